"""A demonstration dataset directory: its layout, its ``meta.json`` and its reader.

Directory layout (see ``docs/dataset.md``)::

    DIR/meta.json                  dataset-level metadata (format, schema, task, split, ...)
    DIR/demos/demo_<seed>.hdf5     one complete demo per file (defgoal_sys.data.hdf5_format)
    DIR/rejected.jsonl             seeds whose demo the demonstrator judged unsuccessful
    DIR/failed.jsonl               seeds whose demonstration raised (with traceback)
    DIR/collect.log                the collector's log
    DIR/.lock                      held (flock) by a running collector

The reader never crashes on a damaged or foreign file: it logs a warning naming the file
and skips it (:attr:`DemoDataset.skipped` lists them).
"""

from __future__ import annotations

import hashlib
import json
import logging
import numbers
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from defgoal_sys.constants import (
    BATCH_CONTEXT,
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_SEEDS,
    CLOUD_SIZE,
)
from defgoal_sys.data.atomic_io import TMP_SUFFIX, atomic_write_json, read_jsonl
from defgoal_sys.data.hdf5_format import (
    FORMAT_NAME as DEMO_FILE_FORMAT,
)
from defgoal_sys.data.hdf5_format import (
    SPLITS,
    DemoFileError,
    DemoFileHeader,
    demo_file_name,
    read_demo_file,
    read_demo_header,
    seed_from_file_name,
)
from defgoal_sys.data.record import DemoRecord, default_units

logger = logging.getLogger(__name__)

DATASET_FORMAT = "defgoal_sys.demo_dataset"
DATASET_SCHEMA_VERSION = 1
META_FILE = "meta.json"
DEMOS_DIR = "demos"
REJECTED_LOG = "rejected.jsonl"
FAILED_LOG = "failed.jsonl"
COLLECT_LOG = "collect.log"
LOCK_FILE = ".lock"
_KNOWN_TOP_LEVEL = {META_FILE, DEMOS_DIR, REJECTED_LOG, FAILED_LOG, COLLECT_LOG, LOCK_FILE}


class DatasetError(ValueError):
    """A dataset directory or a request to it is invalid (message: expected vs got)."""


class UnknownSeedError(DatasetError, KeyError):
    """A requested seed has no readable demo in the dataset."""

    def __str__(self) -> str:
        """The plain message (KeyError would quote it)."""
        return str(self.args[0]) if self.args else ""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (used to pin the scenario a dataset came from)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class DatasetMeta:
    """Content of ``meta.json``: what every demo in the directory has in common.

    Attributes:
        task: Task name, e.g. ``"retraction"``.
        split: ``"train"`` (successful demos only) or ``"test"`` (held-out rollouts kept
            regardless of success).
        demo_function: ``"module:function"`` that produced the demos.
        scenario_path: Scenario YAML given to the demonstrator, or None (task default).
        scenario_sha256: SHA-256 of that file's bytes, or None.
        overrides: The ``--set key=value`` overrides (dotted keys -> YAML-parsed values).
        units: Field -> unit of the stored records.
        format: Always :data:`DATASET_FORMAT`.
        schema_version: Always :data:`DATASET_SCHEMA_VERSION` for data this code writes.
        demo_file_format: Format name of the per-demo files.
    """

    task: str
    split: str
    demo_function: str
    scenario_path: str | None = None
    scenario_sha256: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=default_units)
    format: str = DATASET_FORMAT
    schema_version: int = DATASET_SCHEMA_VERSION
    demo_file_format: str = DEMO_FILE_FORMAT

    def __post_init__(self) -> None:
        """Validates the fields."""
        if not isinstance(self.task, str) or not self.task:
            raise DatasetError(f"meta.task: expected a non-empty str, got {self.task!r}")
        if self.split not in SPLITS:
            raise DatasetError(f"meta.split: expected one of {SPLITS}, got {self.split!r}")
        if self.format != DATASET_FORMAT:
            raise DatasetError(f"meta.format: expected {DATASET_FORMAT!r}, got {self.format!r}")
        if self.schema_version != DATASET_SCHEMA_VERSION:
            raise DatasetError(
                f"meta.schema_version: expected {DATASET_SCHEMA_VERSION}, "
                f"got {self.schema_version!r}"
            )
        if not isinstance(self.overrides, dict):
            raise DatasetError(
                f"meta.overrides: expected a dict, got {type(self.overrides).__name__}"
            )

    def to_json(self) -> dict[str, Any]:
        """The JSON object stored in ``meta.json``."""
        return asdict(self)

    @classmethod
    def from_json(cls, value: Any) -> DatasetMeta:
        """Parses a ``meta.json`` object.

        Raises:
            DatasetError: If the object lacks required keys or has invalid values.
        """
        if not isinstance(value, dict):
            raise DatasetError(f"meta.json: expected a JSON object, got {type(value).__name__}")
        known = set(cls.__dataclass_fields__)
        try:
            return cls(**{key: item for key, item in value.items() if key in known})
        except TypeError as error:
            raise DatasetError(f"meta.json: missing or wrong keys: {error}") from error

    def differences(self, other: DatasetMeta) -> list[str]:
        """What makes ``other`` incompatible with this meta (empty list: compatible).

        Args:
            other: The meta a new collection run would write.

        Returns:
            Human-readable ``"field: stored X, requested Y"`` lines.
        """
        fields = ("task", "split", "demo_function", "scenario_sha256", "overrides", "units")
        return [
            f"{name}: stored {getattr(self, name)!r}, requested {getattr(other, name)!r}"
            for name in fields
            if getattr(self, name) != getattr(other, name)
        ]


def read_meta(directory: str | Path) -> DatasetMeta | None:
    """Reads ``DIR/meta.json``; None if absent.

    Raises:
        DatasetError: If it exists but is not a valid meta file (message names the file).
    """
    path = Path(directory) / META_FILE
    if not path.exists():
        return None
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: not a readable meta.json: {error}") from error
    try:
        return DatasetMeta.from_json(value)
    except DatasetError as error:
        raise DatasetError(f"{path}: {error}") from error


def write_meta(directory: str | Path, meta: DatasetMeta) -> Path:
    """Atomically writes ``DIR/meta.json``."""
    return atomic_write_json(Path(directory) / META_FILE, meta.to_json())


def logged_seeds(path: str | Path) -> set[int]:
    """Seeds listed in a ``rejected.jsonl`` / ``failed.jsonl`` log (damaged lines skipped)."""
    seeds = set()
    for entry in read_jsonl(path):
        seed = entry.get("seed")
        if isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0:
            seeds.add(seed)
        elif "source" in entry and "seed" not in entry:
            continue  # A recording that `collect import` refused: it never had a seed.
        else:
            logger.warning("%s: skipping entry without a valid seed: %r", path, entry)
    return seeds


def _pad_or_sample(cloud: np.ndarray, num_points: int) -> np.ndarray:
    """Resamples one ``(N, 3)`` cloud to ``(num_points, 3)``.

    FPS (``farthest_point_sample_numpy``, start index 0) when ``N >= num_points``;
    otherwise sampling with replacement, deterministically: every point is kept and the
    indices ``0..N-1`` are repeated cyclically.
    """
    from defgoal_sys.ops.farthest_point_sample import farthest_point_sample_numpy

    count = cloud.shape[0]
    if count >= num_points:
        indices = farthest_point_sample_numpy(cloud, num_points)
    else:
        indices = np.arange(num_points) % count
    return np.ascontiguousarray(cloud[indices], dtype=np.float32)


class DemoDataset:
    """Reader of a demonstration dataset directory.

    Construction scans ``DIR/demos/`` and reads every demo file's header; damaged,
    foreign or left-over temporary files are logged (warning, naming the file) and listed
    in :attr:`skipped`, never raised.

    Attributes:
        path: The dataset directory.
        meta: Its :class:`DatasetMeta`, or None if ``meta.json`` is missing or unreadable.
        skipped: ``(path, reason)`` of every file that was skipped.
    """

    def __init__(self, path: str | Path) -> None:
        """Opens the dataset in ``path``.

        Args:
            path: A directory written by the collector (or by :func:`write_meta` and
                ``demos/demo_<seed>.hdf5`` files).

        Raises:
            DatasetError: If ``path`` is not an existing directory.
        """
        self.path = Path(path)
        if not self.path.is_dir():
            raise DatasetError(f"dataset path: expected an existing directory, got {self.path}")
        self.skipped: list[tuple[Path, str]] = []
        self.meta = self._read_meta_or_warn()
        self._headers: dict[int, DemoFileHeader] = {}
        self._scan_top_level()
        self._scan_demos()

    def _skip(self, path: Path, reason: str) -> None:
        """Records and logs a skipped file (the reason without a repeated path prefix)."""
        reason = reason.removeprefix(f"{path}: ")
        logger.warning("skipping %s: %s", path, reason)
        self.skipped.append((path, reason))

    def _read_meta_or_warn(self) -> DatasetMeta | None:
        """Reads meta.json; a damaged one is reported and treated as absent."""
        try:
            return read_meta(self.path)
        except DatasetError as error:
            self._skip(self.path / META_FILE, str(error))
            return None

    def _scan_top_level(self) -> None:
        """Reports entries of the dataset directory that do not belong to the format."""
        for entry in sorted(self.path.iterdir()):
            if entry.name in _KNOWN_TOP_LEVEL:
                continue
            if entry.name.startswith(".") and entry.name.endswith(TMP_SUFFIX):
                self._skip(entry, "left-over temporary file of an interrupted write")
            else:
                self._skip(entry, "foreign entry (not part of the dataset format)")

    def _scan_demos(self) -> None:
        """Reads the header of every ``demos/demo_<seed>.hdf5``; skips anything else."""
        demos_dir = self.path / DEMOS_DIR
        if not demos_dir.is_dir():
            return
        for entry in sorted(demos_dir.iterdir()):
            seed = seed_from_file_name(entry.name)
            if seed is None:
                if entry.name.startswith(".") and entry.name.endswith(TMP_SUFFIX):
                    reason = "left-over temporary file of an interrupted write"
                else:
                    reason = "foreign file (name is not demo_<seed>.hdf5)"
                self._skip(entry, reason)
                continue
            try:
                header = read_demo_header(entry)
            except DemoFileError as error:
                self._skip(entry, str(error))
                continue
            mismatch = self._meta_mismatch(header)
            if mismatch:
                self._skip(entry, mismatch)
                continue
            self._headers[seed] = header

    def _meta_mismatch(self, header: DemoFileHeader) -> str | None:
        """Why a demo does not belong with ``meta.json`` (None if it does)."""
        if self.meta is None:
            return None
        if header.task != self.meta.task:
            return f"task {header.task!r} differs from the dataset's {self.meta.task!r}"
        if header.split != self.meta.split:
            return f"split {header.split!r} differs from the dataset's {self.meta.split!r}"
        return None

    @property
    def seeds(self) -> list[int]:
        """Sorted seeds of the readable demos."""
        return sorted(self._headers)

    @property
    def successful_seeds(self) -> list[int]:
        """Sorted seeds whose demonstrator verdict was success."""
        return [seed for seed in self.seeds if self._headers[seed].success]

    @property
    def split(self) -> str | None:
        """``"train"`` / ``"test"`` from meta.json (None if it is missing)."""
        return self.meta.split if self.meta is not None else None

    @property
    def rejected_seeds(self) -> set[int]:
        """Seeds recorded in ``rejected.jsonl`` (unsuccessful, not training data)."""
        return logged_seeds(self.path / REJECTED_LOG)

    @property
    def failed_seeds(self) -> set[int]:
        """Seeds recorded in ``failed.jsonl`` (the demonstration raised)."""
        return logged_seeds(self.path / FAILED_LOG)

    def __len__(self) -> int:
        """Number of readable demos."""
        return len(self._headers)

    def __contains__(self, seed: object) -> bool:
        """Whether a readable demo with this seed exists."""
        return seed in self._headers

    def header(self, seed: int) -> DemoFileHeader:
        """The header (task, split, success, ...) of the demo with ``seed``."""
        if seed not in self._headers:
            raise UnknownSeedError(f"seed: expected one of the dataset's seeds, got {seed!r}")
        return self._headers[seed]

    def file_path(self, seed: int) -> Path:
        """Path of the demo file with ``seed``."""
        return self.path / DEMOS_DIR / demo_file_name(self.header(seed).seed)

    def get(self, seed: int) -> DemoRecord:
        """Reads the full record of one demo.

        Args:
            seed: One of :attr:`seeds`.

        Returns:
            The validated :class:`DemoRecord`.

        Raises:
            UnknownSeedError: If no readable demo has this seed.
            DemoFileError: If the file turns out damaged when its arrays are read.
        """
        record, _ = read_demo_file(self.file_path(seed))
        return record

    def iter_records(self) -> Iterator[DemoRecord]:
        """Yields every readable record in seed order; damaged files are skipped (warned)."""
        for seed in self.seeds:
            try:
                yield self.get(seed)
            except DemoFileError as error:
                self._skip(self.file_path(seed), str(error))

    def goal_training_arrays(
        self, seeds: Iterable[int] | None = None, num_points: int = CLOUD_SIZE
    ) -> dict[str, np.ndarray]:
        """DefGoalNet training arrays: initial -> current, context, final -> goal.

        Each cloud is resampled to ``num_points`` by farthest point sampling (start index
        0); a cloud with fewer points is sampled with replacement deterministically
        (indices repeated cyclically, every point kept).

        Args:
            seeds: Demo seeds to use, in output order (default: all :attr:`seeds`).
            num_points: Points per cloud, >= 1 (default ``CLOUD_SIZE`` = 512).

        Returns:
            ``{BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL}``: ``(S, num_points, 3)`` float32
            arrays in metres, and ``BATCH_SEEDS``: ``(S,)`` int64 seeds.

        Raises:
            DatasetError: If ``num_points`` or ``seeds`` is invalid or empty.
            UnknownSeedError: If a seed has no readable demo.
            DemoFileError: If a requested demo file is damaged.
        """
        if isinstance(num_points, bool) or not isinstance(num_points, numbers.Integral):
            raise DatasetError(f"num_points: expected an int, got {type(num_points).__name__}")
        if num_points < 1:
            raise DatasetError(f"num_points: expected >= 1, got {num_points}")
        chosen = self.seeds if seeds is None else list(seeds)
        if not chosen:
            raise DatasetError("seeds: expected at least one seed, got none")
        unknown = [seed for seed in chosen if seed not in self._headers]
        if unknown:
            raise UnknownSeedError(
                f"seeds: expected seeds present in {self.path}, got {len(unknown)} unknown: "
                f"{unknown[:10]}"
            )
        current, context, goal = [], [], []
        for seed in chosen:
            record = self.get(seed)
            current.append(_pad_or_sample(record.initial_object_cloud, num_points))
            context.append(_pad_or_sample(record.context_cloud, num_points))
            goal.append(_pad_or_sample(record.final_object_cloud, num_points))
        return {
            BATCH_CURRENT: np.stack(current),
            BATCH_CONTEXT: np.stack(context),
            BATCH_GOAL: np.stack(goal),
            BATCH_SEEDS: np.asarray(chosen, dtype=np.int64),
        }
