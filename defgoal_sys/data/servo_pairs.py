"""Training arrays for DeformerNet (random-action servo records) and the dense predictor.

**DeformerNet** (:func:`servo_training_arrays`). A servo record (task
``servo_retraction``, written by
``defgoal_sys.data.demonstrations:run_servo_demonstration``) holds ``T`` waypoint
clouds; cloud ``i`` was taken with the tool tip at the world pose
``X_WT[i] = extras["recorded_tool_poses_W"][i]`` (``(T, 4, 4)``). Every ordered pair
``i < j`` is one sample (optionally also ``i > j``, the path walked back, and ``i = j``,
goal reached: :func:`pair_indices`):

* current cloud = waypoint cloud ``i``, goal cloud = waypoint cloud ``j`` (both resampled
  to ``num_points`` with the runtime rule, :func:`defgoal_sys.nets.processor.downsample_indices`);
* manipulation point = tool position ``p_i`` (the grasped point at cloud ``i``), metres;
* translation = ``p_j - p_i``, world frame, **metres** (the training loop converts to mm);
* rotation = ``R_j R_i^T``, world frame (``R_WT_next = rotation @ R_WT``).

**Dense predictor** (:func:`grasp_training_arrays`). From the retraction *demonstrations*:
current = initial object cloud, goal = final object cloud, grasp point =
``extras["grasp_point_W"]`` (``(3,)``, metres); the per-point labels are derived from the
grasp point by the training loop (its 50 nearest current points).

**Several arms** (the bimanual wrapping task, ``A = 2``): a servo record written by
``defgoal_sys.data.demonstrations:run_wrapping_servo_demonstration`` stores
``(T, A, 4, 4)`` tool poses (arm order of ``scene_params["arm_names"]``); each arm's
manipulation point, translation and rotation are formed as above from its own poses. A
wrapping demonstration stores
``extras["grasp_points_W"]`` ``(A, 3)``; the dense predictor's labels for two arms are its
4-class scheme (:func:`defgoal_sys.nets.dense_predictor.grasp_labels`).

Arrays are keyed by the :mod:`defgoal_sys.constants` batch keys; the arm axis ``A`` comes
from the records (1 for the retraction tasks).
"""

from __future__ import annotations

import logging
import numbers
from collections.abc import Iterable

import numpy as np

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_SEEDS,
    BATCH_TRANSLATION,
    SERVO_CLOUD_SIZE,
)
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.record import DemoRecord
from defgoal_sys.nets.processor import downsample_indices

_LOG = logging.getLogger(__name__)

TOOL_POSES_KEY = "recorded_tool_poses_W"
GRASP_POINT_KEY = "grasp_point_W"
GRASP_POINTS_KEY = "grasp_points_W"
# Tolerance on |R^T R - I| and on the homogeneous row of a stored (float32) tool pose.
POSE_TOLERANCE = 1e-3


class ServoPairsError(ValueError):
    """A servo or demo record cannot be turned into training arrays (expected vs got)."""


def _check_count(value: object, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ServoPairsError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise ServoPairsError(f"{name}: expected an int >= {minimum}, got {value}")
    return int(value)


def _project_to_rotation(matrices: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (SVD projection) of ``(..., 3, 3)`` float64 matrices."""
    u, _, vt = np.linalg.svd(matrices)
    det = np.linalg.det(u @ vt)
    u = u.copy()
    u[..., :, 2] *= det[..., None]
    return u @ vt


def tool_poses_of(record: DemoRecord) -> np.ndarray:
    """The validated tool poses of a servo record.

    Args:
        record: A servo record with ``T`` waypoint clouds.

    Returns:
        ``(T, 4, 4)`` float64 homogeneous world poses of the tool tip, or ``(T, A, 4, 4)``
        when the record stores several arms' poses; the rotation blocks are projected onto
        SO(3) (stored poses are float32).

    Raises:
        ServoPairsError: If the extra is missing, has a shape other than
            ``(num_waypoints, 4, 4)`` or ``(num_waypoints, A >= 1, 4, 4)``, or holds
            something that is not a rigid transform.
    """
    if TOOL_POSES_KEY not in record.extras:
        raise ServoPairsError(
            f"record seed {record.seed}: expected extras[{TOOL_POSES_KEY!r}] (servo data), got "
            f"extras {sorted(record.extras)}"
        )
    poses = np.asarray(record.extras[TOOL_POSES_KEY], dtype=np.float64)
    if poses.ndim == 4:
        expected = (record.num_waypoints, max(1, poses.shape[1]), 4, 4)
    else:
        expected = (record.num_waypoints, 4, 4)
    if poses.shape != expected:
        raise ServoPairsError(
            f"record seed {record.seed}: expected {TOOL_POSES_KEY} of shape {expected} (one pose "
            f"per waypoint cloud; several arms: (T, A, 4, 4)), got {poses.shape}"
        )
    rotations = poses[..., :3, :3]
    orthogonality = np.abs(np.swapaxes(rotations, -1, -2) @ rotations - np.eye(3)).max(initial=0.0)
    bottom = np.abs(poses[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(initial=0.0)
    if orthogonality > POSE_TOLERANCE or bottom > POSE_TOLERANCE or (np.linalg.det(rotations) <= 0).any():
        raise ServoPairsError(
            f"record seed {record.seed}: expected rigid transforms in {TOOL_POSES_KEY} "
            f"(|R^T R - I| and |last row - [0 0 0 1]| <= {POSE_TOLERANCE}, det R > 0), got "
            f"deviations {orthogonality:.3g} and {bottom:.3g}"
        )
    result = poses.copy()
    result[..., :3, :3] = _project_to_rotation(rotations)
    return result


def pair_indices(num_waypoints: int, max_pairs: int | None = None, seed: int = 0, *,
                 both_directions: bool = False, identity_pairs: int = 0) -> np.ndarray:
    """The ``(i, j)`` waypoint pairs used as samples.

    Args:
        num_waypoints: ``T >= 0``.
        max_pairs: Keep at most this many ``i != j`` pairs, drawn uniformly without
            replacement with ``numpy.random.default_rng(seed)``; ``None`` keeps them all.
        seed: Seed of the draws.
        both_directions: Also the pairs ``i > j`` (the path walked back: the servo must
            learn to return after going past a goal); else only ``i < j``.
        identity_pairs: Also this many pairs ``(i, i)`` (goal = current, label zero: the
            servo must learn to stop), drawn without replacement (at most ``T``).

    Returns:
        ``(P, 2)`` int64 array, rows sorted lexicographically.
    """
    count = _check_count(num_waypoints, "num_waypoints", 0)
    _check_count(identity_pairs, "identity_pairs", 0)
    first, second = np.triu_indices(count, k=1)
    if both_directions:
        first, second = np.concatenate([first, second]), np.concatenate([second, first])
    pairs = np.stack([first, second], axis=1).astype(np.int64)
    rng = np.random.default_rng(seed)
    if max_pairs is not None and len(pairs) > _check_count(max_pairs, "max_pairs", 1):
        pairs = pairs[rng.choice(len(pairs), size=max_pairs, replace=False)]
    if identity_pairs:
        same = rng.choice(count, size=min(identity_pairs, count), replace=False)
        pairs = np.concatenate([pairs, np.stack([same, same], axis=1).astype(np.int64)])
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _resampled(cloud: np.ndarray, num_points: int) -> np.ndarray:
    """``(M, 3)`` -> ``(num_points, 3)`` float32 by the runtime downsampling rule."""
    return np.ascontiguousarray(cloud[downsample_indices(cloud, num_points)], dtype=np.float32)


def servo_pairs_from_record(
    record: DemoRecord,
    *,
    num_points: int = SERVO_CLOUD_SIZE,
    max_pairs: int | None = None,
    pair_seed: int = 0,
    both_directions: bool = False,
    identity_pairs: int = 0,
    to_last: bool = False,
) -> dict[str, np.ndarray]:
    """DeformerNet samples of one servo record (see the module docstring).

    Args:
        record: Servo record with ``T`` waypoint clouds and ``extras[TOOL_POSES_KEY]``.
        num_points: Points per cloud ``N``.
        max_pairs: Cap on the pairs taken from this record (random subset), or ``None``.
        pair_seed: Seed of the pair draw (combined with the record's seed).
        both_directions, identity_pairs: As :func:`pair_indices`.
        to_last: Instead, every waypoint ``i < T - 1`` paired with the last one (a
            correction record's goal at the expert pose,
            :mod:`defgoal_sys.data.corrections`); ``max_pairs``, ``both_directions`` and
            ``identity_pairs`` are then not used.

    Returns:
        ``BATCH_CURRENT``/``BATCH_GOAL`` ``(P, N, 3)`` float32 m,
        ``BATCH_MANIPULATION_POINT`` ``(P, A, 3)`` float32 m, ``BATCH_TRANSLATION``
        ``(P, A, 3)`` float32 m, ``BATCH_ROTATION`` ``(P, A, 3, 3)`` float32 and
        ``BATCH_SEEDS`` ``(P,)`` int64 (the record's seed); ``P`` may be 0; ``A`` = 1 for
        ``(T, 4, 4)`` tool poses, else their arm count.

    Raises:
        ServoPairsError: On missing or malformed tool poses or a bad argument.
    """
    num_points = _check_count(num_points, "num_points", 1)
    poses = tool_poses_of(record)
    if poses.ndim == 3:
        poses = poses[:, None]  # (T, A = 1, 4, 4)
    num_arms = poses.shape[1]
    if to_last:
        count = record.num_waypoints
        pairs = np.stack([np.arange(count - 1), np.full(max(count - 1, 0), count - 1)], axis=1).astype(np.int64)
    else:
        pairs = pair_indices(record.num_waypoints, max_pairs, seed=_pair_seed(pair_seed, record.seed),
                             both_directions=both_directions, identity_pairs=identity_pairs)
    clouds = [_resampled(cloud, num_points) for cloud in record.waypoint_clouds]
    first, second = pairs[:, 0], pairs[:, 1]
    positions = poses[:, :, :3, 3]
    rotations = poses[:, :, :3, :3]
    relative = _project_to_rotation(rotations[second] @ np.swapaxes(rotations[first], -1, -2))
    empty_clouds = np.zeros((0, num_points, 3), np.float32)
    return {
        BATCH_CURRENT: np.stack([clouds[i] for i in first]) if len(pairs) else empty_clouds,
        BATCH_GOAL: np.stack([clouds[j] for j in second]) if len(pairs) else empty_clouds.copy(),
        BATCH_MANIPULATION_POINT: positions[first].astype(np.float32),
        BATCH_TRANSLATION: (positions[second] - positions[first]).astype(np.float32),
        BATCH_ROTATION: relative.reshape(-1, num_arms, 3, 3).astype(np.float32),
        BATCH_SEEDS: np.full(len(pairs), record.seed, dtype=np.int64),
    }


def _pair_seed(pair_seed: int, record_seed: int) -> int:
    """A per-record seed for the pair draw (stable, independent of record order)."""
    _check_count(pair_seed, "pair_seed", 0)
    return int(np.random.SeedSequence([pair_seed, record_seed]).generate_state(1)[0])


def _concatenate(parts: list[dict[str, np.ndarray]], what: str) -> dict[str, np.ndarray]:
    """Concatenates per-record sample dicts; raises if there are no samples at all."""
    total = sum(len(part[BATCH_SEEDS]) for part in parts)
    if total == 0:
        raise ServoPairsError(f"{what}: expected at least one training sample, got 0")
    arm_counts = sorted({part[BATCH_MANIPULATION_POINT].shape[1] for part in parts})
    if len(arm_counts) > 1:
        raise ServoPairsError(f"{what}: expected records with one arm count, got arm counts {arm_counts}")
    return {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}


def _chosen_seeds(dataset: DemoDataset, seeds: Iterable[int] | None) -> list[int]:
    chosen = list(dataset.seeds if seeds is None else seeds)
    if not chosen:
        raise ServoPairsError(f"{dataset.path}: expected at least one record, got none")
    unknown = [seed for seed in chosen if seed not in dataset]
    if unknown:
        raise ServoPairsError(f"seeds: expected seeds present in {dataset.path}, got unknown {unknown[:10]}")
    return chosen


def servo_training_arrays(
    dataset: DemoDataset,
    seeds: Iterable[int] | None = None,
    *,
    num_points: int = SERVO_CLOUD_SIZE,
    max_pairs_per_record: int | None = None,
    pair_seed: int = 0,
    both_directions: bool = False,
    identity_pairs: int = 0,
    to_last: bool = False,
) -> dict[str, np.ndarray]:
    """DeformerNet training arrays of several servo records (concatenated in seed order).

    Args:
        dataset: Servo dataset (e.g. ``data/servo_train``).
        seeds: Records to use (default: all readable ones).
        num_points: Points per cloud ``N`` (1024 shipped).
        max_pairs_per_record: Cap on the pairs per record, or ``None`` for all pairs.
        pair_seed: Seed of the per-record pair draws.
        both_directions, identity_pairs: Per record, as :func:`pair_indices`.
        to_last: Per record, as :func:`servo_pairs_from_record`.

    Returns:
        The keys of :func:`servo_pairs_from_record` with ``S`` = total pairs;
        ``BATCH_SEEDS`` gives each sample's record seed.

    Raises:
        ServoPairsError: If no seeds are given, a seed is unknown, a record is malformed
            or the records yield no pair (each needs >= 2 waypoint clouds).
    """
    parts = []
    for seed in _chosen_seeds(dataset, seeds):
        record = dataset.get(seed)
        if record.num_waypoints < 2:
            _LOG.warning("servo record %d has %d waypoint clouds: no pairs", seed, record.num_waypoints)
        parts.append(
            servo_pairs_from_record(
                record, num_points=num_points, max_pairs=max_pairs_per_record, pair_seed=pair_seed,
                both_directions=both_directions, identity_pairs=identity_pairs, to_last=to_last,
            )
        )
    return _concatenate(parts, f"servo records in {dataset.path}")


def forward_mean_translation_m(
    dataset: DemoDataset, seeds: Iterable[int] | None = None, *, max_pairs_per_record: int | None = None,
    pair_seed: int = 0,
) -> np.ndarray:
    """Mean tool translation ``(A, 3)`` (metres, world) of the forward pairs ``i < j`` of
    the records: the action a servo collapsed to one constant gives when trained on them
    (the constant-push baseline). Reads only the tool poses."""
    total, count = None, 0
    for seed in _chosen_seeds(dataset, seeds):
        record = dataset.get(seed)
        poses = tool_poses_of(record)
        positions = (poses[:, None] if poses.ndim == 3 else poses)[:, :, :3, 3].astype(np.float64)
        pairs = pair_indices(record.num_waypoints, max_pairs_per_record, seed=_pair_seed(pair_seed, record.seed))
        moves = positions[pairs[:, 1]] - positions[pairs[:, 0]]
        total = moves.sum(axis=0) if total is None else total + moves.sum(axis=0)
        count += len(pairs)
    if not count:
        raise ServoPairsError(f"servo records in {dataset.path}: expected at least one pair, got 0")
    return total / count


def grasp_training_arrays(
    dataset: DemoDataset, seeds: Iterable[int] | None = None, *, num_points: int = SERVO_CLOUD_SIZE
) -> dict[str, np.ndarray]:
    """Dense-predictor training arrays from demonstrations (see the module docstring).

    Args:
        dataset: Demonstration dataset (e.g. ``data/retraction_train``).
        seeds: Demos to use, in output order (default: all readable ones).
        num_points: Points per cloud ``N`` (1024 shipped).

    Returns:
        ``BATCH_CURRENT``/``BATCH_GOAL`` ``(S, N, 3)`` float32 m (initial and final
        clouds), ``BATCH_MANIPULATION_POINT`` ``(S, A, 3)`` float32 m (demonstrated grasp
        points: ``A`` = 1 from ``extras["grasp_point_W"]``, else from the ``(A, 3)``
        ``extras["grasp_points_W"]`` of a bimanual demo) and ``BATCH_SEEDS`` ``(S,)`` int64.

    Raises:
        ServoPairsError: If no seeds are given, a seed is unknown, a demo lacks a finite
            ``(3,)`` ``extras["grasp_point_W"]`` (or ``(A, 3)`` ``extras["grasp_points_W"]``),
            or the demos have different arm counts.
    """
    num_points = _check_count(num_points, "num_points", 1)
    current, goal, grasp = [], [], []
    chosen = _chosen_seeds(dataset, seeds)
    for seed in chosen:
        record = dataset.get(seed)
        point = record.extras.get(GRASP_POINT_KEY)
        points = record.extras.get(GRASP_POINTS_KEY)
        if point is None and points is not None:
            if np.ndim(points) != 2 or np.shape(points)[1:] != (3,) or len(points) < 1 or not np.isfinite(points).all():
                raise ServoPairsError(
                    f"demo seed {seed}: expected a finite (A, 3) extras[{GRASP_POINTS_KEY!r}], got shape "
                    f"{np.shape(points)}"
                )
            point = np.asarray(points, dtype=np.float32)
        elif point is None or np.shape(point) != (3,) or not np.isfinite(point).all():
            got = "missing" if point is None else f"shape {np.shape(point)}"
            raise ServoPairsError(
                f"demo seed {seed}: expected a finite (3,) extras[{GRASP_POINT_KEY!r}], got {got} "
                f"(several arms: a finite (A, 3) extras[{GRASP_POINTS_KEY!r}])"
            )
        current.append(_resampled(record.initial_object_cloud, num_points))
        goal.append(_resampled(record.final_object_cloud, num_points))
        grasp.append(np.asarray(point, dtype=np.float32).reshape(-1, 3))
    arm_counts = sorted({len(points) for points in grasp})
    if len(arm_counts) > 1:
        raise ServoPairsError(f"demos in {dataset.path}: expected one arm count, got arm counts {arm_counts}")
    return {
        BATCH_CURRENT: np.stack(current),
        BATCH_GOAL: np.stack(goal),
        BATCH_MANIPULATION_POINT: np.stack(grasp),
        BATCH_SEEDS: np.asarray(chosen, dtype=np.int64),
    }
