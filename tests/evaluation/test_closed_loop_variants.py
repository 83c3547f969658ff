"""``evaluate retraction``'s comparison variants: mean_goal, nearest_demo, wrong_context,
constant_push; the final-to-reference headline, its plot and the summary's ordering.

One real Drake episode per simulated variant (coarse mesh, three servo steps, the shipped
servo and grasp checkpoints) on a tiny synthetic test set of two configurations; the
baselines are fitted on a tiny training set and the constant action is taken from a tiny
servo dataset (``tests/train_eval_data.py``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.constants import BATCH_GOAL, BATCH_ROTATION, BATCH_TRANSLATION
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.servo_pairs import servo_training_arrays
from defgoal_sys.evaluation.closed_loop import (
    CHECKPOINT_DIR,
    BaselineGoals,
    EvaluationError,
    FIXED_VARIANTS,
    main,
    ordering,
    summarise,
    wrong_context_seed,
)
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.constant_action import LABEL_MEAN_TRANSLATION_KEY, ConstantActionPolicy
from tests.train_eval_data import write_goal_dataset, write_servo_dataset

COARSE = ["--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6", "--set", "servo.max_steps=3"]
TEST_SEEDS = [1_000_000, 1_000_001]
SIMULATED = ["oracle", "mean_goal", "nearest_demo", "wrong_context", "constant_push"]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("closed_loop_variants")
    test = write_goal_dataset(root / "test", TEST_SEEDS, split="test")
    train = write_goal_dataset(root / "train", list(range(6)))
    servo = write_servo_dataset(root / "servo", [0, 1, 2])
    checkpoints = root / "checkpoints"  # No goal checkpoint: the baselines use every training demo.
    checkpoints.mkdir()
    for name in ("retraction_deformernet.pt", "retraction_dense_predictor.pt"):
        shutil.copy(CHECKPOINT_DIR / name, checkpoints / name)
    out = root / "eval"
    arguments = ["--test-data", str(test), "--checkpoints", str(checkpoints), "--out", str(out), "--seeds", "1",
                 "--train-data", str(train), "--servo-data", str(servo), "--mean-goal-iterations", "5",
                 "--variants", "all", *COARSE]
    assert main(arguments) == 0
    rows = {row["variant"]: row for row in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    return {"out": out, "rows": rows, "servo": servo, "arguments": arguments,
            "summary": json.loads((out / "summary.json").read_text())}


def test_each_variant_runs_one_episode_with_both_metrics(evaluated: dict) -> None:
    rows = evaluated["rows"]
    assert list(rows) == list(FIXED_VARIANTS)
    for variant in SIMULATED:
        row = rows[variant]
        assert row["seed"] == TEST_SEEDS[0] and row["steps"] <= 3 and not row["diverged"], variant
        assert 0.0 <= row["success_percentage"] <= 100.0
        assert row["final_to_reference_mean_nn_mm"] > 0.0 and row["final_to_goal_mean_nn_mm"] > 0.0
        assert len(row["models"]["goal" if variant in ("mean_goal", "nearest_demo", "wrong_context") else "grasp"]) == 64
        # The plant-step peak is at least the control-period checks' peak.
        assert row["max_tissue_vertex_speed_any_step_m_s"] >= row["max_tissue_vertex_speed_m_s"] > 0.0
        assert row["plant_steps_over_speed_bound"] == 0
    assert rows["scripted"]["final_to_reference_mean_nn_mm"] is None
    assert [rows[v]["goal_source"] for v in SIMULATED] == ["oracle", "mean_goal", "nearest_demo", "wrong_context",
                                                           "oracle"]
    # The oracle (and constant_push) servo to the reference itself.
    for variant in ("oracle", "constant_push"):
        assert rows[variant]["goal_mean_nn_mm"] == pytest.approx(0.0, abs=1e-6)
        assert rows[variant]["final_to_goal_mean_nn_mm"] == pytest.approx(rows[variant]["final_to_reference_mean_nn_mm"])
    assert rows["mean_goal"]["models"]["goal"] != rows["nearest_demo"]["models"]["goal"]
    assert rows["constant_push"]["models"]["servo"] != rows["oracle"]["models"]["servo"]

    summary = evaluated["summary"]
    for variant in SIMULATED:
        assert summary[variant]["median_final_to_reference_mean_nn_mm"] == rows[variant]["final_to_reference_mean_nn_mm"]
        assert summary[variant]["median_final_to_goal_mean_nn_mm"] == rows[variant]["final_to_goal_mean_nn_mm"]
        assert summary[variant]["median_success_pct"] == rows[variant]["success_percentage"]
        assert summary[variant]["spiked_between_checks"] == 0
    assert summary["scripted"]["median_final_to_reference_mean_nn_mm"] is None
    for plot in ("success_violin.png", "final_to_reference_violin.png"):
        assert (evaluated["out"] / plot).stat().st_size > 0

    # Resuming with the same data runs nothing.
    assert main(evaluated["arguments"]) == 0
    assert len((evaluated["out"] / "episodes.jsonl").read_text().splitlines()) == len(FIXED_VARIANTS)


def test_wrong_context_servos_to_another_configurations_goal(evaluated: dict) -> None:
    rows = evaluated["rows"]
    assert rows["wrong_context"]["goal_seed"] == TEST_SEEDS[1]
    assert rows["wrong_context"]["goal_mean_nn_mm"] > 1.0 > rows["oracle"]["goal_mean_nn_mm"]
    assert rows["wrong_context"]["final_to_goal_mean_nn_mm"] != rows["wrong_context"]["final_to_reference_mean_nn_mm"]
    # A fixed derangement: the next seed in sorted order, the last one the first's.
    seeds = [17, 3, 9, 5]
    assert [wrong_context_seed(seeds, s) for s in sorted(seeds)] == [5, 9, 17, 3]
    with pytest.raises(EvaluationError, match="at least 2"):
        wrong_context_seed([3], 3)


def test_constant_push_returns_the_labels_mean_action(evaluated: dict) -> None:
    # The shipped servo checkpoint stores its training labels' mean action (forward pairs).
    _, _, extra = load_checkpoint(CHECKPOINT_DIR / "retraction_deformernet.pt", "deformernet")
    stored = np.asarray(extra[LABEL_MEAN_TRANSLATION_KEY], np.float64)
    assert np.allclose(evaluated["rows"]["constant_push"]["constant_action"]["delta_p_W_m"], stored, atol=1e-7)
    # Without a stored one, the policy takes the mean of a servo dataset's labels.
    arrays = servo_training_arrays(DemoDataset(evaluated["servo"]), num_points=8)
    mean = arrays[BATCH_TRANSLATION].astype(np.float64).mean(axis=0)

    policy = ConstantActionPolicy.from_servo_arrays(arrays)
    rng = np.random.default_rng(0)
    first = policy.predict(rng.random((50, 3), np.float32), rng.random((40, 3), np.float32), np.zeros((1, 3)))
    second = policy.predict(rng.random((70, 3), np.float32), rng.random((20, 3), np.float32), np.ones((1, 3)))
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])
    assert first[0].shape == (1, 3) and np.allclose(first[0], mean)
    rotation = first[1][0]
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9) and np.linalg.det(rotation) > 0
    u, _, vt = np.linalg.svd(arrays[BATCH_ROTATION].astype(np.float64).mean(axis=0)[0])
    assert np.allclose(rotation, u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt, atol=1e-6)
    # A training that stored the mean wins over the data.
    stored_policy = ConstantActionPolicy.from_checkpoint_extra({LABEL_MEAN_TRANSLATION_KEY: [[0.0, 0.0, 0.004]]})
    assert np.array_equal(stored_policy.predict(None, None, None)[0], [[0.0, 0.0, 0.004]])
    assert ConstantActionPolicy.from_checkpoint_extra({}) is None


def test_summary_ordering_lists_every_variant(evaluated: dict) -> None:
    order = evaluated["summary"]["ordering"]
    names = [entry["variant"] for entry in order["variants"]]
    assert sorted(names) == sorted(FIXED_VARIANTS) and names[-1] == "scripted"
    distances = [entry["median_final_to_reference_mean_nn_mm"] for entry in order["variants"][:-1]]
    assert distances == sorted(distances)
    assert isinstance(order["expected_holds"], bool) and order["expected_holds"] == (not order["violations"])

    # The expected order on made-up medians: DefGoalNet sizes, pooled subsets, ties.
    medians = {"oracle": 1.0, "defgoalnet_1000_0": 2.0, "defgoalnet_100_0": 3.0, "defgoalnet_10 (pooled)": 4.0,
               "nearest_demo": 6.0, "mean_goal": 5.0, "wrong_context": 9.0, "constant_push": 0.5, "scripted": None}
    summary = {name: {"median_final_to_reference_mean_nn_mm": value} for name, value in medians.items()}
    result = ordering(summary, list(medians), {"defgoalnet_10 (pooled)": ["defgoalnet_10_0", "defgoalnet_10_1"]})
    assert [e["variant"] for e in result["variants"]] == [
        "constant_push", "oracle", "defgoalnet_1000_0", "defgoalnet_100_0", "defgoalnet_10 (pooled)", "mean_goal",
        "nearest_demo", "wrong_context", "scripted"]
    assert result["variants"][4]["members"] == ["defgoalnet_10_0", "defgoalnet_10_1"]
    assert result["expected_holds"] is True and result["violations"] == []
    summary["defgoalnet_100_0"]["median_final_to_reference_mean_nn_mm"] = 0.8
    result = ordering(summary, list(medians))
    assert result["expected_holds"] is False and result["violations"] == [
        ["oracle", "defgoalnet_100_0"], ["defgoalnet_1000_0", "defgoalnet_100_0"]]


def test_summary_counts_speed_spikes_between_checks_apart_from_divergences() -> None:
    def row(diverged: bool, over: int | None) -> dict:
        extra = {} if over is None else {"plant_steps_over_speed_bound": over}
        return {"variant": "oracle", "diverged": diverged, "success_percentage": None if diverged else 90.0,
                "final_to_reference_mean_nn_mm": None if diverged else 2.0, **extra}
    rows = [row(False, 0), row(False, 3), row(False, 1), row(True, 5), row(False, None)]
    entry = summarise(rows, ["oracle"])["oracle"]
    assert entry["diverged"] == 1 and entry["spiked_between_checks"] == 2
    # Rows written before the plant-step monitor existed give no count.
    assert "spiked_between_checks" not in summarise([row(False, None)], ["oracle"])["oracle"]
    wrapped = [{**row(False, 0), "passed_under_tube": arms} for arms in ([], ["left"], ["left", "right"])]
    assert summarise(wrapped, ["oracle"])["oracle"]["passed_under_tube"] == 2
    assert "passed_under_tube" not in entry


def test_baselines_default_to_the_largest_goal_models_training_demos(tmp_path: Path) -> None:
    train = write_goal_dataset(tmp_path / "train", [0, 1, 2])
    models = {f"defgoalnet_{size}": CHECKPOINT_DIR / f"retraction_defgoalnet_{size}.pt" for size in ("10_0", "1000_0")}
    # The shipped 1000-demo model's recorded seeds are not in the tiny training set: named in the error.
    with pytest.raises(EvaluationError, match="--baseline-demos defgoalnet_1000_0: .*missing"):
        BaselineGoals.from_training_data(train, models, None)
    everything = BaselineGoals.from_training_data(train, models, "all")
    assert everything.arrays[BATCH_GOAL].shape == (3, 512, 3)
    assert BaselineGoals.from_training_data(train, {}, None).description.startswith("all successful demos")
    with pytest.raises(EvaluationError, match="expected 'all' or a goal variant"):
        BaselineGoals.from_training_data(train, models, "defgoalnet_7")


def test_evaluate_help_exits_zero(capsys: pytest.CaptureFixture) -> None:
    from defgoal_sys.evaluate import main as evaluate_main

    assert evaluate_main(["--help"]) == 0 and "retraction" in capsys.readouterr().out
    assert evaluate_main([]) == 2
    with pytest.raises(SystemExit) as exit_info:
        evaluate_main(["retraction", "--help"])
    assert exit_info.value.code == 0 and "constant_push" in capsys.readouterr().out
