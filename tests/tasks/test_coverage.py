"""The tissue-wrapping coverage metric on analytic shells around a cylinder."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from defgoal_sys.scene.mesh_io import boundary_triangles
from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh
from defgoal_sys.tasks.coverage import (
    CoverageInputError,
    coverage_percentage,
    coverage_percentage_reference,
    cylinder_rays,
)

RADIUS = 0.0125
LENGTH = 0.15


def shell(*, radius: float = 1.4 * RADIUS, phi: tuple[float, float] = (0.0, 2 * math.pi),
          z: tuple[float, float] = (-0.5 * LENGTH, 0.5 * LENGTH), segments: int = 48,
          rings: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """A triangulated cylindrical shell (cylinder frame: axis z), vertices and triangles."""
    angles = np.linspace(phi[0], phi[1], segments + 1)
    heights = np.linspace(z[0], z[1], rings + 1)
    aa, hh = np.meshgrid(angles, heights, indexing="ij")
    vertices = np.stack([radius * np.cos(aa).ravel(), radius * np.sin(aa).ravel(), hh.ravel()], axis=1)
    triangles = []
    for i in range(segments):
        for k in range(rings):
            a, b = i * (rings + 1) + k, (i + 1) * (rings + 1) + k
            triangles += [[a, b, b + 1], [a, b + 1, a + 1]]
    return vertices, np.array(triangles)


def _coverage(vertices, triangles, X_WC=RigidTransform(), **kwargs):
    return coverage_percentage(vertices, triangles, X_WC=X_WC, radius_m=RADIUS, length_m=LENGTH, **kwargs)


def _moved(vertices: np.ndarray, X: RigidTransform) -> np.ndarray:
    return vertices @ X.rotation().matrix().T + X.translation()


POSES = [RigidTransform(),
         RigidTransform(RollPitchYaw(0.3, -1.1, 2.0), [0.1, -0.2, 0.05]),
         RigidTransform(RollPitchYaw(math.pi / 2, 0.0, 0.4), [-0.03, 0.02, 0.04])]


def test_rays_are_1024_radial_and_on_the_middle_70_percent():
    rays = cylinder_rays(RigidTransform(), radius_m=RADIUS, length_m=LENGTH)
    assert rays.origins_W.shape == (1024, 3) and rays.directions_W.shape == (1024, 3)
    np.testing.assert_allclose(np.linalg.norm(rays.origins_W[:, :2], axis=1), RADIUS, atol=1e-12)
    np.testing.assert_allclose(rays.directions_W[:, 2], 0.0, atol=1e-15)
    np.testing.assert_allclose(rays.directions_W[:, :2] * RADIUS, rays.origins_W[:, :2], atol=1e-12)
    assert np.abs(rays.origins_W[:, 2]).max() <= 0.35 * LENGTH


@pytest.mark.parametrize("X", POSES)
def test_full_half_none_and_ends_only(X):
    X_WC = X
    full_v, full_t = shell()
    assert _coverage(_moved(full_v, X), full_t, X_WC) == 100.0
    half_v, half_t = shell(phi=(0.0, math.pi), segments=24)
    assert abs(_coverage(_moved(half_v, X), half_t, X_WC) - 50.0) <= 2.0
    # The same shell moved off the tube covers nothing.
    away = RigidTransform([0.0, 0.0, 2.0 * LENGTH])
    assert _coverage(_moved(_moved(full_v, away), X), full_t, X_WC) == 0.0
    # A shell over only the outer 15 % at each end: outside the sampled middle 70 %.
    ends = [shell(z=(0.351 * LENGTH, 0.5 * LENGTH)), shell(z=(-0.5 * LENGTH, -0.351 * LENGTH))]
    vertices = np.concatenate([ends[0][0], ends[1][0]])
    triangles = np.concatenate([ends[0][1], ends[1][1] + len(ends[0][0])])
    assert _coverage(_moved(vertices, X), triangles, X_WC) <= 1.0


def test_quarter_shell_and_max_distance():
    vertices, triangles = shell(phi=(0.5 * math.pi, math.pi), segments=12, radius=3.0 * RADIUS)
    assert abs(_coverage(vertices, triangles) - 25.0) <= 2.0
    # The shell lies 2 R beyond the surface: a 1 R bound misses it, a 3 R bound does not.
    assert _coverage(vertices, triangles, max_distance_m=RADIUS) == 0.0
    assert abs(_coverage(vertices, triangles, max_distance_m=3.0 * RADIUS) - 25.0) <= 2.0


def test_vectorised_matches_the_loop_reference_on_a_deformed_tet_mesh():
    rng = np.random.default_rng(3)
    mesh = make_tissue_layer_mesh([0.08, 0.06, 0.01], [6, 4, 1])
    # Bend the slab into an arch over the cylinder (axis along x after rotating).
    vertices = mesh.vertices.copy()
    angle = vertices[:, 1] / 0.03 * 1.4
    radius = 1.3 * RADIUS + vertices[:, 2]
    arch = np.stack([radius * np.sin(angle), radius * np.cos(angle), vertices[:, 0]], axis=1)
    arch += rng.normal(scale=1e-3, size=arch.shape)
    triangles = boundary_triangles(mesh.tets)
    for X in POSES:
        kwargs = dict(X_WC=X, radius_m=RADIUS, length_m=LENGTH, num_axial=8, num_around=12)
        fast = coverage_percentage(_moved(arch, X), triangles, **kwargs)
        slow = coverage_percentage_reference(_moved(arch, X), triangles, **kwargs)
        assert fast == slow
        assert 0.0 < fast < 100.0


def test_invalid_inputs_raise_specific_errors():
    vertices, triangles = shell(segments=8, rings=2)
    with pytest.raises(CoverageInputError, match=r"vertices_W: expected shape \(V, 3\)"):
        _coverage(vertices[:, :2], triangles)
    with pytest.raises(CoverageInputError, match="vertices_W: expected at least one vertex"):
        _coverage(np.zeros((0, 3)), triangles)
    bad = vertices.copy()
    bad[3, 1] = np.nan
    with pytest.raises(CoverageInputError, match="1 vertices with NaN"):
        _coverage(bad, triangles)
    with pytest.raises(CoverageInputError, match="triangles: expected at least one triangle"):
        _coverage(vertices, np.zeros((0, 3), int))
    with pytest.raises(CoverageInputError, match=r"triangles: expected indices in \[0, "):
        _coverage(vertices, triangles + 1000)
    with pytest.raises(CoverageInputError, match="triangles: expected integer"):
        _coverage(vertices, triangles.astype(float))
    for radius in (0.0, -0.01, float("nan")):
        with pytest.raises(CoverageInputError, match="radius_m: expected a finite number > 0"):
            coverage_percentage(vertices, triangles, X_WC=RigidTransform(), radius_m=radius, length_m=LENGTH)
    with pytest.raises(CoverageInputError, match="length_m"):
        coverage_percentage(vertices, triangles, X_WC=RigidTransform(), radius_m=RADIUS, length_m=0.0)
    with pytest.raises(CoverageInputError, match="X_WC: expected a RigidTransform"):
        coverage_percentage(vertices, triangles, X_WC=np.eye(3), radius_m=RADIUS, length_m=LENGTH)
    with pytest.raises(CoverageInputError, match="num_axial: expected an integer >= 1"):
        _coverage(vertices, triangles, num_axial=0)
    with pytest.raises(CoverageInputError, match="middle_fraction"):
        _coverage(vertices, triangles, middle_fraction=1.5)


def test_vectorised_matches_the_loop_reference_on_random_triangles():
    """Random triangles round the tube, small and large, some across many rings (the per-ring cull)."""
    rng = np.random.default_rng(11)
    centres = rng.normal(scale=0.03, size=(150, 3)) * [1.0, 1.0, 2.0]
    vertices = (centres[:, None, :] + rng.normal(scale=0.012, size=(150, 3, 3))).reshape(-1, 3)
    triangles = np.arange(len(vertices)).reshape(-1, 3)
    for X in POSES:
        kwargs = dict(X_WC=X, radius_m=RADIUS, length_m=LENGTH, num_axial=10, num_around=10)
        moved = _moved(vertices, X)
        fast = coverage_percentage(moved, triangles, **kwargs)
        assert fast == coverage_percentage_reference(moved, triangles, **kwargs)
        assert 0.0 < fast < 100.0
