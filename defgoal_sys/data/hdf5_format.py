"""On-disk format of one demonstration: one HDF5 file per demo, robomimic-style layout.

Layout of ``demo_<seed>.hdf5`` (see ``docs/dataset.md`` for the whole directory)::

    /data                              attrs: format, schema_version, task, total (=1)
    /data/demo_<seed>                  attrs: seed, split, success, success_percentage,
                                              num_samples (= number of waypoints),
                                              scene_params (JSON), units (JSON)
    /data/demo_<seed>/obs/initial_object_cloud   (N, 3) float32, m
    /data/demo_<seed>/obs/context_cloud          (M, 3) float32, m
    /data/demo_<seed>/obs/final_object_cloud     (K, 3) float32, m
    /data/demo_<seed>/obs/waypoint_clouds        (sum N_i, 3) float32, m (concatenated)
    /data/demo_<seed>/obs/waypoint_counts        (T,) int64: N_i of each waypoint cloud
    /data/demo_<seed>/extras/<name>              any shape, bool/int/float

Non-empty datasets are chunked with the Fletcher-32 checksum filter, so bit rot in the
array data is detected on read instead of returning wrong numbers.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from defgoal_sys.constants import (
    DEMO_CONTEXT_CLOUD,
    DEMO_EXTRAS,
    DEMO_FINAL_CLOUD,
    DEMO_INITIAL_CLOUD,
    DEMO_SCENE_PARAMS,
    DEMO_SEED,
    DEMO_SUCCESS,
    DEMO_SUCCESS_PERCENTAGE,
    DEMO_TASK,
    DEMO_UNITS,
    DEMO_WAYPOINT_CLOUDS,
)
from defgoal_sys.data.record import DemoRecord, DemoRecordError

FORMAT_NAME = "defgoal_sys.demo.hdf5"
SCHEMA_VERSION = 1
SPLIT_TRAIN = "train"
SPLIT_TEST = "test"
SPLITS = (SPLIT_TRAIN, SPLIT_TEST)
WAYPOINT_COUNTS = "waypoint_counts"
DEMO_FILE_SUFFIX = ".hdf5"
DEMO_FILE_PATTERN = re.compile(r"^demo_(\d+)\.hdf5$")

_OBS_GROUP = "obs"
_CLOUD_FIELDS = (DEMO_INITIAL_CLOUD, DEMO_CONTEXT_CLOUD, DEMO_FINAL_CLOUD)


class DemoFileError(ValueError):
    """A demo file is unreadable, foreign or inconsistent; the message names the file."""


@dataclass(frozen=True)
class DemoFileHeader:
    """The metadata of a demo file, read without loading its arrays.

    Attributes:
        path: The file.
        task: Task name.
        seed: The demo's seed.
        split: ``"train"`` or ``"test"``.
        success: The demonstrator's verdict.
        success_percentage: Success in percent, 0..100.
    """

    path: Path
    task: str
    seed: int
    split: str
    success: bool
    success_percentage: float


def demo_file_name(seed: int) -> str:
    """File name of the demo with ``seed``: ``demo_<seed>.hdf5``."""
    return f"demo_{seed}{DEMO_FILE_SUFFIX}"


def seed_from_file_name(name: str) -> int | None:
    """The seed in a ``demo_<seed>.hdf5`` name, or None for any other name."""
    match = DEMO_FILE_PATTERN.match(name)
    return int(match.group(1)) if match else None


def _write_array(group: h5py.Group, name: str, array: np.ndarray) -> None:
    """Writes one dataset; chunked + Fletcher-32 when it has elements and dimensions."""
    if array.ndim >= 1 and array.size > 0:
        group.create_dataset(name, data=array, chunks=array.shape, fletcher32=True)
    else:
        group.create_dataset(name, data=array)


def encode_record(record: DemoRecord, split: str) -> bytes:
    """Serialises a record into the bytes of a complete demo HDF5 file.

    Args:
        record: The demonstration.
        split: ``"train"`` or ``"test"``.

    Returns:
        The file image; writing these bytes to ``demo_<seed>.hdf5`` gives a valid file.

    Raises:
        ValueError: If ``split`` is not one of :data:`SPLITS`.
    """
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as handle:
        data = handle.create_group("data")
        data.attrs["format"] = FORMAT_NAME
        data.attrs["schema_version"] = SCHEMA_VERSION
        data.attrs[DEMO_TASK] = record.task
        data.attrs["total"] = 1
        demo = data.create_group(f"demo_{record.seed}")
        demo.attrs[DEMO_SEED] = np.int64(record.seed)
        demo.attrs["split"] = split
        demo.attrs[DEMO_SUCCESS] = np.bool_(record.success)
        demo.attrs[DEMO_SUCCESS_PERCENTAGE] = np.float64(record.success_percentage)
        demo.attrs["num_samples"] = np.int64(record.num_waypoints)
        demo.attrs[DEMO_SCENE_PARAMS] = json.dumps(record.scene_params, sort_keys=True)
        demo.attrs[DEMO_UNITS] = json.dumps(record.units, sort_keys=True)
        obs = demo.create_group(_OBS_GROUP)
        for name in _CLOUD_FIELDS:
            _write_array(obs, name, getattr(record, name))
        if record.waypoint_clouds:
            stacked = np.concatenate(record.waypoint_clouds, axis=0)
        else:
            stacked = np.zeros((0, 3), dtype=np.float32)
        counts = np.array([c.shape[0] for c in record.waypoint_clouds], dtype=np.int64)
        _write_array(obs, DEMO_WAYPOINT_CLOUDS, stacked)
        _write_array(obs, WAYPOINT_COUNTS, counts)
        extras = demo.create_group(DEMO_EXTRAS)
        for name, array in record.extras.items():
            _write_array(extras, name, np.asarray(array))
    return buffer.getvalue()


def _open_demo_group(handle: h5py.File, path: Path) -> h5py.Group:
    """Checks the file-level attributes and returns the single ``data/demo_<seed>`` group."""
    if "data" not in handle:
        raise DemoFileError(f"{path}: expected a '/data' group (format {FORMAT_NAME}), none")
    data = handle["data"]
    found_format = data.attrs.get("format")
    if found_format != FORMAT_NAME:
        raise DemoFileError(
            f"{path}: expected format attribute {FORMAT_NAME!r}, got {found_format!r}"
        )
    version = data.attrs.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DemoFileError(
            f"{path}: expected schema_version {SCHEMA_VERSION}, got {version!r}"
        )
    demo_names = [name for name in data if name.startswith("demo_")]
    if len(demo_names) != 1:
        raise DemoFileError(f"{path}: expected exactly one demo group, got {demo_names}")
    return data[demo_names[0]]


def _header_from_group(path: Path, task: str, demo: h5py.Group) -> DemoFileHeader:
    """Builds and cross-checks the header of an open demo group."""
    seed = int(demo.attrs[DEMO_SEED])
    if demo.name != f"/data/demo_{seed}":
        raise DemoFileError(f"{path}: group {demo.name} holds seed attribute {seed}")
    name_seed = seed_from_file_name(path.name)
    if name_seed is not None and name_seed != seed:
        raise DemoFileError(f"{path}: file name says seed {name_seed}, content says {seed}")
    split = str(demo.attrs["split"])
    if split not in SPLITS:
        raise DemoFileError(f"{path}: expected split in {SPLITS}, got {split!r}")
    return DemoFileHeader(
        path=path,
        task=str(task),
        seed=seed,
        split=split,
        success=bool(demo.attrs[DEMO_SUCCESS]),
        success_percentage=float(demo.attrs[DEMO_SUCCESS_PERCENTAGE]),
    )


# What a damaged or foreign file can raise inside h5py / json / our validation.
_READ_ERRORS = (OSError, KeyError, ValueError, TypeError, IndexError, RuntimeError)


def read_demo_header(path: str | Path) -> DemoFileHeader:
    """Reads a demo file's metadata (no arrays).

    Args:
        path: A ``demo_<seed>.hdf5`` file.

    Returns:
        Its header.

    Raises:
        DemoFileError: If the file is not a readable demo file of this format.
    """
    path = Path(path)
    try:
        with h5py.File(path, "r") as handle:
            demo = _open_demo_group(handle, path)
            return _header_from_group(path, handle["data"].attrs[DEMO_TASK], demo)
    except DemoFileError:
        raise
    except _READ_ERRORS as error:
        raise DemoFileError(f"{path}: not a readable demo file: {error!r}") from error


def _read_waypoints(obs: h5py.Group, path: Path) -> list[np.ndarray]:
    """Splits the concatenated waypoint clouds back into a list of ``(N_i, 3)`` arrays."""
    stacked = obs[DEMO_WAYPOINT_CLOUDS][()]
    counts = obs[WAYPOINT_COUNTS][()]
    if counts.ndim != 1 or (counts < 0).any() or int(counts.sum()) != stacked.shape[0]:
        raise DemoFileError(
            f"{path}: waypoint_counts {counts.tolist()} do not add up to "
            f"{stacked.shape[0]} stacked waypoint points"
        )
    offsets = np.cumsum(counts)[:-1]
    return list(np.split(stacked, offsets)) if counts.size else []


def read_demo_file(path: str | Path) -> tuple[DemoRecord, DemoFileHeader]:
    """Reads a whole demo file.

    Args:
        path: A ``demo_<seed>.hdf5`` file.

    Returns:
        The validated record and its header (split etc.).

    Raises:
        DemoFileError: If the file is unreadable, foreign, fails its checksums or holds an
            invalid record (the message names the file).
    """
    path = Path(path)
    try:
        with h5py.File(path, "r") as handle:
            demo = _open_demo_group(handle, path)
            header = _header_from_group(path, handle["data"].attrs[DEMO_TASK], demo)
            obs = demo[_OBS_GROUP]
            clouds = {name: obs[name][()] for name in _CLOUD_FIELDS}
            record = DemoRecord(
                task=header.task,
                seed=header.seed,
                waypoint_clouds=_read_waypoints(obs, path),
                success_percentage=header.success_percentage,
                success=header.success,
                scene_params=json.loads(demo.attrs[DEMO_SCENE_PARAMS]),
                extras={
                    name: np.asarray(array[()]) for name, array in demo[DEMO_EXTRAS].items()
                },
                units=json.loads(demo.attrs[DEMO_UNITS]),
                **clouds,
            )
    except DemoFileError:
        raise
    except DemoRecordError as error:
        raise DemoFileError(f"{path}: holds an invalid record: {error}") from error
    except _READ_ERRORS as error:
        raise DemoFileError(f"{path}: not a readable demo file: {error!r}") from error
    return record, header
