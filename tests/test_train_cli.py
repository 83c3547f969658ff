"""``python -m defgoal_sys.train``: real training on tiny on-disk datasets.

Tiny config: 32-point clouds, batch 4, a few steps. Covers the files written beside the
checkpoint, resume after a SIGKILL (bit-identical to an uninterrupted run), the three
commands and bad input (exit status 2 with a clear message).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from defgoal_sys.data.dataset import DEMOS_DIR, DatasetMeta, DemoDataset, write_meta
from defgoal_sys.data.servo_pairs import grasp_training_arrays
from defgoal_sys.data.split import subset_seeds
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.defgoalnet import DefGoalNet
from defgoal_sys.nets.deformernet import ServoPipeline
from defgoal_sys.nets.dense_predictor import GraspPipeline
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.constants import (
    BATCH_CONTEXT,
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_SEEDS,
    BATCH_TRANSLATION,
)
from defgoal_sys.nets.training import GoalDataset, TrainingSpec, goal_metrics, predict_goal_dataset
from defgoal_sys.train import RunPaths, extra_servo_arrays, main, scaled_neighbours, validation_size, yaw_augmented
from tests.train_eval_data import write_goal_dataset, write_servo_dataset

REPO = Path(__file__).resolve().parents[1]
TINY = ["--num-points", "32", "--batch-size", "4", "--no-progress"]


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("train_cli")
    return {
        "train": write_goal_dataset(root / "train", list(range(20))),
        "servo": write_servo_dataset(root / "servo", list(range(5)), num_waypoints=4),
    }


def _goal_args(data: Path, out: Path, *extra: str, demos: int = 8, steps: int = 8) -> list[str]:
    return ["goal", "--data", str(data), "--demos", str(demos), "--out", str(out), "--steps", str(steps), *TINY, *extra]


def test_goal_writes_checkpoint_config_and_log(datasets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "models" / "retraction_defgoalnet_8_1.pt"
    assert main(_goal_args(datasets["train"], out, "--subset-seed", "1", "--log-every", "2", "--val-every", "2")) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    paths = RunPaths.from_out(out)
    summary = json.loads(paths.summary.read_text())
    expected_seeds = subset_seeds(DemoDataset(datasets["train"]).successful_seeds, 8, 1)
    assert summary["train_seeds"] == expected_seeds and summary["subset_seed"] == 1
    assert summary["val_seeds"] and not set(summary["val_seeds"]) & set(expected_seeds)
    assert len(summary["val_seeds"]) == validation_size(8, 0.2, 12)
    assert summary["steps"] == 8 and summary["data_dir"] == str(datasets["train"].resolve())
    assert summary["config"]["num_points"] == 32 and summary["config"]["emd_weight"] == 1.0
    assert set(summary["final_losses"]) == {"train_loss", "train_chamfer", "train_emd"}
    assert set(summary["final_validation"]) == {"val_chamfer_m2", "val_mean_nn_mm", "val_emd_mm", "val_nn_plus_emd_mm"}
    assert summary["wall_seconds"] > 0 and summary["torch_threads"] == 1 and not summary["resumed"]
    assert printed["checkpoint"] == str(out) and printed["final_validation"] == summary["final_validation"]
    # Validation improves within 8 steps on this easy data (a run that does not learn fails).
    val = [entry["val_mean_nn_mm"] for entry in summary["history"] if "val_mean_nn_mm" in entry]
    assert len(val) == 4 and val[-1] < val[0]
    model, config, extra = load_checkpoint(out, "defgoalnet")
    assert config.num_points == 32 and extra["step"] == 8 and "optimizer" not in extra
    assert extra["identity"]["train_seeds"] == expected_seeds and extra["stored_weights_dtype"] == "float16"
    assert all(t.dtype == torch.float32 for t in model.state_dict().values())
    # Held out: on the validation demos (outside the training subset) the shipped weights
    # give the recorded validation and beat the same network at its initialisation
    # (measured 14.2 mm against 26.6 mm mean NN distance).
    held_out = GoalDataset.from_arrays(DemoDataset(datasets["train"]).goal_training_arrays(summary["val_seeds"], 32), 32)
    trained = goal_metrics(predict_goal_dataset(model, held_out), held_out.goal_world)["mean_nn_mm"]
    initial = goal_metrics(predict_goal_dataset(DefGoalNet(config).eval(), held_out), held_out.goal_world)["mean_nn_mm"]
    assert trained == pytest.approx(summary["final_validation"]["val_mean_nn_mm"], rel=0.02)  # float16 weights
    assert trained < 0.75 * initial, (trained, initial)
    record = DemoDataset(datasets["train"]).get(summary["val_seeds"][0])
    goal = GoalPredictorPipeline(model).predict(record.initial_object_cloud, record.context_cloud)
    assert goal.shape == (32, 3) and np.isfinite(goal).all()
    assert "defgoalnet step 8" in paths.log.read_text()
    assert not paths.partial.exists() and not paths.partial_meta.exists()


def test_cosine_schedule_is_stored_and_decays_the_learning_rate(datasets: dict[str, Path], tmp_path: Path) -> None:
    spec = TrainingSpec(kind="defgoalnet", num_samples=4, batch_size=2, learning_rate=1e-3, weight_decay=0.0,
                        grad_clip_norm=None, step_loss=None, validate=None, lr_schedule="cosine")
    rates = [spec.learning_rate_at(step, 10) for step in range(10)]
    assert rates[0] == pytest.approx(1e-3) and rates[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(rates, rates[1:]))
    assert dataclasses.replace(spec, lr_schedule="constant").learning_rate_at(9, 10) == 1e-3
    weights = {}
    for schedule in ("constant", "cosine"):
        out = tmp_path / schedule / "goal.pt"
        assert main(_goal_args(datasets["train"], out, "--lr-schedule", schedule)) == 0
        assert json.loads(RunPaths.from_out(out).summary.read_text())["config"]["lr_schedule"] == schedule
        model, config, _ = load_checkpoint(out, "defgoalnet")
        assert config.lr_schedule == schedule
        weights[schedule] = torch.cat([t.flatten() for t in model.state_dict().values()])
    # Same seed, same batches: only the decayed steps differ.
    assert not torch.equal(weights["constant"], weights["cosine"])


def _wait_for(path: Path, process: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert process.poll() is None, "training exited before writing its first checkpoint"
        assert time.monotonic() < deadline, f"no {path} within {timeout_s} s"
        time.sleep(0.02)


def test_resume_after_kill_matches_uninterrupted_run(datasets: dict[str, Path], tmp_path: Path) -> None:
    steps, schedule = 24, ["--log-every", "4", "--checkpoint-every", "4"]
    reference = tmp_path / "reference.pt"
    assert main(_goal_args(datasets["train"], reference, *schedule, steps=steps)) == 0
    killed = tmp_path / "killed.pt"
    growing = tmp_path / "growing"
    shutil.copytree(datasets["train"], growing)
    command = [sys.executable, "-m", "defgoal_sys.train", *_goal_args(growing, killed, *schedule, steps=steps)]
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        _wait_for(RunPaths.from_out(killed).partial, process)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()
    assert not killed.exists(), "the run finished before it was killed"
    _, _, partial_extra = load_checkpoint(RunPaths.from_out(killed).partial, "defgoalnet")
    assert 0 < partial_extra["step"] < steps and "optimizer" in partial_extra
    # Collection goes on meanwhile: a fresh subset draw would now differ, the resumed run keeps its seeds.
    write_goal_dataset(growing, list(range(20, 26)))
    assert subset_seeds(list(range(26)), 8, 0) != subset_seeds(list(range(20)), 8, 0)
    assert main(_goal_args(growing, killed, *schedule, "--resume", steps=steps)) == 0
    resumed_model, _, resumed_extra = load_checkpoint(killed, "defgoalnet")
    reference_model, _, reference_extra = load_checkpoint(reference, "defgoalnet")
    for name, tensor in reference_model.state_dict().items():
        assert torch.equal(tensor, resumed_model.state_dict()[name]), name
    assert resumed_extra["history"] == reference_extra["history"]
    summary = json.loads(RunPaths.from_out(killed).summary.read_text())
    assert summary["resumed"] and summary["wall_seconds"] > 0


def test_resume_refuses_a_different_run(datasets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run.pt"
    paths = RunPaths.from_out(out)
    assert main(_goal_args(datasets["train"], out, steps=2)) == 0
    capsys.readouterr()
    assert main(_goal_args(datasets["train"], out, "--resume", steps=4)) == 2
    assert "expected a partial run" in capsys.readouterr().err
    # --keep-training-state lets a finished run be extended.
    assert main(_goal_args(datasets["train"], out, "--keep-training-state", steps=2)) == 0
    assert paths.partial.is_file()
    assert main(_goal_args(datasets["train"], out, "--resume", steps=3)) == 0
    assert load_checkpoint(out, "defgoalnet")[2]["step"] == 3 and json.loads(paths.summary.read_text())["resumed"]
    assert not paths.partial.exists()
    # A partial run of 8 demos cannot be continued as a 9-demo run.
    paths.partial_meta.write_text(json.dumps({"identity": {"demos": 8}, "previous_wall_s": 0.0}))
    paths.partial.write_bytes(b"")
    assert main(_goal_args(datasets["train"], out, "--resume", demos=9, steps=4)) == 2
    err = capsys.readouterr().err
    assert "expected the same run" in err and "demos" in err and "train_seeds" in err


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"data": "missing"}, "expected an existing dataset directory"),
        ({"demos": 21}, "expected <= 20 (successful demos available), got 21"),
        ({"data": "empty"}, "expected a dataset with at least one readable demo"),
        ({"data": "test_split"}, "TEST_SEED_OFFSET"),
    ],
)
def test_bad_input_exits_2(datasets: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture,
                           change: dict, message: str) -> None:
    data = datasets["train"]
    if change.get("data") == "missing":
        data = tmp_path / "does_not_exist"
    elif change.get("data") == "empty":
        (tmp_path / "empty" / DEMOS_DIR).mkdir(parents=True)
        write_meta(tmp_path / "empty", DatasetMeta(task="retraction", split="train", demo_function="x:y"))
        data = tmp_path / "empty"
    elif change.get("data") == "test_split":
        data = write_goal_dataset(tmp_path / "test", [1_000_000, 1_000_001], split="test")
    status = main(_goal_args(data, tmp_path / "out.pt", demos=change.get("demos", 1), steps=1))
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out.pt").exists()


def test_cli_entry_point_exit_status(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "defgoal_sys.train", *_goal_args(tmp_path / "nope", tmp_path / "o.pt")]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "error: --data: expected an existing dataset directory" in result.stderr



def test_argument_errors_exit_2(capsys: pytest.CaptureFixture) -> None:
    for argv in (["goal", "--data", "x", "--out", "y.pt"], ["goal", "--data", "x", "--out", "y.pt", "--demos", "0"],
                 ["goal", "--data", "x", "--out", "y.pt", "--demos", "3", "--val-fraction", "1.5"], ["fly"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2, argv
    err = capsys.readouterr().err
    assert "--demos" in err and "expected an int >= 1, got 0" in err and "expected a fraction in [0, 1), got 1.5" in err


def test_servo_trains_deformernet(datasets: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "retraction_deformernet.pt"
    args = ["servo", "--data", str(datasets["servo"]), "--out", str(out), "--steps", "4", "--val-fraction", "0.2", *TINY]
    assert main(args) == 0
    summary = json.loads(RunPaths.from_out(out).summary.read_text())
    assert len(summary["val_records"]) == 1 and len(summary["train_records"]) == 4
    assert not set(summary["val_records"]) & set(summary["train_records"])
    # 4 waypoints -> 6 pairs each way and 4 goal-reached pairs per record.
    assert summary["train_samples"] == 4 * 16 and summary["val_samples"] == 16
    assert set(summary["final_validation"]) == {"val_position_rmse_mm", "val_rotation_error_rad"}
    _, config, extra = load_checkpoint(out, "deformernet")
    assert extra["translation_unit"] == "mm" and extra["rotation_weight"] > 0
    assert config.manipulation_neighbours == scaled_neighbours(32) == 2
    record = DemoDataset(datasets["servo"]).get(0)
    pipeline = ServoPipeline.from_checkpoint(out)
    delta_p, delta_r = pipeline.predict(record.waypoint_clouds[0], record.waypoint_clouds[2], record.extras["grasp_point_W"][None])
    assert delta_p.shape == (1, 3) and delta_r.shape == (1, 3, 3)
    fixed = tmp_path / "fixed_weight.pt"
    assert main([*args[:4], str(fixed), "--steps", "1", "--rotation-weight", "5", *TINY]) == 0
    assert load_checkpoint(fixed, "deformernet")[2]["rotation_weight"] == 5.0 != extra["rotation_weight"]


@pytest.mark.parametrize("selection", ["argmax", "region"])
def test_grasp_trains_dense_predictor(datasets: dict[str, Path], tmp_path: Path, selection: str) -> None:
    out = tmp_path / "retraction_dense_predictor.pt"
    args = ["grasp", "--data", str(datasets["train"]), "--demos", "6", "--out", str(out), "--steps", "4",
            "--weights-dtype", "float32", *TINY] + (["--grasp-selection", selection] if selection != "argmax" else [])
    assert main(args) == 0
    summary = json.loads(RunPaths.from_out(out).summary.read_text())
    assert summary["train_seeds"] == subset_seeds(list(range(20)), 6, 0)
    assert summary["val_seeds"] and not set(summary["val_seeds"]) & set(summary["train_seeds"])
    assert set(summary["final_validation"]) == {"val_accuracy", "val_grasp_error_mm", "val_grasp_error_argmax_mm",
                                                "val_grasp_error_weighted_mm", "val_grasp_error_region_mm"}
    final = summary["final_validation"]
    assert final["val_grasp_error_mm"] == final[f"val_grasp_error_{selection}_mm"]
    _, config, _ = load_checkpoint(out, "dense_predictor")
    assert config.num_points == 32 and config.grasp_neighbours == 2 and config.grasp_selection == selection
    # Held out: the recorded validation is the shipped weights' grasp error on the
    # validation demos, recomputed here. (Four steps on 32-point clouds do not learn the
    # grasp: tests/nets/test_dense_predictor.py and tests/evaluation/test_shipped_models.py
    # check that trained predictors beat their baselines on held-out data.)
    pipeline = GraspPipeline.from_checkpoint(out)
    held_out = grasp_training_arrays(DemoDataset(datasets["train"]), summary["val_seeds"], num_points=32)
    errors_mm = [1e3 * np.linalg.norm(pipeline.predict(current, goal)[0] - grasp[0]) for current, goal, grasp in zip(
        held_out[BATCH_CURRENT], held_out[BATCH_GOAL], held_out[BATCH_MANIPULATION_POINT], strict=True)]
    assert np.mean(errors_mm) == pytest.approx(summary["final_validation"]["val_grasp_error_mm"], rel=1e-4)
    record = DemoDataset(datasets["train"]).get(summary["val_seeds"][0])
    point = pipeline.predict(record.initial_object_cloud, record.final_object_cloud)
    assert point.shape == (1, 3)
    assert np.linalg.norm(record.initial_object_cloud - point, axis=1).min() < 1e-6  # argmax, region: a cloud point


def test_servo_extra_data_adds_training_pairs_only(datasets: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    extra = write_servo_dataset(tmp_path / "corrections", [100, 101], num_waypoints=3)
    out = tmp_path / "with_extra.pt"
    args = ["servo", "--data", str(datasets["servo"]), "--out", str(out), "--steps", "2", "--val-fraction", "0.2", *TINY]
    assert main([*args, "--extra-data", str(extra)]) == 0
    summary = json.loads(RunPaths.from_out(out).summary.read_text())
    # 3 waypoints -> the first two, each paired with the last; validation unchanged.
    assert summary["extra_train_samples"] == 2 * 2 and summary["train_samples"] == 4 * 16 + 2 * 2
    assert summary["val_samples"] == 16 and summary["extra_records"] == {str(extra): [100, 101]}
    assert summary["extra_pairs"] == "to_last" and summary["extra_rotation"] == "label"
    every = tmp_path / "every_pair.pt"
    assert main([*args[:4], str(every), *args[5:], "--extra-data", str(extra), "--extra-pairs", "all"]) == 0
    # As --data's records: 3 pairs each way and 3 goal-reached pairs.
    assert json.loads(RunPaths.from_out(every).summary.read_text())["extra_train_samples"] == 2 * 9
    assert main([*args[:4], str(tmp_path / "bad.pt"), *args[5:], "--extra-data", str(tmp_path / "missing")]) == 2
    assert "--extra-data: expected an existing dataset directory" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([*args[:4], str(tmp_path / "bad.pt"), *args[5:], "--extra-rotation", "spin"])
    assert exit_info.value.code == 2 and "argument --extra-rotation: invalid choice" in capsys.readouterr().err
    assert main([*args[:4], str(tmp_path / "goal.pt"), *args[5:], "--extra-data", str(datasets["train"])]) == 2
    assert "expected extras['recorded_tool_poses_W']" in capsys.readouterr().err


def test_extra_rotation_hold_labels_no_rotation_and_keeps_the_translations(tmp_path: Path) -> None:
    dataset = DemoDataset(write_servo_dataset(tmp_path / "corrections", [100, 101], num_waypoints=4))
    pairs = {"num_points": 32, "max_pairs_per_record": None, "pair_seed": 0, "both_directions": False,
             "identity_pairs": 0}
    measured = extra_servo_arrays(dataset, pairs, "to_last", "label")
    held = extra_servo_arrays(dataset, pairs, "to_last", "hold")
    # The records' tool turns about z between waypoints: the measured labels rotate.
    angles = np.arccos(np.clip((np.trace(measured[BATCH_ROTATION], axis1=-2, axis2=-1) - 1) / 2, -1, 1))
    assert angles.min() > 1e-3
    assert held[BATCH_ROTATION].dtype == measured[BATCH_ROTATION].dtype
    np.testing.assert_array_equal(held[BATCH_ROTATION], np.broadcast_to(np.eye(3), held[BATCH_ROTATION].shape))
    np.testing.assert_array_equal(held[BATCH_TRANSLATION], measured[BATCH_TRANSLATION])
    np.testing.assert_array_equal(held[BATCH_CURRENT], measured[BATCH_CURRENT])


def test_servo_rejects_records_without_tool_poses(datasets: dict[str, Path], tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    args = ["servo", "--data", str(datasets["train"]), "--out", str(tmp_path / "d.pt"), "--steps", "1", *TINY]
    assert main(args) == 2
    assert "expected extras['recorded_tool_poses_W']" in capsys.readouterr().err


def test_select_best_ships_the_best_validated_weights(datasets: dict[str, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    earlier = tmp_path / "earlier.json"
    earlier.write_text(json.dumps({"train_seeds": [1, 4, 5, 8, 9, 12, 13, 19]}))
    out = tmp_path / "best.pt"
    args = ["--val-every", "2", "--log-every", "2", "--select-best", "--weights-dtype", "float32", "--lr", "3e-3",
            "--train-seeds-from", str(earlier)]
    assert main(_goal_args(datasets["train"], out, *args, steps=6)) == 0
    summary = json.loads(RunPaths.from_out(out).summary.read_text())
    assert summary["train_seeds"] == [1, 4, 5, 8, 9, 12, 13, 19] and not set(summary["val_seeds"]) & {1, 4, 5, 8}
    assert main(_goal_args(datasets["train"], tmp_path / "x.pt", "--train-seeds-from", str(earlier), demos=7)) == 2
    assert "expected a train_seeds list of --demos = 7 seeds" in capsys.readouterr().err
    val = {e["step"]: e["val_mean_nn_mm"] for e in summary["history"] if "val_mean_nn_mm" in e}
    assert sorted(val) == [2, 4, 6]
    best_step = min(val, key=val.get)
    assert summary["selected"] == {"step": best_step, "metric": "val_mean_nn_mm", "value": val[best_step]}
    model, _, extra = load_checkpoint(out, "defgoalnet")
    assert extra["step"] == best_step and extra["trained_steps"] == 6
    # The shipped weights reproduce the selected validation value.
    arrays = DemoDataset(datasets["train"]).goal_training_arrays(summary["val_seeds"], 32)
    data = GoalDataset.from_arrays(arrays, 32)
    again = goal_metrics(predict_goal_dataset(model, data), data.goal_world)["mean_nn_mm"]
    assert again == pytest.approx(val[best_step], rel=1e-6)
    assert not RunPaths.from_out(out).best.exists()


def test_select_metric_picks_the_weights_of_the_named_validation_metric(datasets: dict[str, Path], tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "emd.pt"
    args = ["--val-every", "2", "--log-every", "2", "--select-best", "--weights-dtype", "float32", "--lr", "3e-3",
            "--select-metric", "val_emd_mm"]
    assert main(_goal_args(datasets["train"], out, *args, steps=6)) == 0
    summary = json.loads(RunPaths.from_out(out).summary.read_text())
    val = {e["step"]: e for e in summary["history"] if "val_emd_mm" in e}
    assert sorted(val) == [2, 4, 6] and summary["select_metric"] == "val_emd_mm"
    for entry in val.values():
        assert entry["val_nn_plus_emd_mm"] == pytest.approx(entry["val_mean_nn_mm"] + entry["val_emd_mm"])
    best_step = min(val, key=lambda step: val[step]["val_emd_mm"])
    assert summary["selected"] == {"step": best_step, "metric": "val_emd_mm", "value": val[best_step]["val_emd_mm"]}
    model, _, _ = load_checkpoint(out, "defgoalnet")
    data = GoalDataset.from_arrays(DemoDataset(datasets["train"]).goal_training_arrays(summary["val_seeds"], 32), 32)
    again = goal_metrics(predict_goal_dataset(model, data), data.goal_world)["emd_mm"]
    assert again == pytest.approx(val[best_step]["val_emd_mm"], rel=1e-6)
    with pytest.raises(SystemExit) as exit_info:
        main(_goal_args(datasets["train"], tmp_path / "x.pt", "--select-metric", "val_chamfer_m2"))
    assert exit_info.value.code == 2 and "argument --select-metric: invalid choice" in capsys.readouterr().err


def test_goal_metrics_report_exact_emd_in_mm() -> None:
    generator = torch.Generator().manual_seed(0)
    goal = torch.rand(2, 64, 3, generator=generator) * 0.1
    shuffled = goal[:, torch.randperm(64, generator=generator)]
    same = goal_metrics(shuffled, goal)
    assert same["emd_mm"] == pytest.approx(0.0, abs=1e-6) and same["mean_nn_mm"] == pytest.approx(0.0, abs=1e-6)
    # A rigid shift by 2 mm moves every point 2 mm and the optimal assignment keeps the pairing.
    shifted = goal_metrics(goal + torch.tensor([0.002, 0.0, 0.0]), goal)
    assert shifted["emd_mm"] == pytest.approx(2.0, rel=1e-4)
    assert shifted["nn_plus_emd_mm"] == pytest.approx(shifted["mean_nn_mm"] + 2.0, rel=1e-4)


def test_yaw_augmentation_turns_whole_scenes_about_the_vertical(datasets: dict[str, Path]) -> None:
    arrays = DemoDataset(datasets["train"]).goal_training_arrays([0, 1, 2], 32)
    assert yaw_augmented(arrays, 0, 30.0, 0) is arrays
    augmented = yaw_augmented(arrays, 4, 30.0, seed=3)
    assert augmented[BATCH_CURRENT].shape == (15, 32, 3) and augmented[BATCH_SEEDS].tolist() == [0, 1, 2] * 5
    assert np.array_equal(augmented[BATCH_GOAL][:3], arrays[BATCH_GOAL])
    for copy_index in range(1, 5):
        for sample in range(3):
            index = 3 * copy_index + sample
            centre = arrays[BATCH_CURRENT][sample].mean(axis=0)
            before = np.concatenate([arrays[key][sample] for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL)]) - centre
            after = np.concatenate([augmented[key][index] for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL)]) - centre
            assert np.allclose(after[:, 2], before[:, 2], atol=1e-6)  # heights unchanged
            # One rotation about z for all three clouds of the scene, within +-30 degrees.
            angle = np.arctan2(after[:, 1], after[:, 0]) - np.arctan2(before[:, 1], before[:, 0])
            angle = (angle + np.pi) % (2 * np.pi) - np.pi
            radius = np.hypot(before[:, 0], before[:, 1])
            assert np.allclose(angle[radius > 0.005], angle[radius > 0.005][0], atol=1e-3)
            assert 0 < abs(angle[radius > 0.005][0]) <= np.radians(30) + 1e-6
    assert not np.array_equal(yaw_augmented(arrays, 1, 30.0, seed=4)[BATCH_GOAL], augmented[BATCH_GOAL][:6])
