"""The shipped goal and grasp models against their baselines, on configurations they were
not trained on (test-split seeds, from ``TEST_SEED_OFFSET`` on).

DefGoalNet: the recorded goal evaluations in ``results/*goal_eval/`` (100 held-out
configurations per task). Their data sets
(``data/``) are not shipped, so the evaluations are read, not rerun: each entry is tied to
the shipped file by its training seeds and training step, the default checkpoint is
byte-identical to one evaluated file, and the verdict is recomputed from the per-sample
values instead of trusting the recorded flag.

Dense grasp predictor: a quick evaluation here, on 8 test-split scenes per task rendered
from scratch (no simulation). The shipped pipeline picks the grasp for the goal the shipped
DefGoalNet predicts, as the learned loop does (the demonstrated goal would need the
demonstrator's simulation); its distance to the demonstrator's grasp point is compared
with that of the current cloud's point nearest the cloud's centroid.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from defgoal_sys.constants import TEST_SEED_OFFSET
from defgoal_sys.episode import plan_goal_and_grasp, sense_initial_clouds
from defgoal_sys.evaluation.goal import METHODS, METRICS
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.scenario import load_scenario
from defgoal_sys.sim import CHECKPOINT_DIR
from defgoal_sys.tasks.scenes import make_task_layout, plan_demonstration, sample_task_params

RESULTS = Path(__file__).resolve().parents[2] / "results"
GOAL_EVALUATIONS = {"retraction": "goal_eval", "wrapping": "wrapping_goal_eval", "hand_retraction": "hand_goal_eval"}
GRASP_SEEDS = [TEST_SEED_OFFSET + index for index in range(8)]


def _evaluation(task: str) -> tuple[dict, dict]:
    """``(summary, per-sample values)`` of the task's recorded goal evaluation."""
    folder = RESULTS / GOAL_EVALUATIONS[task]
    return (json.loads((folder / "summary.json").read_text()),
            json.loads((folder / "per_sample.json").read_text())["values"])


def _lower_medians(values: dict[str, dict[str, list[float]]]) -> dict[tuple[str, str], bool]:
    """(metric, baseline) -> whether DefGoalNet's median error is below the baseline's."""
    return {(metric, baseline): bool(np.median(values["defgoalnet"][metric]) < np.median(values[baseline][metric]))
            for metric in METRICS for baseline in METHODS[1:]}


def _shipped_default(task: str, summary: dict) -> str:
    """The evaluated ``<demos>_<subset>`` key of the task's default DefGoalNet, checked to be
    the very file evaluated (bytes, training seeds, training step, cloud size)."""
    default = CHECKPOINT_DIR / f"{task}_defgoalnet.pt"
    same = [key for key in summary["checkpoints"]
            if (CHECKPOINT_DIR / f"{task}_defgoalnet_{key}.pt").read_bytes() == default.read_bytes()]
    assert len(same) == 1, f"{default.name}: expected one identical evaluated checkpoint, got {same}"
    entry = summary["checkpoints"][same[0]]
    _, config, extra = load_checkpoint(default, "defgoalnet")
    assert entry["train_seeds"] == extra["identity"]["train_seeds"] and entry["trained_steps"] == extra["step"]
    assert int(entry["num_points"]) == config.num_points
    return same[0]


def _check_held_out(summary: dict, values: dict, key: str, num_test: int) -> None:
    seeds = summary["test_seeds"]
    assert summary["num_test"] == len(seeds) == num_test and min(seeds) >= TEST_SEED_OFFSET
    assert not set(seeds) & set(summary["checkpoints"][key]["train_seeds"])
    assert all(len(values[key][method][metric]) == num_test for method in METHODS for metric in METRICS)


@pytest.mark.parametrize("task", ["retraction", "wrapping", "hand_retraction"])
def test_shipped_default_defgoalnet_beats_both_baselines_on_held_out_configurations(task: str) -> None:
    summary, values = _evaluation(task)
    key = _shipped_default(task, summary)
    _check_held_out(summary, values, key, 100)
    lower = _lower_medians(values[key])
    assert all(lower.values()), {pair: won for pair, won in lower.items() if not won}
    assert summary["checkpoints"][key]["comparison"]["beats_both_baselines"] is True
    if task == "hand_retraction":  # no 10-demo subsets: its smallest model has 15 demos
        return
    # The five 10-demo subsets pooled (500 test errors per method) beat both as well.
    pooled = {method: {metric: sum((values[f"10_{subset}"][method][metric] for subset in range(5)), [])
                       for metric in METRICS} for method in METHODS}
    assert all(_lower_medians(pooled).values())
    assert summary["by_demos"]["10"]["comparison"]["beats_both_baselines"] is True


def test_recorded_verdicts_match_their_per_sample_values() -> None:
    for task in GOAL_EVALUATIONS:
        summary, values = _evaluation(task)
        for key, entry in summary["checkpoints"].items():
            lower = _lower_medians(values[key])
            for (metric, baseline), won in lower.items():
                assert entry["comparison"][f"{metric}_vs_{baseline}"]["lower_median"] is won, (task, key)
            assert entry["comparison"]["beats_both_baselines"] is all(lower.values()), (task, key)


def _held_out_scene(scenario, seed: int, workdir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(current, context, demonstrated grasp points (A, 3))`` of one scene before anything
    moves (tools parked): the sensing pass of the learned loop."""
    layout = make_task_layout(scenario, sample_task_params(scenario, seed))
    current, context = sense_initial_clouds(scenario, layout, workdir)
    return current, context, plan_demonstration(scenario, layout).grasp_points_W


@pytest.mark.parametrize("task", ["retraction", "wrapping", "hand_retraction"])
def test_shipped_grasp_predictor_beats_the_centroid_point_on_held_out_scenes(task: str, tmp_path: Path) -> None:
    """Measured (mm, 8 scenes): retraction 2.5-13.9 against 49-56; wrapping 1.2-16.3 per arm
    against 57-88; hand 4.6-38 (median 12.8, with the 800-demo goal model; 6-99, median 18,
    with the 100-demo one) against 46-62 (median 50)."""
    torch.set_num_threads(1)
    scenario = load_scenario(task=task)
    pipelines = load_pipelines(task, CHECKPOINT_DIR, services=("goal", "grasp_point"))
    errors, baseline = [], []
    for seed in GRASP_SEEDS:
        current, context, demonstrated = _held_out_scene(scenario, seed, tmp_path / str(seed))
        _, chosen = plan_goal_and_grasp(pipelines["goal"], pipelines["grasp_point"], current, context,
                                        num_arms=len(demonstrated))
        chosen = np.reshape(chosen, (-1, 3))
        assert np.linalg.norm(current[None] - chosen[:, None], axis=2).min(axis=1).max() < 1e-6  # cloud points
        central = current[np.argmin(np.linalg.norm(current - current.mean(axis=0), axis=1))]
        errors += list(np.linalg.norm(chosen - demonstrated, axis=1))
        baseline += list(np.linalg.norm(central - demonstrated, axis=1))
    errors, baseline = 1e3 * np.array(errors), 1e3 * np.array(baseline)
    assert np.median(errors) < 0.5 * np.median(baseline), (errors.round(1), baseline.round(1))
    if task != "hand_retraction":  # every scene, every arm
        assert errors.max() < 0.5 * baseline.min(), (errors.round(1), baseline.round(1))
