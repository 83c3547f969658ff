"""dVRK patient-side manipulator (PSM): URDF generator and Drake loading helpers.

The URDF (``models/psm/psm.urdf``, regenerate with ``python -m defgoal_sys.scene.psm``) is
built from the PSM's **modified-DH** table (the dVRK's published kinematics). Joint ``i`` maps DH frame
``i-1`` to DH frame ``i`` by

    T_{i-1,i} = RotX(alpha_i) TransX(a_i) RotZ(theta_i) TransZ(d_i),

with ``theta_i = q_i + offset_i`` for revolute joints and ``d_i = q_i + d_offset_i`` for the
prismatic ``outer_insertion``. Since RotZ and TransZ commute, each row becomes one URDF
joint with ``origin = RotX(alpha) TransX(a) RotZ(offset) TransZ(d)`` and axis ``+z``.

Frames:

* ``rcm`` (root link, DH frame 0): the remote centre of motion. :func:`AddPsm` welds it
  to the world at ``X_W_rcm``.
* ``tool_tip`` (massless link welded to the wrist-yaw link): DH frame 6, on the wrist-yaw
  axis (its z axis); the jaw fingers extend along its **+y** axis.

Zero configuration (all q = 0), expressed in the ``rcm`` frame (computed from the table
and checked in tests/scene/test_psm.py):

* the insertion axis (shaft, pointing distally from the instrument base to the tip) is
  ``-z_rcm``; so ``X_W_rcm`` with identity rotation points the shaft straight down;
* the yaw axis (joint 1) is ``-y_rcm`` and the pitch axis (joint 2) is ``-x_rcm``;
  positive yaw swings the tip towards ``+x_rcm``, positive pitch towards ``-y_rcm``;
* the tool tip lies on the shaft line at ``p_rcm_tip = (0, 0, 0.0065 - q_insertion)`` m
  (``0.4318 - 0.4162 - 0.0091``: at q_insertion = 0 the tip is 6.5 mm behind the RCM);
  tool-tip axes: ``x = -x_rcm``, ``y = -z_rcm`` (distal, the jaw direction), ``z = -y_rcm``.

The jaw (revolute about the tool-tip z axis, -0.70 .. 1.40 rad) rotates the moving finger
(link ``jaw_link``) away from the fixed finger carried by ``wrist_yaw_link``: the opening
angle between the fingers equals ``q_jaw`` (no mimic joint, so every joint is actuated).

There is **no collision geometry**: the grasp is modelled by a constraint, and the robot
never needs to touch anything.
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
from defgoal_sys.scene.rotations import rot_x, rot_z, rpy_to_matrix
from defgoal_sys.scene.urdf_text import format_number, format_vector, geometry_xml

_LOGGER = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[2]
PSM_URDF_PATH = REPO_ROOT / "models" / "psm" / "psm.urdf"

PSM_ROBOT_NAME = "psm"
PSM_ARM_JOINT_NAMES = (
    "outer_yaw",
    "outer_pitch",
    "outer_insertion",
    "outer_roll",
    "outer_wrist_pitch",
    "outer_wrist_yaw",
)
PSM_JAW_JOINT_NAME = "jaw"
PSM_JOINT_NAMES = PSM_ARM_JOINT_NAMES + (PSM_JAW_JOINT_NAME,)
PSM_RCM_FRAME_NAME = "rcm"
PSM_TOOL_TIP_FRAME_NAME = "tool_tip"
# Distance (m) from the RCM back to the tool tip at q_insertion = 0, along the shaft.
PSM_TIP_BEHIND_RCM_AT_ZERO_INSERTION_M = 0.4318 - 0.4162 - 0.0091


class PsmError(ValueError):
    """Invalid arguments to the PSM helpers (gains, poses, names, files)."""


@dataclasses.dataclass(frozen=True)
class DhJoint:
    """One modified-DH row plus its URDF joint data.

    Attributes:
        name: URDF joint name.
        kind: ``"revolute"`` or ``"prismatic"``.
        alpha: Twist about the previous x axis (rad).
        a: Offset along the previous x axis (m).
        d: Offset along the new z axis (m); for the prismatic joint the constant joint
            offset (``d = q + d``).
        theta_offset: Rotation about the new z axis added to q (rad); for the prismatic
            joint the constant theta.
        lower: Lower position limit (rad or m).
        upper: Upper position limit (rad or m).
        effort: Effort limit (N m or N), used as the actuator limit.
        velocity: Velocity limit (rad/s or m/s), informational (Drake does not enforce it).
        parent: Parent link name.
        child: Child link name.
    """

    name: str
    kind: str
    alpha: float
    a: float
    d: float
    theta_offset: float
    lower: float
    upper: float
    effort: float
    velocity: float
    parent: str
    child: str


HALF_PI = math.pi / 2.0
PSM_DH_JOINTS = (
    DhJoint("outer_yaw", "revolute", HALF_PI, 0.0, 0.0, HALF_PI, -1.59, 1.59, 20.0, 1.5,
            "rcm", "yaw_link"),
    DhJoint("outer_pitch", "revolute", -HALF_PI, 0.0, 0.0, -HALF_PI, -0.925, 0.925, 20.0, 1.5,
            "yaw_link", "pitch_link"),
    DhJoint("outer_insertion", "prismatic", HALF_PI, 0.0, -0.4318, 0.0, 0.0, 0.24, 40.0, 0.4,
            "pitch_link", "insertion_link"),
    DhJoint("outer_roll", "revolute", 0.0, 0.0, 0.4162, 0.0, -4.54, 4.54, 1.0, 4.0,
            "insertion_link", "roll_link"),
    DhJoint("outer_wrist_pitch", "revolute", -HALF_PI, 0.0, 0.0, -HALF_PI, -1.40, 1.40, 0.5,
            4.0, "roll_link", "wrist_pitch_link"),
    DhJoint("outer_wrist_yaw", "revolute", -HALF_PI, 0.0091, 0.0, -HALF_PI, -1.40, 1.40, 0.5,
            4.0, "wrist_pitch_link", "wrist_yaw_link"),
)
PSM_JAW_LIMITS = (-0.70, 1.40)
PSM_JAW_EFFORT = 0.5
PSM_JAW_VELOCITY = 4.0
PSM_JOINT_LIMITS: dict[str, tuple[float, float]] = {
    **{joint.name: (joint.lower, joint.upper) for joint in PSM_DH_JOINTS},
    PSM_JAW_JOINT_NAME: PSM_JAW_LIMITS,
}

# Default PD gains (kp in N m/rad or N/m, kd in N m s/rad or N s/m), sized for SAP's
# implicit PD at dt 0.01 s against gravity on the link masses below.
DEFAULT_KP: dict[str, float] = {
    "outer_yaw": 2000.0, "outer_pitch": 2000.0, "outer_insertion": 20000.0,
    "outer_roll": 20.0, "outer_wrist_pitch": 10.0, "outer_wrist_yaw": 10.0, "jaw": 5.0,
}
DEFAULT_KD: dict[str, float] = {
    "outer_yaw": 100.0, "outer_pitch": 100.0, "outer_insertion": 1000.0,
    "outer_roll": 0.5, "outer_wrist_pitch": 0.2, "outer_wrist_yaw": 0.2, "jaw": 0.1,
}

# Motor inertia reflected through the transmission (kg m^2, kg for the prismatic joint):
# real drives have it, and it keeps SAP's joint-limit and PD constraints well conditioned
# on the gram-scale wrist links (without it a commanded wrist angle beyond a limit
# overshoots the limit by tens of mrad).
REFLECTED_INERTIA: dict[str, float] = {
    "outer_yaw": 0.02, "outer_pitch": 0.02, "outer_insertion": 0.1,
    "outer_roll": 2e-4, "outer_wrist_pitch": 2e-4, "outer_wrist_yaw": 2e-4, "jaw": 1e-4,
}
DRAKE_XML_NAMESPACE = "http://drake.mit.edu"


@dataclasses.dataclass(frozen=True)
class _Primitive:
    """A visual/inertial primitive: ``("box", (sx, sy, sz))``, ``("cylinder", (r, L))``
    (axis along its local z) or ``("sphere", (r,))``, at ``xyz``/``rpy`` in the link frame."""

    shape: str
    dims: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str = "grey"


@dataclasses.dataclass(frozen=True)
class _LinkSpec:
    name: str
    mass: float  # kg; 0 means massless (no <inertial>)
    inertial: _Primitive | None  # uniform-density body whose inertia the link gets
    visuals: tuple[_Primitive, ...]


_MATERIALS = {
    "grey": (0.6, 0.6, 0.62, 1.0),
    "dark": (0.2, 0.2, 0.22, 1.0),
    "steel": (0.8, 0.8, 0.85, 1.0),
    "blue": (0.25, 0.45, 0.8, 1.0),
}

_SHAFT_RADIUS_M = 0.00425
_FINGER_LENGTH_M = 0.0102
_FINGER = (0.0012, _FINGER_LENGTH_M, 0.003)  # box: x (opening direction), y (distal), z


def _link_specs() -> tuple[_LinkSpec, ...]:
    """Links in their DH frames (axes at zero configuration in the module docstring)."""
    shaft = _Primitive("cylinder", (_SHAFT_RADIUS_M, 0.4162), (0.0, 0.0, -0.2081), material="steel")
    return (
        _LinkSpec("rcm", 0.0, None, (_Primitive("sphere", (0.004,), material="blue"),)),
        # Yaw frame: a column behind the RCM (x1 points back along the shaft at q = 0).
        _LinkSpec("yaw_link", 1.0, _Primitive("box", (0.30, 0.06, 0.06), (0.62, 0.0, 0.0)),
                  (_Primitive("box", (0.30, 0.06, 0.06), (0.62, 0.0, 0.0)),)),
        # Pitch arm (the parallelogram, serialised): beside the instrument, along +y2.
        _LinkSpec("pitch_link", 0.8, _Primitive("box", (0.04, 0.30, 0.04), (0.07, 0.45, 0.0)),
                  (_Primitive("box", (0.04, 0.30, 0.04), (0.07, 0.45, 0.0)),)),
        # Insertion carriage + instrument housing at the instrument base (z3 distal).
        _LinkSpec("insertion_link", 0.5,
                  _Primitive("box", (0.10, 0.06, 0.08), (0.03, 0.0, -0.04)),
                  (_Primitive("box", (0.06, 0.05, 0.08), (0.06, 0.0, -0.04), material="dark"),
                   _Primitive("box", (0.05, 0.05, 0.05), (0.0, 0.0, -0.025), material="blue"))),
        # Instrument shaft: from the instrument base (z4 = -0.4162) to the wrist (z4 = 0).
        _LinkSpec("roll_link", 0.05, shaft, (shaft,)),
        # Wrist pitch link: from the pitch axis (z5) 9.1 mm distally (x5) to the yaw axis.
        _LinkSpec("wrist_pitch_link", 0.02,
                  _Primitive("box", (0.0091, 0.0085, 0.006), (0.00455, 0.0, 0.0)),
                  (_Primitive("box", (0.0091, 0.0085, 0.006), (0.00455, 0.0, 0.0),
                              material="steel"),
                   _Primitive("cylinder", (0.003, 0.0085), material="dark"))),
        # Wrist yaw link: the yaw pulley and the fixed finger (+x6 side), fingers along +y6.
        _LinkSpec("wrist_yaw_link", 0.01,
                  _Primitive("box", _FINGER, (0.0006, _FINGER_LENGTH_M / 2.0, 0.0)),
                  (_Primitive("box", _FINGER, (0.0006, _FINGER_LENGTH_M / 2.0, 0.0),
                              material="steel"),
                   _Primitive("cylinder", (0.002, 0.006), material="dark"))),
        _LinkSpec("tool_tip", 0.0, None, ()),
        # Moving finger (-x6 side); positive jaw angle rotates it away from the fixed one.
        _LinkSpec("jaw_link", 0.01,
                  _Primitive("box", _FINGER, (-0.0006, _FINGER_LENGTH_M / 2.0, 0.0)),
                  (_Primitive("box", _FINGER, (-0.0006, _FINGER_LENGTH_M / 2.0, 0.0),
                              material="steel"),)),
    )






def _matrix_to_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`defgoal_sys.scene.rotations.rpy_to_matrix`; at gimbal lock (|pitch| = pi/2) roll is set to 0."""
    pitch = math.atan2(-rotation[2, 0], math.hypot(rotation[0, 0], rotation[1, 0]))
    if math.cos(pitch) > 1e-9:
        roll = math.atan2(rotation[2, 1], rotation[2, 2])
        yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    else:
        roll = 0.0
        yaw = math.atan2(-rotation[0, 1], rotation[1, 1])
    rpy = (roll, pitch, yaw)
    if not np.allclose(rpy_to_matrix(rpy), rotation, atol=1e-12):
        raise AssertionError(f"rpy extraction failed for {rotation.tolist()}")
    return rpy


def dh_joint_origin(joint: DhJoint) -> tuple[np.ndarray, np.ndarray]:
    """Fixed part of a DH row as a URDF joint origin.

    Args:
        joint: The DH row.

    Returns:
        ``(xyz (3,), rpy (3,))`` of ``RotX(alpha) TransX(a) RotZ(theta0) TransZ(d0)``, where
        ``theta0``/``d0`` are the row's constant theta offset and d (the joint's motion,
        ``RotZ(q)`` or ``TransZ(q)``, then follows about/along the child's z axis).
    """
    rotation = rot_x(joint.alpha) @ rot_z(joint.theta_offset)
    xyz = np.array([joint.a, 0.0, 0.0]) + rotation @ np.array([0.0, 0.0, joint.d])
    return xyz, np.array(_matrix_to_rpy(rotation))


def _primitive_inertia(mass: float, primitive: _Primitive) -> np.ndarray:
    """``(3, 3)`` rotational inertia (kg m^2) about the COM, in the link frame."""
    if primitive.shape == "box":
        sx, sy, sz = primitive.dims
        local = mass / 12.0 * np.diag([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])
    elif primitive.shape == "cylinder":
        radius, length = primitive.dims
        side = mass * (3.0 * radius**2 + length**2) / 12.0
        local = np.diag([side, side, mass * radius**2 / 2.0])
    else:
        local = np.eye(3) * (2.0 / 5.0) * mass * primitive.dims[0] ** 2
    rotation = rpy_to_matrix(primitive.rpy)
    return rotation @ local @ rotation.T




def _geometry_xml(primitive: _Primitive) -> str:
    return geometry_xml(primitive.shape, primitive.dims)


def _link_xml(link: _LinkSpec) -> list[str]:
    lines = [f'  <link name="{link.name}">']
    if link.mass > 0.0 and link.inertial is not None:
        inertia = _primitive_inertia(link.mass, link.inertial)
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


def _joint_xml(name: str, kind: str, parent: str, child: str, xyz: Sequence[float],
               rpy: Sequence[float], limits: tuple[float, float, float, float] | None) -> list[str]:
    lines = [
        f'  <joint name="{name}" type="{kind}">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
        f'    <origin xyz="{format_vector(xyz)}" rpy="{format_vector(rpy)}"/>',
    ]
    if limits is not None:
        lower, upper, effort, velocity = limits
        lines += [
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{format_number(lower)}" upper="{format_number(upper)}" effort="{format_number(effort)}" '
            f'velocity="{format_number(velocity)}"/>',
        ]
    lines.append("  </joint>")
    return lines


def _transmission_xml(joint_name: str) -> list[str]:
    reflected = REFLECTED_INERTIA[joint_name]
    return [
        f'  <transmission name="{joint_name}_transmission">',
        "    <type>transmission_interface/SimpleTransmission</type>",
        f'    <joint name="{joint_name}">',
        "      <hardwareInterface>hardware_interface/EffortJointInterface</hardwareInterface>",
        "    </joint>",
        f'    <actuator name="{joint_name}_actuator">',
        "      <mechanicalReduction>1</mechanicalReduction>",
        f'      <drake:rotor_inertia value="{format_number(reflected)}"/>',
        '      <drake:gear_ratio value="1"/>',
        "    </actuator>",
        "  </transmission>",
    ]


def psm_urdf_text(robot_name: str = PSM_ROBOT_NAME) -> str:
    """Generates the PSM URDF.

    Args:
        robot_name: The ``<robot name>`` (becomes the Drake model instance name).

    Returns:
        The URDF document as a string (deterministic, newline-terminated).
    """
    if not robot_name or any(ch in robot_name for ch in "<>&\"' "):
        raise PsmError(f"robot_name: expected a non-empty XML-safe name, got {robot_name!r}")
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by defgoal_sys/scene/psm.py (python -m defgoal_sys.scene.psm); "
        "do not edit. -->",
        "<!-- dVRK PSM from its modified-DH table. No collision geometry on purpose: the "
        "grasp is modelled by a constraint, so the robot never needs contact. -->",
        f'<robot name="{robot_name}" xmlns:drake="{DRAKE_XML_NAMESPACE}">',
    ]
    for name, rgba in _MATERIALS.items():
        lines += [f'  <material name="{name}">', f'    <color rgba="{format_vector(rgba)}"/>',
                  "  </material>"]
    for link in _link_specs():
        lines += _link_xml(link)
    for joint in PSM_DH_JOINTS:
        xyz, rpy = dh_joint_origin(joint)
        lines += _joint_xml(joint.name, joint.kind, joint.parent, joint.child, xyz, rpy,
                            (joint.lower, joint.upper, joint.effort, joint.velocity))
    lines += _joint_xml("tool_tip_weld", "fixed", "wrist_yaw_link", PSM_TOOL_TIP_FRAME_NAME,
                        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None)
    lines += _joint_xml(PSM_JAW_JOINT_NAME, "revolute", "wrist_yaw_link", "jaw_link",
                        (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                        (*PSM_JAW_LIMITS, PSM_JAW_EFFORT, PSM_JAW_VELOCITY))
    for joint_name in PSM_JOINT_NAMES:
        lines += _transmission_xml(joint_name)
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_psm_urdf(path: str | os.PathLike = PSM_URDF_PATH) -> Path:
    """Writes :func:`psm_urdf_text` atomically to ``path`` and returns the path."""
    return atomic_write_text(path, psm_urdf_text())


@dataclasses.dataclass(frozen=True)
class PsmHandles:
    """What :func:`AddPsm` added to a plant.

    Attributes:
        model_instance: The PSM's model instance.
        rcm_frame: Body frame of the ``rcm`` link (welded to the world at ``X_W_rcm``).
        tool_tip_frame: Body frame of the ``tool_tip`` link (DH frame 6).
        jaw_joint: The ``jaw`` revolute joint.
        arm_joint_names: The six arm joints, base to tip (:data:`PSM_ARM_JOINT_NAMES`).
    """

    model_instance: ModelInstanceIndex
    rcm_frame: Frame
    tool_tip_frame: Frame
    jaw_joint: RevoluteJoint
    arm_joint_names: tuple[str, ...] = PSM_ARM_JOINT_NAMES


def _resolve_gains(
    gains: float | Mapping[str, float] | None, defaults: Mapping[str, float], name: str
) -> dict[str, float]:
    """Per-joint gains from a scalar (all joints), a partial mapping, or None (defaults)."""
    if gains is None:
        resolved = dict(defaults)
    elif isinstance(gains, Mapping):
        unknown = sorted(set(gains) - set(PSM_JOINT_NAMES))
        if unknown:
            raise PsmError(f"{name}: expected keys among {list(PSM_JOINT_NAMES)}, got {unknown}")
        resolved = {**defaults, **{key: float(value) for key, value in gains.items()}}
    elif isinstance(gains, (int, float, np.floating, np.integer)) and not isinstance(gains, bool):
        resolved = {joint: float(gains) for joint in PSM_JOINT_NAMES}
    else:
        raise PsmError(f"{name}: expected a number, a mapping joint -> number, or None, "
                       f"got {type(gains).__name__}")
    bad = {key: value for key, value in resolved.items()
           if not (math.isfinite(value) and value >= 0.0)}
    if bad:
        raise PsmError(f"{name}: expected finite gains >= 0, got {bad}")
    return resolved


def _named_urdf_text(urdf_path: Path, model_name: str) -> str:
    """Reads the URDF file and renames its robot to ``model_name``."""
    if not urdf_path.is_file():
        raise PsmError(f"urdf_path: expected an existing URDF file, got {urdf_path} "
                       "(regenerate with: python -m defgoal_sys.scene.psm)")
    if not model_name or any(ch in model_name for ch in "<>&\"' "):
        raise PsmError(f"model_name: expected a non-empty XML-safe name, got {model_name!r}")
    text = urdf_path.read_text()
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as error:
        raise PsmError(f"urdf_path: {urdf_path} is not valid XML: {error}") from error
    if root.tag != "robot":
        raise PsmError(f"urdf_path: expected a <robot> document, got <{root.tag}>")
    # Textual rename: Drake matches the literal "drake:" prefix, which ElementTree rewrites.
    renamed, count = re.subn(r'<robot name="[^"]*"', f'<robot name="{model_name}"', text, count=1)
    if count != 1:
        raise PsmError(f'urdf_path: expected a <robot name="..."> tag in {urdf_path}')
    return renamed


def _add_psm_model(plant: MultibodyPlant, X_W_rcm: RigidTransform, model_name: str,
                   urdf_path: Path) -> PsmHandles:
    """Parses the PSM into ``plant`` and welds its ``rcm`` link at ``X_W_rcm``."""
    if not isinstance(X_W_rcm, RigidTransform):
        raise PsmError(f"X_W_rcm: expected a pydrake RigidTransform, got {type(X_W_rcm).__name__}")
    if plant.is_finalized():
        raise PsmError("plant: expected a plant that is not finalized yet, got a finalized one")
    if plant.HasModelInstanceNamed(model_name):
        raise PsmError(
            f"model_name: expected a new model instance name, got existing {model_name!r}")
    urdf_text = _named_urdf_text(urdf_path, model_name)
    (instance,) = Parser(plant).AddModelsFromString(urdf_text, "urdf")
    rcm_frame = plant.GetFrameByName(PSM_RCM_FRAME_NAME, instance)
    plant.WeldFrames(plant.world_frame(), rcm_frame, X_W_rcm)
    return PsmHandles(
        model_instance=instance,
        rcm_frame=rcm_frame,
        tool_tip_frame=plant.GetFrameByName(PSM_TOOL_TIP_FRAME_NAME, instance),
        jaw_joint=plant.GetJointByName(PSM_JAW_JOINT_NAME, instance),
    )


def AddPsm(  # pylint: disable=invalid-name  (Drake naming convention)
    plant: MultibodyPlant,
    *,
    X_W_rcm: RigidTransform,
    model_name: str = PSM_ROBOT_NAME,
    kp: float | Mapping[str, float] | None = None,
    kd: float | Mapping[str, float] | None = None,
    urdf_path: str | os.PathLike = PSM_URDF_PATH,
) -> PsmHandles:
    """Adds a PD position-controlled PSM to a (not yet finalized) MultibodyPlant.

    The ``rcm`` link is welded to the world at ``X_W_rcm`` (with identity rotation the shaft
    points down, -z_W, at zero configuration). Every actuator gets SAP's implicit PD
    controller; after finalizing, command it through
    ``plant.get_desired_state_input_port(handles.model_instance)`` with the 14-vector
    ``[q_desired (7), v_desired (7)]`` in joint order :data:`PSM_JOINT_NAMES` (the order of
    the model's actuators, which equals its position order). The plant must use the SAP
    discrete solver for PD control to act. Efforts are clamped at the URDF effort limits.

    Args:
        plant: A ``MultibodyPlant`` (may already hold other models), not finalized.
        X_W_rcm: ``RigidTransform`` pose of the RCM in the world.
        model_name: Name of the new model instance (use distinct names for several PSMs).
        kp: Proportional gains: None (per-joint :data:`DEFAULT_KP`), one number for all
            joints, or a mapping joint name -> gain (others default). N m/rad or N/m.
        kd: Derivative gains, same forms (:data:`DEFAULT_KD`). N m s/rad or N s/m.
        urdf_path: The PSM URDF (default: the committed ``models/psm/psm.urdf``).

    Returns:
        :class:`PsmHandles`.

    Raises:
        PsmError: On a finalized plant, a taken model name, bad gains, a non-RigidTransform
            pose or a missing/invalid URDF.
    """
    kp_by_joint = _resolve_gains(kp, DEFAULT_KP, "kp")
    kd_by_joint = _resolve_gains(kd, DEFAULT_KD, "kd")
    handles = _add_psm_model(plant, X_W_rcm, model_name, Path(urdf_path))
    # GetJointActuatorIndices(model_instance) is empty before Finalize(): filter all.
    all_actuators: list[JointActuator] = [plant.get_mutable_joint_actuator(index)
                                          for index in plant.GetJointActuatorIndices()]
    actuators = [a for a in all_actuators if a.model_instance() == handles.model_instance]
    actuated = sorted(actuator.joint().name() for actuator in actuators)
    if actuated != sorted(PSM_JOINT_NAMES):
        raise PsmError(f"urdf_path: expected actuators on {sorted(PSM_JOINT_NAMES)}, "
                       f"got {actuated}")
    for actuator in actuators:
        joint_name = actuator.joint().name()
        actuator.set_controller_gains(
            PdControllerGains(p=kp_by_joint[joint_name], d=kd_by_joint[joint_name])
        )
    _LOGGER.debug("added PSM %r with kp %s, kd %s", model_name, kp_by_joint, kd_by_joint)
    return handles


def MakePsmIkPlant(  # pylint: disable=invalid-name  (Drake naming convention)
    X_W_rcm: RigidTransform, *, urdf_path: str | os.PathLike = PSM_URDF_PATH
) -> tuple[MultibodyPlant, PsmHandles]:
    """A finalized continuous-time plant holding only the PSM, for differential IK.

    No PD gains are set (the IK plant is never simulated). Its positions are the seven
    PSM joints in :data:`PSM_JOINT_NAMES` order, identical to the PSM's positions in the
    simulation plant built with :func:`AddPsm` at the same ``X_W_rcm``.

    Args:
        X_W_rcm: ``RigidTransform`` pose of the RCM in the world.
        urdf_path: The PSM URDF.

    Returns:
        ``(plant, handles)``: the finalized ``MultibodyPlant`` and its :class:`PsmHandles`.
    """
    plant = MultibodyPlant(time_step=0.0)
    handles = _add_psm_model(plant, X_W_rcm, PSM_ROBOT_NAME, Path(urdf_path))
    plant.Finalize()
    return plant, handles


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m defgoal_sys.scene.psm [OUTPUT]`` regenerates the PSM URDF."""
    return run_asset_writer(
        argv, prog="python -m defgoal_sys.scene.psm",
        description="Regenerate the dVRK PSM URDF from its modified-DH table.",
        outputs=[AssetOutput("OUTPUT", "URDF file to write", PSM_URDF_PATH)],
        write=lambda path: {"written": write_psm_urdf(path)},
    )


if __name__ == "__main__":
    raise SystemExit(main())
