"""Bean-shaped tetrahedral kidney meshes for compliant-hydroelastic contact.

Why tetrahedra: Drake replaces a surface OBJ used for compliant hydroelastic contact by its
convex hull, which would fill the hilum; a tetrahedral ``.vtk`` keeps the concavity. The
boundary triangles (``surface_triangles``) are written as OBJ for display.

Kidney frame ``K`` (the frame of the returned vertices):

* origin at the centre of the mesh's axis-aligned bounding box;
* x = long axis (length), y = width, z = thickness; the bounding box is exactly
  ``[-L/2, L/2] x [-W/2, W/2] x [-T/2, T/2]``;
* the hilum (the concave medial notch) is on the **+y** side at x = 0; the convex lateral
  border is on -y; the poles bend towards +y (``bend_m``).

Construction (all maps are orientation-preserving, checked):

1. a structured grid of the cube ``[-1, 1]^3`` with divisions ``(r, ~0.6 r, ~0.4 r)``
   (``r = resolution``), split into 6 tetrahedra per cell with the octant-mirrored Kuhn
   split, then mapped radially onto the unit ball (``p * |p|_inf / |p|_2``);
2. a smooth, seed-driven radial perturbation of at most 3 % (shape variety);
3. scaling to the ellipsoid of semi-axes (L/2, W/2, T/2);
4. the hilum: ``y -= depth * exp(-(x/sx)^2 - (z/sz)^2) * ((y/b + 1)/2)^2`` (a shear
   in y whose Jacobian is ``1 - d(dy)/dy >= 1 - depth/b > 0``);
5. the bend: ``y += bend * (x/a)^2`` (a shear, volume-preserving);
6. rescaling/recentring so the bounding box matches the requested dimensions exactly.

At the default resolution 10: 1,440 tetrahedra, 496 surface triangles, 385 vertices.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from defgoal_sys.scene.asset_cli import AssetOutput, run_asset_writer
from defgoal_sys.scene.mesh_io import (
    TetMesh,
    boundary_triangles,
    tet_signed_volumes,
    validate_triangles,
    write_obj,
)
from defgoal_sys.scene.tissue_mesh import grid_vertices, kuhn_grid_tets

_LOGGER = logging.getLogger(__name__)

# Adult human kidney ranges (the DefGoalNet paper, Sec. V-B-1), metres.
KIDNEY_LENGTH_RANGE_M = (0.10, 0.13)
KIDNEY_WIDTH_RANGE_M = (0.05, 0.07)
KIDNEY_THICKNESS_RANGE_M = (0.03, 0.04)
# Sampler ranges for the shape parameters, as fractions of the width.
KIDNEY_HILUM_DEPTH_FRACTION_RANGE = (0.15, 0.30)
KIDNEY_BEND_FRACTION_RANGE = (0.05, 0.15)
# Hard limits (fractions of the width) that keep the construction orientation-preserving.
_MAX_HILUM_DEPTH_FRACTION = 0.35
_MAX_BEND_FRACTION = 0.30
_SURFACE_NOISE_AMPLITUDE = 0.03  # relative radius
DEFAULT_KIDNEY_RESOLUTION = 10

REPO_ROOT = Path(__file__).resolve().parents[2]
NOMINAL_KIDNEY_VTK_PATH = REPO_ROOT / "models" / "meshes" / "kidney_nominal.vtk"
NOMINAL_KIDNEY_OBJ_PATH = REPO_ROOT / "models" / "meshes" / "kidney_nominal.obj"


class KidneyMeshError(ValueError):
    """Invalid kidney shape parameters, resolution or query arguments."""


def _check_positive_finite(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise KidneyMeshError(f"{name}: expected a real number, got {type(value).__name__}")
    if not math.isfinite(value) or value <= 0.0:
        raise KidneyMeshError(f"{name}: expected a finite value > 0, got {value}")


@dataclasses.dataclass(frozen=True)
class KidneyShape:
    """Parameters of one kidney (metres).

    Attributes:
        length_m: Extent along x (adult range 0.10-0.13).
        width_m: Extent along y (0.05-0.07); must not exceed the length.
        thickness_m: Extent along z (0.03-0.04); must not exceed the width.
        hilum_depth_m: Depth of the medial (+y) notch before the final rescale, in
            ``[0, 0.35 * width]``.
        bend_m: How far the poles curl towards +y, in ``[0, 0.30 * width]``.
        seed: Seed of the small (<= 3 % radius) smooth surface perturbation, >= 0.
    """

    length_m: float = 0.115
    width_m: float = 0.06
    thickness_m: float = 0.035
    hilum_depth_m: float = 0.012
    bend_m: float = 0.006
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("length_m", "width_m", "thickness_m"):
            _check_positive_finite(name, getattr(self, name))
        if self.width_m > self.length_m:
            raise KidneyMeshError(
                f"width_m: expected <= length_m {self.length_m}, got {self.width_m}"
            )
        if self.thickness_m > self.width_m:
            raise KidneyMeshError(
                f"thickness_m: expected <= width_m {self.width_m}, got {self.thickness_m}"
            )
        for name, fraction in (("hilum_depth_m", _MAX_HILUM_DEPTH_FRACTION),
                               ("bend_m", _MAX_BEND_FRACTION)):
            value = getattr(self, name)
            limit = fraction * self.width_m
            if isinstance(value, bool) or not (math.isfinite(value) and 0.0 <= value <= limit):
                raise KidneyMeshError(
                    f"{name}: expected a value in [0, {fraction} * width_m = {limit:.4g}] m, "
                    f"got {value}"
                )
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) \
                or self.seed < 0:
            raise KidneyMeshError(f"seed: expected an integer >= 0, got {self.seed!r}")


def sample_kidney_shape(rng: np.random.Generator) -> KidneyShape:
    """Draws a kidney from the adult ranges (uniform in each parameter).

    Args:
        rng: The generator to draw from (advanced by 6 draws).

    Returns:
        A :class:`KidneyShape` with length/width/thickness uniform in the
        ``KIDNEY_*_RANGE_M`` ranges, hilum depth and bend uniform fractions of the width.
    """
    if not isinstance(rng, np.random.Generator):
        raise KidneyMeshError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
    length = rng.uniform(*KIDNEY_LENGTH_RANGE_M)
    width = rng.uniform(*KIDNEY_WIDTH_RANGE_M)
    thickness = rng.uniform(*KIDNEY_THICKNESS_RANGE_M)
    hilum = rng.uniform(*KIDNEY_HILUM_DEPTH_FRACTION_RANGE) * width
    bend = rng.uniform(*KIDNEY_BEND_FRACTION_RANGE) * width
    seed = int(rng.integers(0, 2**31 - 1))
    return KidneyShape(float(length), float(width), float(thickness), float(hilum),
                       float(bend), seed)


@dataclasses.dataclass(frozen=True)
class KidneyMesh(TetMesh):
    """A kidney tetrahedral mesh plus its outward surface.

    Attributes:
        vertices: ``(V, 3)`` float64 positions in the kidney frame (m).
        tets: ``(T, 4)`` int64, positively oriented.
        surface_triangles: ``(F, 3)`` int64 outward boundary triangles (indices into
            ``vertices``).
    """

    surface_triangles: np.ndarray = None  # type: ignore[assignment]  (set by the generator)

    def __post_init__(self) -> None:
        super().__post_init__()
        triangles = (self.boundary_triangles() if self.surface_triangles is None
                     else validate_triangles(self.surface_triangles,
                                             num_vertices=self.num_vertices))
        object.__setattr__(self, "surface_triangles", triangles)

    def write_obj(self, path: str | os.PathLike) -> Path:
        """Writes the surface as OBJ (only surface vertices); returns the path."""
        return write_obj(path, self.vertices, self.surface_triangles)


def kidney_grid_divisions(resolution: int) -> tuple[int, int, int]:
    """Cube-grid divisions ``(r, max(2, round(0.6 r)), max(2, round(0.4 r)))``.

    Args:
        resolution: Divisions along the long axis, an integer >= 2.

    Returns:
        ``(nx, ny, nz)``; the mesh has ``6 nx ny nz`` tetrahedra and
        ``4 (nx ny + ny nz + nz nx)`` surface triangles.
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) \
            or resolution < 2:
        raise KidneyMeshError(f"resolution: expected an integer >= 2, got {resolution!r}")
    return (int(resolution), max(2, round(0.6 * resolution)), max(2, round(0.4 * resolution)))


def _unit_ball_points(divisions: tuple[int, int, int]) -> np.ndarray:
    """``(V, 3)`` cube-grid vertices mapped radially onto the unit ball."""
    cube = grid_vertices((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0), divisions)
    norm_inf = np.abs(cube).max(axis=1)
    norm_2 = np.linalg.norm(cube, axis=1)
    scale = np.divide(norm_inf, norm_2, out=np.ones_like(norm_2), where=norm_2 > 0.0)
    return cube * scale[:, None]


def _radial_noise(points: np.ndarray, seed: int) -> np.ndarray:
    """Scales each point radially by ``1 + eps(direction)``, ``|eps| <= 3 %``."""
    rng = np.random.default_rng(seed)
    norms = np.linalg.norm(points, axis=1)
    directions = np.divide(points, norms[:, None], out=np.zeros_like(points),
                           where=norms[:, None] > 0.0)
    u, v, w = directions.T
    basis = np.stack([u, v, w, u * v, v * w, w * u, u * u - v * v, u * v * w, u**3 - v * w * w])
    coefficients = rng.normal(size=basis.shape[0])
    field = coefficients @ basis
    # |basis_i| <= 1 on the unit sphere, so this bound keeps |eps| <= amplitude everywhere.
    epsilon = _SURFACE_NOISE_AMPLITUDE * field / np.abs(coefficients).sum()
    return points * (1.0 + epsilon)[:, None]


def _shape_vertices(shape: KidneyShape, unit_ball: np.ndarray) -> np.ndarray:
    """Applies steps 2-6 of the module docstring to ``(V, 3)`` unit-ball points."""
    semi_axes = np.array([shape.length_m, shape.width_m, shape.thickness_m]) / 2.0
    points = _radial_noise(unit_ball, shape.seed) * semi_axes
    x, y, z = points.T
    sigma_x, sigma_z = shape.length_m / 5.0, 0.7 * semi_axes[2]
    notch = np.exp(-(x / sigma_x) ** 2 - (z / sigma_z) ** 2)
    medial_weight = np.clip((y / semi_axes[1] + 1.0) / 2.0, 0.0, None) ** 2
    y = y - shape.hilum_depth_m * notch * medial_weight
    y = y + shape.bend_m * (x / semi_axes[0]) ** 2
    points = np.stack([x, y, z], axis=1)
    lower, upper = points.min(axis=0), points.max(axis=0)
    target = np.array([shape.length_m, shape.width_m, shape.thickness_m])
    return (points - (lower + upper) / 2.0) * (target / (upper - lower))


@functools.lru_cache(maxsize=32)
def _cached_kidney_mesh(shape: KidneyShape, resolution: int) -> KidneyMesh:
    divisions = kidney_grid_divisions(resolution)
    tets = kuhn_grid_tets(divisions, mirror_about_centre=True)
    vertices = _shape_vertices(shape, _unit_ball_points(divisions))
    volumes = tet_signed_volumes(vertices, tets)
    if not np.all(volumes > 0.0):
        # Guaranteed by the construction for valid shapes; failing means a bug here.
        raise AssertionError(
            f"kidney mesh: {int(np.count_nonzero(volumes <= 0.0))} of {tets.shape[0]} "
            f"tetrahedra not positively oriented for {shape}"
        )
    mesh = KidneyMesh(vertices, tets, boundary_triangles(tets, vertices=vertices))
    _LOGGER.debug("kidney %s: %d vertices, %d tets, %d surface triangles", shape,
                  mesh.num_vertices, mesh.num_tets, mesh.surface_triangles.shape[0])
    return mesh


def make_kidney_mesh(
    shape: KidneyShape, *, resolution: int = DEFAULT_KIDNEY_RESOLUTION
) -> KidneyMesh:
    """Builds the bean-shaped tetrahedral kidney mesh in the kidney frame.

    Deterministic: the same shape and resolution give bit-identical arrays (results are
    cached; the arrays are read-only).

    Args:
        shape: The :class:`KidneyShape`.
        resolution: Grid divisions along the long axis (>= 2); see
            :func:`kidney_grid_divisions` for the element counts (default 10: 1,440 tets,
            496 surface triangles).

    Returns:
        A :class:`KidneyMesh` (positively oriented tets, outward surface).

    Raises:
        KidneyMeshError: If ``shape`` is not a KidneyShape or resolution is invalid.
    """
    if not isinstance(shape, KidneyShape):
        raise KidneyMeshError(f"shape: expected KidneyShape, got {type(shape).__name__}")
    kidney_grid_divisions(resolution)  # validates
    return _cached_kidney_mesh(shape, int(resolution))


def _validated_query(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x_array = np.asarray(x, dtype=np.float64)
    y_array = np.asarray(y, dtype=np.float64)
    if x_array.shape != y_array.shape:
        raise KidneyMeshError(f"x, y: expected equal shapes, got {x_array.shape} and "
                              f"{y_array.shape}")
    if not (np.all(np.isfinite(x_array)) and np.all(np.isfinite(y_array))):
        raise KidneyMeshError("x, y: expected finite coordinates (m), got NaN/inf")
    return x_array, y_array


def _top_facets(mesh: KidneyMesh) -> np.ndarray:
    """``(F', 3, 3)`` corner positions of the upward-facing surface triangles."""
    corners = mesh.vertices[mesh.surface_triangles]
    normal_z = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])[:, 2]
    return corners[normal_z > 0.0]


def kidney_top_height(
    mesh_or_shape: KidneyMesh | KidneyShape,
    x: np.ndarray,
    y: np.ndarray,
    *,
    chunk_size: int = 4096,
) -> np.ndarray:
    """Height of the kidney's top surface above the kidney-frame origin.

    Casts a vertical ray at each (x, y) and returns the highest crossing of the
    piecewise-linear surface (so it is the height of the contact geometry itself).

    Args:
        mesh_or_shape: A :class:`KidneyMesh`, or a :class:`KidneyShape` (meshed at the
            default resolution).
        x: Kidney-frame x coordinates (m), any shape ``S``.
        y: Kidney-frame y coordinates (m), same shape ``S``.
        chunk_size: Query points processed at once (memory ~ chunk * F * 8 bytes * 6).

    Returns:
        ``S``-shaped float64 array of z (m); NaN where (x, y) is outside the footprint.

    Raises:
        KidneyMeshError: On mismatched shapes, non-finite coordinates or a wrong mesh type.
    """
    if isinstance(mesh_or_shape, KidneyShape):
        mesh = make_kidney_mesh(mesh_or_shape)
    elif isinstance(mesh_or_shape, TetMesh) and hasattr(mesh_or_shape, "surface_triangles"):
        mesh = mesh_or_shape
    else:
        raise KidneyMeshError("mesh_or_shape: expected KidneyMesh or KidneyShape, got "
                              f"{type(mesh_or_shape).__name__}")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) \
            or chunk_size < 1:
        raise KidneyMeshError(f"chunk_size: expected an integer >= 1, got {chunk_size!r}")
    x_array, y_array = _validated_query(x, y)
    facets = _top_facets(mesh)
    a, b, c = facets[:, 0], facets[:, 1], facets[:, 2]
    e1, e2 = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2]
    denominator = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]  # > 0 for upward facets
    query = np.stack([x_array.ravel(), y_array.ravel()], axis=1)
    heights = np.full(query.shape[0], np.nan)
    tolerance = 1e-12
    for start in range(0, query.shape[0], chunk_size):
        relative = query[start:start + chunk_size, None, :] - a[None, :, :2]  # (K, F, 2)
        u = (relative[..., 0] * e2[:, 1] - relative[..., 1] * e2[:, 0]) / denominator
        v = (e1[:, 0] * relative[..., 1] - e1[:, 1] * relative[..., 0]) / denominator
        inside = (u >= -tolerance) & (v >= -tolerance) & (u + v <= 1.0 + tolerance)
        z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + v * (c[:, 2] - a[:, 2])
        best = np.where(inside, z, -np.inf).max(axis=1)
        heights[start:start + chunk_size] = np.where(np.isfinite(best), best, np.nan)
    return heights.reshape(x_array.shape)


def write_nominal_kidney_assets(
    vtk_path: str | os.PathLike = NOMINAL_KIDNEY_VTK_PATH,
    obj_path: str | os.PathLike = NOMINAL_KIDNEY_OBJ_PATH,
) -> tuple[Path, Path]:
    """Writes the nominal kidney (``KidneyShape()`` defaults, default resolution).

    Returns:
        ``(vtk_path, obj_path)`` written.
    """
    mesh = make_kidney_mesh(KidneyShape())
    return mesh.write_vtk(vtk_path), mesh.write_obj(obj_path)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m defgoal_sys.scene.kidney_mesh [VTK_PATH [OBJ_PATH]]`` regenerates models/meshes/."""
    return run_asset_writer(
        argv, prog="python -m defgoal_sys.scene.kidney_mesh",
        description="Regenerate the nominal kidney's tetrahedral (VTK) and surface (OBJ) meshes.",
        outputs=[AssetOutput("VTK_PATH", "tetrahedral mesh to write", NOMINAL_KIDNEY_VTK_PATH),
                 AssetOutput("OBJ_PATH", "surface mesh to write", NOMINAL_KIDNEY_OBJ_PATH)],
        write=lambda vtk_path, obj_path: dict(zip(("vtk", "obj"),
                                                  write_nominal_kidney_assets(vtk_path, obj_path))),
    )


if __name__ == "__main__":
    raise SystemExit(main())
