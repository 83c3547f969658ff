"""DeformerNet and dense-predictor training arrays (defgoal_sys.data.servo_pairs).

The servo records carry the patch rigidly with the tool, so applying a sample's action to
its current cloud about the manipulation point must give exactly its goal cloud: that
pins down the pair, translation, rotation and manipulation-point conventions together.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from defgoal_sys.constants import (
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_SEEDS,
    BATCH_TRANSLATION,
)
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.record import DemoRecord
from defgoal_sys.data.servo_pairs import (
    ServoPairsError,
    grasp_training_arrays,
    pair_indices,
    servo_pairs_from_record,
    servo_training_arrays,
)
from defgoal_sys.nets.processor import downsample_cloud
from tests.train_eval_data import servo_record, write_goal_dataset, write_records, write_servo_dataset


def _with_extras(record: DemoRecord, extras: dict[str, np.ndarray], waypoints: int | None = None) -> DemoRecord:
    clouds = record.waypoint_clouds if waypoints is None else record.waypoint_clouds[:waypoints]
    return DemoRecord(task=record.task, seed=record.seed, initial_object_cloud=record.initial_object_cloud,
                      context_cloud=record.context_cloud, final_object_cloud=record.final_object_cloud,
                      waypoint_clouds=clouds, success=True, extras=extras)


def test_pairs_follow_the_rigid_tool_motion() -> None:
    record = servo_record(3, num_waypoints=5)
    arrays = servo_pairs_from_record(record, num_points=32)
    assert arrays[BATCH_CURRENT].shape == (10, 32, 3) and arrays[BATCH_ROTATION].shape == (10, 1, 3, 3)
    assert arrays[BATCH_MANIPULATION_POINT].shape == (10, 1, 3) and arrays[BATCH_TRANSLATION].shape == (10, 1, 3)
    assert (arrays[BATCH_SEEDS] == 3).all() and arrays[BATCH_CURRENT].dtype == np.float32
    poses = record.extras["recorded_tool_poses_W"].astype(np.float64)
    for sample, (i, j) in enumerate(pair_indices(5)):
        assert np.allclose(arrays[BATCH_MANIPULATION_POINT][sample, 0], poses[i, :3, 3], atol=1e-7)
        assert np.allclose(arrays[BATCH_TRANSLATION][sample, 0], poses[j, :3, 3] - poses[i, :3, 3], atol=1e-7)
        assert np.allclose(arrays[BATCH_ROTATION][sample, 0], poses[j, :3, :3] @ poses[i, :3, :3].T, atol=1e-6)
        assert np.array_equal(arrays[BATCH_CURRENT][sample], downsample_cloud(record.waypoint_clouds[i], 32))
        # The action, applied about the manipulation point, moves the current cloud onto the goal.
        rotation = arrays[BATCH_ROTATION][sample, 0].astype(np.float64)
        pivot = arrays[BATCH_MANIPULATION_POINT][sample, 0]
        moved = (arrays[BATCH_CURRENT][sample] - pivot) @ rotation.T + pivot + arrays[BATCH_TRANSLATION][sample, 0]
        assert np.abs(moved - arrays[BATCH_GOAL][sample]).max() < 1e-5


def test_pairs_to_the_last_waypoint_only() -> None:
    record = servo_record(3, num_waypoints=5)
    arrays = servo_pairs_from_record(record, num_points=32, max_pairs=2, both_directions=True, identity_pairs=3,
                                     to_last=True)
    poses = record.extras["recorded_tool_poses_W"].astype(np.float64)
    assert arrays[BATCH_CURRENT].shape == (4, 32, 3)
    for sample in range(4):
        assert np.array_equal(arrays[BATCH_CURRENT][sample], downsample_cloud(record.waypoint_clouds[sample], 32))
        assert np.array_equal(arrays[BATCH_GOAL][sample], downsample_cloud(record.waypoint_clouds[4], 32))
        assert np.allclose(arrays[BATCH_TRANSLATION][sample, 0], poses[4, :3, 3] - poses[sample, :3, 3], atol=1e-7)
    one = _with_extras(record, {"recorded_tool_poses_W": record.extras["recorded_tool_poses_W"][:1]}, waypoints=1)
    assert len(servo_pairs_from_record(one, to_last=True)[BATCH_SEEDS]) == 0


def test_pair_indices_all_and_capped() -> None:
    assert pair_indices(4).tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert pair_indices(1).shape == (0, 2) and pair_indices(0).shape == (0, 2)
    capped = pair_indices(10, max_pairs=7, seed=5)
    assert len(capped) == 7 and (capped[:, 0] < capped[:, 1]).all()
    assert np.array_equal(capped, pair_indices(10, max_pairs=7, seed=5))
    assert not np.array_equal(capped, pair_indices(10, max_pairs=7, seed=6))
    assert {tuple(row) for row in capped} <= {tuple(row) for row in pair_indices(10)}


def test_servo_training_arrays_concatenate_records(tmp_path: Path) -> None:
    dataset = DemoDataset(write_servo_dataset(tmp_path / "servo", [4, 9], num_waypoints=4))
    arrays = servo_training_arrays(dataset, num_points=16, max_pairs_per_record=5, pair_seed=1)
    assert arrays[BATCH_SEEDS].tolist() == [4] * 5 + [9] * 5 and arrays[BATCH_GOAL].shape == (10, 16, 3)
    with pytest.raises(ServoPairsError, match="unknown"):
        servo_training_arrays(dataset, [4, 5])
    with pytest.raises(ServoPairsError, match="expected at least one record"):
        servo_training_arrays(dataset, [])


@pytest.mark.parametrize(
    ("extras", "message"),
    [
        ({}, "expected extras\\['recorded_tool_poses_W'\\]"),
        ({"recorded_tool_poses_W": np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))}, "of shape \\(4, 4, 4\\)"),
        ({"recorded_tool_poses_W": np.tile(2 * np.eye(4, dtype=np.float32), (4, 1, 1))}, "expected rigid transforms"),
    ],
)
def test_malformed_tool_poses_are_refused(extras: dict, message: str) -> None:
    with pytest.raises(ServoPairsError, match=message):
        servo_pairs_from_record(_with_extras(servo_record(0), extras), num_points=16)


def test_records_without_pairs_give_a_clear_error(tmp_path: Path) -> None:
    single = _with_extras(servo_record(0), {"recorded_tool_poses_W": np.eye(4, dtype=np.float32)[None]}, waypoints=1)
    assert len(servo_pairs_from_record(single, num_points=16)[BATCH_SEEDS]) == 0
    write_records(tmp_path, "servo_retraction", "train", [single])
    with pytest.raises(ServoPairsError, match="expected at least one training sample, got 0"):
        servo_training_arrays(DemoDataset(tmp_path), num_points=16)


def test_grasp_training_arrays_from_demos(tmp_path: Path) -> None:
    dataset = DemoDataset(write_goal_dataset(tmp_path / "train", [2, 5, 7]))
    arrays = grasp_training_arrays(dataset, [7, 2], num_points=32)
    assert arrays[BATCH_SEEDS].tolist() == [7, 2]
    assert arrays[BATCH_CURRENT].shape == arrays[BATCH_GOAL].shape == (2, 32, 3)
    record = dataset.get(7)
    assert np.array_equal(arrays[BATCH_MANIPULATION_POINT][0, 0], record.extras["grasp_point_W"])
    assert np.array_equal(arrays[BATCH_CURRENT][0], downsample_cloud(record.initial_object_cloud, 32))
    assert np.array_equal(arrays[BATCH_GOAL][0], downsample_cloud(record.final_object_cloud, 32))
    with pytest.raises(ServoPairsError, match="unknown"):
        grasp_training_arrays(dataset, [3])
    no_grasp = DemoDataset(write_records(tmp_path / "no_grasp", "retraction", "train", [_with_extras(record, {})]))
    with pytest.raises(ServoPairsError, match="expected a finite \\(3,\\) extras\\['grasp_point_W'\\], got missing"):
        grasp_training_arrays(no_grasp, num_points=32)
