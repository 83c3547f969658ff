"""A parametric, articulated human (right) hand: URDF generator, Drake helpers and an
independent numpy forward kinematics.

Used by the hand-conditioned retraction task (paper Sec. V-C): a hand lies beside the
tissue on the base, an RgbdSensor renders it, and its label-segmented partial-view cloud is
DefGoalNet's contextual cloud. The hand never touches anything: it has **no collision
geometry**, only visuals (illustration + perception roles), like the robots.

Palm frame ``palm`` (the root link; :func:`AddHand` welds it to the world at ``X_W_palm``):

* origin: the wrist point, the centre of the wrist crease at mid-thickness of the palm;
* ``+x``: distal, wrist -> middle-finger MCP (the MCP lies on the x axis);
* ``+y``: radial, towards the thumb (a **right** hand);
* ``+z``: dorsal (back of the hand). A palm-down hand on a table has ``+z`` up.

Geometry, from :class:`HandShape` (all lengths in metres):

* index .. little: MCP joint centres at ``(x_f, y_f, 0)``, equally spaced in y with the
  middle MCP on the x axis (the hand's axis runs along the middle metacarpal) and the index
  and little MCPs one finger radius inside the palm's sides, so the breadth across the
  MCPs equals ``B``, the hand breadth (:attr:`HandShape.mcp_spacing_m`);
* palm: a box ``[0, L_palm] x [y_ulnar, y_radial] x [-T/2, T/2]`` with ``L_palm`` the
  middle MCP's x, ``y_radial - y_ulnar = B`` (:attr:`HandShape.palm_side_y_m`; the box is
  off-centre towards the little finger by about half a finger spacing) and ``T`` the palm
  thickness;
* each long finger: a knuckle link (MCP abduction about ``+z``), then proximal, middle and
  distal phalanges along their ``+x`` (MCP flexion, PIP, DIP, all about ``+y``: a positive
  angle curls the finger towards the palm, ``-z``); phalanx lengths are the
  joint-centre-to-joint-centre ratios of Buchholz, Armstrong and Goldstein (1992),
  "Anthropometric data for describing the kinematics of the human hand", times the hand
  length; the distal link's capsule ends exactly at the fingertip, and the middle finger's
  MCP x is chosen so that wrist -> middle fingertip equals the hand length when flat;
* thumb: CMC joint on the radial, palmar side of the palm near the wrist; links
  ``thumb_cmc`` (abduction about the palm's ``+z``, rest yaw :data:`THUMB_REST_YAW_RAD`),
  ``thumb_metacarpal`` (CMC flexion about its ``+y``, its frame rolled by
  :data:`THUMB_ROLL_RAD` about the thumb axis so flexion swings the thumb across the palm),
  ``thumb_proximal`` (MCP) and ``thumb_distal`` (IP);
* massless frames: ``<finger>_tip`` (fingertip, axes of the distal link) and
  ``palm_centre`` (centre of the palm box).

Every joint ``j`` maps its parent link frame to its child frame by
``X_parent_child(q) = Trans(xyz_j) Rot(rpy_j) Rot(axis_j, q)`` (URDF convention,
``Rot(rpy) = RotZ(yaw) RotY(pitch) RotX(roll)``). Joint names: ``<finger>_mcp_abduction``,
``<finger>_mcp_flexion``, ``<finger>_pip``, ``<finger>_dip`` for index .. little and
``thumb_cmc_abduction``, ``thumb_cmc_flexion``, ``thumb_mcp``, ``thumb_ip``
(:data:`HAND_JOINT_NAMES`, also the model's position order).

A :class:`HandPose` (``curl``, ``spread``, ``thumb_abduction``, each in [0, 1]) maps to joint
angles by :func:`hand_joint_positions`; :func:`SetHandPose` writes them into a context and
locks the joints, so a discrete (SAP) plant keeps the hand still under gravity.
:func:`hand_keypoints_W` evaluates the same kinematics in numpy, without Drake.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from pydrake.geometry import Box, Capsule, RenderLabel, Rgba, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, ModelInstanceIndex, RevoluteJoint
from pydrake.systems.framework import Context

from defgoal_sys.scene.asset_cli import AssetOutput, run_asset_writer
from defgoal_sys.scene.mesh_io import atomic_write_text
from defgoal_sys.scene.rotations import rot_x, rot_y, rot_z, rpy_to_matrix
from defgoal_sys.scene.urdf_text import format_number, format_vector, geometry_xml

HAND_MODEL_NAME = "hand"
HAND_PALM_FRAME_NAME = "palm"
HAND_PALM_CENTRE_FRAME_NAME = "palm_centre"
HAND_FINGERS = ("thumb", "index", "middle", "ring", "little")
HAND_LONG_FINGERS = HAND_FINGERS[1:]
HAND_JOINT_NAMES: tuple[str, ...] = (
    "thumb_cmc_abduction", "thumb_cmc_flexion", "thumb_mcp", "thumb_ip",
    *(f"{finger}_{joint}" for finger in HAND_LONG_FINGERS
      for joint in ("mcp_abduction", "mcp_flexion", "pip", "dip")),
)
# Keypoint name -> name of the frame whose origin it is (all frames are link frames).
HAND_KEYPOINT_FRAMES: dict[str, str] = {
    "wrist": HAND_PALM_FRAME_NAME,
    "palm_centre": HAND_PALM_CENTRE_FRAME_NAME,
    "thumb_cmc": "thumb_metacarpal",
    "thumb_mcp": "thumb_proximal",
    "thumb_ip": "thumb_distal",
    "thumb_tip": "thumb_tip",
    **{name: frame for finger in HAND_LONG_FINGERS for name, frame in (
        (f"{finger}_mcp", f"{finger}_proximal"), (f"{finger}_pip", f"{finger}_middle"),
        (f"{finger}_dip", f"{finger}_distal"), (f"{finger}_tip", f"{finger}_tip"))},
}
HAND_FINGERTIP_KEYPOINTS = tuple(f"{finger}_tip" for finger in HAND_FINGERS)
HAND_MCP_KEYPOINTS = tuple(f"{finger}_mcp" for finger in HAND_FINGERS)

# Segment length / hand length (Buchholz et al. 1992, joint centre to joint centre; the
# distal segment ends at the fingertip). Thumb: metacarpal, proximal, distal.
HAND_SEGMENT_RATIOS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}
# MCP x (distance from the wrist along +x) / hand length. The middle finger's follows from
# the hand length (flat middle fingertip at x = hand length); the others are set back so
# the fingertips end where they do on an adult hand (index ~1 cm and little ~3.5 cm short
# of the middle fingertip, ring about level with the index).
_MIDDLE_MCP_RATIO = 1.0 - sum(HAND_SEGMENT_RATIOS["middle"])
HAND_MCP_X_RATIOS: dict[str, float] = {
    "index": _MIDDLE_MCP_RATIO - 0.010,
    "middle": _MIDDLE_MCP_RATIO,
    "ring": _MIDDLE_MCP_RATIO - 0.020,
    "little": _MIDDLE_MCP_RATIO - 0.050,
}
# Proximal-phalanx radius per finger / HandShape.finger_radius_m; middle and distal
# phalanges taper by the factors below.
HAND_RADIUS_SCALES: dict[str, float] = {
    "thumb": 1.10, "index": 1.0, "middle": 1.0, "ring": 0.95, "little": 0.85,
}
HAND_MIDDLE_PHALANX_TAPER = 0.92
HAND_DISTAL_PHALANX_TAPER = 0.84
# Thumb metacarpal capsule radius / thumb radius (it stands in for the thenar eminence).
THUMB_METACARPAL_RADIUS_SCALE = 1.3
# Thumb CMC joint centre: x / hand length, y / hand breadth; its z puts the bottom of the
# thumb metacarpal (thenar) capsule flush with the palm's palmar face (or at z = 0 when the
# capsule is thicker than half the palm), so a flat palm-down hand lies on its palm.
THUMB_CMC_RATIOS = (0.12, 0.30)
# Rest direction of the thumb metacarpal: yaw from +x towards +y (radial), in the palm
# plane; and the roll of its frame about the thumb axis (pronation), which turns the thumb's
# flexion direction from palmar (-z) towards the little finger.
THUMB_REST_YAW_RAD = 0.45
THUMB_ROLL_RAD = -1.0

# Joint limits (rad), (lower, upper); positive flexion curls towards the palm, positive
# abduction turns a finger radially (towards the thumb) about the palm's +z.
HAND_JOINT_LIMITS: dict[str, tuple[float, float]] = {
    "thumb_cmc_abduction": (-0.20, 1.00),
    "thumb_cmc_flexion": (-0.30, 0.80),
    "thumb_mcp": (-0.10, 1.00),
    "thumb_ip": (-0.20, 1.40),
    **{name: limits for finger in HAND_LONG_FINGERS for name, limits in (
        (f"{finger}_mcp_abduction", (-0.40, 0.40)), (f"{finger}_mcp_flexion", (-0.35, 1.60)),
        (f"{finger}_pip", (-0.05, 1.92)), (f"{finger}_dip", (-0.17, 1.40)))},
}
# Pose -> joint rule (rad at curl = 1, spread = 1, thumb_abduction = 1).
HAND_CURL_ANGLES_RAD = {"mcp_flexion": 1.50, "pip": 1.75, "dip": 1.15}
HAND_SPREAD_ANGLES_RAD = {"index": 0.30, "middle": 0.0, "ring": -0.20, "little": -0.38}
THUMB_CURL_ANGLES_RAD = {"thumb_cmc_flexion": 0.35, "thumb_mcp": 0.60, "thumb_ip": 0.90}
THUMB_ABDUCTION_ANGLE_RAD = 0.70
_JOINT_EFFORT_NM = 2.0
_JOINT_VELOCITY_RAD_S = 5.0

# Uniform density of the hand's solids (kg/m^3); whole adult hand ~0.3-0.5 kg.
HAND_DENSITY_KG_M3 = 1160.0
HAND_SKIN_RGBA = (0.87, 0.70, 0.60, 1.0)
_KNUCKLE_RGBA = (0.82, 0.64, 0.55, 1.0)
DRAKE_XML_NAMESPACE = "http://drake.mit.edu"

# Validated ranges (loose: any adult-ish hand); sample_hand_shape draws inside the narrower
# HAND_SAMPLE_RANGES.
HAND_SHAPE_LIMITS: dict[str, tuple[float, float]] = {
    "hand_length_m": (0.12, 0.26),
    "hand_breadth_m": (0.05, 0.12),
    "palm_thickness_m": (0.015, 0.05),
    "finger_radius_m": (0.004, 0.014),
}
HAND_SAMPLE_RANGES: dict[str, tuple[float, float]] = {
    "hand_length_m": (0.17, 0.20),
    "hand_breadth_m": (0.075, 0.09),
    "palm_thickness_m": (0.025, 0.03),
    "finger_radius_m": (0.007, 0.010),
}


class HandError(ValueError):
    """Invalid arguments to the hand helpers (shape, pose, placement, plant, names)."""


def _check_number(value: object, field: str, lower: float, upper: float, unit: str = "") -> float:
    """``value`` as a float if finite and in [lower, upper], else HandError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise HandError(f"{field}: expected a number in [{lower}, {upper}]{unit}, "
                        f"got {type(value).__name__} {value!r}")
    number = float(value)
    if not (math.isfinite(number) and lower <= number <= upper):
        raise HandError(f"{field}: expected a finite value in [{lower}, {upper}]{unit}, "
                        f"got {number!r}")
    return number


@dataclasses.dataclass(frozen=True)
class HandShape:
    """Sizes of an adult right hand (metres). Segment lengths derive from ``hand_length_m``.

    Attributes:
        hand_length_m: Wrist crease to middle fingertip (adult ~0.17-0.20).
        hand_breadth_m: Across the metacarpal heads, index MCP to little MCP, outer sides
            (adult ~0.075-0.09); also the palm box's width.
        palm_thickness_m: Palm (box) thickness, dorsal to palmar (adult ~0.025-0.03).
        finger_radius_m: Radius of the index/middle proximal phalanx (adult ~0.007-0.010);
            other phalanges scale by :data:`HAND_RADIUS_SCALES` and the tapers.

    Raises:
        HandError: If a field is not a finite number inside :data:`HAND_SHAPE_LIMITS`.
    """

    hand_length_m: float = 0.185
    hand_breadth_m: float = 0.083
    palm_thickness_m: float = 0.027
    finger_radius_m: float = 0.0085

    def __post_init__(self) -> None:
        for field, (lower, upper) in HAND_SHAPE_LIMITS.items():
            object.__setattr__(self, field, _check_number(
                getattr(self, field), f"HandShape.{field}", lower, upper, " m"))

    def segment_lengths(self, finger: str) -> tuple[float, float, float]:
        """Joint-to-joint lengths (m) of a finger's three segments, proximal to distal
        (thumb: metacarpal, proximal, distal; the last ends at the fingertip)."""
        ratios = _finger_ratios(finger)
        return tuple(ratio * self.hand_length_m for ratio in ratios)

    def segment_radii(self, finger: str) -> tuple[float, float, float]:
        """Capsule radii (m) of a finger's three segments, proximal to distal."""
        base = self.finger_radius_m * HAND_RADIUS_SCALES[_check_finger(finger)]
        if finger == "thumb":
            return (THUMB_METACARPAL_RADIUS_SCALE * base, base, HAND_DISTAL_PHALANX_TAPER * base)
        return (base, HAND_MIDDLE_PHALANX_TAPER * base, HAND_DISTAL_PHALANX_TAPER * base)

    def mcp_position_P(self, finger: str) -> np.ndarray:
        """(3,) MCP joint centre of a long finger (thumb: its CMC) in the palm frame, m."""
        if _check_finger(finger) == "thumb":
            thenar_radius = self.segment_radii("thumb")[0]
            return np.array([THUMB_CMC_RATIOS[0] * self.hand_length_m,
                             THUMB_CMC_RATIOS[1] * self.hand_breadth_m,
                             min(0.0, thenar_radius - 0.5 * self.palm_thickness_m)])
        slot = 1 - HAND_LONG_FINGERS.index(finger)  # index 1, middle 0, ring -1, little -2
        return np.array([HAND_MCP_X_RATIOS[finger] * self.hand_length_m,
                         slot * self.mcp_spacing_m, 0.0])

    @property
    def mcp_spacing_m(self) -> float:
        """Lateral (y) spacing of neighbouring long-finger MCPs (m): the four are equally
        spaced, the middle one on the palm's x axis, and the index/little ones one finger
        radius inside the palm's sides, so the breadth across the MCPs is the hand breadth."""
        return (self.hand_breadth_m - self.segment_radii("index")[0]
                - self.segment_radii("little")[0]) / 3.0

    @property
    def palm_side_y_m(self) -> tuple[float, float]:
        """(ulnar, radial) y of the palm box's sides (m); radial - ulnar = hand breadth."""
        return (-2.0 * self.mcp_spacing_m - self.segment_radii("little")[0],
                self.mcp_spacing_m + self.segment_radii("index")[0])

    @property
    def palm_length_m(self) -> float:
        """Length of the palm box: wrist to middle MCP (m)."""
        return HAND_MCP_X_RATIOS["middle"] * self.hand_length_m


def _check_finger(finger: str) -> str:
    if finger not in HAND_FINGERS:
        raise HandError(f"finger: expected one of {list(HAND_FINGERS)}, got {finger!r}")
    return finger


def _finger_ratios(finger: str) -> tuple[float, float, float]:
    return HAND_SEGMENT_RATIOS[_check_finger(finger)]


@dataclasses.dataclass(frozen=True)
class HandPose:
    """The hand's articulation in a few parameters (the world placement is separate).

    Attributes:
        curl: 0 = flat, 1 = fist; scales MCP flexion, PIP and DIP of the four fingers and the
            thumb's CMC flexion, MCP and IP (:func:`hand_joint_positions`).
        spread: 0 = fingers side by side, 1 = fully spread (MCP abduction).
        thumb_abduction: 0 = thumb at rest beside the index, 1 = thumb swung out radially.

    Raises:
        HandError: If a field is not a finite number in [0, 1].
    """

    curl: float = 0.0
    spread: float = 0.0
    thumb_abduction: float = 0.0

    def __post_init__(self) -> None:
        for field in ("curl", "spread", "thumb_abduction"):
            object.__setattr__(self, field, _check_number(
                getattr(self, field), f"HandPose.{field}", 0.0, 1.0))


def _check_type(value: object, expected: type, field: str) -> None:
    if not isinstance(value, expected):
        raise HandError(f"{field}: expected a {expected.__name__}, got {type(value).__name__}")


def hand_joint_positions(shape: HandShape, pose: HandPose) -> dict[str, float]:
    """The rule from pose parameters to joint angles.

    Long fingers: MCP flexion, PIP, DIP = ``curl`` x (1.50, 1.75, 1.15) rad; MCP abduction =
    ``spread`` x (index 0.30, middle 0, ring -0.20, little -0.38) rad. Thumb: CMC flexion,
    MCP, IP = ``curl`` x (0.35, 0.60, 0.90) rad; CMC abduction = ``thumb_abduction`` x 0.70
    rad. All within :data:`HAND_JOINT_LIMITS`.

    Args:
        shape: The hand's sizes (validated; the rule itself does not depend on them).
        pose: The pose.

    Returns:
        ``{joint name: angle (rad)}`` in :data:`HAND_JOINT_NAMES` order.

    Raises:
        HandError: If ``shape``/``pose`` are not a HandShape/HandPose.
    """
    _check_type(shape, HandShape, "shape")
    _check_type(pose, HandPose, "pose")
    angles = {
        "thumb_cmc_abduction": THUMB_ABDUCTION_ANGLE_RAD * pose.thumb_abduction,
        **{name: angle * pose.curl for name, angle in THUMB_CURL_ANGLES_RAD.items()},
    }
    for finger in HAND_LONG_FINGERS:
        angles[f"{finger}_mcp_abduction"] = HAND_SPREAD_ANGLES_RAD[finger] * pose.spread
        for joint, angle in HAND_CURL_ANGLES_RAD.items():
            angles[f"{finger}_{joint}"] = angle * pose.curl
    return {name: float(angles[name]) for name in HAND_JOINT_NAMES}


# --- Model description shared by the URDF and the numpy kinematics. -----------------------
@dataclasses.dataclass(frozen=True)
class _Primitive:
    """A solid in a link frame: ``("box", (sx, sy, sz))``, ``("capsule", (r, L))`` (L = the
    cylinder part, along its local z) or ``("sphere", (r,))``, at ``xyz``/``rpy``."""

    shape: str
    dims: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str = "skin"


@dataclasses.dataclass(frozen=True)
class _LinkSpec:
    name: str
    solid: _Primitive | None  # its visual and (uniform density) inertia; None = massless


@dataclasses.dataclass(frozen=True)
class _JointSpec:
    name: str
    kind: str  # "revolute" or "fixed"
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


_MATERIALS = {"skin": HAND_SKIN_RGBA, "knuckle": _KNUCKLE_RGBA}
_X_AXIS_RPY = (0.0, math.pi / 2.0, 0.0)  # turns a capsule's local z onto the link's +x
_Y = (0.0, 1.0, 0.0)
_Z = (0.0, 0.0, 1.0)


def _capsule_along_x(length: float, radius: float) -> _Primitive:
    """Capsule whose cylinder part spans x in [0, length] of the link frame."""
    return _Primitive("capsule", (radius, length), (0.5 * length, 0.0, 0.0), _X_AXIS_RPY)


def _tuple3(values: Sequence[float]) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


def _model(shape: HandShape) -> tuple[list[_LinkSpec], list[_JointSpec]]:
    """Links (in their frames) and joints (in the parent frames) of the hand."""
    palm_length = shape.palm_length_m
    palm_box = _Primitive("box", (palm_length, shape.hand_breadth_m, shape.palm_thickness_m),
                          (0.5 * palm_length, 0.5 * sum(shape.palm_side_y_m), 0.0))
    links = [_LinkSpec(HAND_PALM_FRAME_NAME, palm_box),
             _LinkSpec(HAND_PALM_CENTRE_FRAME_NAME, None)]
    joints = [_JointSpec("palm_centre_weld", "fixed", HAND_PALM_FRAME_NAME,
                         HAND_PALM_CENTRE_FRAME_NAME, palm_box.xyz)]
    # Thumb.
    lengths, radii = shape.segment_lengths("thumb"), shape.segment_radii("thumb")
    links += [
        _LinkSpec("thumb_cmc", _Primitive("sphere", (radii[0],), material="knuckle")),
        _LinkSpec("thumb_metacarpal", _capsule_along_x(lengths[0], radii[0])),
        _LinkSpec("thumb_proximal", _capsule_along_x(lengths[1], radii[1])),
        _LinkSpec("thumb_distal", _capsule_along_x(lengths[2] - radii[2], radii[2])),
        _LinkSpec("thumb_tip", None),
    ]
    joints += [
        _JointSpec("thumb_cmc_abduction", "revolute", HAND_PALM_FRAME_NAME, "thumb_cmc",
                   _tuple3(shape.mcp_position_P("thumb")), (0.0, 0.0, THUMB_REST_YAW_RAD), _Z),
        _JointSpec("thumb_cmc_flexion", "revolute", "thumb_cmc", "thumb_metacarpal",
                   (0.0, 0.0, 0.0), (THUMB_ROLL_RAD, 0.0, 0.0), _Y),
        _JointSpec("thumb_mcp", "revolute", "thumb_metacarpal", "thumb_proximal",
                   (lengths[0], 0.0, 0.0), axis=_Y),
        _JointSpec("thumb_ip", "revolute", "thumb_proximal", "thumb_distal",
                   (lengths[1], 0.0, 0.0), axis=_Y),
        _JointSpec("thumb_tip_weld", "fixed", "thumb_distal", "thumb_tip", (lengths[2], 0.0, 0.0)),
    ]
    for finger in HAND_LONG_FINGERS:
        lengths, radii = shape.segment_lengths(finger), shape.segment_radii(finger)
        links += [
            _LinkSpec(f"{finger}_knuckle", _Primitive("sphere", (radii[0],), material="knuckle")),
            _LinkSpec(f"{finger}_proximal", _capsule_along_x(lengths[0], radii[0])),
            _LinkSpec(f"{finger}_middle", _capsule_along_x(lengths[1], radii[1])),
            _LinkSpec(f"{finger}_distal", _capsule_along_x(lengths[2] - radii[2], radii[2])),
            _LinkSpec(f"{finger}_tip", None),
        ]
        joints += [
            _JointSpec(f"{finger}_mcp_abduction", "revolute", HAND_PALM_FRAME_NAME,
                       f"{finger}_knuckle", _tuple3(shape.mcp_position_P(finger)), axis=_Z),
            _JointSpec(f"{finger}_mcp_flexion", "revolute", f"{finger}_knuckle",
                       f"{finger}_proximal", (0.0, 0.0, 0.0), axis=_Y),
            _JointSpec(f"{finger}_pip", "revolute", f"{finger}_proximal", f"{finger}_middle",
                       (lengths[0], 0.0, 0.0), axis=_Y),
            _JointSpec(f"{finger}_dip", "revolute", f"{finger}_middle", f"{finger}_distal",
                       (lengths[1], 0.0, 0.0), axis=_Y),
            _JointSpec(f"{finger}_tip_weld", "fixed", f"{finger}_distal", f"{finger}_tip",
                       (lengths[2], 0.0, 0.0)),
        ]
    for link in links:
        if link.solid is not None and link.solid.shape == "capsule" and link.solid.dims[1] <= 0.0:
            raise HandError(f"shape: expected fingertip segments longer than their radius, got "
                            f"{link.name} cylinder length {link.solid.dims[1]:.4g} m "
                            f"(finger_radius_m {shape.finger_radius_m} too large for "
                            f"hand_length_m {shape.hand_length_m})")
    return links, joints






def _axis_rotation(axis: Sequence[float], angle: float) -> np.ndarray:
    """Rotation by ``angle`` about a unit coordinate axis (+x, +y or +z)."""
    index = int(np.argmax(np.abs(axis)))
    return (rot_x, rot_y, rot_z)[index](angle if axis[index] > 0.0 else -angle)


def _homogeneous(rotation: np.ndarray, translation: Sequence[float]) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def _link_poses_P(shape: HandShape, pose: HandPose) -> dict[str, np.ndarray]:
    """4x4 pose of every link frame in the palm frame (numpy kinematics, no Drake)."""
    _, joints = _model(shape)
    angles = hand_joint_positions(shape, pose)
    poses = {HAND_PALM_FRAME_NAME: np.eye(4)}
    for joint in joints:  # listed parent before child
        rotation = rpy_to_matrix(joint.rpy)
        if joint.kind == "revolute":
            rotation = rotation @ _axis_rotation(joint.axis, angles[joint.name])
        poses[joint.child] = poses[joint.parent] @ _homogeneous(rotation, joint.xyz)
    return poses


def _check_placement(X_W_palm: object) -> np.ndarray:
    """4x4 of a finite RigidTransform, else HandError."""
    if not isinstance(X_W_palm, RigidTransform):
        raise HandError("X_W_palm: expected a pydrake RigidTransform, got "
                        f"{type(X_W_palm).__name__}")
    matrix = X_W_palm.GetAsMatrix4()
    if not np.all(np.isfinite(matrix)):
        raise HandError(f"X_W_palm: expected a finite pose, got {matrix.tolist()}")
    return matrix


def hand_keypoints_W(shape: HandShape, pose: HandPose,
                     X_W_palm: RigidTransform) -> dict[str, np.ndarray]:
    """Hand keypoints in the world, by numpy forward kinematics (independent of Drake).

    Args:
        shape: The hand's sizes.
        pose: Its articulation.
        X_W_palm: Pose of the palm frame in the world.

    Returns:
        ``{name: (3,) position (m)}`` for every key of :data:`HAND_KEYPOINT_FRAMES`:
        ``wrist``, ``palm_centre``, ``thumb_cmc``, ``thumb_mcp``, ``thumb_ip``, ``thumb_tip``
        and ``<finger>_mcp``, ``<finger>_pip``, ``<finger>_dip``, ``<finger>_tip`` for index
        .. little. Each is the origin of the frame named in :data:`HAND_KEYPOINT_FRAMES`
        (``<finger>_tip`` = the end of the finger's capsule).

    Raises:
        HandError: On a bad shape, pose or placement.
    """
    X_W_P = _check_placement(X_W_palm)
    poses = _link_poses_P(shape, pose)
    return {name: (X_W_P @ poses[frame])[:3, 3].copy()
            for name, frame in HAND_KEYPOINT_FRAMES.items()}


def hand_direction_W(shape: HandShape, X_W_palm: RigidTransform, *,
                     plane_normal_W: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The hand's pointing direction in the base plane: wrist -> middle MCP, projected, unit.

    The middle MCP is fixed in the palm, so the direction does not depend on the pose.

    Args:
        shape: The hand's sizes.
        X_W_palm: Pose of the palm frame in the world.
        plane_normal_W: (3,) normal of the base plane (default: world +z).

    Returns:
        (3,) unit vector in the world, orthogonal to ``plane_normal_W``.

    Raises:
        HandError: On a bad shape or placement, a zero/non-finite normal, or a hand that
            points along the normal (no direction in the plane).
    """
    normal = np.asarray(plane_normal_W, dtype=float)
    if normal.shape != (3,) or not np.all(np.isfinite(normal)) or np.linalg.norm(normal) < 1e-12:
        raise HandError(f"plane_normal_W: expected a finite non-zero (3,) vector, got "
                        f"{normal.tolist()}")
    normal = normal / np.linalg.norm(normal)
    keypoints = hand_keypoints_W(shape, HandPose(), X_W_palm)
    direction = keypoints["middle_mcp"] - keypoints["wrist"]
    direction = direction - np.dot(direction, normal) * normal
    norm = float(np.linalg.norm(direction))
    if norm < 1e-6 * shape.palm_length_m:
        raise HandError("X_W_palm: expected a hand whose wrist -> middle MCP direction is not "
                        f"along the plane normal {normal.tolist()}, got in-plane length "
                        f"{norm:.3g} m")
    return direction / norm


def _primitive_points_and_radius(primitive: _Primitive) -> tuple[np.ndarray, float]:
    """A solid as (points (K, 3) in its link frame, radius): the solid is the set of points
    within ``radius`` of the points' convex hull (box: 8 corners, radius 0)."""
    rotation = rpy_to_matrix(primitive.rpy)
    centre = np.asarray(primitive.xyz)
    if primitive.shape == "box":
        half = 0.5 * np.asarray(primitive.dims)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return centre + (corners * half) @ rotation.T, 0.0
    if primitive.shape == "capsule":
        radius, length = primitive.dims
        ends = np.array([[0.0, 0.0, -0.5 * length], [0.0, 0.0, 0.5 * length]])
        return centre + ends @ rotation.T, radius
    return centre[None, :], primitive.dims[0]


def MakeHandRestingPose(  # pylint: disable=invalid-name  (Drake naming convention)
    shape: HandShape, pose: HandPose, *, p_W_xy: Sequence[float], yaw_rad: float,
    palm_up: bool = False, base_z_m: float = 0.0,
) -> RigidTransform:
    """``X_W_palm`` of a hand lying on a horizontal base, its lowest surface point on it.

    Palm down (default): palm ``+z`` = world ``+z``; palm up: the hand rolled by pi about its
    ``+x`` (palmar side up). The palm x axis points along ``(cos yaw, sin yaw, 0)``. The
    height is the smallest that keeps every visual solid (palm box, capsules, knuckle
    spheres) above ``z = base_z_m`` in this pose; a palm-down fist rests on its folded
    fingers.

    Args:
        shape: The hand's sizes.
        pose: Its articulation (decides the lowest point).
        p_W_xy: (2,) world x, y of the wrist point (palm frame origin), m.
        yaw_rad: Heading of the palm's +x about world +z, rad.
        palm_up: Whether the palmar side faces up.
        base_z_m: Height of the base's top face, m.

    Returns:
        The ``RigidTransform`` ``X_W_palm``.

    Raises:
        HandError: On a bad shape, pose, or non-finite placement numbers.
    """
    xy = np.asarray(p_W_xy, dtype=float)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise HandError(f"p_W_xy: expected a finite (2,) vector, got {np.asarray(p_W_xy).tolist()}")
    yaw = _check_number(yaw_rad, "yaw_rad", -1e6, 1e6, " rad")
    base_z = _check_number(base_z_m, "base_z_m", -1e6, 1e6, " m")
    rotation = rot_z(yaw) @ (rot_x(math.pi) if palm_up else np.eye(3))
    links, _ = _model(shape)
    poses = _link_poses_P(shape, pose)
    lowest = math.inf
    for link in links:
        if link.solid is None:
            continue
        points, radius = _primitive_points_and_radius(link.solid)
        X_P_L = poses[link.name]
        z_values = (points @ X_P_L[:3, :3].T + X_P_L[:3, 3]) @ rotation[2, :]
        lowest = min(lowest, float(np.min(z_values)) - radius)
    return RigidTransform(RotationMatrix(rotation), [xy[0], xy[1], base_z - lowest])


# --- URDF. ---------------------------------------------------------------------------------
def _primitive_volume(primitive: _Primitive) -> float:
    if primitive.shape == "box":
        return float(np.prod(primitive.dims))
    if primitive.shape == "capsule":
        radius, length = primitive.dims
        return math.pi * radius**2 * length + 4.0 / 3.0 * math.pi * radius**3
    return 4.0 / 3.0 * math.pi * primitive.dims[0] ** 3


def _primitive_inertia(mass: float, primitive: _Primitive) -> np.ndarray:
    """(3, 3) rotational inertia (kg m^2) of a uniform solid about its centre, link frame."""
    if primitive.shape == "box":
        sx, sy, sz = primitive.dims
        local = mass / 12.0 * np.diag([sy**2 + sz**2, sx**2 + sz**2, sx**2 + sy**2])
    elif primitive.shape == "capsule":
        radius, length = primitive.dims
        cylinder_volume = math.pi * radius**2 * length
        sphere_volume = 4.0 / 3.0 * math.pi * radius**3
        density = mass / (cylinder_volume + sphere_volume)
        m_cylinder, m_caps = density * cylinder_volume, density * sphere_volume
        axial = m_cylinder * radius**2 / 2.0 + m_caps * 2.0 * radius**2 / 5.0
        # Two hemispheres, each with its centroid 3r/8 beyond the end of the cylinder.
        transverse = (m_cylinder * (length**2 / 12.0 + radius**2 / 4.0)
                      + m_caps * (2.0 * radius**2 / 5.0 + length**2 / 4.0
                                  + 3.0 * length * radius / 8.0))
        local = np.diag([transverse, transverse, axial])
    else:
        local = np.eye(3) * 2.0 / 5.0 * mass * primitive.dims[0] ** 2
    rotation = rpy_to_matrix(primitive.rpy)
    return rotation @ local @ rotation.T


def link_masses_kg(shape: HandShape) -> dict[str, float]:
    """Mass (kg) of every link: uniform density :data:`HAND_DENSITY_KG_M3` over its solid
    (0 for the massless ``palm_centre`` and ``<finger>_tip`` frames)."""
    links, _ = _model(shape)
    return {link.name: (0.0 if link.solid is None
                        else HAND_DENSITY_KG_M3 * _primitive_volume(link.solid))
            for link in links}




def _geometry_xml(primitive: _Primitive) -> str:
    return geometry_xml(primitive.shape, primitive.dims)


def _link_xml(link: _LinkSpec, visuals: bool) -> list[str]:
    lines = [f'  <link name="{link.name}">']
    solid = link.solid
    if solid is not None:
        mass = HAND_DENSITY_KG_M3 * _primitive_volume(solid)
        inertia = _primitive_inertia(mass, solid)
        lines += [
            "    <inertial>",
            f'      <origin xyz="{format_vector(solid.xyz)}" rpy="0 0 0"/>',
            f'      <mass value="{format_number(mass)}"/>',
            f'      <inertia ixx="{format_number(inertia[0, 0])}" ixy="{format_number(inertia[0, 1])}" '
            f'ixz="{format_number(inertia[0, 2])}" iyy="{format_number(inertia[1, 1])}" '
            f'iyz="{format_number(inertia[1, 2])}" izz="{format_number(inertia[2, 2])}"/>',
            "    </inertial>",
        ]
        if visuals:
            lines += [
                f'    <visual name="{link.name}_visual">',
                f'      <origin xyz="{format_vector(solid.xyz)}" rpy="{format_vector(solid.rpy)}"/>',
                f"      <geometry>{_geometry_xml(solid)}</geometry>",
                f'      <material name="{solid.material}"/>',
                "    </visual>",
            ]
    lines.append("  </link>")
    return lines


def _joint_xml(joint: _JointSpec) -> list[str]:
    lines = [
        f'  <joint name="{joint.name}" type="{joint.kind}">',
        f'    <parent link="{joint.parent}"/>',
        f'    <child link="{joint.child}"/>',
        f'    <origin xyz="{format_vector(joint.xyz)}" rpy="{format_vector(joint.rpy)}"/>',
    ]
    if joint.kind == "revolute":
        lower, upper = HAND_JOINT_LIMITS[joint.name]
        lines += [
            f'    <axis xyz="{format_vector(joint.axis)}"/>',
            f'    <limit lower="{format_number(lower)}" upper="{format_number(upper)}" '
            f'effort="{format_number(_JOINT_EFFORT_NM)}" velocity="{format_number(_JOINT_VELOCITY_RAD_S)}"/>',
        ]
    lines.append("  </joint>")
    return lines


def _check_xml_name(name: object, argument: str) -> None:
    if not isinstance(name, str) or not name or any(ch in name for ch in "<>&\"' "):
        raise HandError(f"{argument}: expected a non-empty XML-safe name, got {name!r}")


def _urdf_text(shape: HandShape, model_name: str, visuals: bool) -> str:
    _check_type(shape, HandShape, "shape")
    _check_xml_name(model_name, "model_name")
    links, joints = _model(shape)
    lines = [
        '<?xml version="1.0"?>',
        "<!-- Generated by defgoal_sys/scene/hand.py (hand_urdf_text); do not edit. -->",
        f"<!-- Right hand: hand_length_m={format_number(shape.hand_length_m)} "
        f"hand_breadth_m={format_number(shape.hand_breadth_m)} "
        f"palm_thickness_m={format_number(shape.palm_thickness_m)} "
        f"finger_radius_m={format_number(shape.finger_radius_m)}. No collision geometry on purpose: "
        "the hand is context for perception and never touches the tissue. -->",
        f'<robot name="{model_name}" xmlns:drake="{DRAKE_XML_NAMESPACE}">',
    ]
    for name, rgba in _MATERIALS.items():
        lines += [f'  <material name="{name}">', f'    <color rgba="{format_vector(rgba)}"/>',
                  "  </material>"]
    for link in links:
        lines += _link_xml(link, visuals)
    for joint in joints:
        lines += _joint_xml(joint)
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def hand_urdf_text(shape: HandShape | None = None, model_name: str = HAND_MODEL_NAME) -> str:
    """Generates the hand URDF for one shape.

    Links: ``palm`` (root), ``palm_centre`` (massless), per long finger ``<f>_knuckle``,
    ``<f>_proximal``, ``<f>_middle``, ``<f>_distal``, ``<f>_tip`` (massless), thumb
    ``thumb_cmc``, ``thumb_metacarpal``, ``thumb_proximal``, ``thumb_distal``, ``thumb_tip``
    (massless): 27 links, 20 revolute joints (:data:`HAND_JOINT_NAMES`), 6 fixed ones. Each
    massive link has one visual primitive (box, capsule or sphere; capsules are Drake's URDF
    extension) whose uniform solid, at :data:`HAND_DENSITY_KG_M3`, gives its mass and inertia.
    No collision geometry, no actuators.

    Args:
        shape: The sizes (default ``HandShape()``).
        model_name: The ``<robot name>`` (becomes the Drake model instance name).

    Returns:
        The URDF document (deterministic, newline-terminated).

    Raises:
        HandError: On a bad shape or a non-XML-safe name.
    """
    return _urdf_text(HandShape() if shape is None else shape, model_name, visuals=True)


def write_hand_urdf(path: str | os.PathLike, shape: HandShape | None = None) -> Path:
    """Writes :func:`hand_urdf_text` atomically to ``path`` and returns the path."""
    return atomic_write_text(path, hand_urdf_text(shape))


# --- Drake helpers. -------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class HandHandles:
    """What :func:`AddHand` added to a plant.

    Attributes:
        model_instance: The hand's model instance.
        shape: The sizes it was built with.
        palm_frame: Body frame of ``palm`` (welded to the world at ``X_W_palm``).
        X_W_palm: That pose.
        joints: ``{name: RevoluteJoint}`` in :data:`HAND_JOINT_NAMES` order.
        keypoint_frames: ``{keypoint name: Frame}`` whose origins are the keypoints of
            :func:`hand_keypoints_W` (:data:`HAND_KEYPOINT_FRAMES`).
        label: The perception render label of every hand visual.
    """

    model_instance: ModelInstanceIndex
    shape: HandShape
    palm_frame: Frame
    X_W_palm: RigidTransform
    joints: Mapping[str, RevoluteJoint]
    keypoint_frames: Mapping[str, Frame]
    label: int


def _check_label(label: object) -> int:
    upper = int(RenderLabel.kMaxUnreserved)
    if isinstance(label, bool) or not isinstance(label, (int, np.integer)) \
            or not 1 <= int(label) <= upper:
        raise HandError(f"label: expected an int render label in [1, {upper}], got {label!r}")
    return int(label)


def AddHand(  # pylint: disable=invalid-name  (Drake naming convention)
    plant: MultibodyPlant,
    *,
    shape: HandShape,
    X_W_palm: RigidTransform,
    label: int,
    model_name: str = HAND_MODEL_NAME,
) -> HandHandles:
    """Adds a hand (palm welded to the world) with labelled visuals to an unfinalized plant.

    The kinematics and inertias are parsed from the shape's URDF; the visuals (the same
    primitives as the URDF's ``<visual>`` elements) are registered directly with
    illustration and perception roles (``builder.RegisterVisual``), so every hand geometry
    carries render label ``label`` in RgbdSensor label images. No collision geometry. Set
    the articulation with :func:`SetHandPose` once the plant is finalized (a fresh context
    has every joint at 0: the flat pose).

    Args:
        plant: A ``MultibodyPlant`` registered with a SceneGraph, not finalized.
        shape: The hand's sizes.
        X_W_palm: Pose of the palm frame (wrist point; see the module docstring) in the
            world, e.g. from :func:`MakeHandRestingPose`.
        label: Perception render label of the hand's geometries.
        model_name: Name of the new model instance (distinct names for several hands).

    Returns:
        :class:`HandHandles`.

    Raises:
        HandError: On a finalized plant, a plant without a SceneGraph, a taken or unsafe
            model name, a bad shape, pose or label.
    """
    # builder pulls in the scenario module; imported here so that the URDF and the numpy
    # kinematics need nothing beyond pydrake.
    from defgoal_sys.scene.builder import RegisterVisual  # pylint: disable=import-outside-toplevel

    _check_type(shape, HandShape, "shape")
    _check_placement(X_W_palm)
    label = _check_label(label)
    _check_xml_name(model_name, "model_name")
    if plant.is_finalized():
        raise HandError("plant: expected a plant that is not finalized yet, got a finalized one")
    if not plant.geometry_source_is_registered():
        raise HandError("plant: expected a plant registered with a SceneGraph (visuals), got "
                        "one without")
    if plant.HasModelInstanceNamed(model_name):
        raise HandError(
            f"model_name: expected a new model instance name, got existing {model_name!r}")
    (instance,) = Parser(plant).AddModelsFromString(
        _urdf_text(shape, model_name, visuals=False), "urdf")
    links, _ = _model(shape)
    for link in links:
        if link.solid is None:
            continue
        solid = link.solid
        geometry = {"box": lambda dims: Box(*dims), "capsule": lambda dims: Capsule(*dims),
                    "sphere": lambda dims: Sphere(dims[0])}[solid.shape](solid.dims)
        X_LG = RigidTransform(RotationMatrix(rpy_to_matrix(solid.rpy)), list(solid.xyz))
        RegisterVisual(plant, plant.GetBodyByName(link.name, instance), X_LG, geometry,
                       f"{model_name}::{link.name}_visual", Rgba(*_MATERIALS[solid.material]),
                       label)
    palm_frame = plant.GetFrameByName(HAND_PALM_FRAME_NAME, instance)
    plant.WeldFrames(plant.world_frame(), palm_frame, X_W_palm)
    return HandHandles(
        model_instance=instance,
        shape=shape,
        palm_frame=palm_frame,
        X_W_palm=RigidTransform(X_W_palm),
        joints={name: plant.GetJointByName(name, instance) for name in HAND_JOINT_NAMES},
        keypoint_frames={name: plant.GetFrameByName(frame, instance)
                         for name, frame in HAND_KEYPOINT_FRAMES.items()},
        label=label,
    )


def SetHandPose(  # pylint: disable=invalid-name  (Drake naming convention)
    plant: MultibodyPlant, plant_context: Context, handles: HandHandles, pose: HandPose,
) -> dict[str, float]:
    """Sets every hand joint from ``pose`` and locks it (zero velocity, held by the solver).

    A discrete (SAP) plant keeps locked joints exactly still, gravity included; call again
    to change the pose (the joints stay locked).

    Args:
        plant: The finalized plant holding the hand.
        plant_context: Its context (e.g. ``plant.GetMyMutableContextFromRoot(root)``).
        handles: From :func:`AddHand`.
        pose: The articulation.

    Returns:
        The joint angles set, ``{name: rad}`` (:func:`hand_joint_positions`).

    Raises:
        HandError: On a plant that is not finalized, a bad pose or handles.
    """
    if not plant.is_finalized():
        raise HandError("plant: expected a finalized plant, got one not finalized yet")
    _check_type(handles, HandHandles, "handles")
    angles = hand_joint_positions(handles.shape, pose)
    for name, angle in angles.items():
        joint = handles.joints[name]
        joint.set_angle(plant_context, angle)
        joint.Lock(plant_context)
    return angles


def sample_hand_shape(rng: np.random.Generator) -> HandShape:
    """An adult hand drawn uniformly within :data:`HAND_SAMPLE_RANGES`.

    Args:
        rng: The random generator (four uniform draws, field order of :class:`HandShape`).

    Returns:
        The shape.
    """
    if not isinstance(rng, np.random.Generator):
        raise HandError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    return HandShape(**{field: float(rng.uniform(lower, upper))
                        for field, (lower, upper) in HAND_SAMPLE_RANGES.items()})


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m defgoal_sys.scene.hand OUT.urdf`` writes the default-shape URDF."""
    return run_asset_writer(
        argv, prog="python -m defgoal_sys.scene.hand",
        description="Write the URDF of the default-shape human hand.",
        outputs=[AssetOutput("OUTPUT", "URDF file to write")],
        write=lambda path: {"written": write_hand_urdf(path)},
    )


if __name__ == "__main__":
    raise SystemExit(main())
