"""Tissue wrapping: sampling, layout, the two-arm scene, the scripted demonstrator, CLIs.

Real Drake simulations on a coarse mesh (4 x 8 x 1 cells, 192 tetrahedra).
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant

from defgoal_sys.data.atomic_io import read_jsonl
from defgoal_sys.data.dataset import REJECTED_LOG, DemoDataset
from defgoal_sys.data.demo_functions import resolve_demo_function
from defgoal_sys.episode import make_demonstration_diagram, path_status_fn, run_episode, run_scripted_wrapping
from defgoal_sys.scenario import ScenarioError, load_scenario, scenario_to_yaml
from defgoal_sys.scene.robots import AddTaskRobots
from defgoal_sys.station import InitializeStation, gravity_vector
from defgoal_sys.tasks.scenes import make_task_layout, sample_task_params
from defgoal_sys.tasks.wrapping import (
    UNDER_TUBE_ANGLE_DEG,
    angle_round_tube_deg,
    make_wrapping_layout,
    sample_wrapping_params,
    wrapping_coverage,
    wrapping_waypoints,
)
from tests.data.collect_helpers import REPO_ROOT, cli_env, summary_of
from tests.tasks.wrapping_checks import flat_coverage, reference_coverage

COARSE = {"tissue.divisions": [4, 8, 1]}


@pytest.fixture(scope="module")
def coarse_scenario():
    return load_scenario(task="wrapping", overrides=COARSE)


def _local(points_W: np.ndarray, X: RigidTransform) -> np.ndarray:
    inverse = X.inverse()
    return points_W @ inverse.rotation().matrix().T + inverse.translation()


def test_parameter_sampling_is_deterministic_per_seed_and_within_ranges(coarse_scenario):
    w = coarse_scenario.task.wrapping
    seen = set()
    for seed in range(20):
        params = sample_wrapping_params(coarse_scenario, seed)
        assert params == sample_wrapping_params(coarse_scenario, seed)
        assert sample_task_params(coarse_scenario, seed) == params
        seen.add(params.cylinder_radius_m)
        width, length, thickness = params.tissue_size_m
        assert w.cylinder_radius_m.min <= params.cylinder_radius_m <= w.cylinder_radius_m.max
        assert w.tissue_width_m.min <= width <= w.tissue_width_m.max and params.cylinder_length_m == width
        assert w.tissue_length_m.min <= length <= w.tissue_length_m.max
        assert w.tissue_thickness_m.min <= thickness <= w.tissue_thickness_m.max
        assert abs(math.degrees(params.yaw_rad)) <= 30.0
        assert json.loads(json.dumps(params.to_dict()))["seed"] == seed
    assert len(seen) == 20
    # The public material and a thin layer as the paper describes it.
    assert coarse_scenario.tissue.youngs_modulus_pa == 3.0e3
    assert coarse_scenario.tissue.poisson_ratio == 0.3 and coarse_scenario.tissue.density_kg_m3 == 100.0
    assert 0.014 <= w.tissue_thickness_m.min and w.tissue_thickness_m.max <= 0.016


def test_layout_puts_the_cylinder_across_the_middle_and_the_grasps_on_the_far_edges(coarse_scenario):
    for seed in range(5):
        params = sample_wrapping_params(coarse_scenario, seed)
        layout = make_wrapping_layout(coarse_scenario, params)
        assert make_task_layout(coarse_scenario, params).X_WC.IsExactlyEqualTo(layout.X_WC)
        width, length, thickness = params.tissue_size_m
        local = _local(layout.tissue_mesh_W.vertices, layout.X_WS)
        np.testing.assert_allclose(local.min(axis=0)[:2], [-0.5 * width, -0.5 * length], atol=1e-12)
        np.testing.assert_allclose(np.ptp(local[:, 2]), thickness, atol=1e-12)
        # Axis along the tissue width (x_S), above the layer's centre line, clear of it.
        axis_W = layout.X_WC.rotation().matrix()[:, 2]
        np.testing.assert_allclose(abs(axis_W @ layout.X_WS.rotation().matrix()[:, 0]), 1.0, atol=1e-12)
        centre_S = _local(layout.X_WC.translation()[None], layout.X_WS)[0]
        np.testing.assert_allclose(centre_S[:2], 0.0, atol=1e-12)
        assert centre_S[2] - params.cylinder_radius_m > local[:, 2].max()
        # One grasp on each far edge (parallel to the axis), at its middle, on the top face.
        grasps_S = _local(layout.edge_grasp_points_W, layout.X_WS)
        np.testing.assert_allclose(grasps_S[:, 1], [-0.5 * length, 0.5 * length], atol=1e-12)
        assert np.all(np.abs(grasps_S[:, 0]) <= 0.5 * width / 4 + 1e-9)
        np.testing.assert_allclose(grasps_S[:, 2], local[:, 2].max(), atol=1e-12)
        # Flat under the tube: the rays pointing down hit it, the upper half is bare.
        assert 35.0 <= wrapping_coverage(layout.tissue_mesh_W.vertices, layout, coarse_scenario) <= 60.0


def test_angle_round_the_tube_is_zero_over_the_top_and_180_under_it(coarse_scenario):
    layout = make_wrapping_layout(coarse_scenario, sample_wrapping_params(coarse_scenario, 3))
    R, centre = layout.X_WC.rotation().matrix(), layout.X_WC.translation()
    axis, up = R[:, 2], np.array([0.0, 0.0, 1.0])
    side = np.cross(axis, up)
    r = layout.cylinder_radius_m
    points = centre + 0.02 * axis + np.array([r * up, r * side, -r * side, -r * up + 1e-9 * side,
                                              r * (up + side) / np.sqrt(2.0)])
    np.testing.assert_allclose(angle_round_tube_deg(points, layout), [0.0, 90.0, -90.0, 180.0, 45.0], atol=1e-3)
    # The grasped edges lie on opposite sides, a little below the axis: beyond 90, short of under.
    grasps = angle_round_tube_deg(layout.edge_grasp_points_W, layout)
    assert grasps[0] * grasps[1] < 0 and np.all((np.abs(grasps) > 90.0) & (np.abs(grasps) < UNDER_TUBE_ANGLE_DEG))


def test_both_rcms_reach_the_edges_and_the_top_with_margin_on_joint_limits(coarse_scenario):
    """IK over sampled scenes: each arm at its grasp and at the end of its path (over the top)."""
    plant = MultibodyPlant(0.0)
    robots = AddTaskRobots(plant, coarse_scenario)
    assert [robot.name for robot in robots] == ["psm_left", "psm_right"]
    lower, upper = robots[0].ik_plant.GetPositionLowerLimits(), robots[0].ik_plant.GetPositionUpperLimits()
    insertion = robots[0].ik_plant.GetJointByName("outer_insertion").position_start()
    arm_joints = [index for index in range(7) if index not in (insertion, 6)]  # 6 = the jaw
    worst_angle, worst_insertion = np.inf, np.inf
    for seed in range(12):
        layout = make_wrapping_layout(coarse_scenario, sample_wrapping_params(coarse_scenario, seed))
        paths = wrapping_waypoints(layout, coarse_scenario, layout.edge_grasp_points_W)
        for robot, path in zip(robots, paths):
            for target in (path[0], path[len(path) // 2], path[-1]):
                q = robot.solve_configuration(target)
                margin = np.minimum(q - lower, upper - q)
                worst_angle = min(worst_angle, float(margin[arm_joints].min()))
                worst_insertion = min(worst_insertion, float(margin[insertion]))
    assert worst_angle >= 0.2, worst_angle  # rad (0.24 over 100 scenes, every 4th waypoint)
    assert worst_insertion >= 0.03, worst_insertion  # m


def test_scene_builds_with_two_arms_two_grasps_and_per_arm_ports(coarse_scenario, tmp_path):
    params = sample_wrapping_params(coarse_scenario, 0)
    task = make_demonstration_diagram(coarse_scenario, params, mesh_dir=tmp_path)
    assert task.diagram.get_name() == "wrapping_diagram"
    assert [arm.name for arm in task.station.arms] == ["left", "right"]
    assert [task.station.plant.GetModelInstanceName(arm.robot.model_instance) for arm in task.station.arms] == ["psm_left", "psm_right"]
    assert all(arm.grasped_vertex_count >= 1 for arm in task.station.arms)
    assert task.station.plant.deformable_model().HasConstraint(task.station.tissue.body_id)
    for arm in task.station.arms:
        assert task.diagram.HasSubsystemNamed(f"differential_ik_{arm.name}")
        assert task.diagram.HasSubsystemNamed(f"desired_state_{arm.name}")
        for port in (f"X_WE_desired_{arm.name}", f"robot_state_{arm.name}"):
            assert task.diagram.HasOutputPort(port), port
    for port in ("object_cloud_W", "context_cloud_W", "tissue_vertices_W"):
        assert task.diagram.HasOutputPort(port)
    context = task.diagram.CreateDefaultContext()
    InitializeStation(task.station, context)
    plant_context = task.station.plant.GetMyContextFromRoot(context)
    for arm, grasp in zip(task.station.arms, task.station.layout.edge_grasp_points_W):
        tip = arm.robot.tool_tip_frame.CalcPoseInWorld(plant_context).translation()
        np.testing.assert_allclose(tip, grasp, atol=2e-4)
        pose = task.diagram.GetOutputPort(f"X_WE_desired_{arm.name}").Eval(context)
        np.testing.assert_allclose(pose.translation(), grasp, atol=1e-12)
    # Label-segmented clouds: the tissue and the cylinder's partial view.
    tissue_cloud = task.diagram.GetOutputPort("object_cloud_W").Eval(context)
    cylinder_cloud = np.asarray(task.diagram.GetOutputPort("context_cloud_W").Eval(context))
    assert len(tissue_cloud) > 100 and len(cylinder_cloud) > 50
    local = _local(cylinder_cloud, task.station.layout.X_WC)
    on_side = np.abs(np.hypot(local[:, 0], local[:, 1]) - params.cylinder_radius_m) < 2e-3
    on_cap = np.abs(np.abs(local[:, 2]) - 0.5 * params.cylinder_length_m) < 2e-3
    assert np.all(on_side | on_cap) and on_side.mean() > 0.5


def test_gravity_switch_and_scenario_errors(tmp_path):
    off = load_scenario(task="wrapping", overrides={**COARSE, "gravity_enabled": False})
    np.testing.assert_array_equal(gravity_vector(off), np.zeros(3))
    task = make_demonstration_diagram(off, sample_wrapping_params(off, 1), mesh_dir=tmp_path)
    np.testing.assert_array_equal(task.station.plant.gravity_field().gravity_vector(), np.zeros(3))
    on = load_scenario(task="wrapping")
    np.testing.assert_array_equal(gravity_vector(on), [0.0, 0.0, -9.81])
    assert "wrapping:" in scenario_to_yaml(on) and "wrapping:" not in scenario_to_yaml(load_scenario())
    with pytest.raises(ScenarioError, match=r"wrapping.cylinder_radius_m.min' = 0.0: expected a positive"):
        load_scenario(task="wrapping", overrides={"task.wrapping.cylinder_radius_m": {"min": 0.0, "max": 0.01}})
    with pytest.raises(ScenarioError, match=r"wrapping.tissue_length_m.min' = 0.05: expected > 4 x"):
        load_scenario(task="wrapping", overrides={"task.wrapping.tissue_length_m": {"min": 0.05, "max": 0.15}})
    with pytest.raises(ScenarioError, match=r"wrapping.arms\[\*\].name' = \['left'\]: expected two arms"):
        load_scenario(task="wrapping", overrides={"task.wrapping.arms": [{"name": "left"}]})
    with pytest.raises(ScenarioError, match=r"'robot' = 'baxter': expected 'psm' for the wrapping task"):
        load_scenario(task="wrapping", overrides={"robot": "baxter"})


def test_scripted_steps_raise_coverage_and_the_jaws_hold_the_edges(coarse_scenario, tmp_path):
    params = sample_wrapping_params(coarse_scenario, 0)
    task = make_demonstration_diagram(coarse_scenario, params, mesh_dir=tmp_path)
    initial = wrapping_coverage(task.station.layout.tissue_mesh_W.vertices, task.station.layout, coarse_scenario)
    # A few steps: the edges rise, the coverage grows.
    few, _ = run_episode(task, seed=0, policy_name="scripted", max_steps=12, control_period_s=0.05,
                         settle_time_s=0.0, status_fn=path_status_fn(task))
    assert not few.diverged and few.success_percentage > initial + 5.0
    # The whole path on a fresh scene: wrapped, both edges still in the jaws.
    result, artifacts, _ = run_scripted_wrapping(coarse_scenario, 0)
    assert not result.diverged and result.reason == "path_end"
    # The reported coverage is the final mesh's, recomputed here by the reference implementation.
    final = reference_coverage(artifacts.final_vertices_W, task.station.layout, coarse_scenario)
    assert result.success_percentage == pytest.approx(final, abs=0.2) and final >= 90.0
    assert result.extra["coverage_percentage"] == pytest.approx(final, abs=0.2)
    assert result.success_percentage > few.success_percentage
    assert set(artifacts.arm_tool_tip_trajectories_W) == {"left", "right"}
    for name, trajectory in artifacts.arm_tool_tip_trajectories_W.items():
        assert trajectory.shape == artifacts.tool_tip_trajectory_W.shape
        assert trajectory[-1, 2] > trajectory[0, 2] + 0.02  # the edge went up over the tube
    assert artifacts.joint_positions.shape[1] == 14
    assert artifacts.context_cloud.shape[0] > 50 and artifacts.final_object_cloud.shape[0] > 100
    # The tissue stays outside the (rigid, hydroelastic) cylinder.
    local = _local(artifacts.final_vertices_W, task.station.layout.X_WC)
    along = np.abs(local[:, 2]) < 0.5 * task.station.layout.cylinder_length_m
    assert np.hypot(local[along, 0], local[along, 1]).min() > params.cylinder_radius_m - 1.5e-3


def test_sim_cli_wrapping(tmp_path):
    base = [sys.executable, "-m", "defgoal_sys.sim", "wrapping", "--no-progress"]
    # The default policy is the learned loop: without its checkpoints, exit 2 naming them
    # and the commands that make them (no silent fall-back to the demonstrator).
    empty = ["--checkpoints", str(tmp_path / "no_checkpoints")]
    refused = subprocess.run(base + empty, cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True,
                             timeout=120)
    assert refused.returncode == 2
    for name in ("wrapping_defgoalnet.pt", "wrapping_deformernet.pt", "wrapping_dense_predictor.pt"):
        assert name in refused.stderr
    assert "collect servo --scenario diagrams/wrapping.yaml" in refused.stderr and "train grasp" in refused.stderr
    assert "--policy scripted" in refused.stderr and "Traceback" not in refused.stderr
    learned = subprocess.run(base + ["--policy", "learned", *empty], cwd=REPO_ROOT, env=cli_env(),
                             capture_output=True, text=True, timeout=120)
    assert learned.returncode == 2 and "missing 3" in learned.stderr
    ran = subprocess.run(base + ["--policy", "scripted", "--seed", "3", "--json", "--set", "tissue.divisions=[4,8,1]"],
                         cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr[-3000:]
    line = json.loads(ran.stdout.strip().splitlines()[-1])
    assert line["task"] == "wrapping" and line["seed"] == 3 and line["policy"] == "scripted"
    # The demonstrator wraps the layer: far above its flat coverage (computed here).
    flat = flat_coverage(load_scenario(task="wrapping", overrides=COARSE), 3)
    for key in ("coverage_percentage", "success_percentage"):
        assert line[key] >= max(90.0, flat + 30.0), (key, flat, line)
    assert line["n_tetrahedra"] == 192
    assert line["success_percentage_cloud"] is None and not line["diverged"]


def test_collect_keeps_covered_demos_and_logs_rejected_ones(tmp_path):
    assert resolve_demo_function("wrapping").__module__ == "defgoal_sys.data.demonstrations"
    out = tmp_path / "wrapping"
    command = [sys.executable, "-m", "defgoal_sys.collect", "wrapping", "--demos", "1", "--out", str(out),
               "--no-progress", "--set", "tissue.divisions=[4, 8, 1]", "--max-attempts", "2"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-4000:]
    assert summary_of(result)["demos"] == 1
    record = DemoDataset(out).get(DemoDataset(out).seeds[0])
    assert record.task == "wrapping" and record.success and record.success_percentage >= 95.0
    assert record.scene_params["arm_names"] == ["left", "right"]
    assert record.extras["grasp_points_W"].shape == (2, 3)
    assert record.extras["tool_tip_trajectories_W"].shape[0] == 2
    assert record.context_cloud.shape[0] > 50 and record.num_waypoints >= 2
    # A threshold no demo reaches: the seed is rejected and logged with its coverage.
    strict = tmp_path / "strict"
    command = [sys.executable, "-m", "defgoal_sys.collect", "wrapping", "--demos", "1", "--out", str(strict),
               "--no-progress", "--set", "tissue.divisions=[4, 8, 1]", "--set",
               "task.wrapping.success_threshold_percentage=100.0", "--set", "task.wrapping.max_steps=4", "--max-attempts", "1"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 3, result.stderr[-4000:]
    rejected = read_jsonl(strict / REJECTED_LOG)
    assert len(rejected) == 1 and rejected[0]["success_percentage"] < 100.0


def test_meshcat_draws_both_arms_paths_and_manipulation_points(coarse_scenario, tmp_path):
    from pydrake.systems.analysis import Simulator

    from defgoal_sys.visualization import TARGET_PATH_PATH, TARGET_PLANE_PATH, make_meshcat

    meshcat = make_meshcat(0)
    task = make_demonstration_diagram(coarse_scenario, sample_wrapping_params(coarse_scenario, 0), mesh_dir=tmp_path,
                               meshcat=meshcat)
    simulator = Simulator(task.diagram)
    InitializeStation(task.station, simulator.get_mutable_context())
    simulator.Initialize()
    assert meshcat.HasPath(TARGET_PATH_PATH) and meshcat.HasPath(f"{TARGET_PATH_PATH}_1")
    assert not meshcat.HasPath(TARGET_PLANE_PATH)  # no target plane in this task
    overlay = task.diagram.GetSubsystemByName("meshcat_overlay")
    points = np.asarray(overlay.GetInputPort("p_grasp_W").Eval(overlay.GetMyContextFromRoot(
        simulator.get_context()))).reshape(-1, 3)
    np.testing.assert_allclose(points, task.station.layout.edge_grasp_points_W, atol=2e-4)
