"""``python -m defgoal_sys.evaluate goal`` on a tiny dataset with really trained checkpoints.

The metric values are re-derived independently (dense-matrix Chamfer, linear-programming
EMD, the nearest-neighbour baseline refitted on each checkpoint's recorded training
subset), so a wrong unit, a wrong baseline subset or a wrong pairing fails.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.evaluate import main as evaluate_main
from defgoal_sys.evaluation.goal import METRICS, comparison, main
from defgoal_sys.nets.baselines import NearestNeighbourDemoBaseline
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.ops.reference import chamfer_distance_naive, earth_movers_distance_linprog
from defgoal_sys.train import main as train_main
from tests.train_eval_data import write_goal_dataset

TEST_SEEDS = [1_000_000 + index for index in range(6)]
FAILED_TEST_SEED = 1_000_003


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("goal_eval")
    train = write_goal_dataset(root / "train", list(range(16)))
    test = write_goal_dataset(root / "test", TEST_SEEDS, split="test", failed=(FAILED_TEST_SEED,))
    checkpoints = root / "checkpoints"
    for demos, subset in ((6, 0), (6, 1), (12, 0)):
        out = checkpoints / f"retraction_defgoalnet_{demos}_{subset}.pt"
        argv = ["goal", "--data", str(train), "--demos", str(demos), "--subset-seed", str(subset), "--out", str(out),
                "--steps", "6", "--num-points", "32", "--batch-size", "4", "--no-progress"]
        assert train_main(argv) == 0
    shutil.copy(checkpoints / "retraction_defgoalnet_12_0.pt", checkpoints / "retraction_defgoalnet.pt")  # ignored
    return {"root": root, "train": train, "test": test, "checkpoints": checkpoints}


def _run(setup: dict[str, Path], out: Path, *extra: str, **paths: Path) -> int:
    folders = {"test": setup["test"], "checkpoints": setup["checkpoints"], "train": setup["train"], **paths}
    return main(["--test-data", str(folders["test"]), "--checkpoints", str(folders["checkpoints"]),
                 "--train-data", str(folders["train"]), "--out", str(out), "--mean-goal-iterations", "20", *extra])


@pytest.fixture(scope="module")
def evaluated(setup: dict[str, Path]) -> dict:
    out = setup["root"] / "goal_eval"
    assert _run(setup, out) == 0
    return {"out": out, "summary": json.loads((out / "summary.json").read_text()),
            "per_sample": json.loads((out / "per_sample.json").read_text())}


def test_summary_has_both_chamfer_forms_emd_and_baselines(evaluated: dict) -> None:
    summary = evaluated["summary"]
    assert summary["units"]["chamfer_m2"].startswith("m^2") and summary["units"]["chamfer_mm"].startswith("mm")
    assert summary["units"]["emd_mm"].startswith("mm") and summary["num_test"] == 6
    assert set(summary["checkpoints"]) == {"6_0", "6_1", "12_0"}
    for entry in summary["checkpoints"].values():
        assert set(entry["metrics"]) == {"defgoalnet", "mean_goal", "nn_demo"}
        for metrics in entry["metrics"].values():
            assert set(metrics) == set(METRICS) and all(m["n"] == 6 for m in metrics.values())
        assert {"chamfer_mm_vs_mean_goal", "emd_mm_vs_nn_demo", "beats_both_baselines"} <= set(entry["comparison"])
    assert set(summary["by_demos"]) == {"6", "12"} and summary["by_demos"]["6"]["subsets"] == [0, 1]
    assert summary["by_demos"]["6"]["metrics"]["defgoalnet"]["emd_mm"]["n"] == 12
    # Units: sum of squared NN distances (m^2) / 2N >= (mean NN distance in m)^2 for each sample.
    for methods in evaluated["per_sample"]["values"].values():
        for values in methods.values():
            bound = (np.asarray(values["chamfer_mm"]) / 1000.0) ** 2
            assert (np.asarray(values["chamfer_m2"]) / 64 >= bound * (1 - 1e-9)).all()


def test_verdicts_follow_the_per_sample_values(evaluated: dict) -> None:
    """Six training steps leave DefGoalNet far behind the nearest demo on this data (median
    ~14 mm against ~7 mm mean NN distance, lower on no test sample), ahead of the mean goal:
    ``beats_both_baselines`` must say so."""
    summary, values = evaluated["summary"], evaluated["per_sample"]["values"]
    for key, entry in summary["checkpoints"].items():
        for metric in METRICS:
            model = np.asarray(values[key]["defgoalnet"][metric])
            for baseline in ("mean_goal", "nn_demo"):
                other = np.asarray(values[key][baseline][metric])
                recorded = entry["comparison"][f"{metric}_vs_{baseline}"]
                assert recorded["lower_median"] is bool(np.median(model) < np.median(other)), (key, metric, baseline)
                assert recorded["win_rate"] == pytest.approx(float(np.mean(model < other)))
            assert entry["comparison"][f"{metric}_vs_nn_demo"]["lower_median"] is False
            assert entry["comparison"][f"{metric}_vs_mean_goal"]["lower_median"] is True
        assert entry["comparison"]["beats_both_baselines"] is False, key
    assert {demos: pooled["comparison"]["beats_both_baselines"] for demos, pooled in summary["by_demos"].items()} \
        == {"6": False, "12": False}


def test_beats_both_baselines_needs_a_lower_median_on_every_metric_against_each() -> None:
    rng = np.random.default_rng(0)
    baseline = {metric: rng.uniform(2.0, 3.0, 9) for metric in METRICS}
    values = {"defgoalnet": {metric: 0.5 * errors for metric, errors in baseline.items()},
              "mean_goal": baseline, "nn_demo": {metric: 1.5 * errors for metric, errors in baseline.items()}}
    verdict = comparison(values)
    assert verdict["beats_both_baselines"] is True and verdict["emd_mm_vs_mean_goal"]["win_rate"] == 1.0
    # Worse than one baseline on one metric only: no longer beats both.
    values["defgoalnet"]["emd_mm"] = 1.2 * baseline["emd_mm"]
    verdict = comparison(values)
    assert verdict["beats_both_baselines"] is False
    assert verdict["emd_mm_vs_mean_goal"] == {"lower_median": False, "win_rate": 0.0}
    assert verdict["emd_mm_vs_nn_demo"]["lower_median"] is True


def test_values_match_independent_computation(setup: dict[str, Path], evaluated: dict) -> None:
    entry = evaluated["summary"]["checkpoints"]["6_1"]
    _, _, extra = load_checkpoint(setup["checkpoints"] / "retraction_defgoalnet_6_1.pt", "defgoalnet")
    assert entry["train_seeds"] == extra["identity"]["train_seeds"]
    test_arrays = DemoDataset(setup["test"]).goal_training_arrays(TEST_SEEDS, 32)
    train_arrays = DemoDataset(setup["train"]).goal_training_arrays(entry["train_seeds"], 32)
    predictors = {"defgoalnet": GoalPredictorPipeline.from_checkpoint(setup["checkpoints"] / "retraction_defgoalnet_6_1.pt"),
                  "nn_demo": NearestNeighbourDemoBaseline.fit(train_arrays)}
    values = evaluated["per_sample"]["values"]["6_1"]
    for method, predictor in predictors.items():
        for sample in (0, 4):
            predicted = predictor.predict(test_arrays[BATCH_CURRENT][sample], test_arrays[BATCH_CONTEXT][sample])
            goal = test_arrays[BATCH_GOAL][sample]
            sum_sq, mean_nn = chamfer_distance_naive(torch.from_numpy(predicted)[None].double(),
                                                     torch.from_numpy(goal)[None].double())
            assert values[method]["chamfer_m2"][sample] == pytest.approx(float(sum_sq[0]), rel=1e-5)
            assert values[method]["chamfer_mm"][sample] == pytest.approx(1000 * float(mean_nn[0]), rel=1e-5)
            emd_m = earth_movers_distance_linprog(predicted.astype(np.float64), goal.astype(np.float64))
            assert values[method]["emd_mm"][sample] == pytest.approx(1000 * emd_m, rel=1e-4)


def test_plots_and_final_line(setup: dict[str, Path], evaluated: dict, capsys: pytest.CaptureFixture) -> None:
    for name in ("chamfer_mm_violin.png", "goal_metrics_violin.png"):
        data = (evaluated["out"] / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    out = setup["root"] / "successful_only"
    assert evaluate_main(["goal", "--test-data", str(setup["test"]), "--checkpoints", str(setup["checkpoints"]),
                          "--train-data", str(setup["train"]), "--out", str(out), "--successful-only",
                          "--mean-goal-iterations", "5"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["num_test"] == 5 and set(line["median_by_demos"]) == {"6", "12"}
    assert set(line["median_by_demos"]["6"]) == {"defgoalnet", "mean_goal", "nn_demo"}
    assert FAILED_TEST_SEED not in json.loads((out / "summary.json").read_text())["test_seeds"]


def test_bad_input_exits_2(setup: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "no_models").mkdir()
    assert _run(setup, tmp_path / "a", checkpoints=tmp_path / "no_models") == 2
    assert "retraction_defgoalnet_<demos>_<subset>.pt" in capsys.readouterr().err
    assert _run(setup, tmp_path / "b", test=setup["train"]) == 2
    assert "expected only held-out test seeds" in capsys.readouterr().err
    assert _run(setup, tmp_path / "c", train=tmp_path / "missing") == 2
    assert "--train-data: expected an existing dataset directory" in capsys.readouterr().err
    small_train = write_goal_dataset(tmp_path / "small_train", [0, 1])
    assert _run(setup, tmp_path / "d", train=small_train) == 2
    assert "expected its training seeds in --train-data" in capsys.readouterr().err
