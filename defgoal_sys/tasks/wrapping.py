"""Tissue wrapping (paper Sec. V-B-2): two PSMs wrap a thin layer round a rigid tube.

Frames (right-handed, metres):

* ``W`` world: the base top surface is ``z = 0``.
* ``S`` scene: a yaw about world z plus an offset in the base plane. ``x_S`` runs along
  the cylinder's axis (the tissue's width), ``y_S`` across it (the wrap direction), ``z``
  up. The tissue mesh frame is ``S``: the layer is centred on the origin, bottom on the
  base.
* ``C`` cylinder: axis along ``z_C`` (Drake's ``Cylinder``), origin at its centre, which
  lies above the tissue's centre line; ``z_C = x_S``.

Layout: the tissue lies flat; the cylinder lies across its middle, just clear of its top
face; the two far edges (``y_S = -L/2`` held by the first arm, ``+L/2`` by the second) are
parallel to the axis. **Coverage** (:mod:`defgoal_sys.tasks.coverage`): share of 1024
radial rays from the middle 70 % of the cylinder's surface that hit the tissue surface.

**Scripted demonstrator**: each arm holds the top-face vertex at the middle of its far
edge (a point grasp, so the flap may turn about it) and carries it along the *involute*
of the tube: the path of the end of a sheet wrapped round it without slipping (tangent
point at angle ``-90 deg + alpha`` about the axis, the unwrapped rest straight along the
tangent), until the edge is ``overlap_deg`` past the top, stepping ``step_m`` per control
period (both arms take the same number of steps). Where the flap is shorter than that
wrap, the edge continues on the tube's surface (the tissue stretches). The second arm's
path moves out by one tissue thickness as it rises over the tube, so its edge ends over
the first's. Success
= the final coverage percentage; ``collect wrapping`` keeps demonstrations with coverage
>= ``wrapping.success_threshold_percentage`` (95 %).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from defgoal_sys.scenario import Scenario
from defgoal_sys.scene.mesh_io import TetMesh
from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh
from defgoal_sys.tasks.coverage import coverage_percentage

_SEED_TAG = 20241107


@dataclasses.dataclass(frozen=True)
class WrappingParams:
    """The sampled configuration of one wrapping scene (everything a seed decides).

    Attributes:
        seed: The episode seed.
        cylinder_radius_m: Cylinder radius.
        tissue_size_m: Tissue (width along the axis = cylinder length, length across the
            axis, thickness), metres.
        yaw_rad: Scene yaw about world z (the cylinder's axis from world x).
        xy_m: Scene origin (the cylinder's centre) in the base plane.
    """

    seed: int
    cylinder_radius_m: float
    tissue_size_m: tuple[float, float, float]
    yaw_rad: float
    xy_m: tuple[float, float]

    @property
    def cylinder_length_m(self) -> float:
        """The cylinder's length (= the tissue's width), metres."""
        return self.tissue_size_m[0]

    def to_dict(self) -> dict:
        """JSON-serialisable form (for datasets and episode results)."""
        return dataclasses.asdict(self)


def sample_wrapping_params(scenario: Scenario, seed: int) -> WrappingParams:
    """Draws one scene from the scenario's ``wrapping`` distributions.

    Args:
        scenario: The wrapping scenario.
        seed: Episode seed; the same seed gives the same scene.

    Returns:
        The parameters.
    """
    rng = np.random.default_rng([int(seed), _SEED_TAG])
    w = scenario.task.wrapping
    radius = w.cylinder_radius_m.sample(rng)
    size = (w.tissue_width_m.sample(rng), w.tissue_length_m.sample(rng), w.tissue_thickness_m.sample(rng))
    return WrappingParams(seed=int(seed), cylinder_radius_m=radius, tissue_size_m=size,
                          yaw_rad=math.radians(w.yaw_deg.sample(rng)),
                          xy_m=(w.offset_x_m.sample(rng), w.offset_y_m.sample(rng)))


@dataclasses.dataclass(frozen=True)
class WrappingLayout:
    """Poses and meshes derived from :class:`WrappingParams`.

    Attributes:
        X_WS: Scene (and tissue mesh) frame.
        X_WC: Cylinder pose (axis along ``z_C``).
        cylinder_radius_m: Its radius.
        cylinder_length_m: Its length.
        tissue_mesh_W: The flat tissue layer, vertices in world.
        surface_triangles: (F, 3) the tissue mesh's boundary triangles (coverage).
        edge_grasp_points_W: (2, 3) the top-face vertices at the middles of the far edges
            (``y_S = -L/2`` first, ``+L/2`` second).
        hinge_axis_W: Unit cylinder axis in world (``x_S``), for views.
    """

    X_WS: RigidTransform
    X_WC: RigidTransform
    cylinder_radius_m: float
    cylinder_length_m: float
    tissue_mesh_W: TetMesh
    surface_triangles: np.ndarray
    edge_grasp_points_W: np.ndarray
    hinge_axis_W: np.ndarray


def make_wrapping_layout(scenario: Scenario, params: WrappingParams) -> WrappingLayout:
    """Lays the tissue flat, puts the cylinder across its middle, finds the edge grasps.

    Args:
        scenario: The scenario (mesh resolution, clearances).
        params: The sampled scene.

    Returns:
        The layout.
    """
    width, length, thickness = params.tissue_size_m
    t = scenario.tissue
    nx, ny, nz = (int(d) for d in t.divisions)
    X_WS = RigidTransform(RollPitchYaw(0.0, 0.0, params.yaw_rad), [params.xy_m[0], params.xy_m[1], 0.0])
    mesh_S = make_tissue_layer_mesh([width, length, thickness], [nx, ny, nz],
                                    z_offset_fn=lambda x, y: np.full_like(x, t.drape_clearance_m))
    R_WS = X_WS.rotation().matrix()
    vertices_W = mesh_S.vertices @ R_WS.T + X_WS.translation()
    radius = params.cylinder_radius_m
    z_axis = t.drape_clearance_m + thickness + scenario.task.wrapping.cylinder_clearance_m + radius
    # z_C along x_S: a rotation of +90 deg about y_S takes z to x.
    X_SC = RigidTransform(RotationMatrix.MakeYRotation(0.5 * math.pi), [0.0, 0.0, z_axis])
    X_WC = X_WS @ X_SC
    top = mesh_S.vertices[:, 2] >= mesh_S.vertices[:, 2].max() - 1e-9
    grasps = []
    for side in (-1.0, 1.0):
        edge = top & (np.abs(mesh_S.vertices[:, 1] - side * 0.5 * length) < 1e-9)
        candidates = np.nonzero(edge)[0]
        grasps.append(vertices_W[candidates[int(np.argmin(np.abs(mesh_S.vertices[candidates, 0])))]])
    tissue_mesh_W = TetMesh(vertices_W, mesh_S.tets)
    return WrappingLayout(
        X_WS=X_WS, X_WC=X_WC, cylinder_radius_m=radius, cylinder_length_m=params.cylinder_length_m,
        tissue_mesh_W=tissue_mesh_W, surface_triangles=tissue_mesh_W.boundary_triangles(),
        edge_grasp_points_W=np.array(grasps), hinge_axis_W=R_WS[:, 0].copy())


def wrapping_coverage(vertices_W: np.ndarray, layout: WrappingLayout, scenario: Scenario) -> float:
    """The coverage percentage of the tissue at ``vertices_W`` round the scene's cylinder.

    Args:
        vertices_W: (V, 3) tissue vertices (the plant's deformed configuration), metres.
        layout: The scene layout (cylinder pose and size, surface triangles).
        scenario: Ray counts and the middle share of the length (``wrapping.coverage_*``).

    Returns:
        Percentage in [0, 100].
    """
    w = scenario.task.wrapping
    return coverage_percentage(vertices_W, layout.surface_triangles, X_WC=layout.X_WC,
                               radius_m=layout.cylinder_radius_m, length_m=layout.cylinder_length_m,
                               num_axial=w.coverage_num_axial, num_around=w.coverage_num_around,
                               middle_fraction=w.coverage_middle_fraction)


# A tool tip whose angle round the tube (0 = over the top) exceeds this is under the tube:
# at the lowest height the floor lets it take, only a point within a few mm of the tube's
# lowest line can be that far round.
UNDER_TUBE_ANGLE_DEG = 160.0


def angle_round_tube_deg(points_W: np.ndarray, layout: WrappingLayout) -> np.ndarray:
    """Each point's angle round the cylinder's axis in the cross-section through it,
    degrees: 0 over the top, +-90 level with the axis, +-180 under it; positive on the
    side of ``axis x z``.

    Args:
        points_W: (N, 3) points, world frame, metres.
        layout: The scene layout (cylinder pose).

    Returns:
        (N,) float64 angles in [-180, 180].
    """
    points = np.asarray(points_W, float).reshape(-1, 3)
    axis = layout.X_WC.rotation().matrix()[:, 2]
    offset = points - layout.X_WC.translation()
    radial = offset - np.outer(offset @ axis, axis)
    up = np.array([0.0, 0.0, 1.0]) - axis * axis[2]
    up /= np.linalg.norm(up)
    side = np.cross(axis, up)
    return np.degrees(np.arctan2(radial @ side, radial @ up))


def involute_path(p_start_W: np.ndarray, layout: WrappingLayout, *, wrap_radius_m: float, end_angle_rad: float,
                  end_offset_m: float = 0.0, samples: int = 400) -> np.ndarray:
    """Dense path of a flap's edge wrapped round the cylinder (module docstring).

    In the cross-section through ``p_start_W`` (axis point ``c``, ``e_side`` the horizontal
    direction from the axis to the start, ``e_z`` up), the tangent point is at angle
    ``theta = -pi/2 + alpha`` on the circle of radius ``a = wrap_radius_m``, and the edge at
    ``a (cos, sin)(theta) + (l - a alpha) (-sin, cos)(theta)`` with ``l`` the flap's
    unwrapped length (start to the bottom tangent point). Past ``alpha = l / a`` the edge
    follows the circle. It ends at ``theta = end_angle_rad`` (0 = level with the axis on
    the start side, pi/2 = the top). ``end_offset_m`` pushes the path radially outward by
    up to that much, growing linearly with the edge's angle from 0 (level with the axis)
    to ``end_angle_rad``: the second flap ends one layer out, over the first.

    Args:
        p_start_W: (3,) the grasped edge point.
        layout: The scene layout (cylinder axis).
        wrap_radius_m: Radius ``a`` the flap's grasped face wraps at, metres.
        end_angle_rad: Final angle of the edge about the axis.
        end_offset_m: Outward offset at the end, metres (see above).
        samples: Points of the dense path.

    Returns:
        (samples, 3) points, world frame, from ``p_start_W`` on.
    """
    axis = layout.X_WC.rotation().matrix()[:, 2]
    centre = layout.X_WC.translation()
    offset = np.asarray(p_start_W, float) - centre
    along = axis * (offset @ axis)
    radial = offset - along
    e_z = np.array([0.0, 0.0, 1.0]) - axis * axis[2]
    e_z /= np.linalg.norm(e_z)
    e_side = radial - e_z * (radial @ e_z)
    e_side /= np.linalg.norm(e_side)
    flap_m = float(radial @ e_side)
    height_m = float(radial @ e_z)
    a = float(wrap_radius_m)
    # The grasped face's height may differ from -a by the clearances: a vertical offset
    # that fades out as the flap wraps.
    dz0 = height_m + a
    alpha_end = end_angle_rad + 0.5 * math.pi
    alpha = np.linspace(0.0, alpha_end, samples)
    theta = -0.5 * math.pi + alpha
    rest = np.maximum(flap_m - a * alpha, 0.0)
    side = a * np.cos(theta) - rest * np.sin(theta)
    up = a * np.sin(theta) + rest * np.cos(theta) + dz0 * (1.0 - alpha / alpha_end)
    if end_offset_m:
        angle = np.arctan2(up, side)
        push = end_offset_m * np.clip(angle / end_angle_rad, 0.0, 1.0) / np.maximum(np.hypot(side, up), 1e-12)
        side, up = side * (1.0 + push), up * (1.0 + push)
    return (centre + along)[None, :] + side[:, None] * e_side[None, :] + up[:, None] * e_z[None, :]


def _resample(path_W: np.ndarray, count: int) -> np.ndarray:
    lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path_W, axis=0), axis=1))])
    targets = np.linspace(0.0, lengths[-1], count)
    return np.stack([np.interp(targets, lengths, path_W[:, k]) for k in range(3)], axis=1)


def wrapping_waypoints(layout: WrappingLayout, scenario: Scenario, grasp_points_W: np.ndarray) -> np.ndarray:
    """Both arms' waypoints: involutes over the tube, the same number of steps each.

    Args:
        layout: The scene layout.
        scenario: ``wrapping.step_m``, ``overlap_deg``, ``final_clearance_m``, ``max_steps``.
        grasp_points_W: (2, 3) the grasped edge points (first arm, second arm).

    Returns:
        (2, K, 3) waypoints, world frame, each starting at its grasp point.
    """
    w = scenario.task.wrapping
    thickness = float(np.ptp(layout.tissue_mesh_W.vertices @ layout.X_WS.rotation().matrix()[:, 2]))
    end = 0.5 * math.pi + math.radians(w.overlap_deg)
    paths = []
    for index, p_grasp in enumerate(np.asarray(grasp_points_W, float)):
        radius = layout.cylinder_radius_m + w.cylinder_clearance_m + w.final_clearance_m
        paths.append(involute_path(p_grasp, layout, wrap_radius_m=radius, end_angle_rad=end,
                                   end_offset_m=index * thickness))
    longest = max(float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) for path in paths)
    count = int(min(w.max_steps, max(2, math.ceil(longest / w.step_m) + 1)))
    return np.stack([_resample(path, count) for path in paths])


def random_wrapping_waypoints(layout: WrappingLayout, scenario: Scenario, grasp_points_W: np.ndarray,
                              rng: np.random.Generator) -> np.ndarray:
    """Random smooth paths for both arms: bimanual DeformerNet training data.

    Each arm follows a random 15-100 % share of its demonstrator involute, drawn to end
    0-10 % past the demonstrated end angle (so the data covers the wrapping motions,
    partial ones and a little past the demonstrated end),
    plus a random smooth delta that is zero at the grasp and grows along the path: a
    linear drift (up to 1 cm per axis) and a sinusoidal wobble (up to 6 mm, 1-3 half
    periods). With probability 0.2 an arm skips the involute and follows the random
    delta alone (lifts, pulls and pushes of its edge), amplified up to 2x. Both arms
    take the same number of steps, ``wrapping.step_m`` apart on the longest path. The
    paths never go below the grasp height minus 2 mm (the base is below).

    Args:
        layout: The scene layout.
        scenario: The wrapping scenario (``wrapping.step_m``, ``overlap_deg``, clearances).
        grasp_points_W: (2, 3) the grasped edge points (first arm, second arm), metres.
        rng: The episode's generator.

    Returns:
        (2, K, 3) waypoints, world frame, each starting at its grasp point.
    """
    w = scenario.task.wrapping
    grasp_points_W = np.asarray(grasp_points_W, float)
    thickness = float(np.ptp(layout.tissue_mesh_W.vertices @ layout.X_WS.rotation().matrix()[:, 2]))
    end = 0.5 * math.pi + math.radians(w.overlap_deg)
    dense = []
    for index, p_grasp in enumerate(grasp_points_W):
        radius = layout.cylinder_radius_m + w.cylinder_clearance_m + w.final_clearance_m
        path = involute_path(p_grasp, layout, wrap_radius_m=radius, end_angle_rad=end * float(rng.uniform(1.0, 1.1)),
                             end_offset_m=index * thickness)
        share = float(rng.uniform(0.15, 1.0))
        s = np.linspace(0.0, 1.0, len(path))[:, None]
        path = _resample(path[: max(2, int(round(share * len(path))))], len(path))
        random_only = rng.uniform() < 0.2
        gain = float(rng.uniform(1.0, 2.0)) if random_only else 1.0
        drift = gain * rng.uniform(-0.01, 0.01, 3)[None, :] * s
        wobble = gain * rng.uniform(0.0, 0.006, 3)[None, :] * np.sin(np.pi * s * rng.uniform(1.0, 3.0, 3)[None, :])
        base = np.repeat(p_grasp[None, :], len(path), axis=0) if random_only else path
        arm_path = base + drift + wobble
        arm_path[:, 2] = np.maximum(arm_path[:, 2], p_grasp[2] - 0.002)
        dense.append(arm_path)
    longest = max(float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) for path in dense)
    count = int(min(w.max_steps, max(2, math.ceil(longest / w.step_m) + 1)))
    return np.stack([_resample(path, count) for path in dense])
