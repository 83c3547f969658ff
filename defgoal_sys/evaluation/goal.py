"""``python -m defgoal_sys.evaluate goal``: DefGoalNet's goal error on the held-out test set.

For every checkpoint ``<task>_defgoalnet_<demos>_<subset>.pt`` (``--task``, default ``retraction``) in ``--checkpoints`` it
predicts the goal cloud of every test configuration in ``--test-data`` and compares it
with the demonstrator's final cloud, beside the two baselines each model must beat, both
built from **the same training subset** as the model (the seeds recorded in the
checkpoint):

* ``mean_goal``: the mean training goal in the normalised frame
  (:class:`defgoal_sys.nets.baselines.MeanGoalBaseline`);
* ``nn_demo``: the goal of the training demo whose normalised context is nearest in
  Chamfer distance (:class:`defgoal_sys.nets.baselines.NearestNeighbourDemoBaseline`).

Metrics per test configuration (prediction and ground truth both ``N`` points, the
model's cloud size, ground truth resampled by FPS as in training):

* ``chamfer_m2``: the paper's Chamfer, sum over both directions of squared
  nearest-neighbour distances, **m^2** (grows with ``N``);
* ``chamfer_mm``: mean nearest-neighbour distance averaged over both directions, **mm**;
* ``emd_mm``: exact earth mover's distance (mean matched distance under the optimal
  one-to-one assignment), **mm**.

Outputs in ``--out``: ``summary.json`` (distributions per checkpoint and pooled per
training-set size, baseline comparisons), ``per_sample.json`` (every value, by test
seed), ``chamfer_mm_violin.png`` (the paper's Fig. 3 layout: one violin group per
checkpoint) and ``goal_metrics_violin.png`` (one panel per metric). The last stdout line
is a JSON summary. Bad input exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, MEAN_GOAL_ITERATIONS
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.split import check_train_seeds, is_test_seed, subset_seeds
from defgoal_sys.nets.baselines import MeanGoalBaseline, NearestNeighbourDemoBaseline
from defgoal_sys.nets.checkpoint import load_checkpoint
from defgoal_sys.nets.datasets import GoalDataset
from defgoal_sys.nets.training import predict_goal_dataset
from defgoal_sys.ops.chamfer import chamfer_distance
from defgoal_sys.ops.earth_movers_distance import earth_movers_distance
from defgoal_sys.tasks.registry import TASK_NAMES

_LOG = logging.getLogger("defgoal_sys.evaluate.goal")

def checkpoint_pattern(task: str) -> re.Pattern:
    """File names ``<task>_defgoalnet_<demos>_<subset>.pt``."""
    return re.compile(rf"^{re.escape(task)}_defgoalnet_(\d+)_(\d+)\.pt$")
METHODS = ("defgoalnet", "mean_goal", "nn_demo")
METHOD_LABELS = {"defgoalnet": "DefGoalNet", "mean_goal": "mean training goal", "nn_demo": "nearest-neighbour demo"}
METRICS = ("chamfer_m2", "chamfer_mm", "emd_mm")
METRIC_UNITS = {
    "chamfer_m2": "m^2: sum over both directions of squared nearest-neighbour distances (paper's Chamfer)",
    "chamfer_mm": "mm: mean nearest-neighbour distance, averaged over both directions",
    "emd_mm": "mm: exact earth mover's distance (mean matched distance, optimal assignment)",
}
METRIC_AXIS = {"chamfer_m2": "Chamfer (sum of squared NN), m$^2$", "chamfer_mm": "Chamfer (mean NN), mm",
               "emd_mm": "EMD (mean matched), mm"}
MM_PER_M = 1000.0


class GoalEvalError(ValueError):
    """Invalid evaluation request (missing data, no checkpoints, test/train overlap)."""


@dataclasses.dataclass(frozen=True)
class GoalCheckpoint:
    """One DefGoalNet checkpoint found by name.

    Attributes:
        path: The file.
        demos: Training-set size from the name.
        subset: Subset seed from the name.
    """

    path: Path
    demos: int
    subset: int

    @property
    def key(self) -> str:
        """``"<demos>_<subset>"``."""
        return f"{self.demos}_{self.subset}"

    def label(self, subsets_of_size: int = 1) -> str:
        """Plot label in the paper's style: ``"100"``, or ``"10(3)"`` when the size has
        several subsets (``subsets_of_size > 1``) or the subset is not 0."""
        return f"{self.demos}({self.subset})" if subsets_of_size > 1 or self.subset else str(self.demos)


def find_checkpoints(directory: Path, task: str = "retraction") -> list[GoalCheckpoint]:
    """Checkpoints named ``<task>_defgoalnet_<demos>_<subset>.pt``, largest size first.

    Raises:
        GoalEvalError: If the directory is missing or holds none.
    """
    if not directory.is_dir():
        raise GoalEvalError(f"--checkpoints: expected an existing directory, got {directory}")
    found = []
    for path in directory.iterdir():
        match = checkpoint_pattern(task).match(path.name)
        if match and path.is_file():
            found.append(GoalCheckpoint(path, int(match.group(1)), int(match.group(2))))
    if not found:
        raise GoalEvalError(
            f"--checkpoints: expected files {task}_defgoalnet_<demos>_<subset>.pt in {directory}, got none"
        )
    return sorted(found, key=lambda c: (-c.demos, c.subset))


def checkpoint_train_seeds(extra: dict[str, Any], entry: GoalCheckpoint, train: DemoDataset) -> list[int]:
    """The training seeds of a checkpoint: as recorded by ``defgoal_sys.train``, else
    recomputed with :func:`subset_seeds` from the current training directory (warned:
    a grown directory gives a different subset).

    Raises:
        GoalEvalError: If recorded seeds are missing from ``--train-data``.
    """
    identity = extra.get("identity")
    if isinstance(identity, dict) and isinstance(identity.get("train_seeds"), list):
        seeds = check_train_seeds(identity["train_seeds"])
        missing = [s for s in seeds if s not in train]
        if missing:
            raise GoalEvalError(
                f"{entry.path.name}: expected its training seeds in --train-data {train.path}, got "
                f"{len(missing)} missing: {missing[:10]}"
            )
        return seeds
    _LOG.warning("%s records no training seeds: recomputing subset_seeds(%d, %d)", entry.path.name,
                 entry.demos, entry.subset)
    return subset_seeds(train.successful_seeds, entry.demos, entry.subset)


def goal_errors(predicted_W: torch.Tensor, goal_W: torch.Tensor, emd_workers: int = 1) -> dict[str, np.ndarray]:
    """Per-sample goal errors.

    Args:
        predicted_W: ``(S, N, 3)`` float32 predicted goals, metres.
        goal_W: ``(S, N, 3)`` float32 ground-truth goals, metres.
        emd_workers: Threads of the exact assignment.

    Returns:
        ``chamfer_m2``, ``chamfer_mm``, ``emd_mm``: ``(S,)`` float64 arrays (units in
        the module docstring).
    """
    with torch.no_grad():
        chamfer = chamfer_distance(predicted_W.double(), goal_W.double())
        emd = earth_movers_distance(predicted_W.double(), goal_W.double(), num_workers=emd_workers)
    return {
        "chamfer_m2": chamfer.sum_sq_m2.numpy(),
        "chamfer_mm": chamfer.mean_nn_m.numpy() * MM_PER_M,
        "emd_mm": emd.numpy() * MM_PER_M,
    }


def baseline_predictions(baseline: MeanGoalBaseline | NearestNeighbourDemoBaseline,
                         test: dict[str, np.ndarray]) -> torch.Tensor:
    """``(S, N, 3)`` world-frame goals of a baseline for every test sample."""
    goals = [baseline.predict(current, context) for current, context in zip(test[BATCH_CURRENT], test[BATCH_CONTEXT], strict=True)]
    return torch.from_numpy(np.stack(goals))


def distribution(values: np.ndarray) -> dict[str, float]:
    """Median, quartiles, mean, std, min, max and count of ``(S,)`` values."""
    q25, median, q75 = np.quantile(values, [0.25, 0.5, 0.75])
    return {"median": float(median), "q25": float(q25), "q75": float(q75), "mean": float(np.mean(values)),
            "std": float(np.std(values)), "min": float(np.min(values)), "max": float(np.max(values)), "n": int(len(values))}


def comparison(values: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    """Whether DefGoalNet beats each baseline, per metric: lower median, and the share of
    test configurations where its error is lower (paired)."""
    result: dict[str, Any] = {}
    for baseline in METHODS[1:]:
        for metric in METRICS:
            model, other = values["defgoalnet"][metric], values[baseline][metric]
            result[f"{metric}_vs_{baseline}"] = {
                "lower_median": bool(np.median(model) < np.median(other)),
                "win_rate": float(np.mean(model < other)),
            }
    result["beats_both_baselines"] = all(
        result[f"{metric}_vs_{baseline}"]["lower_median"] for metric in METRICS for baseline in METHODS[1:]
    )
    return result


class HeldOutSet:
    """The test clouds, resampled per model cloud size ``N`` (cached)."""

    def __init__(self, dataset: DemoDataset, seeds: list[int]) -> None:
        self.dataset = dataset
        self.seeds = seeds
        self._arrays: dict[int, dict[str, np.ndarray]] = {}

    def arrays(self, num_points: int) -> dict[str, np.ndarray]:
        """``BATCH_CURRENT``/``BATCH_CONTEXT``/``BATCH_GOAL`` ``(S, N, 3)`` float32 m."""
        if num_points not in self._arrays:
            self._arrays[num_points] = self.dataset.goal_training_arrays(self.seeds, num_points)
        return self._arrays[num_points]


def open_test_set(path: Path, successful_only: bool) -> HeldOutSet:
    """Opens ``--test-data`` and checks it holds only held-out test seeds.

    Raises:
        GoalEvalError: If the directory is missing, empty or holds training seeds.
    """
    if not path.is_dir():
        raise GoalEvalError(f"--test-data: expected an existing dataset directory, got {path}")
    dataset = DemoDataset(path)
    seeds = dataset.successful_seeds if successful_only else dataset.seeds
    if not seeds:
        raise GoalEvalError(f"--test-data: expected test demos in {path}, got none")
    leaked = [s for s in seeds if not is_test_seed(s)]
    if leaked:
        raise GoalEvalError(f"--test-data: expected only held-out test seeds (>= 1,000,000), got {leaked[:10]}")
    return HeldOutSet(dataset, seeds)


def evaluate_checkpoint(entry: GoalCheckpoint, train: DemoDataset, test: HeldOutSet,
                        args: argparse.Namespace, baselines_cache: dict) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """Errors of one checkpoint and of its two baselines on the test set.

    Returns:
        ``(entry_summary, values)`` with ``values[method][metric]`` ``(S,)`` arrays.
    """
    model, config, extra = load_checkpoint(entry.path, "defgoalnet")
    seeds = checkpoint_train_seeds(extra, entry, train)
    if len(seeds) != entry.demos:
        _LOG.warning("%s: name says %d demos, checkpoint records %d", entry.path.name, entry.demos, len(seeds))
    arrays = test.arrays(config.num_points)
    started = time.perf_counter()
    predictions = {"defgoalnet": predict_goal_dataset(model, GoalDataset.from_arrays(arrays, config.num_points, "test"))}
    cache_key = (tuple(seeds), config.num_points)
    if cache_key not in baselines_cache:
        train_arrays = train.goal_training_arrays(seeds, config.num_points)
        baselines_cache[cache_key] = (
            MeanGoalBaseline.fit(train_arrays, iterations=args.mean_goal_iterations, seed=0),
            NearestNeighbourDemoBaseline.fit(train_arrays),
        )
    mean_goal, nn_demo = baselines_cache[cache_key]
    predictions["mean_goal"] = baseline_predictions(mean_goal, arrays)
    predictions["nn_demo"] = baseline_predictions(nn_demo, arrays)
    goal = torch.from_numpy(arrays[BATCH_GOAL])
    values = {method: goal_errors(predicted.float(), goal, args.emd_workers) for method, predicted in predictions.items()}
    summary = {
        "checkpoint": str(entry.path), "demos": entry.demos, "subset": entry.subset,
        "num_points": config.num_points, "train_seeds": seeds, "trained_steps": extra.get("step"),
        "metrics": {method: {metric: distribution(values[method][metric]) for metric in METRICS} for method in METHODS},
        "comparison": comparison(values),
        "eval_seconds": time.perf_counter() - started,
    }
    _LOG.info("%s: median chamfer %.3f mm (mean goal %.3f, nn demo %.3f), emd %.3f mm", entry.path.name,
              *(summary["metrics"][m]["chamfer_mm"]["median"] for m in METHODS),
              summary["metrics"]["defgoalnet"]["emd_mm"]["median"])
    return summary, values


def pooled_by_size(entries: list[GoalCheckpoint], values: dict[str, dict[str, dict[str, np.ndarray]]]) -> dict[str, Any]:
    """Distributions pooled over the subsets of each training-set size (e.g. the five
    10-demo models: 5 x S values)."""
    pooled: dict[str, Any] = {}
    for demos in sorted({e.demos for e in entries}, reverse=True):
        keys = [e.key for e in entries if e.demos == demos]
        merged = {method: {metric: np.concatenate([values[k][method][metric] for k in keys]) for metric in METRICS}
                  for method in METHODS}
        pooled[str(demos)] = {
            "subsets": [e.subset for e in entries if e.demos == demos],
            "metrics": {method: {metric: distribution(merged[method][metric]) for metric in METRICS} for method in METHODS},
            "comparison": comparison(merged),
        }
    return pooled


def _violin_group(axis: Any, entries: list[GoalCheckpoint], values: dict, metric: str) -> None:
    """One violin per (checkpoint, method) on ``axis``, grouped by checkpoint."""
    colours = {"defgoalnet": "tab:blue", "mean_goal": "tab:orange", "nn_demo": "tab:green"}
    width = 0.8 / len(METHODS)
    for offset, method in enumerate(METHODS):
        positions = [index + (offset - 1) * width for index in range(len(entries))]
        data = [values[e.key][method][metric] for e in entries]
        parts = axis.violinplot(data, positions=positions, widths=width * 0.95, showmedians=True)
        for body in parts["bodies"]:
            body.set_facecolor(colours[method])
            body.set_alpha(0.6)
        axis.plot([], [], color=colours[method], linewidth=6, alpha=0.6, label=METHOD_LABELS[method])
    counts = {demos: sum(e.demos == demos for e in entries) for demos in {e.demos for e in entries}}
    axis.set_xticks(range(len(entries)), [e.label(counts[e.demos]) for e in entries])
    axis.set_xlabel("training demonstrations (subset)")
    axis.set_ylabel(METRIC_AXIS[metric])
    axis.grid(axis="y", alpha=0.3)


def save_plots(out: Path, entries: list[GoalCheckpoint], values: dict, num_test: int) -> list[str]:
    """Writes the violin plots; returns their paths.

    * ``chamfer_mm_violin.png``: mean-NN Chamfer (mm) per checkpoint, the paper's Fig. 3;
    * ``goal_metrics_violin.png``: three panels, Chamfer m^2, Chamfer mm, EMD mm.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    paths = []
    figure, axis = pyplot.subplots(figsize=(max(6.0, 1.4 * len(entries)), 4.5))
    _violin_group(axis, entries, values, "chamfer_mm")
    axis.set_title(f"Goal prediction error on {num_test} held-out test configurations")
    axis.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "chamfer_mm_violin.png", dpi=120)
    pyplot.close(figure)
    paths.append(str(out / "chamfer_mm_violin.png"))
    figure, axes = pyplot.subplots(len(METRICS), 1, figsize=(max(6.0, 1.4 * len(entries)), 4.0 * len(METRICS)))
    for axis, metric in zip(axes, METRICS, strict=True):
        _violin_group(axis, entries, values, metric)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"Goal prediction error on {num_test} held-out test configurations")
    figure.tight_layout()
    figure.savefig(out / "goal_metrics_violin.png", dpi=110)
    pyplot.close(figure)
    paths.append(str(out / "goal_metrics_violin.png"))
    return paths


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m defgoal_sys.evaluate goal``."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.evaluate goal", description=__doc__.splitlines()[0])
    parser.add_argument("--test-data", type=Path, required=True, help="held-out test dataset directory")
    parser.add_argument("--checkpoints", type=Path, required=True, help="folder of <task>_defgoalnet_*_*.pt")
    parser.add_argument("--task", default="retraction", choices=TASK_NAMES,
                        help="which checkpoints to evaluate (file-name prefix)")
    parser.add_argument("--train-data", type=Path, required=True, help="training dataset (for the baselines)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--successful-only", action="store_true",
                        help="only test configurations the demonstrator solved (default: all)")
    parser.add_argument("--mean-goal-iterations", type=int, default=MEAN_GOAL_ITERATIONS,
                        help="Adam steps of the mean-goal fit (cosine-decayed step size)")
    parser.add_argument("--emd-workers", type=int, default=1, help="threads of the exact EMD")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    return parser


def _write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(value, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def run_evaluation(args: argparse.Namespace) -> dict[str, Any]:
    """Evaluates every checkpoint; writes ``summary.json``, ``per_sample.json``, plots."""
    entries = find_checkpoints(args.checkpoints, args.task)
    test = open_test_set(args.test_data, args.successful_only)
    if not args.train_data.is_dir():
        raise GoalEvalError(f"--train-data: expected an existing dataset directory, got {args.train_data}")
    train = DemoDataset(args.train_data)
    args.out.mkdir(parents=True, exist_ok=True)
    _LOG.info("evaluating %d checkpoints on %d test configurations", len(entries), len(test.seeds))
    cache: dict = {}
    per_checkpoint, values = {}, {}
    for entry in entries:
        per_checkpoint[entry.key], values[entry.key] = evaluate_checkpoint(entry, train, test, args, cache)
        overlap = sorted(set(per_checkpoint[entry.key]["train_seeds"]) & set(test.seeds))
        if overlap:
            raise GoalEvalError(f"{entry.path.name}: expected no test seeds among its training seeds, got {overlap[:10]}")
    summary = {
        "units": METRIC_UNITS, "test_data": str(args.test_data), "train_data": str(args.train_data),
        "test_seeds": test.seeds, "num_test": len(test.seeds), "successful_only": args.successful_only,
        "methods": METHOD_LABELS, "checkpoints": per_checkpoint, "by_demos": pooled_by_size(entries, values),
        "mean_goal_fit": {"adam_steps": args.mean_goal_iterations, "step_schedule": "cosine"},
    }
    summary["plots"] = save_plots(args.out, entries, values, len(test.seeds))
    per_sample = {"test_seeds": test.seeds, "units": METRIC_UNITS,
                  "values": {key: {m: {k: v.tolist() for k, v in metrics.items()} for m, metrics in methods.items()}
                             for key, methods in values.items()}}
    _write_json(args.out / "summary.json", summary)
    _write_json(args.out / "per_sample.json", per_sample)
    return summary


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The final stdout line: median errors per training-set size and method."""
    medians = {
        demos: {method: {metric: round(pooled["metrics"][method][metric]["median"], 6 if metric == "chamfer_m2" else 4)
                         for metric in METRICS} for method in METHODS}
        for demos, pooled in summary["by_demos"].items()
    }
    beats = {demos: pooled["comparison"]["beats_both_baselines"] for demos, pooled in summary["by_demos"].items()}
    return {"out": str(Path(summary["plots"][0]).parent), "num_test": summary["num_test"],
            "median_by_demos": medians, "beats_both_baselines": beats, "units": {m: METRIC_UNITS[m].split(":")[0] for m in METRICS}}


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the goal evaluation; returns 0, or 2 on bad input."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    if args.mean_goal_iterations < 0 or args.emd_workers < 1 or args.threads < 1:
        print("error: expected --mean-goal-iterations >= 0, --emd-workers >= 1 and --threads >= 1", file=sys.stderr)
        return 2
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    try:
        summary = run_evaluation(args)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(headline(summary)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
