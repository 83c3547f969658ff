"""Tests for the tissue-layer tetrahedral mesh generator and the mesh I/O it relies on."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.scene.mesh_io import (
    MeshFileError,
    MeshValueError,
    TetMesh,
    boundary_triangles,
    read_obj,
    read_tet_vtk,
    tet_signed_volumes,
    write_obj,
    write_tet_vtk,
)
from defgoal_sys.scene.tissue_mesh import (
    TissueMeshError,
    grid_vertices,
    kuhn_grid_tets,
    make_tissue_layer_mesh,
    tissue_tet_count,
    tissue_vertex_index,
)

SIZE_M = (0.12, 0.08, 0.01)


def _wavy_offset(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth bump field (m) with amplitude larger than the layer thickness."""
    return 0.025 * np.exp(-(x / 0.04) ** 2) * np.cos(25.0 * y) + 0.004 * np.sin(60.0 * x)


def _edge_use_counts(triangles: np.ndarray) -> Counter:
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    return Counter(map(tuple, np.sort(edges, axis=1).tolist()))


def _directed_edges(triangles: np.ndarray) -> set:
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    return set(map(tuple, edges.tolist()))


def _surface_enclosed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """Divergence-theorem volume (m^3) of a closed triangle surface; > 0 if outward."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.mark.parametrize("divisions", [(1, 1, 1), (4, 3, 2), (7, 5, 1)])
def test_counts_follow_formula(divisions: tuple[int, int, int]) -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, divisions)
    nx, ny, nz = divisions
    assert mesh.num_vertices == (nx + 1) * (ny + 1) * (nz + 1)
    assert mesh.num_tets == 6 * nx * ny * nz == tissue_tet_count(divisions)
    assert mesh.vertices.dtype == np.float64 and mesh.tets.dtype == np.int64
    assert np.unique(mesh.tets).size == mesh.num_vertices  # every vertex used


def test_frame_is_centred_in_xy_with_bottom_at_zero() -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, (4, 3, 2))
    np.testing.assert_allclose(mesh.vertices.min(axis=0), [-0.06, -0.04, 0.0], atol=1e-15)
    np.testing.assert_allclose(mesh.vertices.max(axis=0), [0.06, 0.04, 0.01], atol=1e-15)
    corner = tissue_vertex_index((4, 3, 2), 4, 0, 2)
    np.testing.assert_allclose(mesh.vertices[corner], [0.06, -0.04, 0.01], atol=1e-15)


@pytest.mark.parametrize("offset", [None, _wavy_offset], ids=["flat", "wavy"])
def test_volumes_positive_and_sum_to_box(offset) -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, (6, 4, 2), z_offset_fn=offset)
    volumes = tet_signed_volumes(mesh.vertices, mesh.tets)
    assert np.all(volumes > 0.0)
    box_volume = float(np.prod(SIZE_M))
    assert mesh.total_volume() == pytest.approx(box_volume, rel=1e-12)
    # The shear keeps every tetrahedron's volume: each equals the flat one.
    flat = make_tissue_layer_mesh(SIZE_M, (6, 4, 2))
    np.testing.assert_allclose(volumes, flat.signed_volumes(), rtol=1e-9)


def test_offset_is_applied_per_vertex() -> None:
    flat = make_tissue_layer_mesh(SIZE_M, (6, 4, 2))
    wavy = make_tissue_layer_mesh(SIZE_M, (6, 4, 2), z_offset_fn=_wavy_offset)
    np.testing.assert_array_equal(wavy.vertices[:, :2], flat.vertices[:, :2])
    expected_dz = _wavy_offset(flat.vertices[:, 0], flat.vertices[:, 1])
    np.testing.assert_allclose(wavy.vertices[:, 2] - flat.vertices[:, 2], expected_dz, atol=1e-15)


@pytest.mark.parametrize("offset", [None, _wavy_offset], ids=["flat", "wavy"])
def test_boundary_is_watertight_and_outward(offset) -> None:
    divisions = (5, 3, 2)
    mesh = make_tissue_layer_mesh(SIZE_M, divisions, z_offset_fn=offset)
    triangles = mesh.boundary_triangles()
    nx, ny, nz = divisions
    assert triangles.shape == (4 * (nx * ny + nx * nz + ny * nz), 3)
    counts = _edge_use_counts(triangles)
    assert set(counts.values()) == {2}
    # Consistent orientation: each directed edge appears once (its twin runs backwards).
    directed = _directed_edges(triangles)
    assert len(directed) == 3 * triangles.shape[0]
    assert all((b, a) in directed for a, b in directed)
    assert _surface_enclosed_volume(mesh.vertices, triangles) == pytest.approx(
        mesh.total_volume(), rel=1e-9
    )
    # No interior vertex on the boundary: boundary vertices are exactly the grid shell.
    shell = (nx + 1) * (ny + 1) * (nz + 1) - (nx - 1) * (ny - 1) * max(nz - 1, 0)
    assert np.unique(triangles).size == shell


def test_neighbouring_cells_share_faces() -> None:
    """Conformity: every interior face is used by exactly two tetrahedra."""
    mesh = make_tissue_layer_mesh(SIZE_M, (3, 3, 3))
    faces = np.concatenate([mesh.tets[:, [1, 2, 3]], mesh.tets[:, [0, 2, 3]],
                            mesh.tets[:, [0, 1, 3]], mesh.tets[:, [0, 1, 2]]])
    counts = Counter(map(tuple, np.sort(faces, axis=1).tolist()))
    boundary = sum(1 for c in counts.values() if c == 1)
    assert set(counts.values()) == {1, 2}
    assert boundary == mesh.boundary_triangles().shape[0]


@pytest.mark.parametrize(
    ("size", "divisions", "fragment"),
    [
        ((0.1, 0.1), (2, 2, 2), "size_xyz_m"),
        ((0.1, -0.1, 0.01), (2, 2, 2), "size_xyz_m"),
        ((0.1, np.nan, 0.01), (2, 2, 2), "size_xyz_m"),
        (("a", "b", "c"), (2, 2, 2), "size_xyz_m"),
        ((0.1, 0.1, 0.01), (2, 0, 2), "divisions"),
        ((0.1, 0.1, 0.01), (2, 2.5, 2), "divisions"),
        ((0.1, 0.1, 0.01), (2, 2), "divisions"),
        ((0.1, 0.1, 0.01), (True, 2, 2), "divisions"),
    ],
)
def test_rejects_bad_arguments(size, divisions, fragment: str) -> None:
    with pytest.raises(TissueMeshError, match=fragment):
        make_tissue_layer_mesh(size, divisions)
    assert issubclass(TissueMeshError, ValueError)


@pytest.mark.parametrize(
    ("offset_fn", "fragment"),
    [
        (lambda x, y: np.zeros(3), "shape"),
        (lambda x, y: np.where(x > 0, np.nan, 0.0), "NaN"),
        (lambda x, y: np.full(x.shape, "a"), "real"),
    ],
)
def test_rejects_bad_offsets(offset_fn, fragment: str) -> None:
    with pytest.raises(TissueMeshError, match=fragment):
        make_tissue_layer_mesh(SIZE_M, (2, 2, 1), z_offset_fn=offset_fn)


def test_vtk_round_trip_is_exact(tmp_path: Path) -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, (4, 3, 2), z_offset_fn=_wavy_offset)
    path = mesh.write_vtk(tmp_path / "sub" / "tissue.vtk")
    vertices, tets = read_tet_vtk(path)
    np.testing.assert_array_equal(vertices, mesh.vertices)
    np.testing.assert_array_equal(tets, mesh.tets)
    assert not list(path.parent.glob("*.tmp"))  # atomic write leaves nothing behind


def test_obj_round_trip_keeps_surface(tmp_path: Path) -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, (4, 3, 2))
    triangles = mesh.boundary_triangles()
    vertices, faces = read_obj(write_obj(tmp_path / "tissue.obj", mesh.vertices, triangles))
    assert faces.shape == triangles.shape
    assert vertices.shape[0] == np.unique(triangles).size  # interior vertices dropped
    assert _surface_enclosed_volume(vertices, faces) == pytest.approx(float(np.prod(SIZE_M)))


def test_read_rejects_wrong_files(tmp_path: Path) -> None:
    with pytest.raises(MeshFileError, match="no such file"):
        read_tet_vtk(tmp_path / "missing.vtk")
    obj_path = write_obj(tmp_path / "a.obj", np.eye(3), np.array([[0, 1, 2]]))
    with pytest.raises(MeshFileError, match="vtk DataFile"):
        read_tet_vtk(obj_path)
    good = make_tissue_layer_mesh(SIZE_M, (1, 1, 1)).write_vtk(tmp_path / "good.vtk")
    text = good.read_text()
    (tmp_path / "poly.vtk").write_text(text.replace("UNSTRUCTURED_GRID", "POLYDATA"))
    with pytest.raises(MeshFileError, match="UNSTRUCTURED_GRID"):
        read_tet_vtk(tmp_path / "poly.vtk")
    (tmp_path / "hex.vtk").write_text(text.replace("\n10\n", "\n12\n", 1))
    with pytest.raises(MeshFileError, match="cell types"):
        read_tet_vtk(tmp_path / "hex.vtk")
    (tmp_path / "short.vtk").write_text(text[: len(text) // 3])
    with pytest.raises(MeshFileError, match="end of file"):
        read_tet_vtk(tmp_path / "short.vtk")


def test_array_validation_errors() -> None:
    vertices = np.eye(4, 3)
    with pytest.raises(MeshValueError, match=r"\(V, 3\)"):
        tet_signed_volumes(np.zeros((4, 2)), np.array([[0, 1, 2, 3]]))
    with pytest.raises(MeshValueError, match="finite"):
        TetMesh(np.where(np.eye(4, 3) > 0, np.inf, 0.0), np.array([[0, 1, 2, 3]]))
    with pytest.raises(MeshValueError, match="< number of vertices"):
        boundary_triangles(np.array([[0, 1, 2, 4]]), vertices=vertices)
    with pytest.raises(MeshValueError, match="integer"):
        tet_signed_volumes(vertices, np.array([[0.0, 1.0, 2.0, 3.0]]))
    with pytest.raises(MeshValueError, match="distinct"):
        write_tet_vtk("/nonexistent/x.vtk", vertices, np.array([[0, 1, 1, 3]]))
    with pytest.raises(MeshValueError, match="at least one"):
        boundary_triangles(np.zeros((0, 4), dtype=np.int64))


def test_boundary_orientation_follows_tet_sign() -> None:
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    positive = boundary_triangles(np.array([[0, 1, 2, 3]]), vertices=vertices)
    negative = boundary_triangles(np.array([[0, 2, 1, 3]]), vertices=vertices)
    assert _surface_enclosed_volume(vertices, positive) == pytest.approx(1 / 6)
    assert _surface_enclosed_volume(vertices, negative) == pytest.approx(1 / 6)


def test_drake_registers_and_simulates_the_layer(tmp_path: Path) -> None:
    from pydrake.geometry import GeometryInstance, Mesh, ProximityProperties, SceneGraphConfig
    from pydrake.math import RigidTransform
    from pydrake.multibody.fem import DeformableBodyConfig
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    mesh = make_tissue_layer_mesh((0.10, 0.06, 0.01), (4, 3, 1), z_offset_fn=_wavy_offset)
    path = mesh.write_vtk(tmp_path / "tissue.vtk")
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"),
        SceneGraphConfig(), builder,
    )
    config = DeformableBodyConfig()
    config.set_youngs_modulus(3e4)
    config.set_poissons_ratio(0.3)
    config.set_mass_density(100.0)
    instance = GeometryInstance(RigidTransform([0.0, 0.0, 0.3]), Mesh(str(path)), "tissue")
    # Without a proximity role the SAP driver aborts (contact data not registered).
    instance.set_proximity_properties(ProximityProperties())
    body_id = plant.mutable_deformable_model().RegisterDeformableBody(instance, config, 1.0)
    plant.Finalize()
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.1)
    plant_context = plant.GetMyContextFromRoot(simulator.get_context())
    model = plant.deformable_model()
    positions = np.asarray(model.GetPositions(plant_context, body_id)).T  # (3, V) -> (V, 3)
    assert positions.shape == (mesh.num_vertices, 3)
    assert np.all(np.isfinite(positions))
    # Drake keeps our vertex order (reference positions are a flat (3V,) vector).
    reference = np.asarray(model.GetReferencePositions(body_id)).reshape(-1, 3)
    np.testing.assert_allclose(reference, mesh.vertices + [0.0, 0.0, 0.3], atol=1e-12)
    # Free fall for 0.1 s from z = 0.3 m: the centroid dropped by about g t^2 / 2 ~ 5 cm.
    drop = 0.3 + mesh.vertices[:, 2].mean() - positions[:, 2].mean()
    assert 0.02 < drop < 0.07


@pytest.mark.parametrize("divisions", [(3, 2, 2), (4, 5, 3)])
def test_mirrored_kuhn_split_is_conforming_and_positive(divisions) -> None:
    vertices = grid_vertices((-1.0, -2.0, 0.0), (1.0, 0.5, 0.3), divisions)
    plain = kuhn_grid_tets(divisions)
    mirrored = kuhn_grid_tets(divisions, mirror_about_centre=True)
    assert mirrored.shape == plain.shape
    assert not np.array_equal(np.sort(mirrored, axis=1), np.sort(plain, axis=1))
    for tets in (plain, mirrored):
        assert np.all(tet_signed_volumes(vertices, tets) > 0.0)
        assert tet_signed_volumes(vertices, tets).sum() == pytest.approx(2.0 * 2.5 * 0.3)
        faces = np.sort(np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 2, 3]],
                                        tets[:, [0, 1, 3]], tets[:, [0, 1, 2]]]), axis=1)
        counts = Counter(map(tuple, faces.tolist()))
        nx, ny, nz = divisions
        boundary = sum(1 for c in counts.values() if c == 1)
        assert set(counts.values()) == {1, 2}
        assert boundary == 4 * (nx * ny + ny * nz + nz * nx)


def test_obj_normals_point_outward(tmp_path: Path) -> None:
    mesh = make_tissue_layer_mesh(SIZE_M, (3, 2, 1))
    path = write_obj(tmp_path / "box.obj", mesh.vertices, mesh.boundary_triangles())
    lines = path.read_text().splitlines()
    positions = np.array([[float(v) for v in line.split()[1:]] for line in lines
                          if line.startswith("v ")])
    normals = np.array([[float(v) for v in line.split()[1:]] for line in lines
                        if line.startswith("vn ")])
    assert normals.shape == positions.shape
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-8)
    centre = np.array([0.0, 0.0, SIZE_M[2] / 2.0])
    assert np.all(np.einsum("ij,ij->i", normals, positions - centre) > 0.0)
    assert all(line.count("//") == 3 for line in lines if line.startswith("f "))
