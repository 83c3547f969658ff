"""Tissue coverage of a cylinder: the tissue-wrapping success metric (the DefGoalNet paper, Sec. V-B-2).

Rays are cast outward (radially, perpendicular to the axis) from points spread evenly over
the cylinder's surface, over the middle ``middle_fraction`` (70 %) of its length:
``num_axial x num_around`` (32 x 32 = 1024) rays. The coverage percentage is the share of
rays that hit the tissue's surface triangle mesh (the deformed vertex positions and the
boundary triangles of its tetrahedral mesh) at any distance in front of their origin.

Cylinder frame ``C``: origin at the cylinder's centre, axis along ``z_C`` (Drake's
``Cylinder`` convention), so a point of the surface is
``p_C = (R cos(phi), R sin(phi), z)`` with ``|z| <= length / 2``. Sample ``(i, j)`` sits at
``z_i = (-1/2 + (i + 1/2) / num_axial) * middle_fraction * length`` and
``phi_j = 2 pi (j + 1/2) / num_around`` (cell centres, so half a shell covers exactly
half the rays).

:func:`coverage_percentage` intersects each ring's rays with the triangles that reach
across the ring's cross-section plane (the others cannot be hit), all at once (a
vectorised Moller-Trumbore test, rays in chunks to bound memory);
:func:`coverage_percentage_reference` is the same test in plain Python loops, the
reference the tests compare against.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.math import RigidTransform

NUM_AXIAL_RAYS = 32
NUM_AROUND_RAYS = 32
MIDDLE_FRACTION = 0.7
# Determinant below which a ray counts as parallel to a triangle (scale-free: the
# determinant is compared against |e1| |e2| |d|).
_PARALLEL_TOLERANCE = 1e-12
# Rays per vectorised chunk (memory ~ chunk * triangles * 3 float64 arrays).
_RAY_CHUNK = 128


class CoverageInputError(ValueError):
    """An input of the coverage metric is malformed (the message says expected vs got)."""


@dataclasses.dataclass(frozen=True)
class CylinderRays:
    """The rays of the coverage metric.

    Attributes:
        origins_W: (R, 3) ray origins on the cylinder surface, world frame, metres.
        directions_W: (R, 3) unit outward radial directions, world frame.
    """

    origins_W: np.ndarray
    directions_W: np.ndarray


def _pose_matrix(X_WC) -> np.ndarray:
    if isinstance(X_WC, RigidTransform):
        return X_WC.GetAsMatrix4()
    matrix = np.asarray(X_WC, dtype=float)
    if matrix.shape != (4, 4):
        raise CoverageInputError(f"X_WC: expected a RigidTransform or a (4, 4) pose matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise CoverageInputError("X_WC: expected finite entries, got NaN or inf")
    rotation = matrix[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6) or np.linalg.det(rotation) <= 0:
        raise CoverageInputError("X_WC: expected a proper rotation in the upper-left 3 x 3 block, got a "
                                 f"matrix with det {np.linalg.det(rotation):.3g}")
    return matrix


def _check_positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise CoverageInputError(f"{name}: expected a number > 0 (metres), got {type(value).__name__}")
    if not (math.isfinite(value) and value > 0):
        raise CoverageInputError(f"{name}: expected a finite number > 0 (metres), got {value!r}")
    return float(value)


def _check_count(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise CoverageInputError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def cylinder_rays(X_WC, *, radius_m: float, length_m: float, num_axial: int = NUM_AXIAL_RAYS,
                  num_around: int = NUM_AROUND_RAYS, middle_fraction: float = MIDDLE_FRACTION) -> CylinderRays:
    """The coverage rays of a cylinder (see the module docstring for their placement).

    Args:
        X_WC: Cylinder pose (``RigidTransform`` or (4, 4) matrix), axis along ``z_C``.
        radius_m: Cylinder radius, metres, > 0.
        length_m: Cylinder length, metres, > 0.
        num_axial: Sample rings along the axis.
        num_around: Samples around each ring.
        middle_fraction: Share of the length the rings span, in (0, 1].

    Returns:
        The rays (``num_axial * num_around`` of them, ring-major).

    Raises:
        CoverageInputError: On a bad pose, size, count or fraction.
    """
    matrix = _pose_matrix(X_WC)
    radius_m = _check_positive("radius_m", radius_m)
    length_m = _check_positive("length_m", length_m)
    num_axial = _check_count("num_axial", num_axial)
    num_around = _check_count("num_around", num_around)
    if not (isinstance(middle_fraction, (int, float)) and 0.0 < middle_fraction <= 1.0):
        raise CoverageInputError(f"middle_fraction: expected a share in (0, 1], got {middle_fraction!r}")
    z = (-0.5 + (np.arange(num_axial) + 0.5) / num_axial) * middle_fraction * length_m
    phi = 2.0 * math.pi * (np.arange(num_around) + 0.5) / num_around
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    directions_C = np.stack([np.cos(pp).ravel(), np.sin(pp).ravel(), np.zeros(pp.size)], axis=1)
    origins_C = radius_m * directions_C + np.stack([np.zeros(zz.size), np.zeros(zz.size), zz.ravel()], axis=1)
    R_WC, p_WC = matrix[:3, :3], matrix[:3, 3]
    return CylinderRays(origins_W=origins_C @ R_WC.T + p_WC, directions_W=directions_C @ R_WC.T)


def _check_mesh(vertices_W, triangles) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices_W)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise CoverageInputError(f"vertices_W: expected shape (V, 3), got {vertices.shape}")
    if vertices.shape[0] == 0:
        raise CoverageInputError("vertices_W: expected at least one vertex, got none")
    if not (np.issubdtype(vertices.dtype, np.floating) or np.issubdtype(vertices.dtype, np.integer)):
        raise CoverageInputError(f"vertices_W: expected real coordinates, got dtype {vertices.dtype}")
    vertices = vertices.astype(np.float64)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise CoverageInputError(f"vertices_W: expected finite coordinates, got {bad} vertices with NaN/inf")
    faces = np.asarray(triangles)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise CoverageInputError(f"triangles: expected shape (T, 3) of vertex indices, got {faces.shape}")
    if faces.shape[0] == 0:
        raise CoverageInputError("triangles: expected at least one triangle, got none")
    if not np.issubdtype(faces.dtype, np.integer):
        raise CoverageInputError(f"triangles: expected integer vertex indices, got dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise CoverageInputError(f"triangles: expected indices in [0, {vertices.shape[0] - 1}], "
                                 f"got [{int(faces.min())}, {int(faces.max())}]")
    return vertices, faces.astype(np.int64)


def ray_hits(origins_W: np.ndarray, directions_W: np.ndarray, vertices_W: np.ndarray, triangles: np.ndarray, *,
             max_distance_m: float | None = None) -> np.ndarray:
    """Which rays hit any triangle in front of their origin (vectorised Moller-Trumbore).

    Args:
        origins_W: (R, 3) ray origins.
        directions_W: (R, 3) ray directions (unit length: ``max_distance_m`` is along them).
        vertices_W: (V, 3) validated vertices.
        triangles: (T, 3) validated vertex indices.
        max_distance_m: Hits farther than this do not count; ``None`` = any distance.

    Returns:
        (R,) bool.
    """
    v0 = vertices_W[triangles[:, 0]]
    e1 = vertices_W[triangles[:, 1]] - v0
    e2 = vertices_W[triangles[:, 2]] - v0
    scale = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    far = np.inf if max_distance_m is None else float(max_distance_m)
    hits = np.zeros(origins_W.shape[0], dtype=bool)
    for start in range(0, origins_W.shape[0], _RAY_CHUNK):
        o = origins_W[start:start + _RAY_CHUNK, None, :]
        d = directions_W[start:start + _RAY_CHUNK, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("rtk,tk->rt", p, e1)
        valid = np.abs(det) > _PARALLEL_TOLERANCE * scale[None]
        inverse = np.where(valid, 1.0 / np.where(valid, det, 1.0), 0.0)
        s = o - v0[None]
        u = np.einsum("rtk,rtk->rt", s, p) * inverse
        q = np.cross(s, e1[None])
        v = np.einsum("rtk,rtk->rt", np.broadcast_to(d, q.shape), q) * inverse
        t = np.einsum("rtk,tk->rt", q, e2) * inverse
        hit = valid & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 0.0) & (t <= far)
        hits[start:start + _RAY_CHUNK] = hit.any(axis=1)
    return hits


def coverage_percentage(vertices_W, triangles, *, X_WC, radius_m: float, length_m: float,
                        num_axial: int = NUM_AXIAL_RAYS, num_around: int = NUM_AROUND_RAYS,
                        middle_fraction: float = MIDDLE_FRACTION, max_distance_m: float | None = None) -> float:
    """Share of the cylinder's radial rays that hit the tissue surface, in percent.

    Args:
        vertices_W: (V, 3) tissue vertex positions, world frame, metres (e.g. the plant's
            deformed configuration).
        triangles: (T, 3) surface triangles as vertex indices (the tet mesh's boundary).
        X_WC: Cylinder pose, axis along ``z_C``, origin at its centre.
        radius_m: Cylinder radius, metres.
        length_m: Cylinder length, metres.
        num_axial: Rings of ray origins along the axis (default 32).
        num_around: Ray origins per ring (default 32).
        middle_fraction: Share of the length the rings span (default 0.7).
        max_distance_m: Optional bound on the hit distance from the surface, metres;
            ``None`` (default, the paper's metric) counts a hit at any distance.

    Returns:
        ``100 * hits / rays`` in [0, 100].

    Raises:
        CoverageInputError: On malformed vertices (shape, dtype, NaN/inf, none),
            triangles (shape, dtype, out-of-range indices, none), pose, sizes (<= 0) or counts.
    """
    vertices, faces = _check_mesh(vertices_W, triangles)
    if max_distance_m is not None:
        _check_positive("max_distance_m", max_distance_m)
    rays = cylinder_rays(X_WC, radius_m=radius_m, length_m=length_m, num_axial=num_axial,
                         num_around=num_around, middle_fraction=middle_fraction)
    # The rays of one ring lie in one cross-section plane (they are perpendicular to the
    # axis), so they can only hit triangles that reach across that plane: an exact cull.
    matrix = _pose_matrix(X_WC)
    axial = (vertices - matrix[:3, 3]) @ matrix[:3, 2]
    corner_axial = axial[faces]
    low, high = corner_axial.min(axis=1), corner_axial.max(axis=1)
    slack = 1e-9 * max(1.0, float(np.abs(axial).max()))
    hits = np.zeros(len(rays.origins_W), dtype=bool)
    for ring in range(int(num_axial)):
        rows = slice(ring * int(num_around), (ring + 1) * int(num_around))
        plane = (rays.origins_W[rows.start] - matrix[:3, 3]) @ matrix[:3, 2]
        candidates = faces[(low <= plane + slack) & (high >= plane - slack)]
        if len(candidates):
            hits[rows] = ray_hits(rays.origins_W[rows], rays.directions_W[rows], vertices, candidates,
                                  max_distance_m=max_distance_m)
    return float(100.0 * np.count_nonzero(hits) / hits.size)


def _ray_hits_triangle(origin, direction, a, b, c, max_distance_m: float) -> bool:
    """One Moller-Trumbore test in scalars (the reference)."""
    e1 = [b[k] - a[k] for k in range(3)]
    e2 = [c[k] - a[k] for k in range(3)]
    p = [direction[1] * e2[2] - direction[2] * e2[1], direction[2] * e2[0] - direction[0] * e2[2],
         direction[0] * e2[1] - direction[1] * e2[0]]
    det = sum(e1[k] * p[k] for k in range(3))
    scale = math.sqrt(sum(x * x for x in e1)) * math.sqrt(sum(x * x for x in e2))
    if abs(det) <= _PARALLEL_TOLERANCE * scale:
        return False
    s = [origin[k] - a[k] for k in range(3)]
    u = sum(s[k] * p[k] for k in range(3)) / det
    if u < 0.0 or u > 1.0:
        return False
    q = [s[1] * e1[2] - s[2] * e1[1], s[2] * e1[0] - s[0] * e1[2], s[0] * e1[1] - s[1] * e1[0]]
    v = sum(direction[k] * q[k] for k in range(3)) / det
    if v < 0.0 or u + v > 1.0:
        return False
    t = sum(e2[k] * q[k] for k in range(3)) / det
    return 0.0 < t <= max_distance_m


def coverage_percentage_reference(vertices_W, triangles, *, X_WC, radius_m: float, length_m: float,
                                  num_axial: int = NUM_AXIAL_RAYS, num_around: int = NUM_AROUND_RAYS,
                                  middle_fraction: float = MIDDLE_FRACTION,
                                  max_distance_m: float | None = None) -> float:
    """:func:`coverage_percentage` with one Python loop per ray and triangle (slow; tests).

    Args and returns as :func:`coverage_percentage`.
    """
    vertices, faces = _check_mesh(vertices_W, triangles)
    rays = cylinder_rays(X_WC, radius_m=radius_m, length_m=length_m, num_axial=num_axial,
                         num_around=num_around, middle_fraction=middle_fraction)
    far = math.inf if max_distance_m is None else _check_positive("max_distance_m", max_distance_m)
    corners = [[vertices[index].tolist() for index in face] for face in faces]
    hits = 0
    for origin, direction in zip(rays.origins_W.tolist(), rays.directions_W.tolist()):
        for a, b, c in corners:
            if _ray_hits_triangle(origin, direction, a, b, c, far):
                hits += 1
                break
    return 100.0 * hits / len(rays.origins_W)
