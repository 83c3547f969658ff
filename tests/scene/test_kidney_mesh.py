"""Tests for the bean-shaped tetrahedral kidney mesh generator."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

from defgoal_sys.scene.kidney_mesh import (
    KIDNEY_LENGTH_RANGE_M,
    KIDNEY_THICKNESS_RANGE_M,
    KIDNEY_WIDTH_RANGE_M,
    NOMINAL_KIDNEY_OBJ_PATH,
    NOMINAL_KIDNEY_VTK_PATH,
    KidneyMesh,
    KidneyMeshError,
    KidneyShape,
    kidney_grid_divisions,
    kidney_top_height,
    make_kidney_mesh,
    sample_kidney_shape,
    write_nominal_kidney_assets,
)
from defgoal_sys.scene.mesh_io import read_obj, read_tet_vtk


def _shapes() -> list[KidneyShape]:
    rng = np.random.default_rng(2024)
    extremes = [
        KidneyShape(0.13, 0.07, 0.04, 0.35 * 0.07, 0.30 * 0.07, 9),
        KidneyShape(0.10, 0.05, 0.03, 0.0, 0.0, 1),
    ]
    return [KidneyShape()] + extremes + [sample_kidney_shape(rng) for _ in range(6)]


SHAPES = _shapes()


def _points_inside_tets(mesh: KidneyMesh, points: np.ndarray) -> np.ndarray:
    """``(K,)`` bool: point lies in some tetrahedron (barycentric test)."""
    corners = mesh.vertices[mesh.tets]  # (T, 4, 3)
    edges = np.transpose(corners[:, 1:] - corners[:, :1], (0, 2, 1))  # columns = edges
    inverse = np.linalg.inv(edges)
    local = np.einsum("tij,ktj->kti", inverse, points[:, None, :] - corners[None, :, 0])
    first = 1.0 - local.sum(axis=-1)
    return ((local >= -1e-12).all(axis=-1) & (first >= -1e-12)).any(axis=1)


def _enclosed_volume(vertices: np.ndarray, triangles: np.ndarray) -> float:
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"L{s.length_m:.3f}-seed{s.seed}")
def test_dimensions_orientation_and_counts(shape: KidneyShape) -> None:
    mesh = make_kidney_mesh(shape)
    extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    requested = np.array([shape.length_m, shape.width_m, shape.thickness_m])
    np.testing.assert_allclose(extent, requested, rtol=0.05)
    np.testing.assert_allclose((mesh.vertices.max(axis=0) + mesh.vertices.min(axis=0)) / 2,
                               0.0, atol=1e-12)  # origin at the bounding-box centre
    assert np.all(mesh.signed_volumes() > 0.0)
    assert 1_000 <= mesh.num_tets <= 4_000
    assert 400 <= mesh.surface_triangles.shape[0] <= 600
    # Volume: less than the bounding ellipsoid's (the hilum removes some), but not much.
    ellipsoid = np.pi / 6.0 * np.prod(requested)
    assert 0.75 * ellipsoid < mesh.total_volume() < 1.1 * ellipsoid


@pytest.mark.parametrize("shape", SHAPES[:3], ids=["nominal", "large", "small"])
def test_surface_is_watertight_and_outward(shape: KidneyShape) -> None:
    mesh = make_kidney_mesh(shape)
    triangles = mesh.surface_triangles
    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    assert set(Counter(map(tuple, np.sort(edges, axis=1).tolist())).values()) == {2}
    directed = set(map(tuple, edges.tolist()))
    assert len(directed) == edges.shape[0]  # each directed edge once: consistent winding
    assert _enclosed_volume(mesh.vertices, triangles) == pytest.approx(mesh.total_volume(),
                                                                       rel=1e-9)
    # Genus 0 (a closed sphere-like surface): V - E + F = 2.
    surface_vertices = np.unique(triangles).size
    assert surface_vertices - edges.shape[0] // 2 + triangles.shape[0] == 2


@pytest.mark.parametrize("shape", [SHAPES[0], SHAPES[1]] + SHAPES[3:],
                         ids=lambda s: f"L{s.length_m:.3f}-seed{s.seed}")
def test_hilum_is_concave(shape: KidneyShape) -> None:
    """A point in the hilum notch is outside the mesh but inside its convex hull."""
    mesh = make_kidney_mesh(shape)
    hull = Delaunay(mesh.vertices)
    ray = np.linspace(0.0, shape.width_m / 2.0, 300)
    points = np.stack([np.zeros_like(ray), ray, np.zeros_like(ray)], axis=1)
    mesh_edge = ray[_points_inside_tets(mesh, points)].max()
    hull_edge = ray[hull.find_simplex(points) >= 0].max()
    assert hull_edge - mesh_edge > 0.3 * shape.hilum_depth_m  # a notch of real depth
    probe = np.array([[0.0, (mesh_edge + hull_edge) / 2.0, 0.0]])
    assert not _points_inside_tets(mesh, probe)[0]
    assert hull.find_simplex(probe)[0] >= 0
    # The lateral (-y) border is convex: there the mesh reaches the hull.
    lateral = points * [1.0, -1.0, 1.0]
    assert ray[_points_inside_tets(mesh, lateral)].max() == pytest.approx(
        ray[hull.find_simplex(lateral) >= 0].max(), abs=2 * (ray[1] - ray[0]))


def test_no_hilum_no_notch() -> None:
    flat = make_kidney_mesh(SHAPES[2])  # hilum 0, bend 0
    hull = Delaunay(flat.vertices)
    ray = np.linspace(0.0, 0.025, 200)
    points = np.stack([np.zeros_like(ray), ray, np.zeros_like(ray)], axis=1)
    gap = ray[hull.find_simplex(points) >= 0].max() - ray[_points_inside_tets(flat, points)].max()
    assert gap < 0.5e-3


def test_deterministic_and_seed_dependent() -> None:
    shape = SHAPES[3]
    first = make_kidney_mesh(shape)
    rebuilt = make_kidney_mesh(dataclasses.replace(shape))  # equal value, new object
    np.testing.assert_array_equal(first.vertices, rebuilt.vertices)
    np.testing.assert_array_equal(first.tets, rebuilt.tets)
    other_seed = make_kidney_mesh(dataclasses.replace(shape, seed=shape.seed + 1))
    assert not np.allclose(first.vertices, other_seed.vertices)
    assert not first.vertices.flags.writeable  # cached result cannot be corrupted


def test_sampler_draws_adult_ranges() -> None:
    shapes = [sample_kidney_shape(np.random.default_rng(seed)) for seed in range(200)]
    for values, (low, high) in (
        ([s.length_m for s in shapes], KIDNEY_LENGTH_RANGE_M),
        ([s.width_m for s in shapes], KIDNEY_WIDTH_RANGE_M),
        ([s.thickness_m for s in shapes], KIDNEY_THICKNESS_RANGE_M),
    ):
        assert low <= min(values) and max(values) <= high
        assert max(values) - min(values) > 0.8 * (high - low)  # covers the range
    assert sample_kidney_shape(np.random.default_rng(5)) == \
        sample_kidney_shape(np.random.default_rng(5))


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"length_m": -0.1}, "length_m"),
        ({"width_m": float("nan")}, "width_m"),
        ({"width_m": 0.2}, "width_m: expected <= length_m"),
        ({"thickness_m": 0.08}, "thickness_m"),
        ({"hilum_depth_m": 0.05}, "hilum_depth_m"),
        ({"bend_m": -0.001}, "bend_m"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_shape_validation(kwargs: dict, fragment: str) -> None:
    with pytest.raises(KidneyMeshError, match=fragment):
        KidneyShape(**kwargs)


def test_resolution_controls_counts() -> None:
    assert kidney_grid_divisions(10) == (10, 6, 4)
    for resolution in (6, 14):
        nx, ny, nz = kidney_grid_divisions(resolution)
        mesh = make_kidney_mesh(SHAPES[0], resolution=resolution)
        assert mesh.num_tets == 6 * nx * ny * nz
        assert mesh.surface_triangles.shape[0] == 4 * (nx * ny + ny * nz + nz * nx)
        assert np.all(mesh.signed_volumes() > 0.0)
    for bad in (1, 2.5, True, "10"):
        with pytest.raises(KidneyMeshError, match="resolution"):
            make_kidney_mesh(SHAPES[0], resolution=bad)
    with pytest.raises(KidneyMeshError, match="KidneyShape"):
        make_kidney_mesh({"length_m": 0.1})


def test_top_height_matches_surface() -> None:
    shape = SHAPES[0]
    mesh = make_kidney_mesh(shape)
    centre = kidney_top_height(mesh, np.array([0.0]), np.array([-0.005]))
    assert 0.9 * shape.thickness_m / 2 < centre[0] <= shape.thickness_m / 2 + 1e-12
    x_grid, y_grid = np.meshgrid(np.linspace(-0.07, 0.07, 57), np.linspace(-0.04, 0.04, 33))
    heights = kidney_top_height(shape, x_grid, y_grid)
    assert heights.shape == x_grid.shape
    assert np.isnan(kidney_top_height(mesh, np.array([0.07, 0.0]), np.array([0.0, -0.035]))).all()
    inside = ~np.isnan(heights)
    assert 0.5 * shape.length_m * shape.width_m < inside.mean() * 0.14 * 0.08
    assert np.nanmax(heights) == pytest.approx(mesh.vertices[:, 2].max(), abs=2e-3)
    # Upper half-surface only: at the silhouette the height is ~0 (the seed's small radial
    # perturbation and the recentring move the rim off z = 0 by well under a millimetre).
    assert np.nanmin(heights) >= -1e-3
    # Points just below the returned height are inside the solid, just above are outside.
    samples = np.flatnonzero(inside.ravel() & (heights.ravel() > 0.004))[::7]
    xs, ys, zs = x_grid.ravel()[samples], y_grid.ravel()[samples], heights.ravel()[samples]
    below = np.stack([xs, ys, zs - 1e-4], axis=1)
    above = np.stack([xs, ys, zs + 1e-4], axis=1)
    assert _points_inside_tets(mesh, below).all()
    assert not _points_inside_tets(mesh, above).any()


def test_top_height_errors() -> None:
    with pytest.raises(KidneyMeshError, match="equal shapes"):
        kidney_top_height(SHAPES[0], np.zeros(3), np.zeros(4))
    with pytest.raises(KidneyMeshError, match="finite"):
        kidney_top_height(SHAPES[0], np.array([np.nan]), np.array([0.0]))
    with pytest.raises(KidneyMeshError, match="KidneyMesh or KidneyShape"):
        kidney_top_height("kidney", np.zeros(1), np.zeros(1))


def test_committed_assets_match_generator(tmp_path: Path) -> None:
    vtk_path, obj_path = write_nominal_kidney_assets(tmp_path / "k.vtk", tmp_path / "k.obj")
    fresh_vertices, fresh_tets = read_tet_vtk(vtk_path)
    committed_vertices, committed_tets = read_tet_vtk(NOMINAL_KIDNEY_VTK_PATH)
    np.testing.assert_array_equal(committed_tets, fresh_tets)
    np.testing.assert_allclose(committed_vertices, fresh_vertices, atol=1e-12)
    surface_vertices, surface_triangles = read_obj(NOMINAL_KIDNEY_OBJ_PATH)
    fresh_surface_vertices, fresh_triangles = read_obj(obj_path)
    np.testing.assert_array_equal(surface_triangles, fresh_triangles)
    np.testing.assert_allclose(surface_vertices, fresh_surface_vertices, atol=1e-12)
    assert _enclosed_volume(surface_vertices, surface_triangles) == pytest.approx(
        make_kidney_mesh(KidneyShape()).total_volume(), rel=1e-9)


def _kidney_contact_scene(vtk_path: Path):
    """Plant + SceneGraph: a welded compliant kidney (tet VTK) and a free rigid probe."""
    from pydrake.geometry import (AddCompliantHydroelasticProperties, AddContactMaterial,
                                  AddRigidHydroelasticProperties, Mesh, ProximityProperties,
                                  SceneGraphConfig, Sphere)
    from pydrake.math import RigidTransform
    from pydrake.multibody.plant import (AddMultibodyPlant, CoulombFriction,
                                         MultibodyPlantConfig)
    from pydrake.multibody.tree import SpatialInertia
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"),
        SceneGraphConfig(), builder,
    )
    kidney_properties = ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.5, 0.5), properties=kidney_properties)
    AddCompliantHydroelasticProperties(0.01, 1e7, kidney_properties)
    kidney = plant.AddRigidBody("kidney", SpatialInertia.SolidSphereWithMass(0.15, 0.03))
    plant.RegisterCollisionGeometry(kidney, RigidTransform(), Mesh(str(vtk_path)), "kidney",
                                    kidney_properties)
    plant.WeldFrames(plant.world_frame(), kidney.body_frame())
    probe_properties = ProximityProperties()
    AddContactMaterial(friction=CoulombFriction(0.5, 0.5), properties=probe_properties)
    AddRigidHydroelasticProperties(0.001, probe_properties)
    probe = plant.AddRigidBody("probe", SpatialInertia.SolidSphereWithMass(0.01, 0.002))
    plant.RegisterCollisionGeometry(probe, RigidTransform(), Sphere(0.0015), "probe",
                                    probe_properties)
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, scene_graph, probe


def test_drake_loads_kidney_as_compliant_hydroelastic_and_keeps_the_hilum(
    tmp_path: Path,
) -> None:
    from pydrake.geometry import HydroelasticContactRepresentation
    from pydrake.math import RigidTransform

    shape = KidneyShape()
    mesh = make_kidney_mesh(shape)
    diagram, plant, scene_graph, probe = _kidney_contact_scene(
        mesh.write_vtk(tmp_path / "kidney.vtk"))
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    scene_graph_context = scene_graph.GetMyContextFromRoot(context)

    def contact_surfaces_at(p_probe: list[float]) -> int:
        plant.SetFreeBodyPose(plant_context, probe, RigidTransform(p_probe))
        query = scene_graph.get_query_output_port().Eval(scene_graph_context)
        return len(query.ComputeContactSurfaces(HydroelasticContactRepresentation.kTriangle))

    hull = Delaunay(mesh.vertices)
    ray = np.linspace(0.0, shape.width_m / 2.0, 300)
    points = np.stack([np.zeros_like(ray), ray, np.zeros_like(ray)], axis=1)
    notch = (ray[_points_inside_tets(mesh, points)].max()
             + ray[hull.find_simplex(points) >= 0].max()) / 2.0
    assert contact_surfaces_at([0.0, notch, 0.0]) == 0  # a convex hull would touch here
    assert contact_surfaces_at([0.0, 0.0, shape.thickness_m / 2.0]) == 1  # on the top
    assert contact_surfaces_at([0.0, 0.0, shape.thickness_m / 2.0 + 0.01]) == 0

    # Contrast: the same surface as OBJ is replaced by its convex hull, filling the notch.
    diagram, plant, scene_graph, probe = _kidney_contact_scene(
        mesh.write_obj(tmp_path / "kidney.obj"))
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    scene_graph_context = scene_graph.GetMyContextFromRoot(context)
    assert contact_surfaces_at([0.0, notch, 0.0]) == 1


def test_tissue_drapes_over_kidney_with_positive_tets() -> None:
    """The lead's use: tissue offset by the kidney's top height stays valid."""
    from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh

    shape = SHAPES[1]
    mesh = make_kidney_mesh(shape)

    def drape(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.nan_to_num(kidney_top_height(mesh, x, y), nan=0.0) + 0.001

    tissue = make_tissue_layer_mesh((0.16, 0.10, 0.01), (16, 10, 2), z_offset_fn=drape)
    assert np.all(tissue.signed_volumes() > 0.0)
    # Bottom layer (k = 0): exactly the drape height, i.e. 1 mm above the kidney surface.
    bottom = np.isclose(tissue.vertices[:, 2],
                        drape(tissue.vertices[:, 0], tissue.vertices[:, 1]), atol=1e-12)
    assert np.count_nonzero(bottom) == 17 * 11
    assert not _points_inside_tets(mesh, tissue.vertices[bottom]).any()
    assert tissue.vertices[bottom, 2].max() > 0.9 * shape.thickness_m / 2.0


def test_display_obj_renders_headless(tmp_path: Path) -> None:
    """The OBJ (with normals) renders in RenderEngineVtk: labels and depth of the top."""
    from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange,
                                  DepthRenderCamera, GeometryInstance, MakeRenderEngineVtk,
                                  Mesh, PerceptionProperties, RenderCameraCore,
                                  RenderEngineVtkParams, RenderLabel, Rgba)
    from pydrake.math import RigidTransform, RotationMatrix
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.sensors import CameraInfo, RgbdSensor

    shape = KidneyShape()
    obj_path = make_kidney_mesh(shape).write_obj(tmp_path / "kidney.obj")
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.01), builder)
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    instance = GeometryInstance(RigidTransform(), Mesh(str(obj_path)), "kidney_visual")
    perception = PerceptionProperties()
    perception.AddProperty("label", "id", RenderLabel(20))
    perception.AddProperty("phong", "diffuse", Rgba(0.7, 0.2, 0.2, 1.0))
    instance.set_perception_properties(perception)
    plant.RegisterVisualGeometry(plant.world_body(), instance)
    plant.Finalize()
    core = RenderCameraCore("vtk", CameraInfo(64, 48, np.pi / 3), ClippingRange(0.01, 2.0),
                            RigidTransform())
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.0, 0.0, 0.3])  # looks down
    sensor = builder.AddSystem(RgbdSensor(scene_graph.world_frame_id(), X_WC,
                                          ColorRenderCamera(core, False),
                                          DepthRenderCamera(core, DepthRange(0.02, 1.5))))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    diagram = builder.Build()
    sensor_context = sensor.GetMyContextFromRoot(diagram.CreateDefaultContext())
    labels = sensor.label_image_output_port().Eval(sensor_context).data
    depth = sensor.depth_image_32F_output_port().Eval(sensor_context).data
    assert np.count_nonzero(labels == 20) > 50
    assert float(np.min(depth)) == pytest.approx(0.3 - shape.thickness_m / 2.0, abs=1.5e-3)
