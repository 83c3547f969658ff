"""Tiny on-disk datasets for the training-CLI and goal-evaluation tests.

Written with the real writer API (``write_meta`` + ``encode_record`` +
``atomic_write_bytes``) and read back by the real ``DemoDataset``. The clouds are
synthetic but the goal depends on the context, so a model (or the nearest-neighbour
baseline) can beat the mean-goal baseline:

* current cloud: a flat ``8 x 6 cm`` tissue patch at a random centre (z = 0);
* context cloud: a blob 6 cm from the patch centre in a random direction ``theta``;
* goal cloud: the patch moved 3 cm towards the blob and lifted by 1-3 cm (both set by
  ``theta``), i.e. the demonstrated motion is a function of the context.

Servo records (task ``servo_retraction``) move the patch rigidly with the tool: cloud
``i`` is the initial patch transformed by the tool motion ``X_WT[i] X_WT[0]^-1``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from defgoal_sys.data.atomic_io import atomic_write_bytes
from defgoal_sys.data.dataset import DEMOS_DIR, DatasetMeta, write_meta
from defgoal_sys.data.hdf5_format import demo_file_name, encode_record
from defgoal_sys.data.record import DemoRecord

DEMO_FUNCTION = "tests.train_eval_data:unused"
PATCH_POINTS = 60
CONTEXT_POINTS = 40


def _patch(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    """``(PATCH_POINTS, 3)`` float64 points of a jittered flat patch around ``centre``."""
    grid = np.stack(np.meshgrid(np.linspace(-0.04, 0.04, 10), np.linspace(-0.03, 0.03, 6)), -1).reshape(-1, 2)
    points = np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)
    return centre + points + 0.001 * rng.standard_normal(points.shape)


def goal_record(seed: int, *, success: bool = True) -> DemoRecord:
    """A retraction-like demo whose goal is a function of the context (module docstring).

    Args:
        seed: Demo seed (fixes every random draw).
        success: The stored demonstrator verdict.

    Returns:
        A :class:`DemoRecord` with ``(60, 3)`` current/goal and ``(40, 3)`` context clouds
        (float32 m), two waypoint clouds and ``extras["grasp_point_W"]`` ``(3,)``.
    """
    rng = np.random.default_rng([seed, 17])
    centre = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    theta = rng.uniform(0.0, 2.0 * np.pi)
    direction = np.array([np.cos(theta), np.sin(theta), 0.0])
    current = _patch(rng, centre)
    context = centre + 0.06 * direction + np.array([0.0, 0.0, -0.01]) + 0.01 * rng.standard_normal((CONTEXT_POINTS, 3))
    lift = 0.02 + 0.01 * np.sin(theta)
    goal = current + 0.03 * direction + np.array([0.0, 0.0, lift])
    waypoints = tuple((current + f * (goal - current)).astype(np.float32) for f in (0.33, 0.66))
    grasp = current[int(np.argmax(-(current - centre) @ direction))]
    return DemoRecord(
        task="retraction", seed=seed, initial_object_cloud=current.astype(np.float32),
        context_cloud=context.astype(np.float32), final_object_cloud=goal.astype(np.float32),
        waypoint_clouds=waypoints, success_percentage=95.0 if success else 40.0, success=success,
        scene_params={"theta_rad": float(theta)}, extras={"grasp_point_W": grasp.astype(np.float32)},
    )


def write_records(root: Path, task: str, split: str, records: list[DemoRecord]) -> Path:
    """Writes ``meta.json`` and one demo file per record into ``root``; returns ``root``."""
    (root / DEMOS_DIR).mkdir(parents=True, exist_ok=True)
    write_meta(root, DatasetMeta(task=task, split=split, demo_function=DEMO_FUNCTION))
    for record in records:
        atomic_write_bytes(root / DEMOS_DIR / demo_file_name(record.seed), encode_record(record, split))
    return root


def write_goal_dataset(root: Path, seeds: list[int], split: str = "train", failed: tuple[int, ...] = ()) -> Path:
    """Writes a retraction-like dataset directory with one demo per seed.

    Args:
        root: Directory to create.
        seeds: Demo seeds (test seeds >= 1,000,000 for ``split="test"``).
        split: ``"train"`` or ``"test"``.
        failed: Seeds stored with ``success=False``.

    Returns:
        ``root``.
    """
    return write_records(root, "retraction", split, [goal_record(s, success=s not in failed) for s in seeds])


def rotation_z(angle: float) -> np.ndarray:
    """``(3, 3)`` rotation about world z by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def servo_record(seed: int, num_waypoints: int = 4) -> DemoRecord:
    """A servo record: the patch carried rigidly by a random tool path.

    Returns:
        A record with ``num_waypoints`` ``(60, 3)`` waypoint clouds and
        ``extras["recorded_tool_poses_W"]`` ``(T, 4, 4)`` float32 world poses.
    """
    rng = np.random.default_rng([seed, 29])
    patch = _patch(rng, np.zeros(3))
    poses, clouds = [], []
    position, angle = np.array([0.04, 0.0, 0.0]), 0.0
    for _ in range(num_waypoints):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation_z(angle), position
        poses.append(pose)
        motion = pose @ np.linalg.inv(poses[0])
        clouds.append((patch @ motion[:3, :3].T + motion[:3, 3]).astype(np.float32))
        position = position + rng.uniform(-0.01, 0.01, 3)
        angle += rng.uniform(-0.2, 0.2)
    return DemoRecord(
        task="servo_retraction", seed=seed, initial_object_cloud=clouds[0], context_cloud=clouds[0][:5],
        final_object_cloud=clouds[-1], waypoint_clouds=tuple(clouds), success_percentage=50.0, success=True,
        extras={"recorded_tool_poses_W": np.stack(poses).astype(np.float32),
                "grasp_point_W": poses[0][:3, 3].astype(np.float32)},
    )


def write_servo_dataset(root: Path, seeds: list[int], num_waypoints: int = 4) -> Path:
    """Writes a servo dataset directory (task ``servo_retraction``, split ``train``)."""
    return write_records(root, "servo_retraction", "train", [servo_record(s, num_waypoints) for s in seeds])
