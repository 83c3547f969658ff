"""Demo files and the dataset reader: exact round trip, damaged/foreign files, arrays."""

from __future__ import annotations

import logging
from pathlib import Path

import h5py
import numpy as np
import pytest

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, BATCH_SEEDS
from defgoal_sys.data.atomic_io import JsonlAppender, atomic_write_bytes, read_jsonl
from defgoal_sys.data.dataset import (
    DEMOS_DIR,
    META_FILE,
    DatasetError,
    DatasetMeta,
    DemoDataset,
    UnknownSeedError,
    write_meta,
)
from defgoal_sys.data.hdf5_format import (
    DemoFileError,
    demo_file_name,
    encode_record,
    read_demo_file,
)
from defgoal_sys.data.record import DemoRecord
from tests.data.synthetic_demo import DEMO_FUNCTION, TASK, expected_record

BIG_CLOUDS = {"max_points": 1500}


def _make_dataset(root: Path, seeds: list[int], split: str = "train", **overrides: int) -> Path:
    """Writes meta.json and one demo file per seed (synthetic records)."""
    (root / DEMOS_DIR).mkdir(parents=True)
    write_meta(root, DatasetMeta(task=TASK, split=split, demo_function=DEMO_FUNCTION))
    for seed in seeds:
        record = expected_record(seed, overrides or None)
        atomic_write_bytes(root / DEMOS_DIR / demo_file_name(seed), encode_record(record, split))
    return root


def test_round_trip_is_exact(tmp_path: Path) -> None:
    seeds = [0, 1, 2, 3, 4, 5, 6]  # includes 0-waypoint demos and seed 3 (verdict false)
    _make_dataset(tmp_path, seeds, split="test")
    dataset = DemoDataset(tmp_path)
    assert dataset.seeds == seeds and len(dataset) == len(seeds) and dataset.split == "test"
    assert dataset.skipped == []
    waypoint_counts = set()
    for seed in seeds:
        back = dataset.get(seed)
        assert back.equals(expected_record(seed)), seed
        assert back.initial_object_cloud.dtype == np.float32
        assert back.extras["steps"].shape == ()
        waypoint_counts.add(back.num_waypoints)
    assert 0 in waypoint_counts and max(waypoint_counts) >= 2
    assert dataset.header(3).success is False and 3 not in dataset.successful_seeds
    assert [record.seed for record in dataset.iter_records()] == seeds


def test_round_trip_of_a_rich_record(tmp_path: Path) -> None:
    cloud = np.arange(30, dtype=np.float32).reshape(10, 3) * np.float32(1e-3)
    record = DemoRecord(
        task="retraction", seed=2**40, initial_object_cloud=cloud, context_cloud=cloud[:1],
        final_object_cloud=cloud[::-1].copy(), waypoint_clouds=[cloud[:4], cloud[4:], cloud],
        success_percentage=100.0, success=True,
        scene_params={"nested": {"list": [1, 2.5, None, True, "s"]}, "empty": {}},
        extras={"mask": np.array([True, False]), "tets": np.arange(12, dtype=np.int32)
                .reshape(3, 4), "empty": np.zeros((0, 3), np.float32), "ee_pose": np.eye(4)},
        units={"ee_pose": "m"},
    )
    path = tmp_path / demo_file_name(record.seed)
    atomic_write_bytes(path, encode_record(record, "train"))
    back, header = read_demo_file(path)
    assert back.equals(record)
    assert header.seed == 2**40 and header.split == "train" and header.task == "retraction"
    with pytest.raises(ValueError, match="split: expected one of"):
        encode_record(record, "validation")


def _write_foreign_hdf5(path: Path) -> None:
    with h5py.File(path, "w") as handle:
        handle.create_dataset("points", data=np.zeros((3, 3)))


def test_reader_skips_damaged_and_foreign_files_naming_them(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _make_dataset(tmp_path, [0, 1, 2, 4, 5, 6])
    demos = tmp_path / DEMOS_DIR
    good_bytes = (demos / demo_file_name(0)).read_bytes()
    bad = {
        demos / demo_file_name(20): b"this is not an HDF5 file",
        demos / demo_file_name(21): good_bytes[: len(good_bytes) // 2],  # truncated
        demos / "notes.txt": b"foreign",
        demos / f".{demo_file_name(23)}.999.tmp": good_bytes[:100],  # interrupted write
        tmp_path / "stray.bin": b"foreign",
    }
    for path, payload in bad.items():
        path.write_bytes(payload)
    _write_foreign_hdf5(demos / demo_file_name(22))
    with h5py.File(demos / demo_file_name(26), "w") as handle:  # a robomimic-style stranger
        handle.create_group("data/demo_26/obs").attrs["x"] = 1
        handle["data"].attrs["format"] = "robomimic"
    (demos / demo_file_name(24)).write_bytes((demos / demo_file_name(1)).read_bytes())
    other_task = DemoRecord(**{**_record_fields(expected_record(25)), "task": "wrapping"})
    (demos / demo_file_name(25)).write_bytes(encode_record(other_task, "train"))
    expected_skips = set(bad) | {demos / demo_file_name(s) for s in (22, 24, 25, 26)}

    with caplog.at_level(logging.WARNING):
        dataset = DemoDataset(tmp_path)
    assert dataset.seeds == [0, 1, 2, 4, 5, 6]
    assert {path for path, _ in dataset.skipped} == expected_skips
    warned = " ".join(r.getMessage() for r in caplog.records if r.levelno == logging.WARNING)
    for path in expected_skips:
        assert str(path) in warned, path
    reasons = dict(dataset.skipped)
    assert "file name says seed 24, content says 1" in reasons[demos / demo_file_name(24)]
    assert "task 'wrapping' differs" in reasons[demos / demo_file_name(25)]
    assert "expected a '/data' group" in reasons[demos / demo_file_name(22)]
    assert "expected format attribute" in reasons[demos / demo_file_name(26)]


def _record_fields(record: DemoRecord) -> dict[str, object]:
    names = DemoRecord.__dataclass_fields__
    return {name: getattr(record, name) for name in names}


def test_bit_rot_in_array_data_is_caught_on_read(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _make_dataset(tmp_path, [0, 1, 2])
    path = tmp_path / DEMOS_DIR / demo_file_name(1)
    raw = bytearray(path.read_bytes())
    offset = raw.find(expected_record(1).initial_object_cloud.tobytes())
    assert offset > 0
    raw[offset + 5] ^= 0x40
    path.write_bytes(bytes(raw))
    dataset = DemoDataset(tmp_path)
    assert dataset.seeds == [0, 1, 2]  # the header is intact
    with pytest.raises(DemoFileError, match=str(path)):
        dataset.get(1)
    with caplog.at_level(logging.WARNING):
        seeds = [record.seed for record in dataset.iter_records()]
    assert seeds == [0, 2]
    assert any(str(path) in record.getMessage() for record in caplog.records)


def test_damaged_meta_is_reported_and_demos_still_read(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _make_dataset(tmp_path, [0, 1])
    (tmp_path / META_FILE).write_text("{not json")
    with caplog.at_level(logging.WARNING):
        dataset = DemoDataset(tmp_path)
    assert dataset.meta is None and dataset.seeds == [0, 1]
    assert any(str(tmp_path / META_FILE) in r.getMessage() for r in caplog.records)
    with pytest.raises(DatasetError, match="expected an existing directory"):
        DemoDataset(tmp_path / "missing")


def test_goal_training_arrays(tmp_path: Path) -> None:
    seeds = [0, 1, 2, 4, 5]
    _make_dataset(tmp_path, seeds, **BIG_CLOUDS)
    dataset = DemoDataset(tmp_path)
    arrays = dataset.goal_training_arrays([5, 0, 2], num_points=512)
    assert arrays[BATCH_SEEDS].tolist() == [5, 0, 2] and arrays[BATCH_SEEDS].dtype == np.int64
    for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL):
        assert arrays[key].shape == (3, 512, 3) and arrays[key].dtype == np.float32
    again = dataset.goal_training_arrays([5, 0, 2], num_points=512)
    assert all(np.array_equal(arrays[key], again[key]) for key in arrays)
    for row, seed in enumerate([5, 0, 2]):
        source = expected_record(seed, BIG_CLOUDS)
        for key, cloud in ((BATCH_CURRENT, source.initial_object_cloud),
                           (BATCH_CONTEXT, source.context_cloud),
                           (BATCH_GOAL, source.final_object_cloud)):
            sampled = arrays[key][row]
            rows_in_source = {tuple(point) for point in cloud.tolist()}
            assert all(tuple(point) in rows_in_source for point in sampled.tolist())
            unique = np.unique(sampled, axis=0).shape[0]
            assert unique == min(512, np.unique(cloud, axis=0).shape[0]), (seed, key)


def test_goal_training_arrays_small_clouds_and_errors(tmp_path: Path) -> None:
    _make_dataset(tmp_path, [0, 1])
    dataset = DemoDataset(tmp_path)
    small = expected_record(0).context_cloud
    arrays = dataset.goal_training_arrays([0], num_points=small.shape[0] * 2 + 1)
    context = arrays[BATCH_CONTEXT][0]
    expected = small[np.arange(context.shape[0]) % small.shape[0]]
    assert np.array_equal(context, expected)  # every point kept, repeated cyclically
    assert dataset.goal_training_arrays()[BATCH_SEEDS].tolist() == [0, 1]
    with pytest.raises(UnknownSeedError, match=r"got 1 unknown: \[7\]"):
        dataset.goal_training_arrays([0, 7])
    with pytest.raises(DatasetError, match="num_points: expected >= 1, got 0"):
        dataset.goal_training_arrays([0], num_points=0)
    with pytest.raises(DatasetError, match="expected at least one seed"):
        dataset.goal_training_arrays([])
    with pytest.raises(UnknownSeedError):
        dataset.get(99)


def test_jsonl_log_survives_a_torn_last_line(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "rejected.jsonl"
    with JsonlAppender(path) as log:
        log.append({"seed": 1})
    with open(path, "ab") as handle:
        handle.write(b'{"seed": 2, "succ')  # a line torn by a power loss
    with JsonlAppender(path) as log:
        log.append({"seed": 3})
    with caplog.at_level(logging.WARNING):
        entries = read_jsonl(path)
    assert entries == [{"seed": 1}, {"seed": 3}]
    assert any(f"{path}:2" in record.getMessage() for record in caplog.records)
