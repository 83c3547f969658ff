"""The retraction scene in real Drake simulations on a coarse mesh."""

import json
import subprocess
import sys

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from defgoal_sys.episode import (
    MAX_VERTEX_SPEED_M_S,
    Divergence,
    TissueSpeedMonitor,
    check_tissue_state,
    make_demonstration_diagram,
    run_scripted_retraction,
    tissue_vertices,
)
from defgoal_sys.scenario import load_scenario
from defgoal_sys.scene.mesh_io import boundary_triangles
from defgoal_sys.station import InitializeStation
from defgoal_sys.tasks.retraction import sample_retraction_params, success_percentage

COARSE = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6}


@pytest.fixture(scope="module")
def coarse_scenario():
    return load_scenario(task="retraction", overrides=COARSE)


@pytest.fixture(scope="module")
def built(coarse_scenario, tmp_path_factory):
    params = sample_retraction_params(coarse_scenario, seed=1)
    task = make_demonstration_diagram(coarse_scenario, params, mesh_dir=tmp_path_factory.mktemp("meshes"))
    simulator = Simulator(task.diagram)
    context = simulator.get_mutable_context()
    InitializeStation(task.station, context)
    simulator.Initialize()
    return task, simulator, context


def _ray_hits_triangles(origin, targets, vertices, triangles, eps=1e-9, margin=0.0):
    """Möller-Trumbore: does the segment origin->target cross any triangle (before target)?

    ``margin`` (barycentric) ignores hits that graze a triangle's edges.
    """
    v0, v1, v2 = (vertices[triangles[:, i]] for i in range(3))
    e1, e2 = v1 - v0, v2 - v0
    hits = np.zeros(len(targets), bool)
    for index, target in enumerate(targets):
        direction = target - origin
        p = np.cross(direction, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = origin - v0
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ direction) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        inside = ok & (u >= margin) & (v >= margin) & (u + v <= 1 - margin) & (t > 1e-6) & (t < 1 - 1e-3)
        hits[index] = bool(np.any(inside))
    return hits


def test_scene_runs_half_a_second_without_nan(built):
    task, simulator, context = built
    simulator.AdvanceTo(0.5)
    vertices = tissue_vertices(task, context)
    assert np.all(np.isfinite(vertices))
    q = task.station.plant.GetPositions(task.station.plant.GetMyContextFromRoot(context), task.station.robot.model_instance)
    assert np.all(np.isfinite(q))
    # The tissue rests: nothing flew off, the anchored edge stayed.
    assert np.abs(vertices - task.station.tissue.reference_vertices_W).max() < 0.05
    # The diagram exports the clouds, the ground-truth mesh vertices and the PSM state.
    diagram = task.diagram
    configuration = diagram.GetOutputPort("tissue_vertices_W").Eval(context)
    assert np.allclose(np.asarray(configuration.value(task.station.tissue.geometry_id)).reshape(-1, 3), vertices)
    assert diagram.GetOutputPort("robot_state").Eval(context).shape == (14,)
    assert diagram.GetOutputPort("object_cloud_W").Eval(context).shape[1] == 3
    assert diagram.GetOutputPort("context_cloud_W").Eval(context).shape[1] == 3


def test_segmentation_gives_tissue_only_and_unoccluded_kidney_only(coarse_scenario, tmp_path):
    params = sample_retraction_params(coarse_scenario, seed=2)
    task = make_demonstration_diagram(coarse_scenario, params, mesh_dir=tmp_path)
    context = task.diagram.CreateDefaultContext()
    InitializeStation(task.station, context)
    extractor_context = task.station.cloud_extractor.GetMyContextFromRoot(context)
    tissue_cloud = task.station.cloud_extractor.GetOutputPort("object_cloud_W").Eval(extractor_context)
    kidney_cloud = task.station.cloud_extractor.GetOutputPort("context_cloud_W").Eval(extractor_context)
    assert tissue_cloud.shape[1] == 3 and tissue_cloud.dtype == np.float32 and len(tissue_cloud) > 100
    assert len(kidney_cloud) > 50
    # Tissue points lie on the tissue surface: near its boundary triangles' vertices/faces.
    tissue_vertices_W = task.station.tissue.reference_vertices_W
    surface = boundary_triangles(task.station.layout.tissue_mesh_W.tets, vertices=tissue_vertices_W)
    centroids = tissue_vertices_W[surface].mean(axis=1)
    samples = np.concatenate([tissue_vertices_W, centroids])
    nearest = np.min(np.linalg.norm(tissue_cloud[:, None, :] - samples[None], axis=2), axis=1)
    assert nearest.max() < 0.012
    # Kidney points lie on the kidney surface.
    kidney = task.station.layout.kidney_mesh
    kidney_W = kidney.vertices @ task.station.layout.X_WK.rotation().matrix().T + task.station.layout.X_WK.translation()
    kidney_samples = np.concatenate([kidney_W, kidney_W[kidney.surface_triangles].mean(axis=1)])
    nearest_kidney = np.min(np.linalg.norm(kidney_cloud[:, None, :] - kidney_samples[None], axis=2), axis=1)
    assert nearest_kidney.max() < 0.01
    # ... and are unoccluded: the line of sight to the camera crosses no tissue triangle.
    camera_origin = task.station.cameras[0].X_WC.translation()
    # A pixel is ~1.3 mm on the kidney: a point within pixel quantisation of the tissue's
    # silhouette may go either way, so a point counts as occluded only if the lines of
    # sight to it and to four neighbours 2 mm away (across the image plane) all cross the
    # tissue surface.
    R_WC = task.station.cameras[0].X_WC.rotation().matrix()
    occluded = np.ones(len(kidney_cloud), bool)
    for shift in ([0, 0], [2e-3, 0], [-2e-3, 0], [0, 2e-3], [0, -2e-3]):
        targets = kidney_cloud.astype(float) + R_WC[:, 0] * shift[0] + R_WC[:, 1] * shift[1]
        occluded &= _ray_hits_triangles(camera_origin, targets, tissue_vertices_W, surface)
    assert occluded.sum() == 0
    # The tissue does occlude part of the kidney: fewer kidney points than with no tissue in
    # front, i.e. some kidney surface points facing the camera are hidden by the tissue.
    facing = kidney_W[kidney_W[:, 2] > task.station.layout.X_WK.translation()[2]]
    hidden = _ray_hits_triangles(camera_origin, facing, tissue_vertices_W, surface)
    assert hidden.any()


def test_scripted_demonstrator_succeeds_on_coarse_mesh(coarse_scenario):
    result, artifacts, params = run_scripted_retraction(coarse_scenario, seed=3)
    assert not result.diverged, result.reason
    # The fastest tissue vertex seen at the control-period checks: moving, and under the bound.
    assert 1e-4 < result.extra["max_tissue_vertex_speed_m_s"] < MAX_VERTEX_SPEED_M_S
    # ... and at every plant step between them: at least as fast, never past the bound.
    assert result.extra["max_tissue_vertex_speed_any_step_m_s"] >= result.extra["max_tissue_vertex_speed_m_s"]
    assert result.extra["plant_steps_over_speed_bound"] == 0
    assert result.success_percentage >= 90.0
    assert result.success_percentage_cloud >= 80.0
    assert success_percentage(artifacts.initial_object_cloud, _layout_of(coarse_scenario, params)) < 60.0
    assert artifacts.tool_tip_trajectory_W.shape[1] == 3


def test_speed_monitor_records_a_spike_the_boundary_check_would_stop(built):
    task, _, _ = built
    context = task.diagram.CreateDefaultContext()
    plant_context = task.station.plant.GetMyMutableContextFromRoot(context)
    model, body = task.station.plant.deformable_model(), task.station.tissue.body_id
    monitor = TissueSpeedMonitor(task)
    monitor(context)  # At rest.
    assert (monitor.steps, monitor.max_speed_m_s, monitor.steps_over_bound) == (1, 0.0, 0)
    velocities = np.zeros_like(model.GetVelocities(plant_context, body))
    velocities[:, 7] = [0.0, 0.6, -0.8]  # 1 m/s: under the bound.
    model.SetVelocities(plant_context, body, velocities)
    monitor(context)
    assert monitor.max_speed_m_s == pytest.approx(1.0) and monitor.steps_over_bound == 0
    velocities[:, 7] *= 2.0 * MAX_VERTEX_SPEED_M_S
    model.SetVelocities(plant_context, body, velocities)
    monitor(context)
    assert monitor.max_speed_m_s == pytest.approx(2.0 * MAX_VERTEX_SPEED_M_S) and monitor.steps_over_bound == 1
    assert monitor.steps == 3
    with pytest.raises(Divergence, match="vertex speed"):  # The check at a boundary stops on the same state.
        check_tissue_state(task, plant_context)


def _layout_of(scenario, params):
    from defgoal_sys.tasks.retraction import make_retraction_layout

    return make_retraction_layout(scenario, params)


def test_divergence_is_reported_not_raised():
    scenario = load_scenario(task="retraction", overrides={**COARSE, "gravity_m_s2": [0.0, 0.0, -3.0e4]})
    result, _, _ = run_scripted_retraction(scenario, seed=0)
    assert result.diverged
    assert result.reason.startswith("diverged")
    # The plant-step monitor saw the bound passed (at least at the step the check caught).
    assert result.extra["plant_steps_over_speed_bound"] >= 1
    assert result.extra["max_tissue_vertex_speed_any_step_m_s"] > MAX_VERTEX_SPEED_M_S
    assert json.loads(result.to_json())["diverged"] is True


def test_cli_json_line_and_bad_scenario():
    command = [sys.executable, "-m", "defgoal_sys.sim", "retraction", "--policy", "scripted", "--seed", "7",
               "--json", "--no-progress", "--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stderr[-2000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    for key in ("task", "policy", "seed", "success_percentage", "sim_time_s", "wall_time_s", "n_tetrahedra",
                "diverged"):
        assert key in result
    assert result["task"] == "retraction" and result["policy"] == "scripted" and result["seed"] == 7
    assert result["n_tetrahedra"] == 6 * 6 * 5 * 1
    bad = subprocess.run([sys.executable, "-m", "defgoal_sys.sim", "retraction", "--set", "tissue.poisson_ratio=0.5"],
                         capture_output=True, text=True, timeout=120, check=False)
    assert bad.returncode == 2
    assert "tissue.poisson_ratio" in bad.stderr
