"""Closed-loop evaluation: the learned pipeline on the held-out test configurations.

For each variant it runs the task's episode on every test configuration (``--test-data``,
default ``data/<task>_test``) and records, per episode, the success percentage (wrapping:
coverage) and the headline **final-to-reference distance**,
``final_to_reference_mean_nn_mm``: the symmetric mean nearest-neighbour distance (mm)
of the final camera cloud to the configuration's demonstrated final shape (the test
demo's final cloud). ``final_to_goal_mean_nn_mm`` is the distance to the goal the loop
was given, ``goal_mean_nn_mm`` that goal's distance to the demonstrated one.

Variants (``--variants``; ``all`` for every one; default: every goal checkpoint,
``oracle`` and ``scripted``):

* ``defgoalnet_<demos>_<subset>``: every goal checkpoint ``<task>_defgoalnet_*.pt`` in
  ``--checkpoints`` (e.g. 10 demos x 5 subsets, 100 and 1000 demos);
* ``oracle``: the goal is the configuration's demonstrated final shape;
* ``mean_goal``: the mean training goal
  (:class:`defgoal_sys.nets.baselines.MeanGoalBaseline`), and ``nearest_demo``: the goal
  of the training demo with the nearest context
  (:class:`defgoal_sys.nets.baselines.NearestNeighbourDemoBaseline`); both fitted on the
  demos of ``--train-data`` (default ``data/<task>_train``) that the DefGoalNet
  checkpoint named by ``--baseline-demos`` was trained on (default: the one with the most
  demos; ``all``, or no goal checkpoint: every successful training demo);
* ``wrong_context``: another configuration's demonstrated goal, a fixed derangement over
  the sorted test seeds of ``--test-data``: configuration ``i`` servos to configuration
  ``(i + 1) mod n``'s final cloud (row: ``goal_seed``);
* ``constant_push``: the oracle goal, with DeformerNet replaced by
  :class:`defgoal_sys.nets.constant_action.ConstantActionPolicy`, which returns the mean
  action of the servo training labels every step (stored in the servo checkpoint, else
  computed from ``--servo-data``, default ``data/<task>_servo_train``; row:
  ``constant_action``);
* ``scripted``: the demonstrator's recorded result (no distance: its final cloud is the
  reference).

Results are appended to ``OUT/episodes.jsonl`` one line per finished episode; a re-run
skips finished ``(variant, seed)`` pairs, so an interrupted evaluation resumes where it
stopped. Each row carries the digests of what it ran (``models``: goal, servo and grasp
``weights_sha256``, for the baselines a digest of their training arrays, for
``wrong_context`` of the test seeds, for ``constant_push`` of its action; and the
scenario's digest); a row whose digests differ from the current ones (a retrained model,
other training data, another scenario) is stale: it is ignored and its episode run again,
as is a simulated row without ``final_to_reference_mean_nn_mm`` (written before it was
measured).

``OUT/summary.json`` is rewritten from whatever is done: per variant (and per training-set
size pooled, ``defgoalnet_<demos> (pooled)``) ``median_final_to_reference_mean_nn_mm``
(null where none), its quartiles, ``median_final_to_goal_mean_nn_mm`` and the success
distribution (``*_success_pct``); and ``ordering``: the variants (subsets of one size
pooled) sorted by median final-to-reference distance, with whether the expected order
oracle < DefGoalNet (more demos first) < nearest_demo / mean_goal < wrong_context holds
(:func:`ordering`). Plots: ``OUT/success_violin.png`` and
``OUT/final_to_reference_violin.png`` (mm).

``--task wrapping`` (also ``python -m defgoal_sys.evaluate wrapping``): the bimanual loop
(:func:`defgoal_sys.episode.run_learned_wrapping`, 2-arm servo and grasp models) on the
held-out wrapping configurations (``data/wrapping_test``); the metric is the coverage
percentage (``summary.json``: ``*_coverage_pct``; plot ``OUT/coverage_violin.png``, y
label coverage), the oracle goal is the test demo's final cloud, ``scripted`` the test
demo's recorded coverage. Output default: ``results/wrapping_closed_loop``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import re
import sys
import textwrap
from pathlib import Path

import numpy as np
from tqdm import tqdm

from defgoal_sys.constants import MEAN_GOAL_ITERATIONS, TEST_SEED_OFFSET
from defgoal_sys.control.end_pose import EndPoseError, end_pose_model_path, load_end_pose_regressor
from defgoal_sys.data.dataset import file_sha256
from defgoal_sys.scenario import WrappingTask, load_scenario, parse_overrides, scenario_to_yaml

LOGGER = logging.getLogger("defgoal_sys.evaluate.retraction")
CHECKPOINT_DIR = Path(__file__).resolve().parents[2] / "models" / "checkpoints"


def _read_done(path: Path, fingerprints: dict[str, dict] | None = None,
               required: tuple[str, ...] = ()) -> dict[tuple[str, int], dict]:
    """Finished episodes of ``path`` by ``(variant, seed)``; later lines win.

    Args:
        path: The ``episodes.jsonl`` file.
        fingerprints: Optional variant -> expected ``models`` digests; a row of a listed
            variant with other digests (or none) is stale and left out.
        required: Keys every simulated (non-``scripted``) row must have; a row without
            one was written before it was measured and is left out.
    """
    done: dict[tuple[str, int], dict] = {}
    if not path.is_file():
        return done
    stale = incomplete = 0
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
        if key[0] != "scripted" and any(name not in row for name in required):
            incomplete += 1
            continue
        done[key] = row
    if stale:
        LOGGER.info("%s: %d episode(s) ran other model weights than the current checkpoints; re-running them",
                    path, stale)
    if incomplete:
        LOGGER.info("%s: %d episode(s) lack %s; re-running them", path, incomplete, ", ".join(required))
    return done


def weights_digest_of(path: Path, kind: str) -> str:
    """The weights digest of a checkpoint file (verified against its stored one)."""
    from defgoal_sys.nets.checkpoint import read_checkpoint, weights_digest

    return weights_digest(read_checkpoint(path, kind)["state_dict"])


def variant_fingerprints(variants: list[str], goal_models: dict[str, Path], servo_path: Path,
                         grasp_path: Path, *, goal_digests: dict[str, str] | None = None,
                         servo_digests: dict[str, str] | None = None) -> dict[str, dict]:
    """Variant -> ``{"goal", "servo", "grasp"}`` digests (None where unused).

    Args:
        variants: Variant names.
        goal_models: Goal variant -> its DefGoalNet checkpoint (digest: its weights).
        servo_path: The DeformerNet checkpoint.
        grasp_path: The dense-predictor checkpoint.
        goal_digests: Digests of the other goal sources by variant (``mean_goal`` ...);
            a variant in neither map (``oracle``) has goal None.
        servo_digests: Variants whose servo is not ``servo_path`` -> its digest.
    """
    servo = weights_digest_of(servo_path, "deformernet")
    grasp = weights_digest_of(grasp_path, "dense_predictor")
    fingerprints = {}
    for variant in variants:
        if variant == "scripted":
            fingerprints[variant] = {"goal": None, "servo": None, "grasp": None}
        else:
            goal = weights_digest_of(goal_models[variant], "defgoalnet") if variant in goal_models else \
                (goal_digests or {}).get(variant)
            fingerprints[variant] = {"goal": goal, "servo": (servo_digests or {}).get(variant, servo), "grasp": grasp}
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


# The headline metric of every variant: final camera cloud to the demonstrated final shape.
HEADLINE = "median_final_to_reference_mean_nn_mm"
REFERENCE_KEY = "final_to_reference_mean_nn_mm"


def _values(rows: list[dict], variant: str, key: str) -> np.ndarray:
    """The non-null ``key`` values of ``variant``'s rows (float64)."""
    return np.array([r[key] for r in rows if r["variant"] == variant and r.get(key) is not None], float)


def summarise(rows: list[dict], variants: list[str], metric: str = "success") -> dict:
    """Per variant: the final-to-reference distance (mm) and the success distribution.

    Args:
        rows: Episode rows (``success_percentage`` is the task's percentage: wrapping's
            coverage).
        variants: Variants to summarise, in order; one without rows is left out.
        metric: Name in the summary's keys (``median_<metric>_pct`` ...): ``success``, or
            ``coverage`` for wrapping.

    Returns:
        Variant -> ``median_final_to_reference_mean_nn_mm`` (null without a measured
        episode, e.g. ``scripted``), its ``q25_``/``q75_``/``mean_``,
        ``median_final_to_goal_mean_nn_mm``, ``episodes`` (with a percentage),
        ``median_<metric>_pct`` and its quartiles, mean and minimum (where measured),
        ``diverged`` and, where the rows have them, ``median_goal_mean_nn_mm``,
        ``goal_reached_rate`` (hand task) and ``spiked_between_checks``: episodes not
        counted as diverged whose tissue passed the divergence speed bound at some plant
        step between two control-period checks (``plant_steps_over_speed_bound`` > 0);
        wrapping: ``passed_under_tube``, episodes in which a commanded tool tip went under
        the tube.
    """
    summary = {}
    for variant in variants:
        mine = [r for r in rows if r["variant"] == variant]
        if not mine:
            continue
        reference = _values(rows, variant, REFERENCE_KEY)
        entry: dict = {HEADLINE: float(np.median(reference)) if len(reference) else None}
        if len(reference):
            entry.update({f"q25_{REFERENCE_KEY}": float(np.percentile(reference, 25)),
                          f"q75_{REFERENCE_KEY}": float(np.percentile(reference, 75)),
                          f"mean_{REFERENCE_KEY}": float(np.mean(reference))})
        to_goal = _values(rows, variant, "final_to_goal_mean_nn_mm")
        entry["median_final_to_goal_mean_nn_mm"] = float(np.median(to_goal)) if len(to_goal) else None
        values = _values(rows, variant, "success_percentage")
        entry["episodes"] = int(len(values))
        if len(values):
            entry.update({
                f"median_{metric}_pct": float(np.median(values)), f"mean_{metric}_pct": float(np.mean(values)),
                f"q25_{metric}_pct": float(np.percentile(values, 25)),
                f"q75_{metric}_pct": float(np.percentile(values, 75)), f"min_{metric}_pct": float(values.min())})
        entry["diverged"] = int(sum(1 for r in mine if r.get("diverged")))
        if any("passed_under_tube" in r for r in mine):  # wrapping
            entry["passed_under_tube"] = int(sum(1 for r in mine if r.get("passed_under_tube")))
        if any("plant_steps_over_speed_bound" in r for r in mine):
            entry["spiked_between_checks"] = int(sum(
                1 for r in mine if not r.get("diverged") and (r.get("plant_steps_over_speed_bound") or 0) > 0))
        goal_mm = _values(rows, variant, "goal_mean_nn_mm")
        if len(goal_mm):
            entry["median_goal_mean_nn_mm"] = float(np.median(goal_mm))
        reached = [r for r in mine if r.get(REFERENCE_KEY) is not None and "goal_reached" in r]
        if reached:
            entry["goal_reached_rate"] = float(np.mean([bool(r["goal_reached"]) for r in reached]))
        summary[variant] = entry
    return summary


EXPECTED_ORDER = "oracle < defgoalnet (more demos first) < nearest_demo, mean_goal < wrong_context"


def expected_rank(name: str) -> tuple | None:
    """Where a variant (or pooled size) belongs in :data:`EXPECTED_ORDER`: a sortable key,
    equal for variants expected to tie, None for those outside it (``scripted``,
    ``constant_push``)."""
    if name == "oracle":
        return (0,)
    match = re.fullmatch(r"defgoalnet_(\d+)(?:_\d+| \(pooled\))?", name)
    if match:
        return (1, -int(match.group(1)))
    if name in GOAL_BASELINES:
        return (2,)
    if name == "wrong_context":
        return (3,)
    return None


def ordering(summary: dict, names: list[str], groups: dict[str, list[str]] | None = None) -> dict:
    """The variants sorted by median final-to-reference distance, and the expected order.

    Args:
        summary: :func:`summarise` output (pooled entries included).
        names: The variants to order (subsets of one size replaced by their pooled entry).
        groups: Pooled name -> its member variants (listed as ``members``).

    Returns:
        ``by`` (the key), ``variants`` (``{"variant", by[, "members"]}`` sorted ascending,
        those without a distance last), ``expected`` (:data:`EXPECTED_ORDER`),
        ``expected_holds`` (True / False; None with fewer than two ranked groups measured)
        and ``violations`` (``[a, b]`` pairs where ``a`` was expected closer than ``b`` but
        is not).
    """
    groups = groups or {}
    value = {name: summary.get(name, {}).get(HEADLINE) for name in names}
    ranked = sorted(names, key=lambda name: (value[name] is None, value[name] or 0.0))
    entries = []
    for name in ranked:
        entry = {"variant": name, HEADLINE: value[name]}
        if name in groups:
            entry["members"] = groups[name]
        entries.append(entry)
    measured = [name for name in names if value[name] is not None and expected_rank(name) is not None]
    violations = [[a, b] for a in measured for b in measured
                  if expected_rank(a) < expected_rank(b) and not value[a] < value[b]]
    holds = None if len({expected_rank(name) for name in measured}) < 2 else not violations
    return {"by": HEADLINE, "variants": entries, "expected": EXPECTED_ORDER, "expected_holds": holds,
            "violations": violations}


def plot(rows: list[dict], variants: list[str], path: Path,
         ylabel: str = "success (% of tissue vertices past plane)",
         title: str = "Retraction on held-out test configurations", *, key: str = "success_percentage",
         ylim: tuple[float, float] | None = (-2, 102)) -> None:
    """Violin plot of one row value per variant: the success percentage (like the paper's
    Fig. 2; wrapping: coverage, with its own ``ylabel`` and ``title``), or with ``key``
    another value such as ``final_to_reference_mean_nn_mm`` (``ylim`` None: automatic)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data, labels = [], []
    for variant in variants:
        values = _values(rows, variant, key)
        if len(values):
            data.append(values)
            labels.append(f"{variant}\n(n={len(values)})")
    if not data:
        return
    figure, axis = plt.subplots(figsize=(1.6 * len(data) + 2, 4))
    axis.violinplot(data, showmedians=True)
    axis.set_xticks(range(1, len(data) + 1), labels, fontsize=8)
    axis.set_ylabel(ylabel)
    if ylim is not None:
        axis.set_ylim(*ylim)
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


# The variants besides the goal checkpoints, in the order ``all`` lists them.
GOAL_BASELINES = ("mean_goal", "nearest_demo")
FIXED_VARIANTS = ("oracle", *GOAL_BASELINES, "wrong_context", "constant_push", "scripted")
DEFAULT_FIXED_VARIANTS = ("oracle", "scripted")


VARIANT_HELP = {
    "defgoalnet_<demos>_<subset>": "goal predicted by that DefGoalNet checkpoint (<task>_defgoalnet_*.pt in "
                                   "--checkpoints)",
    "oracle": "goal: the configuration's demonstrated final shape (the test demo's final cloud)",
    "mean_goal": "goal: the mean training goal (MeanGoalBaseline fitted on --train-data, demos of --baseline-demos)",
    "nearest_demo": "goal: the goal of the training demo with the nearest context (NearestNeighbourDemoBaseline, "
                    "same demos)",
    "wrong_context": "goal: another configuration's demonstrated goal (sorted test seeds of --test-data: i uses "
                     "(i + 1) mod n)",
    "constant_push": "oracle goal; DeformerNet replaced by the servo training labels' mean action every step (from "
                     "the servo checkpoint, else --servo-data)",
    "scripted": "the demonstrator's recorded result (no distance: its final cloud is the reference)",
}


class EvaluationError(ValueError):
    """A variant's inputs are missing or inconsistent (expected vs got)."""


def wrong_context_seed(test_seeds: list[int], seed: int) -> int:
    """The configuration whose demonstrated goal ``wrong_context`` gives ``seed``.

    A fixed derangement over the sorted ``test_seeds``: the ``i``-th servos to the
    ``(i + 1) mod n``-th's goal (never its own, every goal used once).

    Raises:
        EvaluationError: With fewer than two test seeds, or ``seed`` not among them.
    """
    seeds = sorted(test_seeds)
    if len(seeds) < 2:
        raise EvaluationError(f"wrong_context: expected at least 2 test configurations, got {len(seeds)}")
    if seed not in seeds:
        raise EvaluationError(f"wrong_context: expected a seed among the test seeds, got {seed}")
    return seeds[(seeds.index(seed) + 1) % len(seeds)]


def _sha256_of(*parts: bytes) -> str:
    digest = hashlib.sha256()
    for part in parts:
        digest.update(part)
    return digest.hexdigest()


class BaselineGoals:
    """The ``mean_goal`` and ``nearest_demo`` predictors of one training set, fitted on
    first use (a resumed evaluation with nothing left to run fits nothing).

    Args:
        arrays: ``goal_training_arrays`` of the training demos (``(S, N, 3)`` float32 m).
        description: Which demos (reported in the log).
        mean_goal_iterations: Adam steps of the mean-goal fit.
    """

    def __init__(self, arrays: dict[str, np.ndarray], description: str,
                 mean_goal_iterations: int = MEAN_GOAL_ITERATIONS) -> None:
        self.arrays = arrays
        self.description = description
        self.mean_goal_iterations = mean_goal_iterations
        self._predictors: dict[str, object] = {}

    @classmethod
    def from_training_data(cls, train_data: Path, goal_models: dict[str, Path], choice: str | None,
                           mean_goal_iterations: int = MEAN_GOAL_ITERATIONS) -> BaselineGoals:
        """The baselines of the demos a DefGoalNet checkpoint was trained on.

        Args:
            train_data: The training dataset directory.
            goal_models: Goal variant -> checkpoint.
            choice: A goal variant (its recorded training seeds, at its cloud size), ``all``
                (every successful demo, 512 points), or None: the goal variant with the most
                demos (first subset), ``all`` without one.

        Raises:
            EvaluationError: If the directory is missing, ``choice`` unknown, or the
                checkpoint's training seeds are not in it.
        """
        from defgoal_sys.constants import CLOUD_SIZE
        from defgoal_sys.data.dataset import DemoDataset
        from defgoal_sys.evaluation.goal import GoalCheckpoint, checkpoint_train_seeds
        from defgoal_sys.nets.checkpoint import read_checkpoint

        if not train_data.is_dir():
            raise EvaluationError(f"--train-data: expected an existing dataset directory (the baselines' "
                                  f"training demos), got {train_data}")
        train = DemoDataset(train_data)
        if choice is None:
            # expected_rank of a goal variant: (1, -demos); the most demos (then the first subset) first.
            sized = sorted((expected_rank(v), v) for v in goal_models if (expected_rank(v) or (0,))[0] == 1)
            choice = sized[0][1] if sized else "all"
        if choice == "all":
            seeds, num_points, description = train.successful_seeds, CLOUD_SIZE, f"all successful demos of {train_data}"
        elif choice in goal_models:
            payload = read_checkpoint(goal_models[choice], "defgoalnet")
            numbers = [int(n) for n in re.findall(r"\d+", choice)] + [0]
            entry = GoalCheckpoint(goal_models[choice], numbers[0], numbers[1])
            try:
                seeds = checkpoint_train_seeds(payload["extra"], entry, train)
            except ValueError as error:
                raise EvaluationError(f"--baseline-demos {choice}: {error}") from error
            num_points = int(payload["config"]["num_points"])
            description = f"the {len(seeds)} training demos of {choice} in {train_data}"
        else:
            raise EvaluationError(f"--baseline-demos: expected 'all' or a goal variant among {list(goal_models)}, "
                                  f"got {choice!r}")
        if not seeds:
            raise EvaluationError(f"--train-data: expected successful training demos in {train_data}, got none")
        return cls(train.goal_training_arrays(seeds, num_points), description, mean_goal_iterations)

    def digest(self, variant: str) -> str:
        """The goal digest of a baseline variant's rows: its kind and training arrays."""
        from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL

        mean_goal = variant == "mean_goal"
        settings = json.dumps({"variant": variant,
                               "mean_goal_iterations": self.mean_goal_iterations if mean_goal else None,
                               "mean_goal_step": "cosine" if mean_goal else None})
        return _sha256_of(settings.encode(), *(np.ascontiguousarray(self.arrays[key]).tobytes()
                                              for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL)))

    def predictor(self, variant: str):
        """The fitted ``mean_goal`` or ``nearest_demo`` predictor."""
        from defgoal_sys.nets.baselines import MeanGoalBaseline, NearestNeighbourDemoBaseline

        if variant not in self._predictors:
            LOGGER.info("%s: fitting on %s", variant, self.description)
            self._predictors[variant] = MeanGoalBaseline.fit(self.arrays, iterations=self.mean_goal_iterations) \
                if variant == "mean_goal" else NearestNeighbourDemoBaseline.fit(self.arrays)
        return self._predictors[variant]


def constant_push_policy(servo_path: Path, servo_data: Path):
    """The ``constant_push`` servo: the mean training action of the DeformerNet at
    ``servo_path`` (stored in it, else computed from ``servo_data`` with its training
    records; :mod:`defgoal_sys.nets.constant_action`).

    Raises:
        EvaluationError: If the checkpoint stores no mean and ``servo_data`` is missing.
    """
    from defgoal_sys.data.dataset import DemoDataset
    from defgoal_sys.nets.checkpoint import read_checkpoint
    from defgoal_sys.nets.constant_action import ConstantActionPolicy

    extra = read_checkpoint(servo_path, "deformernet")["extra"]
    policy = ConstantActionPolicy.from_checkpoint_extra(extra, source=str(servo_path))
    if policy is not None:
        return policy
    if not servo_data.is_dir():
        raise EvaluationError(f"--servo-data: expected the servo training dataset (for constant_push's mean "
                              f"action; {servo_path.name} stores none), got no directory {servo_data}")
    return ConstantActionPolicy.from_servo_data(DemoDataset(servo_data), extra.get("identity"))


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``python -m defgoal_sys.evaluate retraction`` (and ``wrapping``)."""
    names = ", ".join(["defgoalnet_<demos>_<subset>", *FIXED_VARIANTS])
    lines = ["variants (--variants NAME ...; 'all': every one):"]
    for name, text in VARIANT_HELP.items():
        lines += textwrap.wrap(text, 100, initial_indent=f"  {name:<28}", subsequent_indent=" " * 30)
    lines += ["", *textwrap.wrap(
        "Every row and summary.json report the success % (wrapping: coverage %) and the headline "
        "final_to_reference_mean_nn_mm (mm: final camera cloud to the demonstrated final shape; also "
        "final_to_goal_mean_nn_mm, to the goal given); summary.json's 'ordering' sorts the variants by its "
        f"median and says whether {EXPECTED_ORDER} holds. Plots: success_violin.png (wrapping: "
        "coverage_violin.png) and final_to_reference_violin.png.", 100)]
    parser = argparse.ArgumentParser(
        prog="python -m defgoal_sys.evaluate retraction", description=__doc__.splitlines()[0],
        epilog="\n".join(lines), formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="retraction", choices=tuple(METRICS),
                        help="which task's scenario, checkpoints and defaults")
    parser.add_argument("--out", type=Path, default=None, help="default: results/<task>_closed_loop")
    parser.add_argument("--test-data", type=Path, default=None,
                        help="the held-out test demos (oracle and reference goals, wrong_context's goals, the "
                             "demonstrator's success); default: data/<task>_test")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINT_DIR,
                        help="folder of the task's goal, servo and grasp checkpoints (default: models/checkpoints)")
    parser.add_argument("--variants", nargs="*", default=None, metavar="VARIANT",
                        help=f"variants to run, among {names}; 'all' for every one "
                             "(default: every goal checkpoint, oracle, scripted)")
    parser.add_argument("--train-data", type=Path, default=None,
                        help="training demos of mean_goal and nearest_demo; default: data/<task>_train")
    parser.add_argument("--baseline-demos", default=None, metavar="VARIANT",
                        help="fit mean_goal and nearest_demo on the training demos of this goal variant, or "
                             "'all' (every successful demo); default: the goal variant with the most demos")
    parser.add_argument("--mean-goal-iterations", type=int, default=MEAN_GOAL_ITERATIONS,
                        help="Adam steps of the mean-goal fit (cosine-decayed step size)")
    parser.add_argument("--servo-data", type=Path, default=None,
                        help="servo training records, for constant_push's mean action when the servo checkpoint "
                             "stores none; default: data/<task>_servo_train")
    parser.add_argument("--seeds", type=int, default=100, help="test configurations to run")
    parser.add_argument("--rotate-subsets", action="store_true",
                        help="the subsets of one training-set size take turns over the test configurations "
                             "(one episode per configuration and size; see rotation_plan)")
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Runs (or resumes) the evaluation."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.out = args.out or Path(f"results/{args.task}_closed_loop")
    args.test_data = args.test_data or Path(f"data/{args.task}_test")
    args.train_data = args.train_data or Path(f"data/{args.task}_train")
    args.servo_data = args.servo_data or Path(f"data/{args.task}_servo_train")
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(asctime)s %(levelname)s %(message)s")
    from defgoal_sys.data.dataset import DemoDataset
    from defgoal_sys.episode import run_learned_episode
    from defgoal_sys.nets.deformernet import ServoPipeline
    from defgoal_sys.nets.dense_predictor import GraspPipeline
    from defgoal_sys.nets.pipelines import checkpoint_path
    from defgoal_sys.nets.processor import GoalPredictorPipeline

    goal_models = _goal_variants(args.checkpoints, args.task)
    known = [*goal_models, *FIXED_VARIANTS]
    variants = list(dict.fromkeys(args.variants or [*goal_models, *DEFAULT_FIXED_VARIANTS]))
    if "all" in variants:
        variants = known
    unknown = sorted(set(variants) - set(known))
    if unknown:
        parser.error(f"--variants: expected names among {[*known, 'all']}, got {unknown}")
    if args.mean_goal_iterations < 0:
        parser.error(f"--mean-goal-iterations: expected >= 0, got {args.mean_goal_iterations}")
    scenario = load_scenario(task=args.task, overrides=parse_overrides(args.overrides or []))
    test = DemoDataset(args.test_data)
    test_seeds = [s for s in test.seeds if s >= TEST_SEED_OFFSET]
    seeds = test_seeds[: args.seeds]
    servo_path = checkpoint_path(args.task, "action", args.checkpoints)
    grasp_path = checkpoint_path(args.task, "grasp_point", args.checkpoints)
    goal_digests, servo_digests = {}, {}
    baselines = constant = None
    try:
        if any(variant in GOAL_BASELINES for variant in variants):
            baselines = BaselineGoals.from_training_data(args.train_data, goal_models, args.baseline_demos,
                                                         args.mean_goal_iterations)
            goal_digests.update({v: baselines.digest(v) for v in variants if v in GOAL_BASELINES})
        if "wrong_context" in variants:
            wrong_context_seed(test_seeds, test_seeds[0] if test_seeds else 0)
            goal_digests["wrong_context"] = _sha256_of(json.dumps(sorted(test_seeds)).encode())
        if "constant_push" in variants:
            constant = constant_push_policy(servo_path, args.servo_data)
            servo_digests["constant_push"] = constant.digest()
            LOGGER.info("constant_push: delta_p_W %s m (from %s)", constant.delta_p_W.round(5).tolist(),
                        constant.source)
    except EvaluationError as error:
        parser.error(str(error))
    args.out.mkdir(parents=True, exist_ok=True)
    episodes_path = args.out / "episodes.jsonl"
    fingerprints = variant_fingerprints(variants, goal_models, servo_path, grasp_path,
                                        goal_digests=goal_digests, servo_digests=servo_digests)
    # The scenario (with overrides) is part of what an episode ran: a changed one is stale too.
    scenario_digest = hashlib.sha256(scenario_to_yaml(scenario).encode()).hexdigest()
    # With the end-pose stage, its regressor file is a model of the loop as well.
    end_pose_digest = end_pose = None
    if scenario.servo.end_pose:
        end_pose_file = end_pose_model_path(scenario.servo.end_pose_model, args.checkpoints)
        try:
            end_pose = load_end_pose_regressor(scenario.servo, args.checkpoints)
        except EndPoseError as error:
            parser.error(f"servo.end_pose_model: {error}")
        end_pose_digest = file_sha256(end_pose_file)
    for variant, fingerprint in fingerprints.items():
        if variant != "scripted":
            fingerprint["scenario"] = scenario_digest
            if end_pose_digest is not None:
                fingerprint["end_pose"] = end_pose_digest
    done = _read_done(episodes_path, fingerprints, required=(REFERENCE_KEY,))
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
                   "diverged": False, "reason": "recorded demonstration", REFERENCE_KEY: None}
        else:
            inputs = {"goal_predictor": None, "servo": servo, "oracle_goal_W": None, "goal_source": None}
            extra: dict = {}
            if variant in goal_models:
                if variant not in goal_pipelines:
                    goal_pipelines[variant] = GoalPredictorPipeline.from_checkpoint(goal_models[variant])
                inputs["goal_predictor"] = goal_pipelines[variant]
            elif variant in GOAL_BASELINES:
                inputs.update(goal_predictor=baselines.predictor(variant), goal_source=variant)
            elif variant == "wrong_context":
                extra["goal_seed"] = wrong_context_seed(test_seeds, seed)
                inputs.update(oracle_goal_W=np.asarray(test.get(extra["goal_seed"]).final_object_cloud, np.float32),
                              goal_source=variant)
            else:  # oracle, constant_push
                inputs["oracle_goal_W"] = reference
            if variant == "constant_push":
                inputs["servo"] = constant
                extra["constant_action"] = {"delta_p_W_m": constant.delta_p_W.tolist(),
                                            "delta_R_W": constant.delta_R_W.tolist(), "source": constant.source}
            result, _, _ = run_learned_episode(scenario, seed, grasp_selector=grasp, reference_goal_W=reference,
                                               end_pose_regressor=end_pose, **inputs)
            row = {"variant": variant, **json.loads(result.to_json()), **extra}
        row["models"] = fingerprints[variant]
        _append(episodes_path, row)
        done[(variant, seed)] = row
    rows = list(done.values())
    metric, plot_name, ylabel, title = METRICS[args.task]
    summary = summarise(rows, variants, metric)
    pooled, pooled_names = pooled_rows(rows, variants)
    summary.update({name: value for name, value in summarise(pooled, pooled_names, metric).items()
                    if name not in summary})
    groups = {f"{size} (pooled)": members for size, members in _subset_groups(variants).items()}
    summary["ordering"] = ordering(summary, pooled_names, groups)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_rows, plot_names = (pooled, pooled_names) if args.rotate_subsets else (rows, variants)
    plot(plot_rows, plot_names, args.out / plot_name, ylabel=ylabel, title=title)
    plot(plot_rows, plot_names, args.out / "final_to_reference_violin.png",
         ylabel="final cloud to demonstrated shape\n(mean nearest-neighbour distance, mm)",
         title=title.replace(" on ", ": distance to the demonstrated shape on ", 1), key=REFERENCE_KEY, ylim=None)
    command = "wrapping" if isinstance(scenario.task, WrappingTask) else "retraction"
    print(json.dumps({"evaluate": command, "out": str(args.out), "summary": summary}))
    return 0
