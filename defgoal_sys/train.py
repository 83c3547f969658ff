"""``python -m defgoal_sys.train {goal,servo,grasp} ...``: train the three networks.

* ``goal``: DefGoalNet on ``--demos`` demonstrations drawn from ``--data`` with
  :func:`defgoal_sys.data.split.subset_seeds` (``--subset-seed``); validation Chamfer
  (m^2 and mm) on other demos of the same training directory (never the test set).
* ``servo``: DeformerNet on every ``i < j`` waypoint pair of the servo records in
  ``--data`` (:mod:`defgoal_sys.data.servo_pairs`); validation on held-out records.
  ``--extra-data DIR`` (repeatable) adds every record of DIR to the training pairs only,
  e.g. on-policy correction records (``collect servo_correction``): by default each of
  their states paired with their last waypoint (``--extra-pairs to_last``);
  ``--extra-rotation hold`` labels their pairs with no rotation (the loop holds the tool's
  orientation, so their measured rotation offsets are tracking error, not an action).
* ``grasp``: the dense grasp predictor on ``--demos`` demonstrations (initial cloud,
  final cloud, demonstrated grasp point); validation on other demos.

Files written beside ``--out`` (e.g. ``models/checkpoints/retraction_defgoalnet_10_0.pt``):

* ``<out>``: the final checkpoint (weights, config, history, the seeds trained on; no
  optimizer state, so it stays small);
* ``<out stem>.json``: the resolved run: config, data directory, train/validation seeds,
  options, steps, final losses and validation metrics, history, wall seconds;
* ``<out stem>.log``: the log (appended; the same lines also go to stderr);
* while running: ``<out>.partial`` (checkpoint with optimizer and RNG state, written
  every ``--checkpoint-every`` steps) and ``<out>.partial.json`` (what the run is).
  ``--resume`` continues from them bit-exactly and refuses when the data or config
  differ; both are removed when the run finishes, unless ``--keep-training-state``
  (then ``--resume --steps M`` with a larger ``M`` extends the finished run).

Options worth knowing: ``--select-best`` ships the weights with the best validation
metric (for ``goal`` the mean-NN Chamfer mm, or the one ``--select-metric`` names; position
RMSE mm for ``servo``, grasp-point error mm for ``grasp``), checked every ``--val-every``
steps; ``--augment-yaw-copies K`` adds K copies of every training demo turned about the
vertical (``goal``, ``grasp``); ``--weights-dtype`` (default float16) halves the shipped
file.

Bad input (missing or empty dataset, ``--demos`` above what is available, a mismatching
resume) exits with status 2 and a one-line ``error: ...`` message on stderr. The last
stdout line is a JSON summary.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_SEEDS,
    CLOUD_SIZE,
    MANIPULATION_POINT_NEIGHBOURS,
    SERVO_CLOUD_SIZE,
)
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.servo_pairs import forward_mean_translation_m, grasp_training_arrays, servo_training_arrays
from defgoal_sys.data.split import check_train_seeds, subset_seeds
from defgoal_sys.nets.checkpoint import load_checkpoint, save_checkpoint
from defgoal_sys.nets.config import LR_SCHEDULES, compact_encoder_layers, scaled_encoder_layers
from defgoal_sys.nets.defgoalnet import DefGoalNetConfig
from defgoal_sys.nets.deformernet import DeformerNetConfig
from defgoal_sys.nets.dense_predictor import GRASP_MODES, DensePredictorConfig
from defgoal_sys.nets.servo_baselines import servo_baseline_errors
from defgoal_sys.nets.training import train_defgoalnet, train_deformernet, train_dense_predictor

_LOG = logging.getLogger("defgoal_sys.train")

# Validation set size: ceil(val_fraction * training size), clamped to this range and to
# what is available outside the training subset.
MIN_VALIDATION = 16
MAX_VALIDATION = 32
# Offset between --seed and the seed of the validation draw.
VALIDATION_SEED_OFFSET = 7919
# Extra keys of a training checkpoint that the final (shipped) checkpoint leaves out.
TRAINING_STATE_KEYS = ("optimizer", "generator_state")
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
# Validation metric (lower is better) that --select-best keeps the best checkpoint by.
SELECTION_METRIC = {
    "defgoalnet": "val_mean_nn_mm",
    "deformernet": "val_position_rmse_mm",
    "dense_predictor": "val_grasp_error_mm",
}
# Validation metrics ``goal --select-metric`` may select DefGoalNet weights by (all mm; see
# defgoal_sys.nets.training.goal_metrics).
GOAL_SELECTION_METRICS = ("val_mean_nn_mm", "val_emd_mm", "val_nn_plus_emd_mm")
# Offset between --seed and the seed of the yaw-augmentation angles.
AUGMENT_SEED_OFFSET = 104729


class TrainCliError(ValueError):
    """Invalid training request (bad argument, too few demos, mismatching resume)."""


# Step budgets when --steps is not given, sized for this project's shared 2-core machine
# with one torch thread (measured step times are in the training logs and summaries).


def default_goal_steps(demos: int) -> int:
    """DefGoalNet steps when ``--steps`` is not given: grows like sqrt of the demo count.

    10 demos -> 60, 100 -> 190, 1000 -> 400 (capped).
    """
    return int(min(400, round(19 * math.sqrt(demos))))


DEFAULT_SERVO_STEPS = 300
SERVO_ENCODERS = ("compact", "paper")
DEFAULT_GRASP_STEPS = 150


@dataclasses.dataclass(frozen=True)
class RunPaths:
    """Files of one training run, all beside the output checkpoint.

    Attributes:
        out: Final checkpoint.
        partial: Resumable training checkpoint (``<out>.partial``).
        partial_meta: What the partial run is (``<out>.partial.json``).
        summary: Resolved run (``<out stem>.json``).
        log: Log file (``<out stem>.log``).
        best: Best-so-far weights of a ``--select-best`` run (``<out>.best``).
    """

    out: Path
    partial: Path
    partial_meta: Path
    summary: Path
    log: Path
    best: Path

    @classmethod
    def from_out(cls, out: str | os.PathLike[str]) -> RunPaths:
        """Paths derived from the output checkpoint path."""
        out = Path(out)
        return cls(
            out=out,
            partial=out.with_name(out.name + ".partial"),
            partial_meta=out.with_name(out.name + ".partial.json"),
            summary=out.with_suffix(".json"),
            log=out.with_suffix(".log"),
            best=out.with_name(out.name + ".best"),
        )


@dataclasses.dataclass(frozen=True)
class PreparedRun:
    """Everything a command resolved before training starts.

    Attributes:
        kind: Checkpoint kind (``defgoalnet``, ``deformernet``, ``dense_predictor``).
        config: The network config.
        identity: What must match for ``--resume`` (data, seeds, config, data options).
        train: ``(resume_from, checkpoint_path, steps) -> (model, history)``.
        info: Extra plain data for the summary JSON (sample counts, ...).
        selection_metric: History key (lower is better) ``--select-best`` selects by;
            ``None``: the kind's :data:`SELECTION_METRIC`.
    """

    kind: str
    config: Any
    identity: dict[str, Any]
    train: Callable[[str | None, str, int], tuple[torch.nn.Module, list[dict[str, float]]]]
    info: dict[str, Any]
    selection_metric: str | None = None


def scaled_neighbours(num_points: int) -> int:
    """Points flagged / labelled around a manipulation or grasp point: the shipped 50 of
    1024 (about 5%) kept as a share for smaller clouds (tests), at least 1."""
    return max(1, min(MANIPULATION_POINT_NEIGHBOURS, round(MANIPULATION_POINT_NEIGHBOURS * num_points / SERVO_CLOUD_SIZE)))


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an int >= 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an int >= 0, got {value}")
    return value


def _fraction(text: str) -> float:
    value = float(text)
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite float > 0, got {value}")
    return value


def _widths(text: str) -> tuple[int, int, int]:
    try:
        widths = tuple(int(part) for part in text.split(","))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"expected three comma-separated ints, got {text!r}") from error
    if len(widths) != 3 or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"expected three positive comma-separated ints, got {text!r}")
    return widths


def _add_common(parser: argparse.ArgumentParser, num_points: int) -> None:
    """Options every command shares."""
    parser.add_argument("--data", type=Path, required=True, help="dataset directory")
    parser.add_argument("--out", type=Path, required=True, help="output checkpoint (.pt)")
    parser.add_argument("--steps", type=_positive_int, default=None, help="optimisation steps")
    parser.add_argument("--val-fraction", type=_fraction, default=0.2,
                        help="validation size as a fraction of the training size (0: none)")
    parser.add_argument("--resume", action="store_true", help="continue <out>.partial")
    parser.add_argument("--seed", type=_non_negative_int, default=0, help="init/batch-order seed")
    parser.add_argument("--batch-size", type=_positive_int, default=8)
    parser.add_argument("--lr", type=_positive_float, default=1e-3, help="Adam learning rate")
    parser.add_argument("--num-points", type=_positive_int, default=num_points,
                        help=f"points per cloud (default {num_points}; smaller for quick tests)")
    parser.add_argument("--log-every", type=_positive_int, default=10)
    parser.add_argument("--val-every", type=_positive_int, default=None,
                        help="steps between validations (default steps / 5)")
    parser.add_argument("--checkpoint-every", type=_positive_int, default=None,
                        help="steps between resumable checkpoints (default: --val-every)")
    parser.add_argument("--threads", type=_positive_int, default=1, help="torch threads")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    parser.add_argument("--select-best", action="store_true",
                        help="ship the weights with the best validation metric (checked every --val-every steps)")
    parser.add_argument("--keep-training-state", action="store_true",
                        help="keep <out>.partial after finishing, so --resume --steps M can extend the run")
    parser.add_argument("--weights-dtype", choices=("float16", "float32"), default="float16",
                        help="dtype of the weights in the final checkpoint (training is float32)")


def build_parser() -> argparse.ArgumentParser:
    """The ``goal`` / ``servo`` / ``grasp`` argument parser."""
    parser = argparse.ArgumentParser(prog="python -m defgoal_sys.train", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    goal = commands.add_parser("goal", help="train DefGoalNet")
    _add_common(goal, CLOUD_SIZE)
    goal.add_argument("--demos", type=_positive_int, required=True, help="training demos")
    goal.add_argument("--subset-seed", type=_non_negative_int, default=0)
    goal.add_argument("--emd-weight", type=float, default=1.0, help="loss = Chamfer + w * EMD")
    goal.add_argument("--lr-schedule", choices=LR_SCHEDULES, default="constant",
                      help="constant, or cosine decay to 1 %% of --lr over --steps")
    goal.add_argument("--no-decoder-norm", action="store_true",
                      help="decoder blocks Linear -> ReLU, without the per-sample GroupNorm(1, C)")
    goal.add_argument("--standardize-features", action="store_true",
                      help="standardise the encoders' vector per channel (statistics of training samples)")
    goal.add_argument("--select-metric", choices=GOAL_SELECTION_METRICS, default=SELECTION_METRIC["defgoalnet"],
                      help="validation metric --select-best keeps the weights of (mm; nn_plus_emd = mean NN + EMD)")
    _add_augmentation(goal)
    servo = commands.add_parser("servo", help="train DeformerNet")
    _add_common(servo, SERVO_CLOUD_SIZE)
    servo.add_argument("--records", type=_positive_int, default=None, help="servo records (default all)")
    servo.add_argument("--extra-data", type=Path, action="append", default=None, metavar="DIR",
                       help="more servo records for the training pairs only (repeatable), e.g. on-policy "
                            "correction records of collect servo_correction")
    servo.add_argument("--extra-pairs", choices=("to_last", "all"), default="to_last",
                       help="--extra-data pairs: to_last, every state with the record's last waypoint (a "
                            "correction record's goal at the expert pose); all, as --data's records")
    servo.add_argument("--extra-rotation", choices=("label", "hold"), default="label",
                       help="--extra-data rotation labels: label, the measured tool rotation between the two "
                            "poses; hold, the identity (the shipped loop holds the orientation)")
    servo.add_argument("--max-pairs-per-record", type=_positive_int, default=40)
    servo.add_argument("--rotation-weight", type=_positive_float, default=None,
                       help="loss = MSE(position, mm^2) + w * angle (rad); default: calibrated on the labels")
    servo.add_argument("--pair-directions", choices=("both", "forward"), default="both",
                       help="pairs i < j only (forward), or also i > j (the path walked back)")
    servo.add_argument("--identity-pairs", type=_non_negative_int, default=4,
                       help="pairs (i, i) per record: goal = current, label zero (default 4)")
    servo.add_argument("--encoder", choices=SERVO_ENCODERS, default="compact",
                       help="compact: narrow PointConv layers (N/2, N/8 centroids, k 16, widths "
                            "--encoder-widths), trainable on a CPU; paper: the paper's layers scaled to N")
    servo.add_argument("--encoder-widths", type=_widths, default=(32, 64, 128),
                       help="compact encoder: the three layers' widths, e.g. 32,64,128")
    servo.add_argument("--no-linear-skip", dest="linear_skip", action="store_false",
                       help="no fixed least-squares centroid map added to the translation (the head alone)")
    servo.add_argument("--patch-features", action="store_true",
                       help="add each arm's patch displacements (grasped points to their nearest goal points) "
                            "to the pair geometry (lower validation error, not a better closed loop: docs/servo.md)")
    goal.add_argument("--train-seeds-from", type=Path, default=None,
                      help="JSON of an earlier run (<out stem>.json): train on exactly its train_seeds")
    grasp = commands.add_parser("grasp", help="train the dense grasp predictor")
    _add_common(grasp, SERVO_CLOUD_SIZE)
    grasp.add_argument("--demos", type=_positive_int, required=True, help="training demos")
    grasp.add_argument("--subset-seed", type=_non_negative_int, default=0)
    grasp.add_argument("--grasp-selection", choices=GRASP_MODES, default="argmax",
                       help="how the pipeline reads each grasp point off the probabilities (stored in the "
                            "checkpoint; validation reports every mode, val_grasp_error_mm is this one's)")
    _add_augmentation(grasp)
    return parser


def _add_augmentation(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--augment-yaw-copies", type=_non_negative_int, default=0,
                        help="extra copies of every training demo rotated about the vertical (0: none)")
    parser.add_argument("--augment-yaw-deg", type=_positive_float, default=30.0,
                        help="yaw angles of the copies are uniform in [-deg, deg]")


# ------------------------------------------------------------------ data selection


def open_dataset(path: Path, option: str = "--data") -> DemoDataset:
    """Opens a dataset directory that must hold at least one readable demo.

    Args:
        path: The directory.
        option: The command-line option named in errors.

    Raises:
        TrainCliError: If the directory is missing or holds no readable demo.
    """
    if not path.is_dir():
        raise TrainCliError(f"{option}: expected an existing dataset directory, got {path} (no such directory)")
    dataset = DemoDataset(path)
    if len(dataset) == 0:
        raise TrainCliError(
            f"{option}: expected a dataset with at least one readable demo, got none in {path} "
            f"({len(dataset.skipped)} files skipped)"
        )
    return dataset


def training_pool(dataset: DemoDataset) -> list[int]:
    """Successful training seeds of a demo dataset (test seeds refused).

    Raises:
        TrainCliError: If there are no successful demos.
        SplitError: If the directory holds held-out test seeds.
    """
    pool = check_train_seeds(dataset.successful_seeds)
    if not pool:
        raise TrainCliError(f"--data: expected successful training demos in {dataset.path}, got none")
    return pool


def choose_training_seeds(pool: list[int], demos: int, subset_seed: int) -> list[int]:
    """The ``demos``-seed training subset (:func:`subset_seeds`).

    Raises:
        TrainCliError: If fewer than ``demos`` seeds are available.
    """
    if demos > len(pool):
        raise TrainCliError(f"--demos: expected <= {len(pool)} (successful demos available), got {demos}")
    return subset_seeds(pool, demos, subset_seed)


def validation_size(train_size: int, fraction: float, available: int) -> int:
    """``ceil(fraction * train_size)`` clamped to [MIN_VALIDATION, MAX_VALIDATION] and to
    ``available``; 0 when ``fraction`` is 0."""
    if fraction <= 0.0:
        return 0
    wanted = min(MAX_VALIDATION, max(MIN_VALIDATION, math.ceil(fraction * train_size)))
    return min(wanted, available)


def choose_validation_seeds(pool: list[int], train_seeds: list[int], fraction: float, seed: int) -> list[int]:
    """Validation demos from the same directory but outside the training subset.

    Returns:
        Sorted seeds (possibly empty, with a warning, when every demo is used for training).
    """
    taken = set(train_seeds)
    remaining = [s for s in pool if s not in taken]
    count = validation_size(len(train_seeds), fraction, len(remaining))
    if fraction > 0 and count == 0:
        _LOG.warning("no demos left outside the %d training demos: validation disabled", len(train_seeds))
    if count == 0:
        return []
    chosen = np.random.default_rng(seed + VALIDATION_SEED_OFFSET).choice(len(remaining), size=count, replace=False)
    return sorted(remaining[i] for i in chosen)


def yaw_rotations(angles_rad: np.ndarray) -> np.ndarray:
    """``(K,)`` angles -> ``(K, 3, 3)`` rotations about world z (the vertical)."""
    cos, sin = np.cos(angles_rad), np.sin(angles_rad)
    rotations = np.zeros((len(angles_rad), 3, 3))
    rotations[:, 0, 0], rotations[:, 0, 1], rotations[:, 1, 0], rotations[:, 1, 1] = cos, -sin, sin, cos
    rotations[:, 2, 2] = 1.0
    return rotations


def yaw_augmented(arrays: dict[str, np.ndarray], copies: int, max_deg: float, seed: int) -> dict[str, np.ndarray]:
    """The samples plus ``copies`` rotated copies of each, about the vertical through the
    sample's current-cloud centroid, by angles uniform in ``[-max_deg, max_deg]``.

    Gravity is along -z, so a scene turned about the vertical is again a physically valid
    demonstration (the kidney, tissue and target plane turn together); the task samples
    kidney and tissue yaw anyway. The fixed oblique camera would see a turned scene from a
    slightly different azimuth, so keep ``max_deg`` moderate.

    Args:
        arrays: ``(S, M, 3)`` clouds/points (every float key with a trailing 3) and
            ``BATCH_SEEDS`` ``(S,)``; ``BATCH_CURRENT`` sets each sample's centre.
        copies: Rotated copies per sample (0: ``arrays`` unchanged).
        max_deg: Largest yaw, degrees.
        seed: Seed of the angles.

    Returns:
        The same keys with ``S * (copies + 1)`` samples (originals first).
    """
    if copies == 0:
        return arrays
    count = len(arrays[BATCH_CURRENT])
    angles = np.random.default_rng(seed + AUGMENT_SEED_OFFSET).uniform(-1.0, 1.0, (copies, count)) * np.radians(max_deg)
    centre = arrays[BATCH_CURRENT].astype(np.float64).mean(axis=1, keepdims=True)  # (S, 1, 3)
    result = {key: [value] for key, value in arrays.items()}
    for copy_angles in angles:
        rotation = yaw_rotations(copy_angles)  # (S, 3, 3)
        for key, value in arrays.items():
            if key == BATCH_SEEDS:
                result[key].append(value)
                continue
            turned = np.einsum("sij,smj->smi", rotation, value.astype(np.float64) - centre) + centre
            result[key].append(turned.astype(value.dtype))
    return {key: np.concatenate(parts) for key, parts in result.items()}


def resumed_selection(args: argparse.Namespace, match: dict[str, Any], keys: tuple[str, ...],
                      available: Sequence[int]) -> dict[str, list[int]] | None:
    """The seeds a partial run was started with, when ``--resume`` continues it.

    The training directory may have grown since (collection running): a fresh draw would
    then pick other seeds, so a resumed run keeps the recorded ones.

    Args:
        args: Parsed arguments (``--resume``, ``--out``, ``--data``).
        match: Identity entries that must equal the recorded ones (e.g. ``demos``).
        keys: Identity entries holding seed lists (e.g. ``train_seeds``, ``val_seeds``).
        available: Seeds present in the dataset now.

    Returns:
        ``{key: seeds}``, or ``None`` when not resuming or the partial run differs (the
        mismatch is then reported by :func:`resume_state`).

    Raises:
        TrainCliError: If recorded seeds are no longer in the dataset.
    """
    paths = RunPaths.from_out(args.out)
    if not args.resume or not paths.partial_meta.is_file():
        return None
    stored = _read_partial_meta(paths)["identity"]
    wanted = {"command": args.command, "data_dir": str(args.data.resolve()), **match}
    if any(stored.get(key) != value for key, value in wanted.items()) or not all(isinstance(stored.get(k), list) for k in keys):
        return None
    present = set(available)
    missing = sorted({seed for key in keys for seed in stored[key] if seed not in present})
    if missing:
        raise TrainCliError(f"--resume: expected the recorded seeds in {args.data}, got {len(missing)} missing: {missing[:10]}")
    return {key: list(stored[key]) for key in keys}


def _schedule(args: argparse.Namespace, default_steps: int) -> dict[str, int]:
    steps = args.steps if args.steps is not None else default_steps
    val_every = args.val_every or max(1, steps // 5)
    return {
        "steps": steps,
        "log_every": min(args.log_every, steps),
        "val_every": val_every,
        "checkpoint_every": args.checkpoint_every or val_every,
    }


def _common_identity(args: argparse.Namespace, config: Any) -> dict[str, Any]:
    return {
        "command": args.command,
        "data_dir": str(args.data.resolve()),
        "config": config.to_dict(),
        "seed": args.seed,
        "val_fraction": args.val_fraction,
    }


def _train_call(function: Callable[..., Any], train: dict, val: dict | None, config: Any,
                schedule: dict[str, int], progress: bool, **options: Any) -> Callable[[str | None, str, int], Any]:
    def run(resume_from: str | None, checkpoint_path: str, steps: int) -> Any:
        return function(
            train, config, steps=steps, val_data=val, log_every=schedule["log_every"],
            val_every=schedule["val_every"], resume_from=resume_from, checkpoint_path=checkpoint_path,
            checkpoint_every=schedule["checkpoint_every"], progress=progress, **options,
        )

    return run


# ------------------------------------------------------------------ commands


def _augmentation_identity(args: argparse.Namespace) -> dict[str, Any]:
    copies = args.augment_yaw_copies
    return {"augment_yaw_copies": copies, "augment_yaw_deg": args.augment_yaw_deg if copies else None}


def _demo_selection(args: argparse.Namespace, dataset: DemoDataset) -> tuple[list[int], list[int], list[int]]:
    """``(train_seeds, val_seeds, pool)`` of ``goal``/``grasp``: the recorded ones when
    resuming, else a fresh subset draw plus validation demos outside it."""
    pool = training_pool(dataset)
    match = {"demos": args.demos, "subset_seed": args.subset_seed, "seed": args.seed, "val_fraction": args.val_fraction}
    resumed = resumed_selection(args, match, ("train_seeds", "val_seeds"), pool)
    if resumed is not None:
        return resumed["train_seeds"], resumed["val_seeds"], pool
    if getattr(args, "train_seeds_from", None) is not None:
        train_seeds = seeds_from_run(args.train_seeds_from, args.demos, pool)
    else:
        train_seeds = choose_training_seeds(pool, args.demos, args.subset_seed)
    return train_seeds, choose_validation_seeds(pool, train_seeds, args.val_fraction, args.seed), pool


def seeds_from_run(path: Path, demos: int, pool: list[int]) -> list[int]:
    """The ``train_seeds`` recorded in an earlier run's summary JSON.

    Raises:
        TrainCliError: If the file is unreadable, holds no ``train_seeds`` list, holds a
            number other than ``demos`` or seeds not among the successful demos.
    """
    try:
        seeds = json.loads(path.read_text(encoding="utf-8")).get("train_seeds")
    except (OSError, json.JSONDecodeError, AttributeError) as error:
        raise TrainCliError(f"--train-seeds-from: expected a readable run JSON, got {path}: {error}") from error
    if not isinstance(seeds, list) or len(seeds) != demos:
        got = f"{len(seeds)} seeds" if isinstance(seeds, list) else type(seeds).__name__
        raise TrainCliError(f"--train-seeds-from: expected a train_seeds list of --demos = {demos} seeds in {path}, got {got}")
    missing = sorted(set(seeds) - set(pool))
    if missing:
        raise TrainCliError(f"--train-seeds-from: expected seeds among the successful demos of the dataset, got missing {missing[:10]}")
    return sorted(check_train_seeds(seeds))


def prepare_goal(args: argparse.Namespace) -> tuple[PreparedRun, dict[str, int]]:
    """Data, config and training call of ``train goal``."""
    dataset = open_dataset(args.data)
    train_seeds, val_seeds, pool = _demo_selection(args, dataset)
    config = DefGoalNetConfig.for_num_points(
        args.num_points, batch_size=args.batch_size, learning_rate=args.lr,
        emd_weight=args.emd_weight, seed=args.seed, lr_schedule=args.lr_schedule,
        decoder_norm=not args.no_decoder_norm, standardize_features=args.standardize_features,
    )
    schedule = _schedule(args, default_goal_steps(args.demos))
    _LOG.info("goal: %d training demos %s, %d validation demos, %d steps",
              len(train_seeds), train_seeds[:12], len(val_seeds), schedule["steps"])
    train = dataset.goal_training_arrays(train_seeds, args.num_points)
    train = yaw_augmented(train, args.augment_yaw_copies, args.augment_yaw_deg, args.seed)
    val = dataset.goal_training_arrays(val_seeds, args.num_points) if val_seeds else None
    identity = _common_identity(args, config)
    identity.update(demos=args.demos, subset_seed=args.subset_seed, train_seeds=train_seeds, val_seeds=val_seeds,
                    train_seeds_from=None if args.train_seeds_from is None else str(args.train_seeds_from),
                    select_metric=args.select_metric, **_augmentation_identity(args))
    run = _train_call(train_defgoalnet, train, val, config, schedule, not args.no_progress)
    info = {"available_train_demos": len(pool), "train_samples": len(train[BATCH_SEEDS]), "val_samples": len(val_seeds)}
    return PreparedRun("defgoalnet", config, identity, run, info, selection_metric=args.select_metric), schedule


def split_records(seeds: list[int], fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Servo records -> (training, validation) records; validation is
    ``ceil(fraction * R)`` records (at least 1, at most ``R - 1``; none when ``R < 2``)."""
    if fraction <= 0.0 or len(seeds) < 2:
        return list(seeds), []
    count = min(len(seeds) - 1, max(1, math.ceil(fraction * len(seeds))))
    chosen = set(np.random.default_rng(seed + VALIDATION_SEED_OFFSET).choice(len(seeds), size=count, replace=False))
    val = [s for index, s in enumerate(seeds) if index in chosen]
    return [s for index, s in enumerate(seeds) if index not in chosen], val


def _record_selection(args: argparse.Namespace, dataset: DemoDataset) -> tuple[list[int], list[int]]:
    """``(train_records, val_records)`` of ``servo``: recorded ones when resuming."""
    seeds = dataset.seeds
    match = {"records": args.records, "seed": args.seed, "val_fraction": args.val_fraction}
    resumed = resumed_selection(args, match, ("train_records", "val_records"), seeds)
    if resumed is not None:
        return resumed["train_records"], resumed["val_records"]
    if args.records is not None:
        if args.records > len(seeds):
            raise TrainCliError(f"--records: expected <= {len(seeds)} (records available), got {args.records}")
        seeds = sorted(np.random.default_rng(args.seed).choice(seeds, size=args.records, replace=False).tolist())
    return split_records(seeds, args.val_fraction, args.seed)


def _data_num_arms(train: dict[str, np.ndarray], val: dict[str, np.ndarray] | None, command: str) -> int:
    """The arm count ``A`` of ``(S, A, 3)`` manipulation points (training and validation agree).

    Raises:
        TrainCliError: If validation has another arm count, or it is not 1 or 2.
    """
    num_arms = int(train[BATCH_MANIPULATION_POINT].shape[1])
    if val is not None and int(val[BATCH_MANIPULATION_POINT].shape[1]) != num_arms:
        raise TrainCliError(f"{command}: expected the validation data to have {num_arms} arm(s) like the "
                            f"training data, got {val[BATCH_MANIPULATION_POINT].shape[1]}")
    if num_arms not in (1, 2):
        raise TrainCliError(f"{command}: expected data with 1 or 2 arms, got {num_arms}")
    return num_arms


def servo_validation_pairs(val: dict[str, np.ndarray], seed: int) -> dict[str, np.ndarray]:
    """At most ``8 * MAX_VALIDATION`` of ``train servo``'s validation pairs, drawn with ``seed``
    (kept in their order); all of them when there are no more."""
    count = len(val[BATCH_SEEDS])
    if count <= 8 * MAX_VALIDATION:
        return val
    keep = np.sort(np.random.default_rng(seed).choice(count, 8 * MAX_VALIDATION, replace=False))
    return {key: value[keep] for key, value in val.items()}


def extra_servo_arrays(dataset: DemoDataset, pairs: dict[str, Any], extra_pairs: str,
                       extra_rotation: str) -> dict[str, np.ndarray]:
    """The training arrays of one ``--extra-data`` dataset.

    Args:
        dataset: Servo or correction records.
        pairs: Keyword arguments of :func:`servo_training_arrays` (points, pair caps, seed).
        extra_pairs: ``to_last`` (every state with the last waypoint) or ``all``.
        extra_rotation: ``label`` (the measured rotation between the poses) or ``hold``
            (every rotation label the identity).

    Returns:
        The arrays of :func:`servo_training_arrays`.
    """
    arrays = servo_training_arrays(dataset, None, **pairs, to_last=extra_pairs == "to_last")
    if extra_rotation == "hold":
        rotation = arrays[BATCH_ROTATION]
        arrays[BATCH_ROTATION] = np.broadcast_to(np.eye(3, dtype=rotation.dtype), rotation.shape).copy()
    return arrays


def prepare_servo(args: argparse.Namespace) -> tuple[PreparedRun, dict[str, int]]:
    """Data, config and training call of ``train servo``."""
    dataset = open_dataset(args.data)
    train_records, val_records = _record_selection(args, dataset)
    neighbours = scaled_neighbours(args.num_points)
    pairs = {"num_points": args.num_points, "max_pairs_per_record": args.max_pairs_per_record, "pair_seed": args.seed,
             "both_directions": args.pair_directions == "both", "identity_pairs": args.identity_pairs}
    train = servo_training_arrays(dataset, train_records, **pairs)
    val = servo_training_arrays(dataset, val_records, **pairs) if val_records else None
    extra_records, extra_samples = {}, 0
    for path in args.extra_data or []:
        extra = open_dataset(path, "--extra-data")
        arrays = extra_servo_arrays(extra, pairs, args.extra_pairs, args.extra_rotation)
        if arrays[BATCH_MANIPULATION_POINT].shape[1:] != train[BATCH_MANIPULATION_POINT].shape[1:]:
            raise TrainCliError(f"--extra-data {path}: expected records with {train[BATCH_MANIPULATION_POINT].shape[1]} "
                                f"arm(s) as in --data, got {arrays[BATCH_MANIPULATION_POINT].shape[1]}")
        train = {key: np.concatenate([value, arrays[key]]) for key, value in train.items()}
        extra_records[str(path)] = sorted(int(seed) for seed in extra.seeds)
        extra_samples += len(arrays[BATCH_SEEDS])
    # The arm count comes from the data: (P, A, 3) manipulation points (wrapping: A = 2).
    layers = (compact_encoder_layers(args.num_points, args.encoder_widths) if args.encoder == "compact"
              else scaled_encoder_layers(args.num_points))
    config = DeformerNetConfig(
        num_points=args.num_points, encoder_layers=layers, batch_size=args.batch_size, learning_rate=args.lr,
        seed=args.seed, manipulation_neighbours=neighbours, rotation_weight=args.rotation_weight,
        num_arms=_data_num_arms(train, val, "servo"), linear_skip=args.linear_skip,
        patch_features=args.patch_features,
    )
    if val is not None:
        val = servo_validation_pairs(val, args.seed)
    schedule = _schedule(args, DEFAULT_SERVO_STEPS)
    _LOG.info("servo: %d records (%d pairs) for training, %d records (%d pairs) for validation, %d steps",
              len(train_records), len(train[BATCH_SEEDS]), len(val_records),
              0 if val is None else len(val[BATCH_SEEDS]), schedule["steps"])
    identity = _common_identity(args, config)
    identity.update(records=args.records, train_records=train_records, val_records=val_records,
                    extra_records=extra_records, extra_pairs=args.extra_pairs if extra_records else None,
                    extra_rotation=args.extra_rotation if extra_records else None, **pairs)
    # The constant-push baseline: the mean tool motion of the forward pairs i < j (with
    # pairs walked back the mean of all labels is near zero).
    forward_mean = forward_mean_translation_m(dataset, train_records, max_pairs_per_record=args.max_pairs_per_record,
                                              pair_seed=args.seed).tolist()
    run = _train_call(train_deformernet, train, val, config, schedule, not args.no_progress,
                      extra={"label_mean_translation_m": forward_mean})
    info = {"available_records": len(dataset.seeds), "train_samples": int(len(train[BATCH_SEEDS])),
            "val_samples": 0 if val is None else int(len(val[BATCH_SEEDS])),
            "label_mean_translation_m": forward_mean, "extra_train_samples": extra_samples}
    if val is not None:
        info["baselines"] = servo_baseline_errors(train, val)
        _LOG.info("servo baselines on the validation pairs: %s", info["baselines"])
    return PreparedRun("deformernet", config, identity, run, info), schedule


def prepare_grasp(args: argparse.Namespace) -> tuple[PreparedRun, dict[str, int]]:
    """Data, config and training call of ``train grasp``."""
    dataset = open_dataset(args.data)
    train_seeds, val_seeds, pool = _demo_selection(args, dataset)
    neighbours = scaled_neighbours(args.num_points)
    schedule = _schedule(args, DEFAULT_GRASP_STEPS)
    _LOG.info("grasp: %d training demos, %d validation demos, %d steps",
              len(train_seeds), len(val_seeds), schedule["steps"])
    train = grasp_training_arrays(dataset, train_seeds, num_points=args.num_points)
    train = yaw_augmented(train, args.augment_yaw_copies, args.augment_yaw_deg, args.seed)
    val = grasp_training_arrays(dataset, val_seeds, num_points=args.num_points) if val_seeds else None
    # The arm count comes from the demos' grasp points (wrapping: 2, 4-class labels).
    config = DensePredictorConfig.for_num_points(
        args.num_points, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed,
        grasp_neighbours=neighbours, num_arms=_data_num_arms(train, val, "grasp"),
        grasp_selection=args.grasp_selection,
    )
    identity = _common_identity(args, config)
    identity.update(demos=args.demos, subset_seed=args.subset_seed, train_seeds=train_seeds, val_seeds=val_seeds,
                    **_augmentation_identity(args))
    run = _train_call(train_dense_predictor, train, val, config, schedule, not args.no_progress)
    info = {"available_train_demos": len(pool), "train_samples": len(train[BATCH_SEEDS]), "val_samples": len(val_seeds)}
    return PreparedRun("dense_predictor", config, identity, run, info), schedule


COMMANDS: dict[str, Callable[[argparse.Namespace], tuple[PreparedRun, dict[str, int]]]] = {
    "goal": prepare_goal,
    "servo": prepare_servo,
    "grasp": prepare_grasp,
}


# ------------------------------------------------------------------ run, resume, outputs


def _write_json(path: Path, value: Any) -> None:
    """Writes JSON atomically (temporary sibling + ``os.replace``)."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    temporary.write_text(json.dumps(value, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(temporary, path)


def _read_partial_meta(paths: RunPaths) -> dict[str, Any]:
    try:
        meta = json.loads(paths.partial_meta.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise TrainCliError(f"--resume: expected a readable {paths.partial_meta}, got {error}") from error
    if not isinstance(meta, dict) or "identity" not in meta:
        raise TrainCliError(f"--resume: expected a run description in {paths.partial_meta}, got {type(meta).__name__}")
    return meta


def resume_state(paths: RunPaths, identity: dict[str, Any], resume: bool) -> tuple[str | None, float]:
    """Where to resume from and the wall seconds already spent.

    Returns:
        ``(resume_from, previous_wall_s)``: the partial checkpoint (or ``None`` for a fresh
        run) and the wall seconds of earlier segments up to their last checkpoint.

    Raises:
        TrainCliError: If ``resume`` but no partial run exists, or it was a different run.
    """
    if not resume:
        if paths.partial.exists():
            _LOG.warning("starting afresh: %s exists but --resume was not given", paths.partial)
        return None, 0.0
    if not paths.partial.is_file() or not paths.partial_meta.is_file():
        done = " (that run finished: the checkpoint exists)" if paths.out.is_file() else ""
        raise TrainCliError(f"--resume: expected a partial run at {paths.partial}, got none{done}")
    meta = _read_partial_meta(paths)
    stored = meta["identity"]
    differences = sorted(key for key in set(stored) | set(identity) if stored.get(key) != identity.get(key))
    if differences:
        raise TrainCliError(
            f"--resume: expected the same run as {paths.partial_meta}, got different {differences}"
        )
    last_segment = max(0.0, paths.partial.stat().st_mtime - float(meta.get("segment_started_unix", time.time())))
    return str(paths.partial), float(meta.get("previous_wall_s", 0.0)) + last_segment


def _final_metrics(history: list[dict[str, float]]) -> tuple[dict[str, float], dict[str, float]]:
    """Last training-loss entry and last validation entry of the history."""
    losses = next((e for e in reversed(history) if any(k.startswith("train_") for k in e)), {})
    val = next((e for e in reversed(history) if any(k.startswith("val_") for k in e)), {})
    return ({k: v for k, v in losses.items() if k.startswith("train_")},
            {k: v for k, v in val.items() if k.startswith("val_")})


def _step_of(checkpoint: str | None, kind: str) -> int:
    return 0 if checkpoint is None else int(load_checkpoint(checkpoint, kind)[2]["step"])


def _read_best(paths: RunPaths, kind: str, resumed: bool) -> dict[str, Any] | None:
    """Best-so-far of a resumed ``--select-best`` run (``None`` for a fresh run)."""
    if not resumed or not paths.best.is_file():
        return None
    _, _, extra = load_checkpoint(paths.best, kind)
    return {"step": int(extra["step"]), "metric": extra["selection_metric"], "value": float(extra["selection_value"])}


def train_with_selection(prepared: PreparedRun, schedule: dict[str, int], paths: RunPaths,
                         resume_from: str | None, select_best: bool) -> tuple[torch.nn.Module, list, dict | None]:
    """Trains to ``schedule["steps"]``; with ``select_best``, in segments of ``val_every``
    steps (each resuming the partial checkpoint, so the weights are those of one
    uninterrupted run), keeping the weights of the best validation metric in
    ``<out>.best``.

    Returns:
        ``(model, history, best)``: the model to ship (the best one when selecting) and
        ``best = {"step", "metric", "value"}`` or ``None``.
    """
    metric = prepared.selection_metric or SELECTION_METRIC[prepared.kind]
    if not select_best or not prepared.info.get("val_samples"):
        model, history = prepared.train(resume_from, str(paths.partial), schedule["steps"])
        return model, history, None
    best = _read_best(paths, prepared.kind, resume_from is not None)
    start = _step_of(resume_from, prepared.kind)
    ends = [end for end in range(schedule["val_every"], schedule["steps"], schedule["val_every"]) if end > start]
    model, history = None, []
    for end in [*ends, schedule["steps"]]:
        model, history = prepared.train(resume_from, str(paths.partial), end)
        resume_from = str(paths.partial)
        value = history[-1].get(metric) if history else None
        if value is not None and (best is None or value < best["value"]):
            best = {"step": end, "metric": metric, "value": float(value)}
            save_checkpoint(paths.best, model, prepared.config,
                            extra={"step": end, "selection_metric": metric, "selection_value": float(value)})
            _LOG.info("best %s so far: %.6g at step %d", metric, value, end)
    if best is not None:
        model, _, _ = load_checkpoint(paths.best, prepared.kind)
    return model, history, best


def save_final_checkpoint(paths: RunPaths, prepared: PreparedRun, model: torch.nn.Module, weights_dtype: str,
                          best: dict[str, Any] | None = None) -> int:
    """Writes the shipped checkpoint: the partial's extras minus optimizer/RNG state, plus
    the seeds trained on, with floating-point weights stored as ``weights_dtype``
    (``float16`` halves the file; ``load_checkpoint`` casts them back into the float32
    model). Returns the file size in bytes."""
    _, _, extra = load_checkpoint(paths.partial, prepared.kind)
    slim = {key: value for key, value in extra.items() if key not in TRAINING_STATE_KEYS}
    slim["identity"] = prepared.identity
    slim["stored_weights_dtype"] = weights_dtype
    slim["trained_steps"] = slim.get("step")
    if best is not None:
        slim.update(step=best["step"], selected_by=best)
    stored = copy.deepcopy(model).to(getattr(torch, weights_dtype))
    save_checkpoint(paths.out, stored, prepared.config, extra=slim)
    return paths.out.stat().st_size


def execute(args: argparse.Namespace, paths: RunPaths) -> dict[str, Any]:
    """Prepares, trains (fresh or resumed), writes the final checkpoint and summary JSON."""
    prepared, schedule = COMMANDS[args.command](args)
    resume_from, previous_wall_s = resume_state(paths, prepared.identity, args.resume)
    started = time.time()
    _write_json(paths.partial_meta, {"identity": prepared.identity, "previous_wall_s": previous_wall_s,
                                     "segment_started_unix": started})
    model, history, best = train_with_selection(prepared, schedule, paths, resume_from, args.select_best)
    wall_s = previous_wall_s + (time.time() - started)
    size = save_final_checkpoint(paths, prepared, model, args.weights_dtype, best)
    losses, validation = _final_metrics(history)
    summary = {
        "kind": prepared.kind, "checkpoint": str(paths.out), "checkpoint_bytes": size,
        **prepared.identity, **prepared.info, **schedule,
        "batch_size": args.batch_size, "learning_rate": args.lr, "torch_threads": torch.get_num_threads(),
        "resumed": resume_from is not None, "final_losses": losses, "final_validation": validation,
        "selected": best,
        "history": history, "wall_seconds": wall_s, "torch_version": torch.__version__,
    }
    _write_json(paths.summary, summary)
    if args.keep_training_state:
        _write_json(paths.partial_meta, {"identity": prepared.identity, "previous_wall_s": wall_s,
                                         "segment_started_unix": paths.partial.stat().st_mtime})
    else:
        for leftover in (paths.partial, paths.partial_meta, paths.best):
            leftover.unlink(missing_ok=True)
    _LOG.info("wrote %s (%d bytes) and %s in %.1f s", paths.out, size, paths.summary, wall_s)
    keys = ("kind", "checkpoint", "steps", "final_losses", "final_validation", "selected", "wall_seconds")
    return {key: summary[key] for key in keys}


def _attach_logging(log_path: Path) -> list[logging.Handler]:
    """Logs INFO and above to stderr and to ``log_path`` (appended)."""
    formatter = logging.Formatter(LOG_FORMAT)
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr), logging.FileHandler(log_path, encoding="utf-8")]
    root = logging.getLogger()
    root.setLevel(logging.INFO)
    for handler in handlers:
        handler.setFormatter(formatter)
        root.addHandler(handler)
    return handlers


def main(argv: Sequence[str] | None = None) -> int:
    """Runs one training command; returns the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    paths = RunPaths.from_out(args.out)
    if not paths.out.parent.is_dir():
        try:
            paths.out.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            print(f"error: --out: expected a writable folder, got {error}", file=sys.stderr)
            return 2
    torch.set_num_threads(args.threads)
    handlers = _attach_logging(paths.log)
    try:
        _LOG.info("train %s: %s", args.command, " ".join(sys.argv if argv is None else list(argv)))
        result = execute(args, paths)
    except ValueError as error:
        _LOG.error("error: %s", error)
        return 2
    finally:
        for handler in handlers:
            logging.getLogger().removeHandler(handler)
            handler.close()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
