"""Typed scenario files (``diagrams/<task>.yaml``) and their validation.

A scenario describes the distribution of scenes of one task: simulation settings, the
task's own block, tissue material and mesh resolution, how the tissue is anchored, the
rigid contact, the robot's placement, the cameras, and the demonstrator. The task block
is a tagged union (:data:`TaskConfig`): ``task: !RetractionTask {kidney: ...}``,
``task: !HandRetractionTask {hand_scene: ...}`` or ``task: !WrappingTask {wrapping: ...}``,
so a scenario holds only its own task's settings (overrides reach them as, e.g.,
``task.kidney.resolution``). It is loaded with Drake's ``yaml_load_typed`` into the
dataclasses below (unknown keys are rejected), then checked by :func:`validate_scenario`,
which names the key, the value and what was expected.

Units are SI and in the field names: ``_m`` metres, ``_deg`` degrees, ``_s`` seconds,
``_pa`` pascal, ``_kg_m3`` kg/m^3.
"""

import copy
import dataclasses
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import ClassVar

import numpy as np
import yaml
from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraConfig, CameraInfo

from defgoal_sys.constants import ROBOT_NAMES
from defgoal_sys.tasks.registry import TASK_NAMES

DIAGRAMS_DIR = Path(__file__).resolve().parent.parent / "diagrams"

MATERIAL_MODELS = ("linear_corotated", "corotated", "neohookean", "linear")
CONTACT_APPROXIMATIONS = ("sap", "similar", "lagged")
ANCHOR_MODES = ("wall", "none")
REFINE_METHODS = ("centroid_jacobian", "compass_search")


class ScenarioError(ValueError):
    """A scenario file or override is malformed or holds an invalid value."""


@dataclasses.dataclass
class UniformRange:
    """A closed interval ``[min, max]`` sampled uniformly; ``min == max`` is a constant."""

    min: float = 0.0
    max: float = 0.0

    def sample(self, rng: np.random.Generator) -> float:
        """Draws one value.

        Args:
            rng: The random generator (the episode seed's).

        Returns:
            A float in ``[min, max]``.
        """
        if self.min == self.max:
            return float(self.min)
        return float(rng.uniform(self.min, self.max))


@dataclasses.dataclass
class RigidContactConfig:
    """Compliant-hydroelastic contact of the rigid base (and the kidney), and the tissue's
    friction against them."""

    hydroelastic_modulus_pa: float = 1.0e7
    hunt_crossley_dissipation_s_m: float = 5.0
    friction: float = 0.5
    margin_m: float = 2.0e-4


@dataclasses.dataclass
class KidneyConfig:
    """Kidney size (adult human ranges), pose and mesh resolution (its contact:
    :class:`RigidContactConfig`)."""

    length_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.10, 0.13))
    width_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.05, 0.07))
    thickness_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.03, 0.04))
    yaw_deg: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-40.0, 40.0))
    offset_x_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    offset_y_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    # Share of the kidney's thickness sunk below the base surface (it lies in a bed of fat).
    embed_fraction: float = 0.25
    resolution: int = 8


@dataclasses.dataclass
class TissueConfig:
    """The FEM tissue layer draped over the kidney and anchored along one edge.

    The layer spans the kidney's long axis (x) and runs across it (y) from the anchored
    edge, beside the kidney on its -y side, over the kidney to a free edge on the +y side.
    """

    # Layer length along the kidney as a share of the kidney's length: shorter than the
    # kidney, so the kidney's ends stay visible (the contextual cloud).
    length_fraction: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.55, 0.8))
    # Shift of the layer along the kidney's long axis, as a share of the kidney's length.
    offset_x_fraction: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.08, 0.08))
    width_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.10, 0.12))
    thickness_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.006, 0.009))
    anchor_gap_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.008, 0.015))
    yaw_deg: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-5.0, 5.0))
    divisions: list[int] = dataclasses.field(default_factory=lambda: [10, 8, 2])
    youngs_modulus_pa: float = 3.0e4
    poisson_ratio: float = 0.3
    density_kg_m3: float = 100.0
    material_model: str = "linear_corotated"
    mass_damping_1_s: float = 0.0
    stiffness_damping_s: float = 0.01
    # "wall": zero-displacement boundary condition on the vertices within anchor_width_m
    # of the anchored edge; "none": the layer is free (physics tests and mutation checks).
    anchor: str = "wall"
    anchor_width_m: float = 0.01
    drape_clearance_m: float = 5.0e-4
    drape_max_slope: float = 0.8


@dataclasses.dataclass
class PsmConfig:
    """dVRK PSM base placement (its remote centre of motion) and joint PD gains."""

    rcm_xyz_m: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.17])
    rcm_rpy_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Joint PD gains (N m/rad or N/m); 0 = the PSM model's per-joint defaults.
    kp: float = 0.0
    kd: float = 0.0
    grasp_radius_m: float = 0.007


@dataclasses.dataclass
class HandSceneConfig:
    """Hand-conditioned retraction (:class:`HandRetractionTask`): flap and hand placement.

    The flap's width, thickness, material, mesh and anchoring come from ``tissue``; the
    rule constants (``clear_depth_m``, ``anchor_margin_m``) are documented in
    :mod:`defgoal_sys.tasks.hand_retraction`.
    """

    tissue_length_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.10, 0.13))
    offset_x_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    offset_y_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    # Fingertip along the free edge (share of the flap length, from its middle) and beyond it.
    lateral_fraction: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.35, 0.35))
    gap_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.005, 0.02))
    # Heading relative to pointing straight at the anchored edge.
    yaw_deg: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-25.0, 25.0))
    curl: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.0, 0.6))
    spread: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.0, 1.0))
    thumb_abduction: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.0, 1.0))
    clear_depth_m: float = 0.05
    anchor_margin_m: float = 0.012


@dataclasses.dataclass
class WrappingArmConfig:
    """One PSM of the bimanual wrapping task: its name and remote centre of motion.

    The arm's model instance is ``psm_<name>``, its ports end in ``_<name>`` (e.g.
    ``X_WE_desired_left``). PD gains and the grasp radius come from the ``psm`` block.
    """

    name: str = "left"
    rcm_xyz_m: list[float] = dataclasses.field(default_factory=lambda: [0.0, -0.06, 0.19])
    rcm_rpy_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])


def _default_wrapping_arms() -> list[WrappingArmConfig]:
    return [WrappingArmConfig(name="left", rcm_xyz_m=[0.0, -0.06, 0.19]),
            WrappingArmConfig(name="right", rcm_xyz_m=[0.0, 0.06, 0.19])]


@dataclasses.dataclass
class WrappingConfig:
    """Tissue wrapping (:class:`WrappingTask`, paper Sec. V-B-2): a layer wrapped round a tube.

    The tissue lies flat on the base; the rigid cylinder lies across its middle, axis along
    the tissue's width (``tissue_width_m`` = the cylinder's length); two PSMs grasp the
    middles of the two far edges (parallel to the axis) and carry them up and over the
    tube. Material, mesh resolution and damping come from the ``tissue`` block.
    """

    cylinder_radius_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.010, 0.015))
    # Along the cylinder axis (= the cylinder's length).
    tissue_width_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.10, 0.20))
    # Across the axis, far edge to far edge.
    tissue_length_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.15, 0.17))
    tissue_thickness_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(0.014, 0.016))
    # Pose of the cylinder (and the tissue under it) on the base.
    yaw_deg: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-30.0, 30.0))
    offset_x_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    offset_y_m: UniformRange = dataclasses.field(default_factory=lambda: UniformRange(-0.01, 0.01))
    # Gap between the tissue's top face and the cylinder's bottom at rest.
    cylinder_clearance_m: float = 5.0e-4
    # Cylinder contact (compliant hydroelastic: Drake's deformable-rigid contact needs it).
    hydroelastic_modulus_pa: float = 1.0e7
    hunt_crossley_dissipation_s_m: float = 5.0
    friction: float = 0.3
    margin_m: float = 2.0e-4
    resolution_hint_m: float = 0.004
    arms: list[WrappingArmConfig] = dataclasses.field(default_factory=_default_wrapping_arms)
    # Coverage metric: num_axial x num_around rays over the middle share of the length.
    coverage_num_axial: int = 32
    coverage_num_around: int = 32
    coverage_middle_fraction: float = 0.7
    # A demonstration is kept when its final coverage reaches this (the paper's rule).
    success_threshold_percentage: float = 95.0
    # Demonstrator: arc-length step of the longer path, how far past the top each edge
    # goes, and the clearance of the edges' final radius over the wrapped layer.
    step_m: float = 0.004
    overlap_deg: float = 40.0
    final_clearance_m: float = 0.003
    max_steps: int = 200


@dataclasses.dataclass
class BaxterConfig:
    """Baxter placement (its torso link), PD gains and differential-IK limits.

    The right arm holds the laparoscopic tool; the left arm and the jaw hold still.
    """

    torso_xyz_m: list[float] = dataclasses.field(default_factory=lambda: [-0.8, 0.3, 0.1])
    torso_rpy_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Joint PD gains (N m/rad, N m s/rad); 0 = the Baxter model's per-joint defaults.
    kp: float = 0.0
    kd: float = 0.0
    grasp_radius_m: float = 0.007
    max_joint_speed_rad_s: float = 1.0
    # The initial tool shaft points down within this angle (deg).
    tool_down_tolerance_deg: float = 25.0
    # Tool-tip position while the scene is sensed (out of the cameras' view).
    park_xyz_m: list[float] = dataclasses.field(default_factory=lambda: [-0.3, 0.0, 0.35])


# The renderer every scenario camera names (``renderer_name``); the station adds it once.
RENDERER_NAME = "vtk"


def look_at(xyz_m: Sequence[float], target_xyz_m: Sequence[float]) -> RigidTransform:
    """Pose X_WC of a camera frame (x right, y down, z forward) at ``xyz_m`` looking at
    ``target_xyz_m`` (world frame, metres), with world +z (or +y when looking straight
    down) as the image's up direction.

    Raises:
        ScenarioError: If the camera sits on its target.
    """
    forward = np.asarray(target_xyz_m, float) - np.asarray(xyz_m, float)
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        _fail("camera target", list(target_xyz_m), "a point away from the camera position")
    z_axis = forward / norm
    up = np.array([0.0, 0.0, 1.0]) if abs(z_axis[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x_axis = np.cross(z_axis, up)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)
    return RigidTransform(RotationMatrix(np.column_stack([x_axis, y_axis, z_axis])), np.asarray(xyz_m, float))


def aimed_camera(name: str, xyz_m: Sequence[float], target_xyz_m: Sequence[float], *, width: int = 320,
                 height: int = 240, fov_y_deg: float = 50.0, depth_range_m: Sequence[float] = (0.05, 1.5)) -> CameraConfig:
    """A Drake ``CameraConfig`` rendering depth and labels, placed by :func:`look_at`.

    The clipping range is half the near depth to twice the far depth.
    """
    near, far = (float(v) for v in depth_range_m)
    return CameraConfig(
        name=name, width=width, height=height, focal=CameraConfig.FovDegrees(y=fov_y_deg),
        z_near=near, z_far=far, clipping_near=0.5 * near, clipping_far=2.0 * far,
        X_PB=Transform(look_at(xyz_m, target_xyz_m)), renderer_name=RENDERER_NAME,
        rgb=True, depth=True, label=True,
    )


def _default_cameras() -> list[CameraConfig]:
    return [aimed_camera("overhead", [0.0, 0.22, 0.30], [0.0, 0.0, 0.02])]


@dataclasses.dataclass
class DemonstratorConfig:
    """Scripted retraction: grasp the point farthest from the plane, sweep it over the anchor."""

    control_period_s: float = 0.05
    step_m: float = 0.004
    max_steps: int = 160
    sweep_deg: float = 120.0
    radius_scale: float = 0.92
    settle_time_s: float = 0.3
    success_threshold_percentage: float = 99.0
    # Steps taken past the first success, so the flap ends securely beyond the plane.
    overshoot_steps: int = 6
    # Random-action (servo training) paths: drift along the anchored edge and vertical ramp
    # reach up to these, metres (tasks.retraction.random_servo_waypoints).
    servo_drift_m: float = 0.015
    servo_lift_m: float = 0.0


@dataclasses.dataclass
class ServoConfig:
    """The learned closed loop (DeformerNet shape servo, after the DeformerNet paper)."""

    control_period_s: float = 0.1
    max_step_m: float = 0.01
    small_step_m: float = 0.006
    shape_tolerance_m: float = 0.002
    max_steps: int = 60
    min_steps: int = 3
    # Stop when the goal distance has not improved by stall_tolerance_m in stall_steps.
    stall_steps: int = 8
    stall_tolerance_m: float = 0.001
    # Stop when the goal distance rises this far above its best (0 = off), and then go
    # back to the tool pose of the best distance (return_to_best).
    overshoot_tolerance_m: float = 0.0
    return_to_best: bool = False
    settle_time_s: float = 0.3
    # Keep the commanded tool tips out of a cylinder fitted to the sensed context cloud
    # (the wrapping tube; systems/keep_out.py), its fitted radius plus keep_out_clearance_m.
    keep_out: bool = False
    keep_out_clearance_m: float = 0.003
    # With keep_out: each arm's commanded tool tip also stays within +-keep_out_axial_band_m
    # along the fitted axis of where it grasped (< 0: no band).
    keep_out_axial_band_m: float = -1.0
    # With keep_out: each arm's commanded tool tip also stays at or above its grasp height
    # less keep_out_floor_below_grasp_m (< 0: no floor).
    keep_out_floor_below_grasp_m: float = -1.0
    # With keep_out: a commanded tool tip inside the region and below the fitted axis goes
    # to the surface at its mirror image above the axis instead of radially down (the tube
    # lies on the layer: there is no way under it; systems/keep_out.py).
    keep_out_over_the_top: bool = False
    # A refinement stage after DeformerNet's large motion. refine_method
    # "centroid_jacobian" (one arm only): steer the cloud centroid onto the goal's with an online Jacobian
    # (defgoal_sys/control/jacobian_refinement.py) once the goal mean-NN distance is below
    # refine_switch_distance_m, refine_gain of the error per step. "compass_search": once
    # DeformerNet's step is within small_step_m and the goal mean-NN distance below
    # refine_switch_distance_m, a compass search of the tool position on the measured goal
    # distance (defgoal_sys/control/compass_refinement.py; each probe moves one arm), probes
    # of refine_step_m halved down to refine_min_step_m.
    refine: bool = False
    refine_method: str = "centroid_jacobian"
    refine_switch_distance_m: float = 0.018
    refine_gain: float = 0.7
    refine_step_m: float = 0.004
    refine_min_step_m: float = 0.002
    # An end-pose stage between DeformerNet and the refinement (defgoal_sys/control/end_pose.py):
    # once every component of DeformerNet's step is within end_pose_switch_step_m, each tool
    # heads straight for the tool tip that a regression (end_pose_model: an .npz of
    # `python -m defgoal_sys.control.end_pose`, a path relative to the checkpoint folder in use,
    # models/checkpoints unless --checkpoints names another, or
    # absolute) reads off the goal cloud. With it, small_step_m is the refinement's switch only
    # (0.001 on validation), as the stage makes DeformerNet's small step its own switch.
    end_pose: bool = False
    end_pose_model: str = "wrapping_end_pose.npz"
    end_pose_switch_step_m: float = 0.006
    # Quasi-static settling (ShapeServo): while the tissue's fastest vertex moves faster than
    # this (m/s, measured on the simulated tissue each control period), the tools hold their
    # poses and DeformerNet is not asked; 0 disables.
    settle_speed_m_s: float = 0.0


@dataclasses.dataclass
class RetractionTask:
    """Task ``retraction`` (YAML tag ``!RetractionTask``): a tissue layer lifted off a kidney."""

    name: ClassVar[str] = "retraction"
    kidney: KidneyConfig = dataclasses.field(default_factory=KidneyConfig)


@dataclasses.dataclass
class HandRetractionTask:
    """Task ``hand_retraction`` (YAML tag ``!HandRetractionTask``): a flap turned back
    until it clears the space in front of a hand."""

    name: ClassVar[str] = "hand_retraction"
    hand_scene: HandSceneConfig = dataclasses.field(default_factory=HandSceneConfig)


@dataclasses.dataclass
class WrappingTask:
    """Task ``wrapping`` (YAML tag ``!WrappingTask``): two PSMs wrap a layer round a tube."""

    name: ClassVar[str] = "wrapping"
    wrapping: WrappingConfig = dataclasses.field(default_factory=WrappingConfig)


# The task block of a scenario: one of the tasks of defgoal_sys.tasks.registry.TASK_NAMES.
TaskConfig = RetractionTask | HandRetractionTask | WrappingTask
TASK_CONFIGS: tuple[type, ...] = (RetractionTask, HandRetractionTask, WrappingTask)


@dataclasses.dataclass
class Scenario:
    """One task's scene distribution and simulation settings."""

    task: TaskConfig = dataclasses.field(default_factory=RetractionTask)
    time_step_s: float = 0.01
    discrete_contact_approximation: str = "sap"
    gravity_m_s2: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, -9.81])
    # False simulates without gravity (gravity_m_s2 is then ignored).
    gravity_enabled: bool = True
    cloud_max_points: int = 2048
    # False removes the kidney's and base's collision geometry (benchmarks: FEM cost alone).
    contact: bool = True
    # Threads for the FEM solve of the tissue (1 when several episodes run in parallel).
    fem_threads: int = 1
    rigid_contact: RigidContactConfig = dataclasses.field(default_factory=RigidContactConfig)
    tissue: TissueConfig = dataclasses.field(default_factory=TissueConfig)
    # The robot holding the tool: "psm" (dVRK PSM) or "baxter" (right arm, laparoscopic tool).
    robot: str = "psm"
    psm: PsmConfig = dataclasses.field(default_factory=PsmConfig)
    baxter: BaxterConfig = dataclasses.field(default_factory=BaxterConfig)
    # Drake camera configs (pydrake.systems.sensors.CameraConfig), fixed in the world frame.
    cameras: list[CameraConfig] = dataclasses.field(default_factory=_default_cameras)
    demonstrator: DemonstratorConfig = dataclasses.field(default_factory=DemonstratorConfig)
    servo: ServoConfig = dataclasses.field(default_factory=ServoConfig)

    @property
    def task_name(self) -> str:
        """The task's name (``retraction``, ``hand_retraction`` or ``wrapping``)."""
        return self.task.name


def _fail(key: str, value: object, expected: str) -> None:
    raise ScenarioError(f"scenario key '{key}' = {value!r}: expected {expected}")


def _check_range(key: str, value: UniformRange, *, lower: float | None = None,
                 upper: float | None = None, positive: bool = False) -> None:
    if not (math.isfinite(value.min) and math.isfinite(value.max)):
        _fail(key, (value.min, value.max), "finite numbers")
    if value.min > value.max:
        _fail(key, (value.min, value.max), "min <= max")
    if positive and value.min <= 0:
        _fail(key + ".min", value.min, "a positive value")
    if lower is not None and value.min < lower:
        _fail(key + ".min", value.min, f">= {lower}")
    if upper is not None and value.max > upper:
        _fail(key + ".max", value.max, f"<= {upper}")


def _check_positive(key: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        _fail(key, value, "a finite positive number")


def _check_vector(key: str, value: Sequence[float], size: int) -> None:
    if len(value) != size or not all(math.isfinite(v) for v in value):
        _fail(key, list(value), f"a list of {size} finite numbers")


def _validate_kidney(kidney: KidneyConfig) -> None:
    key = "task.kidney"
    for name in ("length_m", "width_m", "thickness_m"):
        _check_range(f"{key}.{name}", getattr(kidney, name), positive=True)
    _check_range(f"{key}.yaw_deg", kidney.yaw_deg, lower=-180.0, upper=180.0)
    _check_range(f"{key}.offset_x_m", kidney.offset_x_m)
    _check_range(f"{key}.offset_y_m", kidney.offset_y_m)
    if not 0.0 <= kidney.embed_fraction < 0.5:
        _fail(f"{key}.embed_fraction", kidney.embed_fraction, "a value in [0, 0.5)")
    if kidney.resolution < 2:
        _fail(f"{key}.resolution", kidney.resolution, "an integer >= 2")


def _validate_rigid_contact(contact: RigidContactConfig) -> None:
    _check_positive("rigid_contact.hydroelastic_modulus_pa", contact.hydroelastic_modulus_pa)
    for name in ("hunt_crossley_dissipation_s_m", "friction", "margin_m"):
        if not getattr(contact, name) >= 0:
            _fail(f"rigid_contact.{name}", getattr(contact, name), ">= 0")


def _validate_tissue(tissue: TissueConfig) -> None:
    for name in ("width_m", "thickness_m", "anchor_gap_m"):
        _check_range(f"tissue.{name}", getattr(tissue, name), positive=True)
    _check_range("tissue.length_fraction", tissue.length_fraction, lower=0.1, upper=1.5)
    _check_range("tissue.offset_x_fraction", tissue.offset_x_fraction, lower=-0.5, upper=0.5)
    _check_range("tissue.yaw_deg", tissue.yaw_deg, lower=-45.0, upper=45.0)
    if len(tissue.divisions) != 3 or any(int(d) < 1 for d in tissue.divisions):
        _fail("tissue.divisions", tissue.divisions, "three integers >= 1 (nx, ny, nz)")
    _check_positive("tissue.youngs_modulus_pa", tissue.youngs_modulus_pa)
    if not (math.isfinite(tissue.poisson_ratio) and 0.0 <= tissue.poisson_ratio < 0.5):
        _fail("tissue.poisson_ratio", tissue.poisson_ratio, "a value in [0, 0.5)")
    _check_positive("tissue.density_kg_m3", tissue.density_kg_m3)
    if tissue.material_model not in MATERIAL_MODELS:
        _fail("tissue.material_model", tissue.material_model, f"one of {MATERIAL_MODELS}")
    if tissue.mass_damping_1_s < 0 or tissue.stiffness_damping_s < 0:
        _fail("tissue.*_damping", (tissue.mass_damping_1_s, tissue.stiffness_damping_s), ">= 0")
    if tissue.anchor not in ANCHOR_MODES:
        _fail("tissue.anchor", tissue.anchor, f"one of {ANCHOR_MODES}")
    _check_positive("tissue.anchor_width_m", tissue.anchor_width_m)
    if tissue.anchor_width_m >= tissue.width_m.min:
        _fail("tissue.anchor_width_m", tissue.anchor_width_m, f"< tissue.width_m.min ({tissue.width_m.min})")
    if tissue.drape_clearance_m < 0 or not 0.05 <= tissue.drape_max_slope <= 5.0:
        _fail("tissue.drape_*", (tissue.drape_clearance_m, tissue.drape_max_slope), "clearance >= 0 and slope in [0.05, 5]")


def camera_pose(camera: CameraConfig) -> RigidTransform:
    """Pose X_WC of a scenario camera (its ``X_PB``; the camera is fixed in the world).

    Raises:
        ScenarioError: If ``X_PB`` names a parent frame other than the world, is random,
            or ``X_BC``/``X_BD`` are not the identity (colour, depth and labels share one
            frame).
    """
    key = f"cameras['{camera.name}']"
    if camera.X_PB.base_frame not in (None, "world", "WorldBody"):
        _fail(key + ".X_PB.base_frame", camera.X_PB.base_frame, "the world frame (cameras are fixed in the world)")
    for name in ("X_BC", "X_BD"):
        offset = getattr(camera, name)
        if not offset.IsDeterministic() or not offset.GetDeterministicValue().IsExactlyIdentity():
            _fail(f"{key}.{name}", offset, "the identity (colour, depth and labels share one camera frame)")
    if not camera.X_PB.IsDeterministic():
        _fail(key + ".X_PB", camera.X_PB, "a fixed transform (translation and rotation)")
    return camera.X_PB.GetDeterministicValue()


def camera_intrinsics(camera: CameraConfig) -> CameraInfo:
    """The depth camera's intrinsics (colour and labels share them).

    Raises:
        ScenarioError: If Drake rejects the config (sizes, focal length, clipping).
    """
    try:
        _, depth = camera.MakeCameras()
    except RuntimeError as error:
        _fail(f"cameras['{camera.name}']", camera.name, f"a camera config Drake accepts ({error})")
    return depth.core().intrinsics()


def _validate_camera(index: int, camera: CameraConfig, scenario: Scenario) -> None:
    key = f"cameras[{index}]"
    if camera.width < 16 or camera.height < 16:
        _fail(key + ".width/height", (camera.width, camera.height), "at least 16 x 16 pixels")
    if not (camera.depth and camera.label):
        _fail(key + ".depth/label", (camera.depth, camera.label), "both true (clouds come from depth and label images)")
    if camera.renderer_name != RENDERER_NAME or camera.renderer_class not in ("", "RenderEngineVtk"):
        _fail(key + ".renderer_name/renderer_class", (camera.renderer_name, camera.renderer_class),
              f"renderer_name '{RENDERER_NAME}' and the VTK renderer (the station adds it)")
    camera_intrinsics(camera)
    camera_pose(camera)
    near, far = camera.z_near, camera.z_far
    # The kidney (the hand task: the flap's centre) must be in view wherever it may be.
    for corner in _context_extreme_centres(scenario):
        pixel, depth = project_point(camera, corner)
        if not (near < depth < far and 0 <= pixel[0] < camera.width and 0 <= pixel[1] < camera.height):
            _fail(key, camera,
                  f"a camera that sees the scene (kidney or flap centre {corner.round(3).tolist()} "
                  f"projects to pixel {np.round(pixel, 1).tolist()} at depth {depth:.3f} m)")


def _context_extreme_centres(scenario: Scenario) -> list[np.ndarray]:
    task = scenario.task
    if isinstance(task, HandRetractionTask):
        hand = task.hand_scene
        return [np.array([x, y, 0.0]) for x in (hand.offset_x_m.min, hand.offset_x_m.max)
                for y in (hand.offset_y_m.min, hand.offset_y_m.max)]
    if isinstance(task, WrappingTask):
        wrap = task.wrapping
        z = wrap.tissue_thickness_m.max + wrap.cylinder_radius_m.max
        return [np.array([x, y, z]) for x in (wrap.offset_x_m.min, wrap.offset_x_m.max)
                for y in (wrap.offset_y_m.min, wrap.offset_y_m.max)]
    return _kidney_extreme_centres(task.kidney)


def _kidney_extreme_centres(kidney: KidneyConfig) -> list[np.ndarray]:
    z = 0.5 * kidney.thickness_m.max * (1.0 - 2.0 * kidney.embed_fraction)
    return [np.array([x, y, z]) for x in (kidney.offset_x_m.min, kidney.offset_x_m.max)
            for y in (kidney.offset_y_m.min, kidney.offset_y_m.max)]


def project_point(camera: CameraConfig, p_W: np.ndarray) -> tuple[np.ndarray, float]:
    """Projects a world point into a scenario camera (pinhole, its own intrinsics).

    Args:
        camera: The camera configuration.
        p_W: (3,) point in world, metres.

    Returns:
        ``(pixel (2,), depth_m)``; depth <= 0 means behind the camera.
    """
    p_C = camera_pose(camera).inverse() @ np.asarray(p_W, float)
    info = camera_intrinsics(camera)
    if p_C[2] <= 1e-9:
        return np.array([-1.0, -1.0]), float(p_C[2])
    u = info.focal_x() * p_C[0] / p_C[2] + info.center_x() + 0.5
    v = info.focal_y() * p_C[1] / p_C[2] + info.center_y() + 0.5
    return np.array([u, v]), float(p_C[2])


def validate_scenario(scenario: Scenario) -> Scenario:
    """Checks every value; raises :class:`ScenarioError` naming key, value and expectation.

    Args:
        scenario: The loaded scenario.

    Returns:
        The same scenario, for chaining.
    """
    if not isinstance(scenario.task, TASK_CONFIGS) or scenario.task_name not in TASK_NAMES:
        _fail("task", scenario.task, _TASK_EXPECTATION)
    _check_positive("time_step_s", scenario.time_step_s)
    if scenario.discrete_contact_approximation not in CONTACT_APPROXIMATIONS:
        _fail("discrete_contact_approximation", scenario.discrete_contact_approximation,
              f"one of {CONTACT_APPROXIMATIONS}")
    _check_vector("gravity_m_s2", scenario.gravity_m_s2, 3)
    if not 1 <= scenario.fem_threads <= 64:
        _fail("fem_threads", scenario.fem_threads, "an integer in [1, 64]")
    if scenario.cloud_max_points < 16:
        _fail("cloud_max_points", scenario.cloud_max_points, "an integer >= 16")
    task = scenario.task
    _validate_rigid_contact(scenario.rigid_contact)
    _validate_tissue(scenario.tissue)
    _check_vector("psm.rcm_xyz_m", scenario.psm.rcm_xyz_m, 3)
    _check_vector("psm.rcm_rpy_deg", scenario.psm.rcm_rpy_deg, 3)
    if not (scenario.psm.kp >= 0 and scenario.psm.kd >= 0):
        _fail("psm.kp/kd", (scenario.psm.kp, scenario.psm.kd), "gains >= 0 (0 = model defaults)")
    _check_positive("psm.grasp_radius_m", scenario.psm.grasp_radius_m)
    if scenario.robot not in ROBOT_NAMES:
        _fail("robot", scenario.robot, f"one of {ROBOT_NAMES}")
    if isinstance(task, WrappingTask) and scenario.robot != "psm":
        _fail("robot", scenario.robot, "'psm' for the wrapping task (two dVRK PSMs, placed by task.wrapping.arms)")
    _validate_baxter(scenario.baxter)
    if isinstance(task, RetractionTask):
        _validate_kidney(task.kidney)
    elif isinstance(task, HandRetractionTask):
        _validate_hand_scene(task.hand_scene)
    else:
        _validate_wrapping(task.wrapping)
    if not scenario.cameras:
        _fail("cameras", scenario.cameras, "at least one camera")
    names = [camera.name for camera in scenario.cameras]
    if len(set(names)) != len(names):
        _fail("cameras[*].name", names, "unique names")
    for index, camera in enumerate(scenario.cameras):
        _validate_camera(index, camera, scenario)
    demo = scenario.demonstrator
    _check_positive("demonstrator.control_period_s", demo.control_period_s)
    if demo.control_period_s < scenario.time_step_s:
        _fail("demonstrator.control_period_s", demo.control_period_s, f">= time_step_s ({scenario.time_step_s})")
    _check_positive("demonstrator.step_m", demo.step_m)
    if demo.max_steps < 1:
        _fail("demonstrator.max_steps", demo.max_steps, "an integer >= 1")
    if not 0 < demo.sweep_deg <= 170:
        _fail("demonstrator.sweep_deg", demo.sweep_deg, "a value in (0, 170]")
    if not 0.3 <= demo.radius_scale <= 1.2:
        _fail("demonstrator.radius_scale", demo.radius_scale, "a value in [0.3, 1.2]")
    if demo.settle_time_s < 0:
        _fail("demonstrator.settle_time_s", demo.settle_time_s, ">= 0")
    if demo.overshoot_steps < 0:
        _fail("demonstrator.overshoot_steps", demo.overshoot_steps, "an integer >= 0")
    for name in ("servo_drift_m", "servo_lift_m"):
        if not 0 <= getattr(demo, name) <= 0.1:
            _fail(f"demonstrator.{name}", getattr(demo, name), "a value in [0, 0.1] m")
    if not 0 < demo.success_threshold_percentage <= 100:
        _fail("demonstrator.success_threshold_percentage", demo.success_threshold_percentage, "(0, 100]")
    servo = scenario.servo
    for name in ("control_period_s", "max_step_m", "small_step_m", "shape_tolerance_m"):
        _check_positive(f"servo.{name}", getattr(servo, name))
    if servo.control_period_s < scenario.time_step_s:
        _fail("servo.control_period_s", servo.control_period_s, f">= time_step_s ({scenario.time_step_s})")
    if servo.stall_steps < 0 or servo.stall_tolerance_m < 0:
        _fail("servo.stall_steps/stall_tolerance_m", (servo.stall_steps, servo.stall_tolerance_m), ">= 0")
    if not (math.isfinite(servo.overshoot_tolerance_m) and servo.overshoot_tolerance_m >= 0):
        _fail("servo.overshoot_tolerance_m", servo.overshoot_tolerance_m, "a distance >= 0 (0 = off)")
    if servo.max_steps < 1 or servo.min_steps < 0:
        _fail("servo.max_steps/min_steps", (servo.max_steps, servo.min_steps), "max_steps >= 1, min_steps >= 0")
    if servo.settle_time_s < 0:
        _fail("servo.settle_time_s", servo.settle_time_s, ">= 0")
    if not (math.isfinite(servo.keep_out_clearance_m) and servo.keep_out_clearance_m >= 0):
        _fail("servo.keep_out_clearance_m", servo.keep_out_clearance_m, "a distance >= 0")
    if not math.isfinite(servo.keep_out_axial_band_m):
        _fail("servo.keep_out_axial_band_m", servo.keep_out_axial_band_m, "a finite distance (< 0: no band)")
    if not math.isfinite(servo.keep_out_floor_below_grasp_m):
        _fail("servo.keep_out_floor_below_grasp_m", servo.keep_out_floor_below_grasp_m,
              "a finite distance (< 0: no floor)")
    if not (math.isfinite(servo.refine_switch_distance_m) and servo.refine_switch_distance_m > 0):
        _fail("servo.refine_switch_distance_m", servo.refine_switch_distance_m, "a distance > 0")
    if not (math.isfinite(servo.refine_gain) and 0 < servo.refine_gain <= 1):
        _fail("servo.refine_gain", servo.refine_gain, "a share in (0, 1]")
    if servo.refine_method not in REFINE_METHODS:
        _fail("servo.refine_method", servo.refine_method, f"one of {list(REFINE_METHODS)}")
    if not (math.isfinite(servo.refine_min_step_m) and servo.refine_min_step_m > 0):
        _fail("servo.refine_min_step_m", servo.refine_min_step_m, "a length > 0")
    if not (math.isfinite(servo.refine_step_m) and servo.refine_step_m >= servo.refine_min_step_m):
        _fail("servo.refine_step_m", servo.refine_step_m, "a length >= servo.refine_min_step_m")
    if not (math.isfinite(servo.end_pose_switch_step_m) and servo.end_pose_switch_step_m > 0):
        _fail("servo.end_pose_switch_step_m", servo.end_pose_switch_step_m, "a length > 0")
    if not (math.isfinite(servo.settle_speed_m_s) and servo.settle_speed_m_s >= 0):
        _fail("servo.settle_speed_m_s", servo.settle_speed_m_s, "a speed >= 0 (0: off)")
    if servo.end_pose and not servo.end_pose_model:
        _fail("servo.end_pose_model", servo.end_pose_model, "a regressor file (with servo.end_pose)")
    if servo.keep_out and not isinstance(task, WrappingTask):
        _fail("servo.keep_out", servo.keep_out, "false outside the wrapping task (it fits the tube)")
    return scenario


def _set_nested(tree: dict, dotted_key: str, value: object) -> None:
    parts = dotted_key.split(".")
    node = tree
    for part in parts[:-1]:
        if not isinstance(node, dict):
            raise ScenarioError(f"override '{dotted_key}': '{part}' is not a mapping")
        node = node.setdefault(part, {})
    if not isinstance(node, dict):
        raise ScenarioError(f"override '{dotted_key}': parent is not a mapping")
    node[parts[-1]] = value


def parse_overrides(items: Iterable[str]) -> dict[str, object]:
    """Parses ``key.sub=value`` strings (values in YAML syntax) into a dict.

    Args:
        items: Strings such as ``"tissue.divisions=[4, 4, 1]"``.

    Returns:
        Dotted key -> parsed value.

    Raises:
        ScenarioError: If an item has no ``=`` or an unparsable value.
    """
    overrides: dict[str, object] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"override {item!r}: expected 'key=value'")
        try:
            overrides[key.strip()] = yaml.safe_load(raw)
        except yaml.YAMLError as error:
            raise ScenarioError(f"override {item!r}: value is not valid YAML ({error})") from error
    return overrides


_TASK_EXPECTATION = (
    "a task block tagged with its kind, one of " + ", ".join(f"!{kind.__name__}" for kind in TASK_CONFIGS)
    + " (tasks " + ", ".join(map(repr, TASK_NAMES[:-1])) + f" or {TASK_NAMES[-1]!r}), e.g. "
    "'task: !RetractionTask {kidney: {resolution: 8}}'")


# Each task's own block, by its key inside the task block.
_TASK_BLOCKS = {"kidney": RetractionTask, "hand_scene": HandRetractionTask, "wrapping": WrappingTask}


class _TaggedMapping(dict):
    """A YAML mapping with its tag (``!WrappingTask``), kept through overrides."""

    def __init__(self, tag: str, items: dict) -> None:
        super().__init__(items)
        self.tag = tag


class _TagLoader(yaml.SafeLoader):
    """PyYAML's safe loader, keeping ``!Tag`` mappings as :class:`_TaggedMapping`."""


class _TagDumper(yaml.SafeDumper):
    """PyYAML's safe dumper, writing :class:`_TaggedMapping` back with its tag."""


def _construct_tagged(loader: yaml.SafeLoader, suffix: str, node: yaml.Node) -> _TaggedMapping:
    if not isinstance(node, yaml.MappingNode):
        raise yaml.constructor.ConstructorError(None, None, f"tag !{suffix}: expected a mapping", node.start_mark)
    return _TaggedMapping(f"!{suffix}", loader.construct_mapping(node, deep=True))


_TagLoader.add_multi_constructor("!", _construct_tagged)
_TagDumper.add_representer(_TaggedMapping, lambda dumper, data: dumper.represent_mapping(data.tag, dict(data)))


def parse_scenario_tree(text: str):
    """The plain YAML tree of a scenario file's text, its ``!Tag`` mappings kept (they
    are ``dict`` subclasses, written back by :func:`dump_scenario_tree`).

    Raises:
        yaml.YAMLError: If ``text`` is not valid YAML.
    """
    return yaml.load(text, Loader=_TagLoader)  # noqa: S506 (a safe loader, tags kept as mappings)


def dump_scenario_tree(tree: dict) -> str:
    """YAML text of a tree read by :func:`parse_scenario_tree` (tags written back)."""
    return yaml.dump(tree, Dumper=_TagDumper, sort_keys=False)


def _load_typed(tree: dict, origin: str) -> Scenario:
    """The typed scenario of a YAML tree (tags kept), or :class:`ScenarioError` naming ``origin``."""
    task = tree.get("task", None)
    if "task" in tree and not isinstance(task, dict):  # An untagged mapping is the first kind's.
        _fail("task", task, _TASK_EXPECTATION)
    for key, kind in _TASK_BLOCKS.items():
        if key in tree:
            _fail(key, "...", f"the block under its task, 'task: !{kind.__name__} {{{key}: ...}}' "
                  f"(overrides: task.{key}.KEY=VALUE)")
    for index, camera in enumerate(tree.get("cameras") or []):
        old = sorted({"xyz_m", "target_xyz_m", "fov_y_deg", "depth_range_m"} & set(camera if isinstance(camera, dict) else ()))
        if old:
            _fail(f"cameras[{index}]", old, "a Drake CameraConfig: 'X_PB: {translation: [x, y, z], rotation: "
                  "!Rpy {deg: [r, p, y]}}', 'focal: !FovDegrees {y: deg}', 'z_near'/'z_far' for the depth "
                  "range, 'clipping_near'/'clipping_far', 'depth: true', 'label: true', 'renderer_name: vtk'")
    try:
        return yaml_load_typed(schema=Scenario, data=dump_scenario_tree(tree))
    except (RuntimeError, TypeError, ValueError, AssertionError) as error:
        raise ScenarioError(f"{origin}: {error}") from error


def _validate_hand_scene(hand: HandSceneConfig) -> None:
    _check_range("task.hand_scene.tissue_length_m", hand.tissue_length_m, positive=True)
    _check_range("task.hand_scene.offset_x_m", hand.offset_x_m)
    _check_range("task.hand_scene.offset_y_m", hand.offset_y_m)
    _check_range("task.hand_scene.lateral_fraction", hand.lateral_fraction, lower=-0.5, upper=0.5)
    _check_range("task.hand_scene.gap_m", hand.gap_m, lower=0.0)
    _check_range("task.hand_scene.yaw_deg", hand.yaw_deg, lower=-60.0, upper=60.0)
    for key in ("curl", "spread", "thumb_abduction"):
        _check_range(f"task.hand_scene.{key}", getattr(hand, key), lower=0.0, upper=1.0)
    _check_positive("task.hand_scene.clear_depth_m", hand.clear_depth_m)
    _check_positive("task.hand_scene.anchor_margin_m", hand.anchor_margin_m)


def _validate_wrapping(wrap: WrappingConfig) -> None:
    for name in ("cylinder_radius_m", "tissue_width_m", "tissue_length_m", "tissue_thickness_m"):
        _check_range(f"task.wrapping.{name}", getattr(wrap, name), positive=True)
    _check_range("task.wrapping.yaw_deg", wrap.yaw_deg, lower=-90.0, upper=90.0)
    _check_range("task.wrapping.offset_x_m", wrap.offset_x_m)
    _check_range("task.wrapping.offset_y_m", wrap.offset_y_m)
    if wrap.tissue_length_m.min <= 4.0 * wrap.cylinder_radius_m.max:
        _fail("task.wrapping.tissue_length_m.min", wrap.tissue_length_m.min,
              f"> 4 x task.wrapping.cylinder_radius_m.max ({4.0 * wrap.cylinder_radius_m.max:.4g} m): each flap must "
              "reach round the tube")
    for name in ("hydroelastic_modulus_pa", "resolution_hint_m", "step_m"):
        _check_positive(f"task.wrapping.{name}", getattr(wrap, name))
    for name in ("cylinder_clearance_m", "hunt_crossley_dissipation_s_m", "friction", "margin_m",
                 "final_clearance_m"):
        value = getattr(wrap, name)
        if not (math.isfinite(value) and value >= 0):
            _fail(f"task.wrapping.{name}", value, "a finite value >= 0")
    names = [arm.name for arm in wrap.arms]
    if len(wrap.arms) != 2 or len(set(names)) != 2:
        _fail("task.wrapping.arms[*].name", names, "two arms with distinct names")
    for index, arm in enumerate(wrap.arms):
        if not arm.name or not arm.name.replace("_", "").isalnum() or not arm.name[0].isalpha():
            _fail(f"task.wrapping.arms[{index}].name", arm.name, "a snake_case name starting with a letter")
        _check_vector(f"task.wrapping.arms[{index}].rcm_xyz_m", arm.rcm_xyz_m, 3)
        _check_vector(f"task.wrapping.arms[{index}].rcm_rpy_deg", arm.rcm_rpy_deg, 3)
    if wrap.coverage_num_axial < 1 or wrap.coverage_num_around < 1:
        _fail("task.wrapping.coverage_num_axial/coverage_num_around", (wrap.coverage_num_axial, wrap.coverage_num_around),
              "integers >= 1")
    if not 0.0 < wrap.coverage_middle_fraction <= 1.0:
        _fail("task.wrapping.coverage_middle_fraction", wrap.coverage_middle_fraction, "a share in (0, 1]")
    if not 0.0 < wrap.success_threshold_percentage <= 100.0:
        _fail("task.wrapping.success_threshold_percentage", wrap.success_threshold_percentage, "(0, 100]")
    if not 0.0 <= wrap.overlap_deg <= 60.0:
        _fail("task.wrapping.overlap_deg", wrap.overlap_deg, "an angle in [0, 60] degrees")
    if wrap.max_steps < 2:
        _fail("task.wrapping.max_steps", wrap.max_steps, "an integer >= 2")


def _validate_baxter(baxter: BaxterConfig) -> None:
    _check_vector("baxter.torso_xyz_m", baxter.torso_xyz_m, 3)
    _check_vector("baxter.torso_rpy_deg", baxter.torso_rpy_deg, 3)
    _check_vector("baxter.park_xyz_m", baxter.park_xyz_m, 3)
    if not (baxter.kp >= 0 and baxter.kd >= 0):
        _fail("baxter.kp/kd", (baxter.kp, baxter.kd), "gains >= 0 (0 = model defaults)")
    _check_positive("baxter.grasp_radius_m", baxter.grasp_radius_m)
    _check_positive("baxter.max_joint_speed_rad_s", baxter.max_joint_speed_rad_s)
    if not 0.0 < baxter.tool_down_tolerance_deg <= 90.0:
        _fail("baxter.tool_down_tolerance_deg", baxter.tool_down_tolerance_deg, "an angle in (0, 90]")


def load_scenario(path: str | Path | None = None, *, task: str = "retraction",
                  overrides: dict[str, object] | None = None) -> Scenario:
    """Loads, overrides and validates a scenario.

    Args:
        path: A YAML file; ``None`` means ``diagrams/<task>.yaml``.
        task: Used to find the default file.
        overrides: Dotted key -> value, applied on top of the file.

    Returns:
        The validated :class:`Scenario`.

    Raises:
        ScenarioError: If the file is missing, malformed, has unknown keys or bad values.
    """
    path = Path(path) if path is not None else DIAGRAMS_DIR / f"{task}.yaml"
    if not path.is_file():
        raise ScenarioError(f"scenario file {str(path)!r} does not exist")
    try:
        tree = parse_scenario_tree(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ScenarioError(f"{path}: not valid YAML ({error})") from error
    if not isinstance(tree, dict):
        raise ScenarioError(f"{path}: expected a mapping at the top level, got {type(tree).__name__}")
    tree = copy.deepcopy(tree)
    for key, value in (overrides or {}).items():
        _set_nested(tree, key, value)
    scenario = _load_typed(tree, str(path))
    return validate_scenario(scenario)


def scenario_to_yaml(scenario: Scenario) -> str:
    """Serialises a scenario (for logs, datasets' provenance and the closed-loop
    evaluation's resume fingerprint); :func:`load_scenario` reads it back (Drake writes the
    task block untagged when it is the union's first kind, :class:`RetractionTask`)."""
    return yaml_dump_typed(scenario)
