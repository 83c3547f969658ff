"""Surgical retraction: scene sampling, layout, success metric and the demonstrator rule.

Frames (all right-handed, metres):

* ``W`` world: the base (abdominal wall / fat bed) top surface is ``z = 0``.
* ``K`` kidney: origin at the kidney centre, x along its long axis, y across its width,
  z up (thickness). ``X_WK`` is a yaw about world z plus an offset.
* ``T`` tissue: the layer's mesh frame (x along the kidney, y across, bottom at z = 0 on
  the base). The anchored edge is at ``y_T = -Ly/2``, beside the kidney on its -y side;
  the layer climbs over the kidney to its free edge at ``y_T = +Ly/2``.

The **target plane** bisects the kidney along its long axis: it contains the kidney's x
and z axes. "Beyond the plane" is the anchored side (``-y_K``), so the plane's normal
``n_W = -y_K``. Success percentage = 100 x share of tissue points ``p`` with
``n_W . (p - p_WK) > 0``.

The scripted demonstrator (paper Sec. V-B-1) grasps the tissue point farthest from the
plane and retracts it in steps until every point has passed the plane: the grasp point is
swept along an arc about the anchored edge (like turning a page) up and over past
vertical, so the flap stands beyond the plane without folding onto itself (a deformable
body has no self-contact).
"""

import dataclasses
import math

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from defgoal_sys.scenario import Scenario
from defgoal_sys.scene.kidney_mesh import KidneyShape, kidney_top_height, make_kidney_mesh, sample_kidney_shape
from defgoal_sys.scene.mesh_io import TetMesh
from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh


@dataclasses.dataclass(frozen=True)
class RetractionParams:
    """The sampled configuration of one retraction scene (everything a seed decides).

    Attributes:
        seed: The episode seed.
        kidney: Kidney shape (sizes in metres, its own shape seed).
        kidney_yaw_rad: Kidney yaw about world z.
        kidney_xy_m: Kidney centre offset in the base plane.
        tissue_size_m: Tissue layer (Lx, Ly, Lz) in metres.
        tissue_yaw_rad: Tissue yaw relative to the kidney.
        anchor_gap_m: Distance from the kidney's -y side to the anchored edge.
        tissue_offset_x_m: Shift of the layer along the kidney's long axis.
    """

    seed: int
    kidney: KidneyShape
    kidney_yaw_rad: float
    kidney_xy_m: tuple[float, float]
    tissue_size_m: tuple[float, float, float]
    tissue_yaw_rad: float
    anchor_gap_m: float
    tissue_offset_x_m: float = 0.0

    def to_dict(self) -> dict:
        """JSON-serialisable form (for datasets and episode results)."""
        out = dataclasses.asdict(self)
        out["kidney"] = dataclasses.asdict(self.kidney)
        return out


def sample_retraction_params(scenario: Scenario, seed: int) -> RetractionParams:
    """Draws one scene from the scenario's distributions.

    Args:
        scenario: The retraction scenario.
        seed: Episode seed; the same seed gives the same scene.

    Returns:
        The parameters.
    """
    rng = np.random.default_rng([int(seed), 20240611])
    k = scenario.task.kidney
    length, width, thickness = k.length_m.sample(rng), k.width_m.sample(rng), k.thickness_m.sample(rng)
    # Hilum depth, bend and surface detail from the kidney model's own distribution,
    # scaled to the scenario's size ranges.
    natural = sample_kidney_shape(rng)
    kidney = dataclasses.replace(
        natural, length_m=length, width_m=width, thickness_m=thickness,
        hilum_depth_m=natural.hilum_depth_m * width / natural.width_m,
        bend_m=natural.bend_m * width / natural.width_m)
    t = scenario.tissue
    tissue_size = (length * t.length_fraction.sample(rng), t.width_m.sample(rng), t.thickness_m.sample(rng))
    tissue_offset_x = length * t.offset_x_fraction.sample(rng)
    return RetractionParams(
        seed=int(seed), kidney=kidney,
        kidney_yaw_rad=math.radians(k.yaw_deg.sample(rng)),
        kidney_xy_m=(k.offset_x_m.sample(rng), k.offset_y_m.sample(rng)),
        tissue_size_m=tissue_size,
        tissue_yaw_rad=math.radians(t.yaw_deg.sample(rng)),
        anchor_gap_m=t.anchor_gap_m.sample(rng),
        tissue_offset_x_m=tissue_offset_x)


@dataclasses.dataclass(frozen=True)
class RetractionLayout:
    """Poses and meshes derived from :class:`RetractionParams`.

    Attributes:
        X_WK: Kidney pose.
        X_WT: Tissue mesh frame pose.
        kidney_mesh: Kidney meshes in ``K``.
        tissue_mesh_W: The tissue layer, draped, vertices in world.
        plane_point_W: A point of the target plane (the kidney centre).
        plane_normal_W: Unit normal pointing to the "beyond" (anchored) side.
        hinge_point_W: A point on the anchored edge's hinge line.
        hinge_axis_W: Unit direction of the hinge line (tissue x).
        anchor_point_W: A point of the anchor's wall-boundary plane.
        anchor_normal_W: Outward normal of that plane (vertices behind it are fixed).
    """

    X_WK: RigidTransform
    X_WT: RigidTransform
    kidney_mesh: object
    tissue_mesh_W: TetMesh
    plane_point_W: np.ndarray
    plane_normal_W: np.ndarray
    hinge_point_W: np.ndarray
    hinge_axis_W: np.ndarray
    anchor_point_W: np.ndarray
    anchor_normal_W: np.ndarray


def _support_height_fn(kidney_mesh, X_WK: RigidTransform, X_WT: RigidTransform, *,
                       clearance_m: float, slope: float, cell_m: tuple[float, float]):
    """Height field (tissue frame) of the surface the layer is draped on.

    The kidney's top surface is sampled on a grid and dilated by a cone of the given
    slope (``h(p) = max_q h_q - slope * |p - q|``), so the layer lies above the kidney
    everywhere with bounded steepness, and never below the base (z = 0). Each vertex
    takes the maximum over its surrounding mesh cell (half a cell each way), so the
    piecewise-linear bottom face between vertices also stays above the curved kidney.
    """
    bounds = np.asarray(kidney_mesh.vertices)
    xs = np.linspace(bounds[:, 0].min(), bounds[:, 0].max(), 48)
    ys = np.linspace(bounds[:, 1].min(), bounds[:, 1].max(), 32)
    grid_x, grid_y = np.meshgrid(xs, ys, indexing="ij")
    heights_K = kidney_top_height(kidney_mesh, grid_x.ravel(), grid_y.ravel())
    valid = np.isfinite(heights_K)
    samples_K = np.stack([grid_x.ravel()[valid], grid_y.ravel()[valid], heights_K[valid]], axis=1)
    samples_W = samples_K @ X_WK.rotation().matrix().T + X_WK.translation()
    X_TW = X_WT.inverse()
    samples_T = samples_W @ X_TW.rotation().matrix().T + X_TW.translation()

    def cone_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        distance = np.hypot(x[:, None] - samples_T[None, :, 0], y[:, None] - samples_T[None, :, 1])
        return (samples_T[None, :, 2] - slope * distance).max(axis=1)

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        half_x, half_y = 0.5 * cell_m[0], 0.5 * cell_m[1]
        best = np.full(x.shape, -np.inf)
        for dx in (-half_x, 0.0, half_x):
            for dy in (-half_y, 0.0, half_y):
                best = np.maximum(best, cone_height(x + dx, y + dy))
        return np.maximum(best, 0.0) + clearance_m

    return height


def make_retraction_layout(scenario: Scenario, params: RetractionParams) -> RetractionLayout:
    """Poses the kidney and the draped tissue, and derives the plane and the hinge.

    Args:
        scenario: The scenario (mesh resolution, anchoring, drape settings).
        params: The sampled scene.

    Returns:
        The layout.
    """
    kidney_mesh = make_kidney_mesh(params.kidney, resolution=scenario.task.kidney.resolution)
    z_k = 0.5 * params.kidney.thickness_m - scenario.task.kidney.embed_fraction * params.kidney.thickness_m
    X_WK = RigidTransform(RollPitchYaw(0.0, 0.0, params.kidney_yaw_rad),
                          [params.kidney_xy_m[0], params.kidney_xy_m[1], z_k])
    length, width, thickness = params.tissue_size_m
    y_anchor_K = -(0.5 * params.kidney.width_m + params.anchor_gap_m)
    # Tissue frame: rotate about the anchored edge's midpoint so the anchor stays clear.
    R_KT = RotationMatrix.MakeZRotation(params.tissue_yaw_rad)
    p_K_anchor_mid = np.array([params.tissue_offset_x_m, y_anchor_K, -z_k])
    p_KT = p_K_anchor_mid + R_KT.matrix() @ np.array([0.0, 0.5 * width, 0.0])
    X_WT = X_WK @ RigidTransform(R_KT, p_KT)
    t = scenario.tissue
    nx, ny, nz = (int(d) for d in t.divisions)
    height = _support_height_fn(kidney_mesh, X_WK, X_WT, clearance_m=t.drape_clearance_m,
                                slope=t.drape_max_slope, cell_m=(length / nx, width / ny))
    mesh_T = make_tissue_layer_mesh([length, width, thickness], [nx, ny, nz], z_offset_fn=height)
    vertices_W = mesh_T.vertices @ X_WT.rotation().matrix().T + X_WT.translation()
    tissue_mesh_W = TetMesh(vertices_W, mesh_T.tets)
    R_WT = X_WT.rotation().matrix()
    R_WK = X_WK.rotation().matrix()
    hinge_point_W = X_WT.multiply(np.array([0.0, -0.5 * width, 0.5 * thickness]))
    anchor_point_W = X_WT.multiply(np.array([0.0, -0.5 * width + t.anchor_width_m, 0.0]))
    return RetractionLayout(
        X_WK=X_WK, X_WT=X_WT, kidney_mesh=kidney_mesh, tissue_mesh_W=tissue_mesh_W,
        plane_point_W=X_WK.translation().copy(), plane_normal_W=-R_WK[:, 1].copy(),
        hinge_point_W=hinge_point_W, hinge_axis_W=R_WT[:, 0].copy(),
        anchor_point_W=anchor_point_W, anchor_normal_W=R_WT[:, 1].copy())


def success_percentage(points_W: np.ndarray, layout: RetractionLayout) -> float:
    """Share of points beyond the target plane, in percent.

    Args:
        points_W: (N, 3) tissue points in world (mesh vertices or a camera cloud).
        layout: The scene layout (plane).

    Returns:
        ``100 * mean(n . (p - q) > 0)``; 0 for an empty cloud.
    """
    points_W = np.asarray(points_W, float).reshape(-1, 3)
    if points_W.shape[0] == 0:
        return 0.0
    signed = (points_W - layout.plane_point_W) @ layout.plane_normal_W
    return float(100.0 * np.mean(signed > 0.0))


def farthest_point_from_plane(points_W: np.ndarray, layout: RetractionLayout, *,
                              band_m: float = 0.01) -> np.ndarray:
    """The demonstrator's grasp: the tissue point farthest from the target plane.

    Among the points within ``band_m`` of the farthest distance (the free edge, which a
    small tissue yaw tilts by millimetres), the one nearest the edge's middle is taken, so
    the lifted edge stays level instead of hanging from one corner.

    Args:
        points_W: (N, 3) tissue points in world.
        layout: The scene layout.
        band_m: Width of the near-farthest band, metres.

    Returns:
        (3,) the chosen point, world frame.
    """
    points_W = np.asarray(points_W, float).reshape(-1, 3)
    distance = -(points_W - layout.plane_point_W) @ layout.plane_normal_W
    candidates = np.nonzero(distance >= distance.max() - band_m)[0]
    along = (points_W[candidates] - points_W[candidates].mean(axis=0)) @ layout.hinge_axis_W
    score = np.abs(along) - 1e-3 * points_W[candidates, 2]
    return points_W[candidates[int(np.argmin(score))]].copy()


def top_surface_vertices(layout: RetractionLayout, divisions: list[int]) -> np.ndarray:
    """Indices of the tissue mesh's top-layer vertices (the graspable surface)."""
    nx, ny, nz = (int(d) for d in divisions)
    grid = np.arange((nx + 1) * (ny + 1) * (nz + 1)).reshape(nx + 1, ny + 1, nz + 1)
    return grid[:, :, nz].ravel()


def retraction_waypoints(layout: RetractionLayout, p_grasp_W: np.ndarray, *, step_m: float,
                         sweep_deg: float, radius_scale: float, max_steps: int) -> np.ndarray:
    """The demonstrator's path: the grasp point swept about the hinge, up and over.

    Args:
        layout: The scene layout (hinge line).
        p_grasp_W: (3,) initial grasp point.
        step_m: Arc length between waypoints, metres.
        sweep_deg: Total sweep angle about the hinge.
        radius_scale: Final radius as a share of the initial hinge distance (slack).
        max_steps: Upper bound on the number of waypoints.

    Returns:
        (K, 3) waypoints, world frame, starting at the grasp point.
    """
    axis = layout.hinge_axis_W / np.linalg.norm(layout.hinge_axis_W)
    offset = np.asarray(p_grasp_W, float) - layout.hinge_point_W
    along = axis * (offset @ axis)
    radial = offset - along
    radius0 = float(np.linalg.norm(radial))
    e_r = radial / radius0
    # Rotate from e_r toward +z: the rotation axis is e_r x z (sign fixed by the hinge side).
    e_up = np.cross(axis, e_r)
    if e_up[2] < 0:
        e_up = -e_up
    sweep = math.radians(sweep_deg)
    arc_length = radius0 * sweep
    count = int(min(max_steps, max(2, math.ceil(arc_length / step_m) + 1)))
    theta = np.linspace(0.0, sweep, count)
    radius = radius0 * (1.0 - (1.0 - radius_scale) * theta / sweep)
    points = (layout.hinge_point_W + along)[None, :] + radius[:, None] * (
        np.cos(theta)[:, None] * e_r[None, :] + np.sin(theta)[:, None] * e_up[None, :])
    return points


def random_servo_waypoints(layout: RetractionLayout, p_grasp_W: np.ndarray, rng: np.random.Generator, *,
                           step_m: float, max_steps: int, drift_m: float = 0.015,
                           lift_m: float = 0.0) -> np.ndarray:
    """A random tool path for DeformerNet's training data (random motions, as in the DeformerNet paper).

    The path sweeps the grasp about the anchored edge to a random angle (0-130 deg, so
    it covers partial and full retractions and overshoots), with a random radius
    scale, a random drift along the edge, a random vertical wobble and (``lift_m > 0``)
    a random vertical ramp, so the recorded shapes span the ones the servo must reach
    and the tool moves along every world axis.

    Args:
        layout: The scene layout.
        p_grasp_W: (3,) grasp point.
        rng: The episode's generator.
        step_m: Arc length between waypoints, metres.
        max_steps: Upper bound on the number of waypoints.
        drift_m: The drift along the anchored edge reaches up to this, either way, metres.
        lift_m: The vertical ramp reaches up to this, up or down, at the path's end, metres
            (0: no ramp, and no random draw for it, so paths of earlier records repeat).

    Returns:
        (K, 3) waypoints, world frame.
    """
    sweep = float(rng.uniform(15.0, 130.0))
    base = retraction_waypoints(layout, p_grasp_W, step_m=step_m, sweep_deg=sweep,
                                radius_scale=float(rng.uniform(0.8, 1.05)), max_steps=max_steps)
    s = np.linspace(0.0, 1.0, len(base))[:, None]
    axis = layout.hinge_axis_W / np.linalg.norm(layout.hinge_axis_W)
    up = np.array([0.0, 0.0, 1.0])
    drift = float(rng.uniform(-drift_m, drift_m)) * s * axis[None, :]
    wobble_amplitude = float(rng.uniform(0.0, 0.01))
    wobble = wobble_amplitude * np.sin(np.pi * s * float(rng.uniform(1.0, 3.0))) * up
    path = base + drift + wobble
    if lift_m > 0.0:
        path = path + float(rng.uniform(-lift_m, lift_m)) * s * up
    return path
