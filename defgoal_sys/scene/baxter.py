"""Baxter (both arms, laparoscopic tool on the right hand): URDF generator and Drake helpers.

The URDF (``models/baxter/baxter.urdf``, regenerate with ``python -m defgoal_sys.scene.baxter``)
is built from Baxter's published joint table. Every arm joint ``j`` of an arm
maps its parent link frame to its child link frame by

    X_parent_child(q) = Trans(xyz_j) Rot(rpy_j) RotZ(q),

with ``Rot(rpy) = RotZ(yaw) RotY(pitch) RotX(roll)`` (URDF convention). The chain of one arm,
with frame = link name (prefix ``right_`` or ``left_``):

    torso --arm_mount (fixed)--> arm_mount --s0--> upper_shoulder --s1--> lower_shoulder
      --e0--> upper_elbow --e1--> lower_elbow --w0--> upper_forearm --w1--> lower_forearm
      --w2--> wrist --hand (fixed, +0.11355 m along z)--> hand

The arm mounts sit on the torso at ``(0.024645, -/+0.219645, 0.118588)`` m with yaw ``-/+pi/4``
(right/left). Joint names are ``right_s0 .. right_w2`` and ``left_s0 .. left_w2``.

Laparoscopic tool (right hand only), rigidly mounted on ``right_hand``:

* ``right_tool_shaft``: a 0.30 m shaft of radius 5 mm along ``+z`` of ``right_hand`` (an
  adapter housing at its base, the fixed jaw finger at its end);
* ``tool_tip`` (massless link, frame name ``tool_tip``): at the shaft's distal end,
  ``(0, 0, 0.30)`` m in ``right_hand``, with the hand's orientation (its ``+z`` is the shaft
  direction, pointing distally);
* ``right_tool_jaw``: revolute joint about ``+x`` of ``tool_tip`` through its origin, moving
  finger link ``right_tool_jaw_link``. The fingers extend distally (``+z``); the fixed finger
  lies on the ``+y`` side, the moving one on the ``-y`` side, and a positive jaw angle rotates
  the moving finger away from the fixed one (opening angle = ``q_jaw``). The jaw does not move
  ``tool_tip``.

Visual geometry is primitives only (cylinders and boxes); there is **no collision geometry**:
grasps are modelled by constraints, so the robot never needs contact. Inertias are those of
uniform solid cylinders/boxes spanning each link (physically valid by construction). Every
joint has a transmission with a Drake reflected (rotor) inertia.

Joint (position) order of the model instance, also its actuator order and the order of the
desired-state input port: :data:`BAXTER_JOINT_NAMES` = right arm (7), ``right_tool_jaw``,
left arm (7).

Differential IK of the right arm (:func:`MakeBaxterIkPlant`): the IK plant holds the whole
Baxter (15 positions, the same order as in the simulation plant, so the IK output can be fed
straight to the desired-state port). The left arm and the jaw are held by giving them zero
velocity limits: pass :func:`right_arm_velocity_limits` to
``DifferentialInverseKinematicsParameters.set_joint_velocity_limits``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
import xml.etree.ElementTree as ElementTree
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    Frame,
    JointActuator,
    ModelInstanceIndex,
    PdControllerGains,
    RevoluteJoint,
)

from defgoal_sys.scene.asset_cli import AssetOutput, run_asset_writer
from defgoal_sys.scene.mesh_io import atomic_write_text
from defgoal_sys.scene.rotations import rpy_to_matrix
from defgoal_sys.scene.urdf_text import format_number, format_vector, geometry_xml

_LOGGER = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
BAXTER_URDF_PATH = REPO_ROOT / "models" / "baxter" / "baxter.urdf"

BAXTER_ROBOT_NAME = "baxter"
BAXTER_ARM_SIDES = ("right", "left")
BAXTER_ARM_JOINT_SUFFIXES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
BAXTER_RIGHT_ARM_JOINT_NAMES = tuple(f"right_{suffix}" for suffix in BAXTER_ARM_JOINT_SUFFIXES)
BAXTER_LEFT_ARM_JOINT_NAMES = tuple(f"left_{suffix}" for suffix in BAXTER_ARM_JOINT_SUFFIXES)
BAXTER_JAW_JOINT_NAME = "right_tool_jaw"
# Position order of the model instance (= actuator order = desired-state port order).
BAXTER_JOINT_NAMES = (BAXTER_RIGHT_ARM_JOINT_NAMES + (BAXTER_JAW_JOINT_NAME,)
                      + BAXTER_LEFT_ARM_JOINT_NAMES)
BAXTER_TORSO_FRAME_NAME = "torso"
BAXTER_TOOL_TIP_FRAME_NAME = "tool_tip"
BAXTER_RIGHT_HAND_FRAME_NAME = "right_hand"
BAXTER_LEFT_HAND_FRAME_NAME = "left_hand"

# Hand frame offset along z of the wrist link (m), from Baxter's joint table.
BAXTER_HAND_OFFSET_M = 0.11355
# Laparoscopic tool on the right hand: shaft length from the hand frame to the tool tip (m)
# and shaft radius (m).
BAXTER_TOOL_SHAFT_LENGTH_M = 0.30
BAXTER_TOOL_SHAFT_RADIUS_M = 0.005
BAXTER_TOOL_MASS_KG = 0.20
BAXTER_JAW_LIMITS = (-0.2, 1.2)  # rad; 0 = closed, negative = squeezing
BAXTER_JAW_EFFORT = 0.5  # N m
BAXTER_JAW_VELOCITY = 4.0  # rad/s


class BaxterError(ValueError):
    """Invalid arguments to the Baxter helpers (gains, poses, names, files)."""


@dataclasses.dataclass(frozen=True)
class ArmJoint:
    """One row of the Baxter arm joint table plus the geometry of its child link.

    Attributes:
        suffix: Joint name without the arm prefix (``"s0"`` .. ``"w2"``).
        child: Child link name without the arm prefix.
        xyz: Joint origin translation in the parent link frame (m), (3,).
        rpy: Joint origin roll-pitch-yaw (rad), (3,), URDF convention.
        lower: Lower position limit (rad).
        upper: Upper position limit (rad).
        effort: Effort limit (N m), used as the actuator limit.
        velocity: Velocity limit (rad/s), informational (Drake does not enforce it).
        mass: Child link mass (kg).
        radius: Radius (m) of the child link's cylinder (visual and inertia).
    """

    suffix: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower: float
    upper: float
    effort: float
    velocity: float
    mass: float
    radius: float


HALF_PI = math.pi / 2.0
BAXTER_ARM_JOINTS = (
    ArmJoint("s0", "upper_shoulder", (0.055695, 0.0, 0.011038), (0.0, 0.0, 0.0),
             -1.70168, 1.70168, 60.0, 1.5, 5.70, 0.075),
    ArmJoint("s1", "lower_shoulder", (0.069, 0.0, 0.27035), (-HALF_PI, 0.0, 0.0),
             -2.147, 1.047, 60.0, 1.5, 3.23, 0.065),
    ArmJoint("e0", "upper_elbow", (0.102, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI),
             -3.05418, 3.05418, 60.0, 1.5, 4.31, 0.06),
    ArmJoint("e1", "lower_elbow", (0.069, 0.0, 0.26242), (-HALF_PI, -HALF_PI, 0.0),
             -0.05, 2.618, 60.0, 1.5, 2.07, 0.055),
    ArmJoint("w0", "upper_forearm", (0.10359, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI),
             -3.059, 3.059, 20.0, 4.0, 2.25, 0.05),
    ArmJoint("w1", "lower_forearm", (0.01, 0.0, 0.2707), (-HALF_PI, -HALF_PI, 0.0),
             -1.5708, 2.094, 20.0, 4.0, 1.61, 0.045),
    ArmJoint("w2", "wrist", (0.115975, 0.0, 0.0), (HALF_PI, 0.0, HALF_PI),
             -3.059, 3.059, 20.0, 4.0, 0.35, 0.04),
)
BAXTER_HAND_MASS_KG = 0.19
# Arm mounts on the torso: xyz (m) and yaw (rad) per side.
BAXTER_ARM_MOUNTS: dict[str, tuple[tuple[float, float, float], float]] = {
    "right": ((0.024645, -0.219645, 0.118588), -math.pi / 4.0),
    "left": ((0.024645, 0.219645, 0.118588), math.pi / 4.0),
}
BAXTER_JOINT_LIMITS: dict[str, tuple[float, float]] = {
    **{f"{side}_{joint.suffix}": (joint.lower, joint.upper)
       for side in BAXTER_ARM_SIDES for joint in BAXTER_ARM_JOINTS},
    BAXTER_JAW_JOINT_NAME: BAXTER_JAW_LIMITS,
}
BAXTER_JOINT_EFFORTS: dict[str, float] = {
    **{f"{side}_{joint.suffix}": joint.effort
       for side in BAXTER_ARM_SIDES for joint in BAXTER_ARM_JOINTS},
    BAXTER_JAW_JOINT_NAME: BAXTER_JAW_EFFORT,
}


def _per_arm(values: Mapping[str, float]) -> dict[str, float]:
    """Expands ``{suffix: value}`` to both arms' joint names."""
    return {f"{side}_{suffix}": value for side in BAXTER_ARM_SIDES
            for suffix, value in values.items()}


# Default PD gains (kp in N m/rad, kd in N m s/rad), sized for SAP's implicit PD at dt 0.01 s
# holding the arm against gravity without feed-forward (steady-state sag = torque / kp).
# Near critical damping: kd ~ 2 sqrt(kp I) with I ~ 1-5 kg m^2 (shoulder, elbow) and
# ~0.05 kg m^2 (wrist, with the reflected inertia). At a typical working pose the shoulder
# carries ~45 N m of gravity: ~2 mrad of sag, ~2.5 mm at the tool tip.
DEFAULT_KP: dict[str, float] = {
    **_per_arm({"s0": 20000.0, "s1": 20000.0, "e0": 20000.0, "e1": 20000.0,
                "w0": 3000.0, "w1": 3000.0, "w2": 3000.0}),
    BAXTER_JAW_JOINT_NAME: 2.0,
}
DEFAULT_KD: dict[str, float] = {
    **_per_arm({"s0": 600.0, "s1": 600.0, "e0": 400.0, "e1": 400.0,
                "w0": 30.0, "w1": 30.0, "w2": 15.0}),
    BAXTER_JAW_JOINT_NAME: 0.02,
}
# Motor inertia reflected through the transmission (kg m^2): real geared drives have it,
# and it keeps SAP's PD and joint-limit constraints well conditioned on the light links.
REFLECTED_INERTIA: dict[str, float] = {
    **_per_arm({"s0": 0.05, "s1": 0.05, "e0": 0.05, "e1": 0.05,
                "w0": 0.01, "w1": 0.01, "w2": 0.005}),
    BAXTER_JAW_JOINT_NAME: 1e-5,
}
DRAKE_XML_NAMESPACE = "http://drake.mit.edu"

_MATERIALS = {
    "red": (0.62, 0.1, 0.1, 1.0),
    "dark": (0.2, 0.2, 0.22, 1.0),
    "grey": (0.6, 0.6, 0.62, 1.0),
    "steel": (0.8, 0.8, 0.85, 1.0),
}
_FINGER_SIZE_M = (0.006, 0.003, 0.018)  # box: x (jaw axis), y (opening direction), z (distal)
_FINGER_MASS_KG = 0.005
_ADAPTER_SIZE_M = (0.05, 0.05, 0.04)


@dataclasses.dataclass(frozen=True)
class _Shape:
    """A primitive in a link frame: ``("box", (sx, sy, sz))`` or ``("cylinder", (r, L))``
    (axis along its local z), at ``xyz`` (m) / ``rpy`` (rad)."""

    kind: str
    dims: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str = "grey"


@dataclasses.dataclass(frozen=True)
class _Link:
    """A URDF link: mass (kg; 0 = massless, no ``<inertial>``), the uniform-density primitive
    its inertia comes from, and its visuals."""

    name: str
    mass: float
    inertial: _Shape | None
    visuals: tuple[_Shape, ...]


@dataclasses.dataclass(frozen=True)
class _Joint:
    """A URDF joint; ``limits`` = ``(lower, upper, effort, velocity)`` for revolute joints."""

    name: str
    kind: str
    parent: str
    child: str
    xyz: tuple[float, ...]
    rpy: tuple[float, ...] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    limits: tuple[float, float, float, float] | None = None






def _segment_cylinder(end: Sequence[float], radius: float, material: str) -> _Shape:
    """Solid cylinder from the link origin to ``end`` (3,) m: centre and rpy aligning its z."""
    end_point = np.asarray(end, dtype=float)
    length = float(np.linalg.norm(end_point))
    direction = end_point / length
    # RotY(pitch) RotX(roll) e_z = (cos(roll) sin(pitch), -sin(roll), cos(roll) cos(pitch)).
    roll = -math.asin(direction[1])
    pitch = math.atan2(direction[0], direction[2])
    center = tuple(float(value) for value in 0.5 * end_point)
    return _Shape("cylinder", (radius, length), center, (roll, pitch, 0.0), material)


def _shape_inertia(mass: float, shape: _Shape) -> np.ndarray:
    """(3, 3) rotational inertia (kg m^2) of a uniform solid about its centre, link frame."""
    if shape.kind == "box":
        sx, sy, sz = shape.dims
        local = mass / 12.0 * np.diag([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])
    else:
        radius, length = shape.dims
        side = mass * (3.0 * radius**2 + length**2) / 12.0
        local = np.diag([side, side, mass * radius**2 / 2.0])
    rotation = rpy_to_matrix(shape.rpy)
    return rotation @ local @ rotation.T


def _arm_links(side: str) -> list[_Link]:
    """Mount, the seven moving links and the hand of one arm, in their link frames."""
    links = [_Link(f"{side}_arm_mount", 0.0, None,
                   (_Shape("cylinder", (0.08, 0.02), (0.0, 0.0, 0.01), material="dark"),))]
    next_origins = [joint.xyz for joint in BAXTER_ARM_JOINTS[1:]]
    next_origins.append((0.0, 0.0, BAXTER_HAND_OFFSET_M))
    for joint, end in zip(BAXTER_ARM_JOINTS, next_origins):
        body = _segment_cylinder(end, joint.radius, "red")
        housing = _Shape("cylinder", (joint.radius * 1.05, 2.0 * joint.radius), material="dark")
        links.append(_Link(f"{side}_{joint.child}", joint.mass, body, (body, housing)))
    flange = _Shape("cylinder", (0.04, 0.02), (0.0, 0.0, -0.01), material="dark")
    links.append(_Link(f"{side}_hand", BAXTER_HAND_MASS_KG, flange, (flange,)))
    return links


def _tool_links() -> list[_Link]:
    """The laparoscopic tool on ``right_hand``: shaft (with adapter and fixed finger), the
    massless ``tool_tip`` and the moving jaw finger."""
    length = BAXTER_TOOL_SHAFT_LENGTH_M
    shaft = _Shape("cylinder", (BAXTER_TOOL_SHAFT_RADIUS_M, length), (0.0, 0.0, length / 2.0),
                   material="steel")
    adapter = _Shape("box", _ADAPTER_SIZE_M, (0.0, 0.0, _ADAPTER_SIZE_M[2] / 2.0),
                     material="dark")
    half_y, half_z = _FINGER_SIZE_M[1] / 2.0, _FINGER_SIZE_M[2] / 2.0
    fixed_finger = _Shape("box", _FINGER_SIZE_M, (0.0, half_y, length + half_z), material="steel")
    moving_finger = _Shape("box", _FINGER_SIZE_M, (0.0, -half_y, half_z), material="steel")
    return [
        _Link("right_tool_shaft", BAXTER_TOOL_MASS_KG, shaft, (shaft, adapter, fixed_finger)),
        _Link(BAXTER_TOOL_TIP_FRAME_NAME, 0.0, None, ()),
        _Link("right_tool_jaw_link", _FINGER_MASS_KG, moving_finger, (moving_finger,)),
    ]


def _arm_joints(side: str) -> list[_Joint]:
    """Mount weld, the seven revolute joints and the hand weld of one arm."""
    mount_xyz, mount_yaw = BAXTER_ARM_MOUNTS[side]
    joints = [_Joint(f"{side}_arm_mount_weld", "fixed", BAXTER_TORSO_FRAME_NAME,
                     f"{side}_arm_mount", mount_xyz, (0.0, 0.0, mount_yaw))]
    parent = f"{side}_arm_mount"
    for joint in BAXTER_ARM_JOINTS:
        child = f"{side}_{joint.child}"
        joints.append(_Joint(f"{side}_{joint.suffix}", "revolute", parent, child, joint.xyz,
                             joint.rpy, limits=(joint.lower, joint.upper, joint.effort,
                                                joint.velocity)))
        parent = child
    joints.append(_Joint(f"{side}_hand_weld", "fixed", parent, f"{side}_hand",
                         (0.0, 0.0, BAXTER_HAND_OFFSET_M)))
    return joints


def _tool_joints() -> list[_Joint]:
    tip = (0.0, 0.0, BAXTER_TOOL_SHAFT_LENGTH_M)
    return [
        _Joint("right_tool_mount", "fixed", BAXTER_RIGHT_HAND_FRAME_NAME, "right_tool_shaft",
               (0.0, 0.0, 0.0)),
        _Joint("tool_tip_weld", "fixed", "right_tool_shaft", BAXTER_TOOL_TIP_FRAME_NAME, tip),
        _Joint(BAXTER_JAW_JOINT_NAME, "revolute", "right_tool_shaft", "right_tool_jaw_link", tip,
               axis=(1.0, 0.0, 0.0),
               limits=(*BAXTER_JAW_LIMITS, BAXTER_JAW_EFFORT, BAXTER_JAW_VELOCITY)),
    ]




def _geometry_xml(shape: _Shape) -> str:
    return geometry_xml(shape.kind, shape.dims)


def _link_xml(link: _Link) -> list[str]:
    lines = [f'  <link name="{link.name}">']
    if link.mass > 0.0 and link.inertial is not None:
        inertia = _shape_inertia(link.mass, link.inertial)
        lines += [
            "    <inertial>",
            f'      <origin xyz="{format_vector(link.inertial.xyz)}" rpy="0 0 0"/>',
            f'      <mass value="{format_number(link.mass)}"/>',
            f'      <inertia ixx="{format_number(inertia[0, 0])}" ixy="{format_number(inertia[0, 1])}" '
            f'ixz="{format_number(inertia[0, 2])}" iyy="{format_number(inertia[1, 1])}" '
            f'iyz="{format_number(inertia[1, 2])}" izz="{format_number(inertia[2, 2])}"/>',
            "    </inertial>",
        ]
    for index, visual in enumerate(link.visuals):
        lines += [
            f'    <visual name="{link.name}_visual_{index}">',
            f'      <origin xyz="{format_vector(visual.xyz)}" rpy="{format_vector(visual.rpy)}"/>',
            f"      <geometry>{_geometry_xml(visual)}</geometry>",
            f'      <material name="{visual.material}"/>',
            "    </visual>",
        ]
    lines.append("  </link>")
    return lines


def _joint_xml(joint: _Joint) -> list[str]:
    lines = [
        f'  <joint name="{joint.name}" type="{joint.kind}">',
        f'    <parent link="{joint.parent}"/>',
        f'    <child link="{joint.child}"/>',
        f'    <origin xyz="{format_vector(joint.xyz)}" rpy="{format_vector(joint.rpy)}"/>',
    ]
    if joint.limits is not None:
        lower, upper, effort, velocity = joint.limits
        lines += [
            f'    <axis xyz="{format_vector(joint.axis)}"/>',
            f'    <limit lower="{format_number(lower)}" upper="{format_number(upper)}" effort="{format_number(effort)}" '
            f'velocity="{format_number(velocity)}"/>',
        ]
    lines.append("  </joint>")
    return lines


def _transmission_xml(joint_name: str) -> list[str]:
    return [
        f'  <transmission name="{joint_name}_transmission">',
        "    <type>transmission_interface/SimpleTransmission</type>",
        f'    <joint name="{joint_name}">',
        "      <hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface>",
        "    </joint>",
        f'    <actuator name="{joint_name}_actuator">',
        "      <mechanicalReduction>1</mechanicalReduction>",
        f'      <drake:rotor_inertia value="{format_number(REFLECTED_INERTIA[joint_name])}"/>',
        '      <drake:gear_ratio value="1"/>',
        "    </actuator>",
        "  </transmission>",
    ]


def _check_xml_name(name: str, argument: str) -> None:
    if not isinstance(name, str) or not name or any(ch in name for ch in "<>&\"' "):
        raise BaxterError(f"{argument}: expected a non-empty XML-safe name, got {name!r}")


def baxter_urdf_text(robot_name: str = BAXTER_ROBOT_NAME) -> str:
    """Generates the Baxter URDF.

    Args:
        robot_name: The ``<robot name>`` (becomes the Drake model instance name).

    Returns:
        The URDF document as a string (deterministic, newline-terminated).

    Raises:
        BaxterError: If ``robot_name`` is empty or not XML-safe.
    """
    _check_xml_name(robot_name, "robot_name")
    torso = _Link(BAXTER_TORSO_FRAME_NAME, 0.0, None, (
        _Shape("box", (0.28, 0.36, 0.55), (-0.04, 0.0, -0.16), material="dark"),
        _Shape("cylinder", (0.12, 0.5), (-0.04, 0.0, -0.685), material="grey"),
    ))
    links = [torso, *_arm_links("right"), *_tool_links(), *_arm_links("left")]
    joints = [*_arm_joints("right"), *_tool_joints(), *_arm_joints("left")]
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by defgoal_sys/scene/baxter.py (python -m defgoal_sys.scene.baxter); "
        "do not edit. -->",
        "<!-- Baxter from its joint table, laparoscopic tool with a jaw on the right hand. No "
        "collision geometry on purpose: grasps are modelled by constraints, so the robot "
        "never needs contact. -->",
        f'<robot name="{robot_name}" xmlns:drake="{DRAKE_XML_NAMESPACE}">',
    ]
    for name, rgba in _MATERIALS.items():
        lines += [f'  <material name="{name}">', f'    <color rgba="{format_vector(rgba)}"/>',
                  "  </material>"]
    for link in links:
        lines += _link_xml(link)
    for joint in joints:
        lines += _joint_xml(joint)
    for joint_name in BAXTER_JOINT_NAMES:
        lines += _transmission_xml(joint_name)
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_baxter_urdf(path: str | os.PathLike = BAXTER_URDF_PATH) -> Path:
    """Writes :func:`baxter_urdf_text` atomically to ``path`` and returns the path."""
    return atomic_write_text(path, baxter_urdf_text())


@dataclasses.dataclass(frozen=True)
class BaxterHandles:
    """What :func:`AddBaxter` added to a plant.

    Attributes:
        model_instance: The Baxter's model instance.
        torso_frame: Body frame of the ``torso`` link (welded to the world at ``X_W_torso``).
        tool_tip_frame: Body frame of the ``tool_tip`` link (end of the right-hand tool shaft).
        right_arm_joint_names: ``right_s0 .. right_w2``, base to tip.
        left_arm_joint_names: ``left_s0 .. left_w2``, base to tip.
        jaw_joint: The ``right_tool_jaw`` revolute joint.
        right_hand_frame: Body frame of ``right_hand``.
        left_hand_frame: Body frame of ``left_hand``.
    """

    model_instance: ModelInstanceIndex
    torso_frame: Frame
    tool_tip_frame: Frame
    right_arm_joint_names: tuple[str, ...]
    left_arm_joint_names: tuple[str, ...]
    jaw_joint: RevoluteJoint
    right_hand_frame: Frame
    left_hand_frame: Frame


def _resolve_gains(
    gains: float | Mapping[str, float] | None, defaults: Mapping[str, float], name: str
) -> dict[str, float]:
    """Per-joint gains from a scalar (all joints), a partial mapping, or None (defaults)."""
    if gains is None:
        resolved = dict(defaults)
    elif isinstance(gains, Mapping):
        unknown = sorted(set(gains) - set(BAXTER_JOINT_NAMES))
        if unknown:
            raise BaxterError(f"{name}: expected keys among {list(BAXTER_JOINT_NAMES)}, "
                              f"got {unknown}")
        resolved = {**defaults, **{key: float(value) for key, value in gains.items()}}
    elif isinstance(gains, (int, float, np.floating, np.integer)) and not isinstance(gains, bool):
        resolved = {joint: float(gains) for joint in BAXTER_JOINT_NAMES}
    else:
        raise BaxterError(f"{name}: expected a number, a mapping joint -> number, or None, "
                          f"got {type(gains).__name__}")
    bad = {key: value for key, value in resolved.items()
           if not (math.isfinite(value) and value >= 0.0)}
    if bad:
        raise BaxterError(f"{name}: expected finite gains >= 0, got {bad}")
    return resolved


def _named_urdf_text(urdf_path: Path, model_name: str) -> str:
    """Reads the URDF file and renames its robot to ``model_name``."""
    _check_xml_name(model_name, "model_name")
    if not urdf_path.is_file():
        raise BaxterError(f"urdf_path: expected an existing URDF file, got {urdf_path} "
                          "(regenerate with: python -m defgoal_sys.scene.baxter)")
    text = urdf_path.read_text()
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise BaxterError(f"urdf_path: {urdf_path} is not valid XML: {error}") from error
    if root.tag != "robot":
        raise BaxterError(f"urdf_path: expected a <robot> document, got <{root.tag}>")
    # Textual rename: Drake matches the literal "drake:" prefix, which ElementTree rewrites.
    renamed, count = re.subn(r'<robot name="[^"]*"', f'<robot name="{model_name}"', text, count=1)
    if count != 1:
        raise BaxterError(f'urdf_path: expected a <robot name="..."> tag in {urdf_path}')
    return renamed


def _add_baxter_model(plant: MultibodyPlant, X_W_torso: RigidTransform, model_name: str,
                      urdf_path: Path) -> BaxterHandles:
    """Parses the Baxter into ``plant`` and welds its ``torso`` link at ``X_W_torso``."""
    if not isinstance(X_W_torso, RigidTransform):
        raise BaxterError("X_W_torso: expected a pydrake RigidTransform, got "
                          f"{type(X_W_torso).__name__}")
    if not np.all(np.isfinite(X_W_torso.GetAsMatrix34())):
        raise BaxterError(f"X_W_torso: expected a finite pose, got {X_W_torso.GetAsMatrix34()}")
    if plant.is_finalized():
        raise BaxterError("plant: expected a plant that is not finalized yet, got a finalized one")
    if plant.HasModelInstanceNamed(model_name):
        raise BaxterError(
            f"model_name: expected a new model instance name, got existing {model_name!r}")
    urdf_text = _named_urdf_text(urdf_path, model_name)
    (instance,) = Parser(plant).AddModelsFromString(urdf_text, "urdf")
    torso_frame = plant.GetFrameByName(BAXTER_TORSO_FRAME_NAME, instance)
    plant.WeldFrames(plant.world_frame(), torso_frame, X_W_torso)
    return BaxterHandles(
        model_instance=instance,
        torso_frame=torso_frame,
        tool_tip_frame=plant.GetFrameByName(BAXTER_TOOL_TIP_FRAME_NAME, instance),
        right_arm_joint_names=BAXTER_RIGHT_ARM_JOINT_NAMES,
        left_arm_joint_names=BAXTER_LEFT_ARM_JOINT_NAMES,
        jaw_joint=plant.GetJointByName(BAXTER_JAW_JOINT_NAME, instance),
        right_hand_frame=plant.GetFrameByName(BAXTER_RIGHT_HAND_FRAME_NAME, instance),
        left_hand_frame=plant.GetFrameByName(BAXTER_LEFT_HAND_FRAME_NAME, instance),
    )


def AddBaxter(  # pylint: disable=invalid-name  (Drake naming convention)
    plant: MultibodyPlant,
    *,
    X_W_torso: RigidTransform,
    model_name: str = BAXTER_ROBOT_NAME,
    kp: float | Mapping[str, float] | None = None,
    kd: float | Mapping[str, float] | None = None,
    urdf_path: str | os.PathLike = BAXTER_URDF_PATH,
) -> BaxterHandles:
    """Adds a PD position-controlled Baxter to a (not yet finalized) MultibodyPlant.

    The ``torso`` link is welded to the world at ``X_W_torso`` (torso +x forward, +z up).
    Every actuator gets SAP's implicit PD controller; after finalizing, command it through
    ``plant.get_desired_state_input_port(handles.model_instance)`` with the 30-vector
    ``[q_desired (15), v_desired (15)]`` in :data:`BAXTER_JOINT_NAMES` order (the model's
    actuator order, which equals its position order). The plant must use the SAP discrete
    solver for PD control to act. Efforts are clamped at the URDF effort limits (60 N m for
    s0-e1, 20 N m for w0-w2, 0.5 N m for the jaw). There is no gravity feed-forward: the
    steady-state sag of a joint is its gravity torque / kp (a feed-forward torque, if wanted,
    goes into ``plant.get_actuation_input_port(handles.model_instance)``, which SAP adds to
    the PD output).

    Args:
        plant: A ``MultibodyPlant`` (may already hold other models), not finalized.
        X_W_torso: ``RigidTransform`` pose of the torso in the world.
        model_name: Name of the new model instance (distinct names for several robots).
        kp: Proportional gains: None (per-joint :data:`DEFAULT_KP`), one number for all
            joints, or a mapping joint name -> gain (others default). N m/rad.
        kd: Derivative gains, same forms (:data:`DEFAULT_KD`). N m s/rad.
        urdf_path: The Baxter URDF (default: the committed ``models/baxter/baxter.urdf``).

    Returns:
        :class:`BaxterHandles`.

    Raises:
        BaxterError: On a finalized plant, a taken or unsafe model name, bad gains, a
            non-RigidTransform or non-finite pose, or a missing/invalid URDF.
    """
    kp_by_joint = _resolve_gains(kp, DEFAULT_KP, "kp")
    kd_by_joint = _resolve_gains(kd, DEFAULT_KD, "kd")
    handles = _add_baxter_model(plant, X_W_torso, model_name, Path(urdf_path))
    # GetJointActuatorIndices(model_instance) is empty before Finalize(): filter all.
    all_actuators: list[JointActuator] = [plant.get_mutable_joint_actuator(index)
                                          for index in plant.GetJointActuatorIndices()]
    actuators = [a for a in all_actuators if a.model_instance() == handles.model_instance]
    actuated = [actuator.joint().name() for actuator in actuators]
    if actuated != list(BAXTER_JOINT_NAMES):
        raise BaxterError(f"urdf_path: expected actuators on {list(BAXTER_JOINT_NAMES)} in "
                          f"this order, got {actuated}")
    for actuator in actuators:
        joint_name = actuator.joint().name()
        actuator.set_controller_gains(
            PdControllerGains(p=kp_by_joint[joint_name], d=kd_by_joint[joint_name])
        )
    _LOGGER.debug("added Baxter %r with kp %s, kd %s", model_name, kp_by_joint, kd_by_joint)
    return handles


def MakeBaxterIkPlant(  # pylint: disable=invalid-name  (Drake naming convention)
    X_W_torso: RigidTransform, *, urdf_path: str | os.PathLike = BAXTER_URDF_PATH
) -> tuple[MultibodyPlant, BaxterHandles]:
    """A finalized continuous-time plant holding only the Baxter, for differential IK.

    No PD gains are set (the IK plant is never simulated). Its 15 positions are the Baxter
    joints in :data:`BAXTER_JOINT_NAMES` order, identical to the Baxter's positions in a
    simulation plant built with :func:`AddBaxter` at the same ``X_W_torso``; so the IK output
    connects directly to the desired-state port. For differential IK of the right arm's
    ``tool_tip``, hold the left arm and the jaw with zero velocity limits:
    ``params.set_joint_velocity_limits(right_arm_velocity_limits(plant, handles, speed))``.

    Args:
        X_W_torso: ``RigidTransform`` pose of the torso in the world.
        urdf_path: The Baxter URDF.

    Returns:
        ``(plant, handles)``: the finalized ``MultibodyPlant`` and its :class:`BaxterHandles`.

    Raises:
        BaxterError: As :func:`AddBaxter` for the pose and the URDF.
    """
    plant = MultibodyPlant(time_step=0.0)
    handles = _add_baxter_model(plant, X_W_torso, BAXTER_ROBOT_NAME, Path(urdf_path))
    plant.Finalize()
    return plant, handles


def right_arm_velocity_limits(
    plant: MultibodyPlant, handles: BaxterHandles, max_speed_rad_per_s: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Joint velocity limits that let only the right arm move (for differential IK).

    Args:
        plant: A finalized plant holding the Baxter of ``handles`` (e.g. from
            :func:`MakeBaxterIkPlant`).
        handles: Its handles.
        max_speed_rad_per_s: Speed limit of each right-arm joint (rad/s), > 0.

    Returns:
        ``(lower (nv,), upper (nv,))`` over all of ``plant``'s velocities: ``-/+max_speed`` on
        the seven right-arm joints, 0 everywhere else (left arm, jaw, other models).

    Raises:
        BaxterError: On a plant that is not finalized or a non-positive / non-finite speed.
    """
    if not plant.is_finalized():
        raise BaxterError("plant: expected a finalized plant, got one not finalized yet")
    speed = float(max_speed_rad_per_s)
    if not (math.isfinite(speed) and speed > 0.0):
        raise BaxterError(f"max_speed_rad_per_s: expected a finite value > 0, got {speed}")
    upper = np.zeros(plant.num_velocities())
    for name in handles.right_arm_joint_names:
        upper[plant.GetJointByName(name, handles.model_instance).velocity_start()] = speed
    return -upper, upper


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m defgoal_sys.scene.baxter [OUTPUT]`` regenerates the Baxter URDF."""
    return run_asset_writer(
        argv, prog="python -m defgoal_sys.scene.baxter",
        description="Regenerate the Baxter URDF (both arms, laparoscopic tool) from its joint table.",
        outputs=[AssetOutput("OUTPUT", "URDF file to write", BAXTER_URDF_PATH)],
        write=lambda path: {"written": write_baxter_urdf(path)},
    )


if __name__ == "__main__":
    raise SystemExit(main())
