"""The bimanual learned loop of the wrapping task: random-action data, 2-arm training,
the bimanual ShapeServo in the wrapping diagram, ``sim wrapping`` and ``evaluate wrapping``.

Real Drake simulations on the coarse mesh (4 x 8 x 1 cells, 192 tetrahedra). The module
fixture collects four bimanual random-action records and trains a 2-arm DeformerNet for
100 steps on them (about a minute), plus a few steps of the dense predictor and
DefGoalNet on two scripted demonstrations (so that the CLIs find all three checkpoints).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_SEEDS,
    BATCH_TRANSLATION,
)
from defgoal_sys.control.end_pose import EndPoseRegressor, demo_arrays
from defgoal_sys.data import demonstrations
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.demo_functions import resolve_demo_function
from defgoal_sys.data.servo_pairs import (
    ServoPairsError,
    grasp_training_arrays,
    servo_pairs_from_record,
    servo_training_arrays,
)
from defgoal_sys.diagram import AddLearnedPolicy, MakeTaskDiagram
from defgoal_sys.episode import plan_goal_and_grasp, run_learned_wrapping, run_scripted_wrapping
from defgoal_sys.nets.deformernet import ServoPipeline
from defgoal_sys.nets.dense_predictor import GraspPipeline, grasp_labels
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.scenario import load_scenario
from defgoal_sys.scene.psm import PSM_JOINT_LIMITS, PSM_JOINT_NAMES
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist
from defgoal_sys.tasks.wrapping import make_wrapping_layout, sample_wrapping_params, wrapping_coverage
from tests.data.collect_helpers import REPO_ROOT, cli_env
from tests.tasks.wrapping_checks import flat_coverage, reference_coverage
from tests.train_eval_data import servo_record, write_records

COARSE = {"tissue.divisions": [4, 8, 1]}
COARSE_SET = ["--set", "tissue.divisions=[4,8,1]"]
SERVO_SEEDS = (0, 1, 3, 4)  # Seeds whose random bimanual paths do not diverge on the coarse mesh.
DEMO_SEEDS = (0, 3)
TEST_SEED = 1_000_001
NUM_POINTS = 256


def _train(arguments: list[str]) -> None:
    from defgoal_sys.train import main

    assert main([*arguments, "--num-points", str(NUM_POINTS), "--no-progress", "--val-fraction", "0"]) == 0


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("learned_wrapping")
    # Seed 0 through the ``servo`` task with the wrapping scenario, the others directly.
    wrapping_yaml = str(REPO_ROOT / "diagrams" / "wrapping.yaml")
    records = [demonstrations.run_servo_demonstration(SERVO_SEEDS[0], scenario_path=wrapping_yaml, overrides=COARSE)]
    records += [demonstrations.run_wrapping_servo_demonstration(seed, overrides=COARSE) for seed in SERVO_SEEDS[1:]]
    servo_data = write_records(root / "servo", "servo", "train", records)
    demos = [demonstrations.run_wrapping_demonstration(seed, overrides=COARSE) for seed in DEMO_SEEDS]
    demo_data = write_records(root / "demos", "wrapping", "train", demos)
    checkpoints = root / "checkpoints"
    checkpoints.mkdir()
    # Forward pairs and the head alone: 100 steps on four coarse records learn the forward
    # push this plumbing test needs. (Pairs both ways average to no motion; a centroid map
    # fitted on four records moved coverage 13 points, not the 15 asserted below. The
    # shipped servo's answers are checked in tests/nets/test_servo_response.py and below.)
    _train(["servo", "--data", str(servo_data), "--out", str(checkpoints / "wrapping_deformernet.pt"),
            "--steps", "100", "--pair-directions", "forward", "--identity-pairs", "0", "--no-linear-skip"])
    _train(["grasp", "--data", str(demo_data), "--demos", "2", "--out",
            str(checkpoints / "wrapping_dense_predictor.pt"), "--steps", "5"])
    _train(["goal", "--data", str(demo_data), "--demos", "2", "--out", str(checkpoints / "wrapping_defgoalnet.pt"),
            "--steps", "2"])
    # The end-pose stage's regressor (on in the shipped scenario), read from the same folder.
    goals, grasps, tips, seeds = demo_arrays(demo_data)
    EndPoseRegressor.fit(goals, grasps, tips, seeds=seeds).save(checkpoints / "wrapping_end_pose.npz")
    return {"root": root, "records": records, "servo_data": servo_data, "demo_data": demo_data,
            "checkpoints": checkpoints}


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(task="wrapping", overrides={**COARSE, "servo.max_steps": 18})


def _limits() -> tuple[np.ndarray, np.ndarray]:
    lower = np.array([PSM_JOINT_LIMITS[name][0] for name in PSM_JOINT_NAMES])
    upper = np.array([PSM_JOINT_LIMITS[name][1] for name in PSM_JOINT_NAMES])
    return np.tile(lower, 2), np.tile(upper, 2)  # Both arms, left then right.


class EdgeGrasp:
    """A grasp selector returning fixed points (the layout's far-edge middles)."""

    def __init__(self, points_W: np.ndarray) -> None:
        self.points_W = np.asarray(points_W, float)

    def predict(self, current_W, goal_W, mode="argmax"):
        return self.points_W


def test_bimanual_random_records_give_two_arm_samples(trained: dict) -> None:
    assert resolve_demo_function("wrapping_servo") is demonstrations.run_wrapping_servo_demonstration
    for record in trained["records"]:
        poses = record.extras["recorded_tool_poses_W"]
        assert record.task == "servo" and record.scene_params["arm_names"] == ["left", "right"]
        assert poses.shape == (record.num_waypoints, 2, 4, 4) and record.num_waypoints >= 4
        # The first clouds are taken with the jaws on their grasp points.
        assert np.abs(poses[0, :, :3, 3] - record.extras["grasp_points_W"]).max() < 0.01
    record = trained["records"][0]
    arrays = servo_pairs_from_record(record, num_points=64)
    count = record.num_waypoints * (record.num_waypoints - 1) // 2
    assert arrays[BATCH_MANIPULATION_POINT].shape == (count, 2, 3) and arrays[BATCH_TRANSLATION].shape == (count, 2, 3)
    assert arrays[BATCH_ROTATION].shape == (count, 2, 3, 3)
    poses = record.extras["recorded_tool_poses_W"].astype(np.float64)
    i, j = 0, record.num_waypoints - 1
    row = record.num_waypoints - 2  # Pairs are sorted: (0, 1), ..., (0, T - 1) come first.
    assert np.allclose(arrays[BATCH_MANIPULATION_POINT][row], poses[i, :, :3, 3], atol=1e-6)
    assert np.allclose(arrays[BATCH_TRANSLATION][row], poses[j, :, :3, 3] - poses[i, :, :3, 3], atol=1e-6)
    # The paths mix the wrapping arc and random deltas: both arms travel, mostly upward.
    travel = poses[-1, :, :3, 3] - poses[0, :, :3, 3]
    assert np.all(np.linalg.norm(travel, axis=1) > 0.01)
    # Records of one and of two arms do not mix.
    one_arm = servo_record(50)
    two_arms = dataclasses.replace(record, task=one_arm.task)
    mixed = DemoDataset(write_records(trained["root"] / "mixed", one_arm.task, "train", [one_arm, two_arms]))
    with pytest.raises(ServoPairsError, match=r"expected records with one arm count, got arm counts \[1, 2\]"):
        servo_training_arrays(mixed, num_points=64)


def test_grasp_arrays_have_two_points_and_four_class_labels(trained: dict) -> None:
    arrays = grasp_training_arrays(DemoDataset(trained["demo_data"]), num_points=NUM_POINTS)
    assert arrays[BATCH_MANIPULATION_POINT].shape == (2, 2, 3) and arrays[BATCH_SEEDS].tolist() == list(DEMO_SEEDS)
    labels = grasp_labels(torch.from_numpy(arrays[BATCH_CURRENT]),
                          torch.from_numpy(arrays[BATCH_MANIPULATION_POINT]), 20)
    values = set(labels.unique().tolist())
    assert {0, 1, 2} <= values <= {0, 1, 2, 3}


def test_train_cli_takes_the_arm_count_from_the_data(trained: dict) -> None:
    servo = ServoPipeline.from_checkpoint(trained["checkpoints"] / "wrapping_deformernet.pt")
    grasp = GraspPipeline.from_checkpoint(trained["checkpoints"] / "wrapping_dense_predictor.pt")
    assert servo.num_arms == 2 and grasp.model.config.num_arms == 2 and grasp.model.config.num_classes == 4
    history = json.loads((trained["checkpoints"] / "wrapping_deformernet.json").read_text())
    assert history["steps"] == 100


def test_bimanual_loop_raises_coverage_within_psm_limits(trained: dict, scenario) -> None:
    seed = 3
    _, demo, _ = run_scripted_wrapping(scenario, seed)
    layout = make_wrapping_layout(scenario, sample_wrapping_params(scenario, seed))
    initial = wrapping_coverage(layout.tissue_mesh_W.vertices, layout, scenario)
    servo = ServoPipeline.from_checkpoint(trained["checkpoints"] / "wrapping_deformernet.pt")
    result, artifacts, _ = run_learned_wrapping(
        scenario, seed, goal_predictor=None, servo=servo, grasp_selector=EdgeGrasp(layout.edge_grasp_points_W),
        oracle_goal_W=demo.final_object_cloud)
    assert not result.diverged, result.reason
    assert result.extra["goal_source"] == "oracle" and result.extra["arm_names"] == ["left", "right"]
    # The reported coverage is the final mesh's, recomputed by the reference implementation.
    final = reference_coverage(artifacts.final_vertices_W, layout, scenario)
    assert result.success_percentage == pytest.approx(final, abs=0.2)
    assert result.extra["coverage_percentage"] == pytest.approx(final, abs=0.2)
    # Coverage rises well above the flat layer's (about 44 %); the goal distance falls.
    assert result.success_percentage > initial + 15.0, (initial, result.to_json())
    errors = artifacts.policy_status[:, 3]
    errors = errors[np.isfinite(errors) & (errors > 0)]
    assert len(errors) >= 5 and errors[-1] < 0.6 * errors[0]
    # Both arms moved, and every joint stayed in the PSM limits (PD overshoot tolerance).
    for name in ("left", "right"):
        path = artifacts.arm_tool_tip_trajectories_W[name]
        assert np.linalg.norm(path[-1] - path[0]) > 0.02
    lower, upper = _limits()
    assert artifacts.joint_positions.shape[1] == 14
    assert np.all(artifacts.joint_positions >= lower - 0.02) and np.all(artifacts.joint_positions <= upper + 0.02)


def test_end_pose_stage_drives_both_tools_to_the_regressed_tips(trained: dict, scenario, tmp_path: Path) -> None:
    """``servo.end_pose`` in the real wrapping diagram: the stage's targets are the
    regression's reading of the goal at the grasps, and the differential IK takes both tool
    tips most of the way there (switch at once here: the fixture's servo is a weak push)."""
    from defgoal_sys.control.end_pose import EndPoseRegressor, demo_arrays

    goals, grasps, tips, seeds = demo_arrays(trained["demo_data"])
    regressor = EndPoseRegressor.fit(goals, grasps, tips, seeds=seeds)
    path = regressor.save(tmp_path / "end_pose.npz")
    seed = 3
    _, demo, _ = run_scripted_wrapping(scenario, seed)
    layout = make_wrapping_layout(scenario, sample_wrapping_params(scenario, seed))
    staged = dataclasses.replace(scenario, servo=dataclasses.replace(
        scenario.servo, end_pose=True, end_pose_model=str(path), end_pose_switch_step_m=1.0, small_step_m=0.001,
        refine=False))
    servo = ServoPipeline.from_checkpoint(trained["checkpoints"] / "wrapping_deformernet.pt")
    result, artifacts, _ = run_learned_wrapping(
        staged, seed, goal_predictor=None, servo=servo, grasp_selector=EdgeGrasp(layout.edge_grasp_points_W),
        oracle_goal_W=demo.final_object_cloud)
    assert not result.diverged, result.reason
    targets = np.array(result.extra["end_pose_targets_W"])
    start = np.array([artifacts.arm_tool_tip_trajectories_W[name][0] for name in ("left", "right")])
    # Read at the measured tool tips of the first control step, the grasps to within a mm.
    np.testing.assert_allclose(targets, regressor.predict(demo.final_object_cloud, layout.edge_grasp_points_W),
                               atol=1e-3)
    assert result.extra["end_pose_switched_at"] == 1
    end = np.array([artifacts.arm_tool_tip_trajectories_W[name][-1] for name in ("left", "right")])
    before, after = np.linalg.norm(start - targets, axis=1), np.linalg.norm(end - targets, axis=1)
    assert (before > 0.03).all() and (after < 0.5 * before).all(), (before, after)


@pytest.mark.skipif(not shipped_checkpoints_exist("wrapping", CHECKPOINT_DIR),
                    reason="trained wrapping checkpoints are not in models/checkpoints")
def test_shipped_models_wrap_the_tube() -> None:
    """The shipped DefGoalNet, 2-arm DeformerNet and dense predictor, closed loop on a
    coarse mesh of a scene they were not trained on: coverage rises from the flat layer's."""
    scenario = load_scenario(task="wrapping", overrides={**COARSE, "servo.max_steps": 25})
    seed = 1_000_002  # a held-out configuration
    layout = make_wrapping_layout(scenario, sample_wrapping_params(scenario, seed))
    initial = wrapping_coverage(layout.tissue_mesh_W.vertices, layout, scenario)
    pipelines = load_pipelines("wrapping", CHECKPOINT_DIR)
    result, artifacts, _ = run_learned_wrapping(
        scenario, seed, goal_predictor=pipelines["goal"], servo=pipelines["action"],
        grasp_selector=pipelines["grasp_point"])
    assert not result.diverged, result.reason
    assert result.extra["goal_source"] == "predicted"
    assert result.success_percentage > initial + 30.0, (initial, result.to_json())
    # Each arm starts on its own side of the tube (+-90..160 deg) and moves up round it.
    ranges = result.extra["tool_angle_range_deg"]
    assert set(ranges) == {"left", "right"} and result.extra["passed_under_tube"] == []
    assert ranges["left"][1] > 90.0 and ranges["right"][0] < -90.0
    assert min(ranges["left"][0], -ranges["right"][1]) < 60.0
    errors = artifacts.policy_status[:, 3]
    errors = errors[np.isfinite(errors) & (errors > 0)]
    assert errors[-1] < 0.6 * errors[0]


@pytest.mark.skipif(not shipped_checkpoints_exist("wrapping", CHECKPOINT_DIR),
                    reason="trained wrapping checkpoints are not in models/checkpoints")
def test_axial_band_holds_the_shipped_servo_to_the_wrapping_plane() -> None:
    """On validation scene 5033 the shipped servo drives the two edges apart along the
    tube's axis (5 cm and more; on the default mesh this sheared the layer off the tube's
    ends and the episode diverged); with the shipped band of +-1 cm round each grasp every
    command stays within it."""
    pipelines = load_pipelines("wrapping", CHECKPOINT_DIR)
    drifts = {}
    for band in (-1.0, 0.01):
        scenario = load_scenario(task="wrapping", overrides={**COARSE, "servo.keep_out_axial_band_m": band})
        layout = make_wrapping_layout(scenario, sample_wrapping_params(scenario, 5033))
        axis = layout.X_WC.rotation().matrix()[:, 2]
        result, artifacts, _ = run_learned_wrapping(
            scenario, 5033, goal_predictor=pipelines["goal"], servo=pipelines["action"],
            grasp_selector=pipelines["grasp_point"])
        assert not result.diverged, result.reason
        drifts[band] = max(float(np.abs((path - artifacts.arm_grasp_points_W[name]) @ axis).max())
                           for name, path in artifacts.arm_tool_tip_trajectories_W.items())
    shipped = load_scenario(task="wrapping")
    assert shipped.servo.keep_out_axial_band_m == 0.01 and shipped.servo.keep_out_floor_below_grasp_m == 0.002
    assert shipped.time_step_s == 0.005
    assert drifts[0.01] < 0.012, drifts  # the fitted axis is within about a degree of the true one
    assert drifts[-1.0] > 0.03, drifts


def test_wrong_arm_counts_fail_clearly(tmp_path: Path) -> None:
    scenario = load_scenario(task="wrapping", overrides=COARSE)
    params = sample_wrapping_params(scenario, 0)
    one_arm = load_pipelines("retraction", services=("action",), untrained=True)["action"]
    layout = make_wrapping_layout(scenario, params)

    def add_policy(builder, station):
        return AddLearnedPolicy(builder, station, servo=one_arm, servo_config=scenario.servo,
                                goal_W=np.zeros((8, 3), np.float32))

    with pytest.raises(ValueError, match="expected a 2-arm servo policy for arms \\['left', 'right'\\], got a 1-arm"):
        MakeTaskDiagram(scenario, layout, mesh_dir=tmp_path / "a", grasp_points_W=layout.edge_grasp_points_W,
                        add_policy=add_policy)
    with pytest.raises(ValueError, match=r"grasp_points_W: expected finite \(2, 3\) points.*got shape \(1, 3\)"):
        MakeTaskDiagram(scenario, layout, mesh_dir=tmp_path / "b", grasp_points_W=np.zeros((1, 3)),
                        add_policy=add_policy)
    cloud = np.random.default_rng(0).uniform(-0.05, 0.05, (300, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=r"expected 2 manipulation point\(s\), shape \(2, 3\).*got shape \(1, 3\)"):
        plan_goal_and_grasp(None, EdgeGrasp(np.zeros((1, 3))), cloud, cloud, fixed_goal_W=cloud, num_arms=2)
    with pytest.raises(ValueError, match="expected a wrapping scenario, got task 'retraction'"):
        run_learned_wrapping(load_scenario(task="retraction"), 0, goal_predictor=None, servo=one_arm,
                             grasp_selector=None)


def test_sim_cli_names_a_missing_end_pose_file(trained: dict, tmp_path: Path,
                                               capsys: pytest.CaptureFixture) -> None:
    """The three networks but no regressor in --checkpoints: exit 2, naming the file and
    the command that fits it, before any simulation."""
    from defgoal_sys.sim import main as sim_main

    for path in trained["checkpoints"].glob("*.pt"):
        shutil.copy(path, tmp_path / path.name)
    assert sim_main(["wrapping", "--checkpoints", str(tmp_path), "--no-progress", *COARSE_SET]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "wrapping_end_pose.npz") in err and "defgoal_sys.control.end_pose" in err, err


def test_sim_cli_runs_the_learned_wrapping_loop(trained: dict) -> None:
    command = [sys.executable, "-m", "defgoal_sys.sim", "wrapping", "--no-progress", "--checkpoints",
               str(trained["checkpoints"]), "--goal", "oracle", "--seed", "3", "--json", *COARSE_SET,
               "--set", "servo.max_steps=3"]
    ran = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(), capture_output=True, text=True, timeout=300)
    assert ran.returncode == 0, ran.stderr[-3000:]
    line = json.loads(ran.stdout.strip().splitlines()[-1])
    assert line["task"] == "wrapping" and line["policy"] == "learned" and line["goal_source"] == "oracle"
    assert not line["diverged"]
    # Three small steps cannot pull the layer off the tube's underside: at least the flat
    # layer's coverage (computed here; measured 43.75 % before and after).
    flat = flat_coverage(load_scenario(task="wrapping", overrides=COARSE), 3)
    for key in ("coverage_percentage", "success_percentage"):
        assert flat - 5.0 <= line[key] <= 100.0, (key, flat, line)
    assert line["steps"] <= 3 and set(line["p_grasp_W"]) == {"left", "right"}


def test_evaluate_wrapping_reports_coverage_and_resumes(trained: dict) -> None:
    from defgoal_sys.evaluate import main as evaluate_main
    from defgoal_sys.evaluation.closed_loop import METRICS

    root = trained["root"]
    test_demos = [demonstrations.run_wrapping_demonstration(TEST_SEED, overrides=COARSE)]
    test = write_records(root / "test", "wrapping", "test", test_demos)
    checkpoints = root / "eval_checkpoints"
    checkpoints.mkdir()
    for name in ("wrapping_deformernet.pt", "wrapping_dense_predictor.pt", "wrapping_end_pose.npz"):
        shutil.copy(trained["checkpoints"] / name, checkpoints / name)
    shutil.copy(trained["checkpoints"] / "wrapping_defgoalnet.pt", checkpoints / "wrapping_defgoalnet_2_0.pt")
    out = root / "eval"
    arguments = ["wrapping", "--test-data", str(test), "--checkpoints", str(checkpoints), "--out", str(out),
                 "--seeds", "1", *COARSE_SET, "--set", "servo.max_steps=2"]
    assert evaluate_main(arguments) == 0
    rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [row["variant"] for row in rows] == ["defgoalnet_2_0", "oracle", "scripted"]
    assert all(row["seed"] == TEST_SEED for row in rows)
    # The scripted row is the recorded demonstration's coverage (read back from the test
    # data here); two learned steps keep at least the flat layer's (measured 43.75 %).
    assert rows[2]["success_percentage"] == DemoDataset(test).get(TEST_SEED).success_percentage >= 90.0
    flat = flat_coverage(load_scenario(task="wrapping", overrides=COARSE), TEST_SEED)
    for row in rows[:2]:
        assert flat - 5.0 <= row["coverage_percentage"] <= 100.0, (flat, row)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"defgoalnet_2_0", "oracle", "scripted", "ordering"}
    assert summary["scripted"]["median_coverage_pct"] > 90.0 and "median_success_pct" not in summary["oracle"]
    # The headline distance to the demonstrated shape is measured for the simulated variants.
    assert rows[1]["goal_mean_nn_mm"] == pytest.approx(0.0, abs=1e-6) and rows[1]["final_to_reference_mean_nn_mm"] > 0
    assert summary["oracle"]["median_final_to_reference_mean_nn_mm"] == rows[1]["final_to_reference_mean_nn_mm"]
    assert [entry["variant"] for entry in summary["ordering"]["variants"]][-1] == "scripted"
    assert (out / "final_to_reference_violin.png").stat().st_size > 0
    assert (out / "coverage_violin.png").stat().st_size > 0 and METRICS["wrapping"][2].startswith("coverage")
    # Resuming runs nothing new.
    assert evaluate_main(arguments) == 0
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 3
    assert evaluate_main(["wrapping", "--task", "wrapping"]) == 2
