"""Structured tetrahedral meshes of box-shaped tissue layers.

Tissue frame ``T`` (the frame of the returned vertices):

* x in ``[-Lx/2, Lx/2]`` and y in ``[-Ly/2, Ly/2]`` (centred in the horizontal plane);
* z in ``[0, Lz]``: the bottom face lies on ``z = 0`` and the top face on ``z = Lz``
  (before the optional vertical offset ``z += dz(x, y)`` is applied).

So posing the layer means placing its bottom-centre point; to drape it over a kidney, pass
a ``z_offset_fn`` that returns the height of the surface under each (x, y) in this frame.

Grid: ``(nx + 1) * (ny + 1) * (nz + 1)`` vertices, vertex ``(i, j, k)`` at index
``(i * (ny + 1) + j) * (nz + 1) + k`` (see :func:`tissue_vertex_index`); each of the
``nx * ny * nz`` hexahedral cells is split into 6 tetrahedra by the Kuhn (Freudenthal)
split along its (0,0,0)-(1,1,1) diagonal, identical in every cell, so neighbouring cells
share matching triangles (a conforming mesh). Tetrahedron count: ``6 * nx * ny * nz``.

The vertical offset is a shear ``(x, y, z) -> (x, y, z + dz(x, y))`` applied to the
vertices. Every Kuhn tetrahedron has exactly one edge parallel to z, so the shear changes
no tetrahedron's volume (exactly, for any ``dz``): orientation and total volume are
preserved. The shape of a cell can still degrade for steep offsets (slopes >> Lz / cell
width); keep ``|grad dz|`` moderate.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Sequence

import numpy as np

from defgoal_sys.scene.mesh_io import TetMesh, tet_signed_volumes

_LOGGER = logging.getLogger(__name__)

ZOffsetFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class TissueMeshError(ValueError):
    """Invalid arguments to the tissue mesh generator."""


def _kuhn_cell_corners() -> np.ndarray:
    """Returns ``(6, 4, 3)`` corner offsets (0/1 per axis) of the 6 Kuhn tetrahedra.

    Tetrahedron for axis permutation (a, b, c): corners 0, e_a, e_a + e_b, e_a + e_b + e_c,
    all sharing the cell diagonal from corner (0, 0, 0) to corner (1, 1, 1).
    """
    unit = np.eye(3, dtype=np.int64)
    tets = []
    for permutation in itertools.permutations(range(3)):
        corners = [np.zeros(3, dtype=np.int64)]
        for axis in permutation:
            corners.append(corners[-1] + unit[axis])
        tets.append(corners)
    return np.array(tets)


def _validate_size(size_xyz_m: Sequence[float]) -> np.ndarray:
    size = np.asarray(size_xyz_m, dtype=np.float64) if _is_real_sequence(size_xyz_m) else None
    if size is None or size.shape != (3,):
        raise TissueMeshError(
            f"size_xyz_m: expected 3 real numbers (Lx, Ly, Lz) in metres, got {size_xyz_m!r}"
        )
    if not np.all(np.isfinite(size)) or np.any(size <= 0.0):
        raise TissueMeshError(
            f"size_xyz_m: expected finite sizes > 0 m, got {size.tolist()}"
        )
    return size


def _is_real_sequence(value: object) -> bool:
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        return False
    return array.dtype != np.bool_ and (
        np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)
    )


def _validate_divisions(divisions: Sequence[int]) -> tuple[int, int, int]:
    try:
        values = tuple(divisions)
    except TypeError as error:
        raise TissueMeshError(
            f"divisions: expected 3 integers (nx, ny, nz) >= 1, got {divisions!r}"
        ) from error
    valid = len(values) == 3 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in values
    )
    if not valid:
        raise TissueMeshError(
            f"divisions: expected 3 integers (nx, ny, nz) >= 1, got {divisions!r}"
        )
    if any(v < 1 for v in values):
        raise TissueMeshError(f"divisions: expected every entry >= 1, got {list(values)}")
    return int(values[0]), int(values[1]), int(values[2])


def tissue_vertex_index(divisions: Sequence[int], i: int, j: int, k: int) -> int:
    """Index of grid vertex ``(i, j, k)`` in :func:`make_tissue_layer_mesh`'s output.

    Args:
        divisions: ``(nx, ny, nz)`` used to build the mesh.
        i: x index in ``[0, nx]``.
        j: y index in ``[0, ny]``.
        k: z index in ``[0, nz]`` (0 = bottom face).

    Returns:
        ``(i * (ny + 1) + j) * (nz + 1) + k``.

    Raises:
        TissueMeshError: If an index is outside the grid.
    """
    nx, ny, nz = _validate_divisions(divisions)
    for name, value, upper in (("i", i, nx), ("j", j, ny), ("k", k, nz)):
        if not 0 <= value <= upper:
            raise TissueMeshError(f"{name}: expected an integer in [0, {upper}], got {value}")
    return (i * (ny + 1) + j) * (nz + 1) + k


def grid_vertices(lower: Sequence[float], upper: Sequence[float],
                  divisions: Sequence[int]) -> np.ndarray:
    """Vertices of a structured grid over the box ``[lower, upper]``.

    Args:
        lower: ``(3,)`` box minimum corner (m).
        upper: ``(3,)`` box maximum corner (m).
        divisions: ``(nx, ny, nz)`` cells per axis.

    Returns:
        ``((nx+1)(ny+1)(nz+1), 3)`` float64 positions; vertex ``(i, j, k)`` at index
        ``(i * (ny + 1) + j) * (nz + 1) + k`` (the order :func:`kuhn_grid_tets` uses).
    """
    nx, ny, nz = _validate_divisions(divisions)
    xs = np.linspace(lower[0], upper[0], nx + 1)
    ys = np.linspace(lower[1], upper[1], ny + 1)
    zs = np.linspace(lower[2], upper[2], nz + 1)
    grid_x, grid_y, grid_z = np.meshgrid(xs, ys, zs, indexing="ij")
    return np.stack([grid_x.ravel(), grid_y.ravel(), grid_z.ravel()], axis=1)


def kuhn_grid_tets(
    divisions: Sequence[int], *, mirror_about_centre: bool = False
) -> np.ndarray:
    """Conforming Kuhn split of a structured ``nx x ny x nz`` hexahedral grid.

    Vertex ``(i, j, k)`` has index ``(i * (ny + 1) + j) * (nz + 1) + k``. Every cell is cut
    into 6 tetrahedra around one cell diagonal. With ``mirror_about_centre=False`` the
    diagonal runs (0,0,0)-(1,1,1) in every cell (translation-invariant split); with True,
    cells below the grid's middle along an axis are mirrored along that axis, so every
    diagonal points away from the grid centre (better shaped tetrahedra after mapping the
    grid onto a ball). Both are conforming: neighbouring cells split their shared face
    along the same diagonal, including across the mirror planes.

    Args:
        divisions: ``(nx, ny, nz)`` integers >= 1.
        mirror_about_centre: Mirror the split per octant (see above).

    Returns:
        ``(6 * nx * ny * nz, 4)`` int64 vertex indices, each tetrahedron positively
        oriented for any grid whose vertex positions are increasing in i, j and k
        (orientation is fixed combinatorially from the integer corner offsets).
    """
    nx, ny, nz = _validate_divisions(divisions)
    cell_i, cell_j, cell_k = np.meshgrid(
        np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"
    )
    cell_origin = np.stack([cell_i.ravel(), cell_j.ravel(), cell_k.ravel()], axis=1)
    base = _kuhn_cell_corners()[None, :, :, :]  # (1, 6, 4, 3)
    if mirror_about_centre:
        mirrored = (2 * cell_origin + 1) < np.array([nx, ny, nz])  # cell centre below middle
        offsets = np.where(mirrored[:, None, None, :], 1 - base, base)
    else:
        offsets = np.broadcast_to(base, (cell_origin.shape[0],) + base.shape[1:])
    corners = cell_origin[:, None, None, :] + offsets  # (C, 6, 4, 3)
    index = ((corners[..., 0] * (ny + 1) + corners[..., 1]) * (nz + 1) + corners[..., 2])
    index = index.reshape(-1, 4).astype(np.int64)
    edges = (offsets[:, :, 1:, :] - offsets[:, :, :1, :]).reshape(-1, 3, 3)
    negative = np.linalg.det(edges.astype(np.float64)) < 0.0
    index[negative] = index[negative][:, [0, 1, 3, 2]]
    return index


def _apply_z_offset(vertices: np.ndarray, z_offset_fn: ZOffsetFn) -> np.ndarray:
    """Returns a copy of ``(V, 3)`` vertices with ``z += dz(x, y)``; validates ``dz``."""
    x_coords = vertices[:, 0].copy()
    y_coords = vertices[:, 1].copy()
    offset = np.asarray(z_offset_fn(x_coords, y_coords))
    if offset.shape != (vertices.shape[0],):
        raise TissueMeshError(
            f"z_offset_fn: expected an array of shape ({vertices.shape[0]},) (one dz per "
            f"vertex), got shape {offset.shape}"
        )
    if not (np.issubdtype(offset.dtype, np.floating) or np.issubdtype(offset.dtype, np.integer)):
        raise TissueMeshError(f"z_offset_fn: expected real values, got dtype {offset.dtype}")
    offset = offset.astype(np.float64)
    if not np.all(np.isfinite(offset)):
        bad = int(np.count_nonzero(~np.isfinite(offset)))
        raise TissueMeshError(
            f"z_offset_fn: expected finite dz in metres, got {bad} NaN/inf values "
            "(e.g. a kidney height queried outside its footprint: fill those with a value)"
        )
    shifted = vertices.copy()
    shifted[:, 2] += offset
    return shifted


def make_tissue_layer_mesh(
    size_xyz_m: Sequence[float],
    divisions: Sequence[int],
    *,
    z_offset_fn: ZOffsetFn | None = None,
) -> TetMesh:
    """Builds a conforming tetrahedral mesh of a box-shaped tissue layer.

    See the module docstring for the frame (centred in x/y, bottom at z = 0), the vertex
    order and the Kuhn split.

    Args:
        size_xyz_m: ``(3,)`` box sizes ``(Lx, Ly, Lz)`` in metres, each > 0.
        divisions: ``(nx, ny, nz)`` cells per axis, each an integer >= 1.
        z_offset_fn: Optional vertical offset field ``dz = f(x (K,), y (K,)) -> (K,)`` in
            metres, evaluated once for all ``K = V`` vertices at their tissue-frame (x, y);
            it must return finite values. Volume-preserving (see module docstring).

    Returns:
        A :class:`TetMesh` with ``(nx+1)(ny+1)(nz+1)`` vertices and ``6 nx ny nz``
        positively oriented tetrahedra.

    Raises:
        TissueMeshError: On invalid sizes, divisions or offset values.
    """
    size = _validate_size(size_xyz_m)
    grid = _validate_divisions(divisions)
    vertices = grid_vertices((-size[0] / 2.0, -size[1] / 2.0, 0.0),
                             (size[0] / 2.0, size[1] / 2.0, size[2]), grid)
    if z_offset_fn is not None:
        vertices = _apply_z_offset(vertices, z_offset_fn)
    tets = kuhn_grid_tets(grid)
    volumes = tet_signed_volumes(vertices, tets)
    # The construction guarantees this (Kuhn split fixed up + volume-preserving shear);
    # a failure here is a bug in this module, not bad input.
    cell_volume = float(np.prod(size)) / (grid[0] * grid[1] * grid[2])
    if not np.all(volumes > 1e-9 * cell_volume):
        raise AssertionError(
            f"tissue mesh: {int(np.count_nonzero(volumes <= 0))} tetrahedra not positively "
            "oriented"
        )
    _LOGGER.debug(
        "tissue mesh %s m, divisions %s: %d vertices, %d tets",
        size.tolist(), grid, vertices.shape[0], tets.shape[0],
    )
    return TetMesh(vertices, tets)


def tissue_tet_count(divisions: Sequence[int]) -> int:
    """Number of tetrahedra :func:`make_tissue_layer_mesh` makes: ``6 * nx * ny * nz``."""
    nx, ny, nz = _validate_divisions(divisions)
    return 6 * nx * ny * nz
