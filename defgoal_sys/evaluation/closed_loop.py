"""Closed-loop evaluation: the learned pipeline on the held-out test configurations.

For each goal model (DefGoalNet checkpoints ``<task>_defgoalnet_<demos>_<subset>.pt``,
e.g. 10 demos x 5 subsets, 100 and 1000 demos), plus the oracle goal (the demonstrator's real final shape of the same
scene) and the scripted demonstrator itself, it runs the retraction episode on every
test configuration and records the success percentage. Results are appended to
``OUT/episodes.jsonl`` one line per finished episode; a re-run skips finished
``(variant, seed)`` pairs, so an interrupted evaluation resumes where it stopped.
Each row carries the weights digests of the models it ran (``models``: goal, servo and
grasp ``weights_sha256``, and the scenario's digest); a row whose digests differ from the
checkpoints now in ``--checkpoints`` (a retrained model) or from the scenario now loaded
is stale: it is ignored and its episode run again.
``OUT/summary.json`` and ``OUT/success_violin.png`` are rewritten from whatever is done.

``--task wrapping`` (also ``python -m defgoal_sys.evaluate wrapping``): the bimanual loop
(:func:`defgoal_sys.episode.run_learned_wrapping`, 2-arm servo and grasp models) on the
held-out wrapping configurations (``data/wrapping_test``); the metric is the coverage
percentage (``summary.json``: ``*_coverage_pct``; plot ``OUT/coverage_violin.png``, y
label coverage), the oracle goal is the test demo's final cloud, ``scripted`` the test
demo's recorded coverage. Output default: ``results/wrapping_closed_loop``.
"""

import argparse
import hashlib
import json
import logging
import os
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from defgoal_sys.constants import TEST_SEED_OFFSET
from defgoal_sys.scenario import load_scenario, parse_overrides, scenario_to_yaml

LOGGER = logging.getLogger("defgoal_sys.evaluate.retraction")
CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "models" / "checkpoints"


def _read_done(path: Path, fingerprints: dict[str, dict] | None = None) -> dict[tuple[str, int], dict]:
    """Finished episodes of ``path`` by ``(variant, seed)``; later lines win.

    Args:
        path: The ``episodes.jsonl`` file.
        fingerprints: Optional variant -> expected ``models`` digests; a row of a listed
            variant with other digests (or none) is stale and left out.
    """
    done: dict[tuple[str, int], dict] = {}
    if not path.is_file():
        return done
    stale = 0
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        try:
            row = json.loads(line)
            key = (row["variant"], int(row["seed"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            LOGGER.warning("%s:%d: skipping an unreadable line (interrupted write?)", path, number)
            continue
        if fingerprints is not None and key[0] in fingerprints and row.get("models") != fingerprints[key[0]]:
            stale += 1
            continue
        done[key] = row
    if stale:
        LOGGER.info("%s: %d episode(s) ran other model weights than the current checkpoints; re-running them",
                    path, stale)
    return done


def weights_digest_of(path: Path, kind: str) -> str:
    """The weights digest of a checkpoint file (verified against its stored one)."""
    from defgoal_sys.nets.checkpoint import read_checkpoint, weights_digest

    return weights_digest(read_checkpoint(path, kind)["state_dict"])


def variant_fingerprints(variants: list[str], goal_models: dict[str, Path], servo_path: Path,
                         grasp_path: Path) -> dict[str, dict]:
    """Variant -> ``{"goal", "servo", "grasp"}`` weights digests (None where unused)."""
    servo = weights_digest_of(servo_path, "deformernet")
    grasp = weights_digest_of(grasp_path, "dense_predictor")
    fingerprints = {}
    for variant in variants:
        if variant == "scripted":
            fingerprints[variant] = {"goal": None, "servo": None, "grasp": None}
        else:
            goal = None if variant == "oracle" else weights_digest_of(goal_models[variant], "defgoalnet")
            fingerprints[variant] = {"goal": goal, "servo": servo, "grasp": grasp}
    return fingerprints


def _append(path: Path, row: dict) -> None:
    with path.open("a") as stream:
        stream.write(json.dumps(row) + "\n")
        stream.flush()
        os.fsync(stream.fileno())


# Per task: the summary's metric name and the plot's file, y label and title.
METRICS = {
    "retraction": ("success", "success_violin.png", "success (% of tissue vertices past plane)",
                   "Retraction on held-out test configurations"),
    "hand_retraction": ("success", "success_violin.png", "success (% of tissue vertices past plane)",
                        "Retraction on held-out test configurations"),
    "wrapping": ("coverage", "coverage_violin.png", "coverage (% of the tube's rays\nhitting tissue)",
                 "Wrapping on held-out test configurations"),
}


def summarise(rows: list[dict], variants: list[str], metric: str = "success") -> dict:
    """Success-percentage distribution per variant (percent; mesh vertices).

    Args:
        rows: Episode rows (``success_percentage`` is the task's percentage: wrapping's
            coverage).
        variants: Variants to summarise, in order.
        metric: Name in the summary's keys (``median_<metric>_pct`` ...): ``success``, or
            ``coverage`` for wrapping.
    """
    summary = {}
    for variant in variants:
        values = np.array([r["success_percentage"] for r in rows if r["variant"] == variant
                           and r.get("success_percentage") is not None], float)
        goal_mm = np.array([r["goal_mean_nn_mm"] for r in rows if r["variant"] == variant
                            and r.get("goal_mean_nn_mm") is not None], float)
        if len(values) == 0:
            continue
        summary[variant] = {
            "episodes": int(len(values)), f"median_{metric}_pct": float(np.median(values)),
            f"mean_{metric}_pct": float(np.mean(values)), f"q25_{metric}_pct": float(np.percentile(values, 25)),
            f"q75_{metric}_pct": float(np.percentile(values, 75)), f"min_{metric}_pct": float(values.min()),
            "diverged": int(sum(1 for r in rows if r["variant"] == variant and r.get("diverged"))),
        }
        if len(goal_mm):
            summary[variant]["median_goal_mean_nn_mm"] = float(np.median(goal_mm))
        reached = [r for r in rows if r["variant"] == variant and r.get("final_to_reference_mean_nn_mm") is not None]
        if reached:
            # Distance (mm) of the final tissue cloud to the demonstrated goal; hand task: goal_reached.
            summary[variant]["median_final_to_reference_mean_nn_mm"] = float(
                np.median([r["final_to_reference_mean_nn_mm"] for r in reached]))
            if any("goal_reached" in r for r in reached):
                summary[variant]["goal_reached_rate"] = float(np.mean([bool(r.get("goal_reached")) for r in reached]))
    return summary


def plot(rows: list[dict], variants: list[str], path: Path,
         ylabel: str = "success (% of tissue vertices past plane)",
         title: str = "Retraction on held-out test configurations") -> None:
    """Violin plot of success percentage per variant (like the paper's Fig. 2; wrapping:
    coverage, with its own ``ylabel`` and ``title``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, labels = [], []
    for variant in variants:
        values = [r["success_percentage"] for r in rows if r["variant"] == variant
                  and r.get("success_percentage") is not None]
        if values:
            data.append(values)
            labels.append(f"{variant}\n(n={len(values)})")
    if not data:
        return
    figure, axis = plt.subplots(figsize=(1.6 * len(data) + 2, 4))
    axis.violinplot(data, showmedians=True)
    axis.set_xticks(range(1, len(data) + 1), labels, fontsize=8)
    axis.set_ylabel(ylabel)
    axis.set_ylim(-2, 102)
    axis.set_title(title)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def _subset_groups(variants: list[str]) -> dict[str, list[str]]:
    """Goal variants ``defgoalnet_<demos>_<subset>`` grouped by training-set size.

    Returns:
        ``defgoalnet_<demos>`` -> its variants in order, for sizes with two or more subsets.
    """
    groups: dict[str, list[str]] = {}
    for variant in variants:
        head, _, subset = variant.rpartition("_")
        if variant.startswith("defgoalnet_") and head != "defgoalnet" and subset.isdigit():
            groups.setdefault(head, []).append(variant)
    return {size: members for size, members in groups.items() if len(members) > 1}


def rotation_plan(variants: list[str], seeds: list[int]) -> list[tuple[str, int]]:
    """Seed-major ``(variant, seed)`` pairs where subsets of one size share the seeds.

    The subsets of a training-set size (e.g. ``defgoalnet_10_0`` ... ``_4``) take turns:
    the ``i``-th test configuration is run by subset ``i mod n`` only, so that size gets one
    episode per configuration (every subset on a fifth of them) instead of ``n``.

    Args:
        variants: Variant names, in order.
        seeds: Test seeds, in order.

    Returns:
        The pairs to run, test configuration by configuration.
    """
    member_of = {m: (size, members) for size, members in _subset_groups(variants).items() for m in members}
    plan = []
    for index, seed in enumerate(seeds):
        for variant in variants:
            if variant in member_of:
                members = member_of[variant][1]
                if members[index % len(members)] != variant:
                    continue
            plan.append((variant, seed))
    return plan


def pooled_rows(rows: list[dict], variants: list[str]) -> tuple[list[dict], list[str]]:
    """Rows relabelled by training-set size, for the summary and the plot.

    Args:
        rows: Episode rows.
        variants: Variant names in order.

    Returns:
        The rows of the subsets of one size under ``defgoalnet_<demos> (pooled)`` (other
        rows unchanged), and the variant names in order with each group in its first
        member's place.
    """
    groups = _subset_groups(variants)
    label_of = {m: f"{size} (pooled)" for size, members in groups.items() for m in members}
    pooled = [{**row, "variant": label_of.get(row["variant"], row["variant"])} for row in rows]
    names: list[str] = []
    for variant in variants:
        name = label_of.get(variant, variant)
        if name not in names:
            names.append(name)
    return pooled, names


def _goal_variants(checkpoint_dir: Path, task: str = "retraction") -> dict[str, Path]:
    """Goal checkpoints named ``<task>_defgoalnet_<demos>[_<subset>].pt``."""
    variants = {}
    for path in sorted(checkpoint_dir.glob(f"{task}_defgoalnet_*.pt")):
        variants["defgoalnet_" + path.stem.removeprefix(f"{task}_defgoalnet_")] = path
    return variants


def main(argv: list[str] | None = None) -> int:
    """Runs (or resumes) the evaluation."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.evaluate retraction", description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="retraction", choices=tuple(METRICS),
                        help="which task's scenario, checkpoints and defaults")
    parser.add_argument("--out", type=Path, default=None, help="default: results/<task>_closed_loop")
    parser.add_argument("--test-data", type=Path, default=None,
                        help="the held-out test demos (oracle goals and the demonstrator's success); "
                             "default: data/<task>_test")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINT_DIR)
    parser.add_argument("--variants", nargs="*", default=None,
                        help="subset of variants (default: every goal checkpoint, oracle, scripted)")
    parser.add_argument("--seeds", type=int, default=100, help="test configurations to run")
    parser.add_argument("--rotate-subsets", action="store_true",
                        help="the subsets of one training-set size take turns over the test configurations "
                             "(one episode per configuration and size; see rotation_plan)")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    args.out = args.out or Path(f"results/{args.task}_closed_loop")
    args.test_data = args.test_data or Path(f"data/{args.task}_test")
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(message)s")
    from defgoal_sys.data.dataset import DemoDataset
    from defgoal_sys.episode import run_learned_retraction, run_learned_wrapping
    from defgoal_sys.nets.deformernet import ServoPipeline
    from defgoal_sys.nets.dense_predictor import GraspPipeline
    from defgoal_sys.nets.processor import GoalPredictorPipeline

    from defgoal_sys.services.models import checkpoint_path

    scenario = load_scenario(task=args.task, overrides=parse_overrides(args.overrides or []))
    test = DemoDataset(args.test_data)
    seeds = [s for s in test.seeds if s >= TEST_SEED_OFFSET][: args.seeds]
    goal_models = _goal_variants(args.checkpoints, args.task)
    variants = args.variants or [*goal_models, "oracle", "scripted"]
    args.out.mkdir(parents=True, exist_ok=True)
    episodes_path = args.out / "episodes.jsonl"
    unknown = sorted(set(variants) - {*goal_models, "oracle", "scripted"})
    if unknown:
        parser.error(f"--variants: expected names among {[*goal_models, 'oracle', 'scripted']}, got {unknown}")
    servo_path = checkpoint_path(args.task, "action", args.checkpoints)
    grasp_path = checkpoint_path(args.task, "grasp_point", args.checkpoints)
    fingerprints = variant_fingerprints(variants, goal_models, servo_path, grasp_path)
    # The scenario (with overrides) is part of what an episode ran: a changed one is stale too.
    scenario_digest = hashlib.sha256(scenario_to_yaml(scenario).encode()).hexdigest()
    for variant, fingerprint in fingerprints.items():
        if variant != "scripted":
            fingerprint["scenario"] = scenario_digest
    done = _read_done(episodes_path, fingerprints)
    servo = ServoPipeline.from_checkpoint(servo_path)
    grasp = GraspPipeline.from_checkpoint(grasp_path)
    # Seed-major, so an interrupted run covers every variant on the same configurations.
    plan = rotation_plan(variants, seeds) if args.rotate_subsets else [(v, s) for s in seeds for v in variants]
    todo = [pair for pair in plan if pair not in done]
    LOGGER.info("%d episodes done, %d to run (%d variants x %d seeds)", len(done), len(todo), len(variants), len(seeds))
    goal_pipelines = {}
    for variant, seed in tqdm(todo, desc=f"evaluate {args.task}", unit="episode"):
        record = test.get(seed)
        reference = np.asarray(record.final_object_cloud, np.float32)
        if variant == "scripted":
            row = {"variant": variant, "seed": seed, "success_percentage": float(record.success_percentage),
                   "diverged": False, "reason": "recorded demonstration"}
        else:
            if variant != "oracle" and variant not in goal_pipelines:
                goal_pipelines[variant] = GoalPredictorPipeline.from_checkpoint(goal_models[variant])
            if args.task == "wrapping":
                result, _, _ = run_learned_wrapping(
                    scenario, seed, goal_predictor=goal_pipelines.get(variant), servo=servo, grasp_selector=grasp,
                    oracle_goal_W=reference if variant == "oracle" else None)
            else:
                result, _, _ = run_learned_retraction(
                    scenario, seed, goal_predictor=goal_pipelines.get(variant), servo=servo, grasp_selector=grasp,
                    oracle_goal_W=reference if variant == "oracle" else None, reference_goal_W=reference)
            row = {"variant": variant, **json.loads(result.to_json())}
        row["models"] = fingerprints[variant]
        _append(episodes_path, row)
        done[(variant, seed)] = row
    rows = list(done.values())
    metric, plot_name, ylabel, title = METRICS[args.task]
    summary = summarise(rows, variants, metric)
    pooled, pooled_names = pooled_rows(rows, variants)
    summary.update({name: value for name, value in summarise(pooled, pooled_names, metric).items()
                    if name not in summary})
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(pooled if args.rotate_subsets else rows, pooled_names if args.rotate_subsets else variants,
         args.out / plot_name, ylabel=ylabel, title=title)
    command = "wrapping" if args.task == "wrapping" else "retraction"
    print(json.dumps({"evaluate": command, "out": str(args.out), "summary": summary}))
    return 0
