"""Import real recorded demonstrations (point-cloud files) into a dataset directory.

Behind ``python -m defgoal_sys.collect import --from DIR --out OUT``. The input holds one
demonstration per entry of ``DIR``, taken in sorted name order (see ``docs/dataset.md``,
"Importing real recordings"):

* a sub-directory with ``initial.*``, ``final.*`` and ``context.*`` (one cloud each,
  ``.ply``/``.pcd``/``.npz``/``.npy``), optionally ``meta.json`` (``{"units": "mm",
  "seed": 7, ...}``) and ``waypoints/*`` (clouds, sorted by name);
* or one ``<name>.npz`` holding arrays ``initial``, ``final``, ``context`` ``(N, 3)`` and
  optionally ``units`` (a string) and ``seed`` (an int).

Each demo becomes one ``OUT/demos/demo_<seed>.hdf5``, written with the collector's atomic
writer, as a :class:`~defgoal_sys.data.record.DemoRecord` in metres (float32) with
``success=True`` and ``success_percentage=100`` (the human's demonstration is the goal by
definition) and ``scene_params`` saying where it came from (``source``, ``source_path``,
``source_units``, ...). A demo that cannot be imported is logged by file name, appended
to ``OUT/rejected.jsonl`` (an entry with ``source``, ``file`` and ``error``, no
``seed``) and skipped; the others are imported. The run derives its state from the
directory (the ``source_path`` stored in every imported demo), so a re-run imports only
what is new and never reuses a seed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import numbers
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from defgoal_sys.constants import (
    DEMO_CONTEXT_CLOUD,
    DEMO_FINAL_CLOUD,
    DEMO_INITIAL_CLOUD,
    DEMO_SCENE_PARAMS,
    TEST_SEED_OFFSET,
)
from defgoal_sys.data.atomic_io import JsonlAppender, atomic_write_bytes, read_jsonl

# The collector's directory handling (creation, flock, collect.log, stale temporaries) is
# reused as is, so an import directory behaves exactly like a collected one.
from defgoal_sys.data.collector import (
    CollectError,
    DirectoryLock,
    FileLogging,
    ensure_meta,
    prepare_out_dir,
    remove_stale_temporaries,
)
from defgoal_sys.data.cloud_files import (
    CLOUD_SUFFIXES,
    NPZ_SUFFIX,
    CloudFileError,
    read_cloud,
    read_npz_arrays,
    validate_cloud,
)
from defgoal_sys.data.dataset import (
    COLLECT_LOG,
    DEMOS_DIR,
    REJECTED_LOG,
    DatasetMeta,
    DemoDataset,
)
from defgoal_sys.data.hdf5_format import (
    SPLIT_TEST,
    SPLIT_TRAIN,
    SPLITS,
    demo_file_name,
    encode_record,
    seed_from_file_name,
)
from defgoal_sys.data.record import MAX_SEED, DemoRecord, DemoRecordError

logger = logging.getLogger(__name__)

IMPORT_DEMO_FUNCTION = "import"
DEFAULT_TASK = "hand_retraction"
UNIT_METRES = "m"
UNIT_MILLIMETRES = "mm"
UNITS = (UNIT_METRES, UNIT_MILLIMETRES)
SOURCE_TAG = "import"
IMPORT_SUCCESS_PERCENTAGE = 100.0
DEMO_META_FILE = "meta.json"
WAYPOINTS_DIR = "waypoints"
# Input cloud name (file stem / npz array) -> record field.
ROLES = {"initial": DEMO_INITIAL_CLOUD, "final": DEMO_FINAL_CLOUD, "context": DEMO_CONTEXT_CLOUD}
NPZ_UNITS_KEY = "units"
NPZ_SEED_KEY = "seed"
# Plausibility of the declared unit: a cloud in m wider than this looks like mm ...
MAX_EXTENT_M = 5.0
# ... and a cloud in mm narrower than this (with >= 2 points) looks like m.
MIN_EXTENT_MM = 1.0
_MM_TO_M = 1e-3
_UNIT_HINT = "check the unit the demo declares (meta.json / npz 'units'), else --units"
KIND_DIRECTORY = "directory"
KIND_NPZ = "npz"


class RecordingImportError(CollectError):
    """Invalid import settings or an unusable ``--from``/``--out`` (CLI exit status 2)."""


class DemoSourceError(CloudFileError):
    """One recorded demonstration cannot be imported (it is reported and skipped).

    Same fields as :class:`CloudFileError`; ``path`` may also be the demo's directory or
    ``.npz``.
    """


def _split_seed_range(split: str) -> tuple[int, int]:
    """Inclusive seed range of a split: training below, test from ``TEST_SEED_OFFSET``."""
    if split == SPLIT_TEST:
        return TEST_SEED_OFFSET, MAX_SEED
    return 0, TEST_SEED_OFFSET - 1


@dataclass(frozen=True)
class ImportConfig:
    """Settings of one import run.

    Attributes:
        source_dir: The recordings directory (``--from``).
        out_dir: The dataset directory (``--out``; created if needed, resumed if present).
        task: Task name stored in ``meta.json`` and in every demo.
        units: Default unit of the input clouds, ``"m"`` or ``"mm"``; a demo's own
            declaration wins. None: every demo to import must declare its unit.
        split: ``"train"`` or ``"test"``.
        first_seed: Seed of the first demo without a declared seed (then the next free
            ones). None: 0 for ``train``, ``TEST_SEED_OFFSET`` for ``test``. Training
            seeds must stay below ``TEST_SEED_OFFSET``, test seeds at or above it.
    """

    source_dir: Path
    out_dir: Path
    task: str = DEFAULT_TASK
    units: str | None = None
    split: str = SPLIT_TRAIN
    first_seed: int | None = None

    def __post_init__(self) -> None:
        """Validates and normalises the settings (messages: expected vs got)."""
        object.__setattr__(self, "source_dir", Path(self.source_dir))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if not self.source_dir.is_dir():
            raise RecordingImportError(
                f"source_dir (--from): expected an existing directory, got {self.source_dir}"
            )
        out = self.out_dir.resolve()
        if out.is_relative_to(self.source_dir.resolve()):
            raise RecordingImportError(
                f"out_dir (--out): expected a directory outside --from {self.source_dir}, got "
                f"{self.out_dir}"
            )
        if not isinstance(self.task, str) or not self.task.strip():
            raise RecordingImportError(f"task (--task): expected a non-empty name, got "
                                       f"{self.task!r}")
        if self.units is not None and self.units not in UNITS:
            raise RecordingImportError(f"units (--units): expected one of {UNITS}, got "
                                       f"{self.units!r}")
        if self.split not in SPLITS:
            raise RecordingImportError(f"split (--split): expected one of {SPLITS}, got "
                                       f"{self.split!r}")
        low, high = _split_seed_range(self.split)
        if self.first_seed is None:
            object.__setattr__(self, "first_seed", low)
        elif isinstance(self.first_seed, bool) or not isinstance(self.first_seed, int):
            raise RecordingImportError(
                f"first_seed (--first-seed): expected an int, got {type(self.first_seed).__name__}"
            )
        if not low <= self.first_seed <= high:
            raise RecordingImportError(
                f"first_seed (--first-seed): expected {low} <= seed <= {high} for the "
                f"{self.split} split, got {self.first_seed}"
            )

    def dataset_meta(self) -> DatasetMeta:
        """The ``meta.json`` content this import writes / must match."""
        return DatasetMeta(task=self.task, split=self.split, demo_function=IMPORT_DEMO_FUNCTION)


@dataclass(frozen=True)
class DemoSource:
    """One recorded demonstration in the input directory.

    Attributes:
        name: Its entry name in the input directory (sort key, shown in reports).
        path: Its resolved absolute path (the key that makes a re-run skip it).
        kind: ``"directory"`` or ``"npz"``.
    """

    name: str
    path: Path
    kind: str


@dataclass(frozen=True)
class Declaration:
    """What a demo declares about itself (``meta.json`` or the ``.npz``'s scalars).

    Attributes:
        units: ``"m"``, ``"mm"`` or None (use the default).
        seed: Its seed, or None (assigned).
        meta: The whole ``meta.json`` object (empty for ``.npz`` demos).
        path: The file the declaration came from (for messages).
    """

    units: str | None
    seed: int | None
    meta: dict[str, Any]
    path: Path


@dataclass
class ImportSummary:
    """Result of an import run (printed by the CLI as one JSON line, ``from_dir`` as ``from``).

    Attributes:
        from_dir: The input directory.
        out: The dataset directory.
        task: Task name.
        split: ``"train"`` or ``"test"``.
        found: Demonstrations found in the input directory.
        new_demos: Demos written in this run.
        imported: ``{"source", "seed"}`` of each demo written in this run.
        already_imported: Demos found that an earlier run had imported (not re-read).
        skipped: ``{"source", "file", "error"}`` of each demo that could not be imported.
        ignored: Entries of the input directory that are no demo (neither a directory
            nor an ``.npz``).
        changed: ``{"source", "seed"}`` of already imported demos whose files changed
            since (not re-imported; delete the demo file to import them again).
        demos: Readable demos in the dataset directory now.
        complete: True if no demo was skipped and the run was not interrupted.
        interrupted: True if the run stopped on Ctrl-C / SIGTERM.
        wall_s: Wall-clock duration in seconds.
    """

    from_dir: str
    out: str
    task: str
    split: str
    found: int
    new_demos: int = 0
    imported: list[dict[str, Any]] = field(default_factory=list)
    already_imported: int = 0
    skipped: list[dict[str, Any]] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    changed: list[dict[str, Any]] = field(default_factory=list)
    demos: int = 0
    complete: bool = False
    interrupted: bool = False
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        """The summary as a JSON-serialisable dict (``from_dir`` under ``"from"``)."""
        value = asdict(self)
        value["from"] = value.pop("from_dir")
        value["command"] = "import"
        return value


def discover_sources(source_dir: Path) -> tuple[list[DemoSource], list[str]]:
    """Lists the demonstrations in ``source_dir``, sorted by name.

    Args:
        source_dir: The recordings directory.

    Returns:
        ``(sources, ignored)``: every sub-directory and ``.npz`` file (hidden entries
        skipped), and the names of the other entries.
    """
    sources, ignored = [], []
    for entry in sorted(source_dir.iterdir(), key=lambda item: item.name):
        if entry.name.startswith("."):
            continue
        if entry.is_dir():
            sources.append(DemoSource(entry.name, entry.resolve(), KIND_DIRECTORY))
        elif entry.is_file() and entry.suffix.lower() == NPZ_SUFFIX:
            sources.append(DemoSource(entry.name, entry.resolve(), KIND_NPZ))
        else:
            ignored.append(entry.name)
    return sources, ignored


def _checked_unit(value: Any, path: Path, what: str) -> str:
    """A declared unit: ``"m"`` or ``"mm"``."""
    if not isinstance(value, str) or value.strip() not in UNITS:
        raise DemoSourceError(path, f"{what}: expected one of {UNITS}, got {value!r}")
    return value.strip()


def _checked_seed(value: Any, path: Path, what: str) -> int:
    """A declared seed: an int (not bool) in ``0 .. MAX_SEED``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise DemoSourceError(path, f"{what}: expected an int, got {value!r}")
    if not 0 <= int(value) <= MAX_SEED:
        raise DemoSourceError(path, f"{what}: expected 0 <= seed <= {MAX_SEED}, got {value}")
    return int(value)


def _npz_scalar(array: np.ndarray, path: Path, key: str, kinds: str) -> Any:
    """The single value of a 0-d or one-element npz array of a dtype kind in ``kinds``."""
    if array.size != 1 or array.dtype.kind not in kinds:
        raise DemoSourceError(
            path, f"array {key!r}: expected one value of dtype kind {kinds!r}, got shape "
                  f"{array.shape} dtype {array.dtype}"
        )
    value = array.reshape(()).item()
    return value.decode("ascii", errors="replace") if isinstance(value, bytes) else value


def read_declaration(source: DemoSource) -> Declaration:
    """Reads what a demo declares: units and seed (``meta.json`` or ``.npz`` scalars).

    Args:
        source: The demonstration.

    Returns:
        Its declaration (fields None where it declares nothing).

    Raises:
        DemoSourceError: If ``meta.json`` is not a JSON object or declares an invalid
            unit or seed.
        CloudFileError: If the ``.npz`` is unreadable.
    """
    if source.kind == KIND_NPZ:
        arrays = read_npz_arrays(source.path, (NPZ_UNITS_KEY, NPZ_SEED_KEY))
        units = seed = None
        if NPZ_UNITS_KEY in arrays:
            raw = _npz_scalar(arrays[NPZ_UNITS_KEY], source.path, NPZ_UNITS_KEY, "US")
            units = _checked_unit(raw, source.path, f"array {NPZ_UNITS_KEY!r}")
        if NPZ_SEED_KEY in arrays:
            raw = _npz_scalar(arrays[NPZ_SEED_KEY], source.path, NPZ_SEED_KEY, "iu")
            seed = _checked_seed(raw, source.path, f"array {NPZ_SEED_KEY!r}")
        return Declaration(units, seed, {}, source.path)
    path = source.path / DEMO_META_FILE
    if not path.exists():
        return Declaration(None, None, {}, path)
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DemoSourceError(
            path, f"expected a JSON object, got unreadable JSON ({error})"
        ) from error
    if not isinstance(meta, dict):
        raise DemoSourceError(path, f"expected a JSON object, got {type(meta).__name__}")
    units = _checked_unit(meta["units"], path, "units") if "units" in meta else None
    seed = _checked_seed(meta["seed"], path, "seed") if "seed" in meta else None
    return Declaration(units, seed, meta, path)


def _role_file(directory: Path, role: str) -> Path:
    """The one ``<role>.{ply,pcd,npz,npy}`` file of a demo directory."""
    found = [directory / f"{role}{suffix}" for suffix in CLOUD_SUFFIXES
             if (directory / f"{role}{suffix}").is_file()]
    pattern = f"{role}.{{{','.join(suffix[1:] for suffix in CLOUD_SUFFIXES)}}}"
    if not found:
        raise DemoSourceError(
            directory / pattern, f"missing: expected one {pattern} file, got none"
        )
    if len(found) > 1:
        raise DemoSourceError(
            directory / pattern,
            f"ambiguous: expected one {pattern} file, got {[path.name for path in found]}",
        )
    return found[0]


def source_files(source: DemoSource) -> dict[str, Any]:
    """The files an import of ``source`` reads.

    Args:
        source: The demonstration.

    Returns:
        ``{"roles": {role: path}, "waypoints": [paths], "meta": path or None}`` for a
        directory; ``{"npz": path}`` for an ``.npz`` demo.

    Raises:
        DemoSourceError: If a cloud file is missing or ambiguous.
    """
    if source.kind == KIND_NPZ:
        return {"npz": source.path}
    roles = {role: _role_file(source.path, role) for role in ROLES}
    waypoint_dir = source.path / WAYPOINTS_DIR
    waypoints = []
    if waypoint_dir.is_dir():
        waypoints = sorted(
            (path for path in waypoint_dir.iterdir()
             if path.is_file() and not path.name.startswith(".")
             and path.suffix.lower() in CLOUD_SUFFIXES),
            key=lambda path: path.name,
        )
    meta = source.path / DEMO_META_FILE
    return {"roles": roles, "waypoints": waypoints, "meta": meta if meta.is_file() else None}


def _listed_files(files: dict[str, Any]) -> list[Path]:
    """Every path of a :func:`source_files` result, in a fixed order."""
    if "npz" in files:
        return [files["npz"]]
    listed = [files["roles"][role] for role in ROLES] + list(files["waypoints"])
    return listed + ([files["meta"]] if files["meta"] is not None else [])


def source_digest(source: DemoSource) -> str:
    """SHA-256 over the names (relative to the demo) and bytes of the files it imports.

    Raises:
        DemoSourceError: If a cloud file is missing or ambiguous.
        OSError: If a file cannot be read.
    """
    digest = hashlib.sha256()
    root = source.path.parent if source.kind == KIND_NPZ else source.path
    for path in _listed_files(source_files(source)):
        digest.update(path.relative_to(root).as_posix().encode("utf-8") + b"\0")
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        digest.update(b"\0")
    return digest.hexdigest()


def check_scale(cloud: np.ndarray, units: str, path: Path, label: str | None = None) -> None:
    """Refuses a cloud whose extent does not fit its declared unit.

    Args:
        cloud: ``(N, 3)`` coordinates in ``units``.
        units: ``"m"`` or ``"mm"``.
        path: Its file (for the message).
        label: Which array of the file, or None.

    Raises:
        DemoSourceError: If a cloud in m is wider than :data:`MAX_EXTENT_M` (looks like
            mm) or a cloud of >= 2 points in mm is narrower than :data:`MIN_EXTENT_MM`
            (looks like m). The extent is the largest side of the bounding box.
    """
    if cloud.shape[0] < 2:
        return
    extent = float(np.ptp(cloud, axis=0).max())
    prefix = f"{label}: " if label else ""
    if units == UNIT_METRES and extent > MAX_EXTENT_M:
        raise DemoSourceError(
            path,
            f"{prefix}absurd scale: expected an extent <= {MAX_EXTENT_M} m for a cloud in m, "
            f"got {extent:.4g} m: looks like mm ({_UNIT_HINT})",
        )
    if units == UNIT_MILLIMETRES and extent < MIN_EXTENT_MM:
        raise DemoSourceError(
            path,
            f"{prefix}absurd scale: expected an extent >= {MIN_EXTENT_MM} mm for a cloud in "
            f"mm, got {extent:.4g} mm: looks like m ({_UNIT_HINT})",
        )


def to_metres(cloud: np.ndarray, units: str) -> np.ndarray:
    """``(N, 3)`` coordinates in ``units`` -> float32 metres."""
    scale = _MM_TO_M if units == UNIT_MILLIMETRES else 1.0
    return np.ascontiguousarray(np.asarray(cloud, dtype=np.float64) * scale, dtype=np.float32)


def load_clouds(source: DemoSource, units: str) -> dict[str, Any]:
    """Reads, validates and converts the clouds of one demonstration.

    Args:
        source: The demonstration.
        units: Its unit, ``"m"`` or ``"mm"``.

    Returns:
        ``{record field: (N, 3) float32 m}`` for the three clouds, plus
        ``"waypoint_clouds"``: a list of such clouds, and ``"files"``: the names read
        (relative to the demo).

    Raises:
        CloudFileError: If a file is unreadable or holds no valid cloud.
        DemoSourceError: If a file is missing or ambiguous, an npz array is missing, or a
            cloud's scale does not fit ``units``.
    """
    files = source_files(source)
    if "npz" in files:
        arrays = read_npz_arrays(source.path)
        missing = [role for role in ROLES if role not in arrays]
        if missing:
            raise DemoSourceError(
                source.path,
                f"expected arrays {list(ROLES)}, got {sorted(arrays)} (missing {missing})",
            )
        loaded: dict[str, Any] = {"waypoint_clouds": [], "files": [source.name]}
        for role, name in ROLES.items():
            label = f"array {role!r}"
            cloud = validate_cloud(arrays[role], source.path, label)
            check_scale(cloud, units, source.path, label)
            loaded[name] = to_metres(cloud, units)
        return loaded
    loaded = {"files": [path.relative_to(source.path).as_posix() for path in _listed_files(files)]}
    for role, name in ROLES.items():
        path = files["roles"][role]
        cloud = read_cloud(path)
        check_scale(cloud, units, path)
        loaded[name] = to_metres(cloud, units)
    waypoints = []
    for path in files["waypoints"]:
        cloud = read_cloud(path)
        check_scale(cloud, units, path)
        waypoints.append(to_metres(cloud, units))
    loaded["waypoint_clouds"] = waypoints
    return loaded


@dataclass
class _DirectoryState:
    """What the dataset directory already holds.

    Attributes:
        used_seeds: Seeds of every ``demos/demo_<seed>.hdf5`` name (readable or not).
        by_source: ``source_path -> (seed, source_sha256 or None)`` of imported demos.
    """

    used_seeds: set[int] = field(default_factory=set)
    by_source: dict[str, tuple[int, str | None]] = field(default_factory=dict)


def _stored_scene_params(path: Path, seed: int) -> dict[str, Any]:
    """The ``scene_params`` attribute of a readable demo file (empty dict if unusable)."""
    try:
        with h5py.File(path, "r") as handle:
            text = handle["data"][f"demo_{seed}"].attrs[DEMO_SCENE_PARAMS]
        value = json.loads(text)
    except (OSError, KeyError, ValueError, TypeError) as error:
        logger.warning("%s: cannot read scene_params (%s); treated as not imported", path, error)
        return {}
    return value if isinstance(value, dict) else {}


def read_directory_state(out_dir: Path) -> _DirectoryState:
    """Reads the seeds in use and the imported source paths of a dataset directory."""
    state = _DirectoryState()
    demos_dir = out_dir / DEMOS_DIR
    if not demos_dir.is_dir():
        return state
    for entry in demos_dir.iterdir():
        seed = seed_from_file_name(entry.name)
        if seed is not None:
            state.used_seeds.add(seed)
    dataset = DemoDataset(out_dir)
    for seed in dataset.seeds:
        params = _stored_scene_params(dataset.file_path(seed), seed)
        source_path = params.get("source_path")
        if params.get("source") != SOURCE_TAG or not isinstance(source_path, str):
            continue
        if source_path in state.by_source:
            logger.warning("%s was imported twice (seeds %d and %d)", source_path,
                           state.by_source[source_path][0], seed)
            continue
        digest = params.get("source_sha256")
        state.by_source[source_path] = (seed, digest if isinstance(digest, str) else None)
    return state


def _declarations(
    sources: list[DemoSource],
) -> dict[str, Declaration | CloudFileError | DemoSourceError]:
    """Each source's declaration, or the error that makes it unusable."""
    declared: dict[str, Declaration | CloudFileError | DemoSourceError] = {}
    for source in sources:
        try:
            declared[source.name] = read_declaration(source)
        except (CloudFileError, DemoSourceError) as error:
            declared[source.name] = error
    return declared


def _check_units_given(
    config: ImportConfig, sources: list[DemoSource],
    declared: dict[str, Declaration | CloudFileError | DemoSourceError],
) -> None:
    """Raises RecordingImportError when --units is missing and a demo to import needs it."""
    if config.units is not None:
        return
    undeclared = [
        source for source in sources
        if isinstance(declared[source.name], Declaration) and declared[source.name].units is None
    ]
    if undeclared and config.out_dir.is_dir():
        imported = read_directory_state(config.out_dir).by_source
        undeclared = [source for source in undeclared if str(source.path) not in imported]
    if undeclared:
        names = [source.name for source in undeclared]
        raise RecordingImportError(
            f"units (--units): expected m or mm (required: {len(names)} demo(s) declare no "
            f"unit in meta.json or an npz 'units' array: {names[:10]}), got none"
        )


def import_recordings(config: ImportConfig) -> ImportSummary:
    """Imports every new recorded demonstration of ``config.source_dir``.

    Args:
        config: The run's settings.

    Returns:
        The summary (``complete`` False if a demo was skipped or the run interrupted).

    Raises:
        RecordingImportError: If the input holds no demonstration at all, ``--units`` is
            needed but missing, or the output directory is unusable, locked or holds a
            dataset made with other settings.
    """
    started = time.monotonic()
    sources, ignored = discover_sources(config.source_dir)
    if not sources:
        raise RecordingImportError(
            f"source_dir (--from): expected demo sub-directories or .npz files in "
            f"{config.source_dir}, got none (entries: {ignored[:10]})"
        )
    declared = _declarations(sources)
    _check_units_given(config, sources, declared)
    out_dir = prepare_out_dir(config.out_dir)
    with DirectoryLock(out_dir), FileLogging(out_dir / COLLECT_LOG):
        ensure_meta(config.dataset_meta(), out_dir, RecordingImportError)
        remove_stale_temporaries(out_dir)
        for name in ignored:
            logger.warning("%s: ignored (neither a demo directory nor an .npz file)",
                           config.source_dir / name)
        summary = _ImportRun(config, out_dir, sources, declared).execute()
    summary.ignored = ignored
    summary.wall_s = round(time.monotonic() - started, 3)
    return summary


class _ImportRun:
    """One import run, holding the directory lock."""

    def __init__(
        self, config: ImportConfig, out_dir: Path, sources: list[DemoSource],
        declared: dict[str, Declaration | CloudFileError | DemoSourceError],
    ) -> None:
        self.config = config
        self.out_dir = out_dir
        self.sources = sources
        self.declared = declared
        self.state = read_directory_state(out_dir)
        self.summary = ImportSummary(
            from_dir=str(config.source_dir), out=str(out_dir), task=config.task,
            split=config.split, found=len(sources),
        )
        self.logged_errors = {
            (entry.get("source"), entry.get("file"), entry.get("error"))
            for entry in read_jsonl(out_dir / REJECTED_LOG)
        }
        self.next_seed = config.first_seed
        # Seeds declared by demos still to import: never given to another demo.
        self.claimed: dict[int, str] = {}
        self.rejected_log: JsonlAppender | None = None

    def execute(self) -> ImportSummary:
        """Imports the pending demos; returns the summary."""
        pending = self._pending()
        logger.info(
            "import %d demo(s) from %s into %s (%s split): %d already imported, %d new",
            len(self.sources), self.config.source_dir, self.out_dir, self.config.split,
            self.summary.already_imported, len(pending),
        )
        with JsonlAppender(self.out_dir / REJECTED_LOG) as rejected_log:
            self.rejected_log = rejected_log
            try:
                for source, declaration in self._claim_declared_seeds(pending):
                    self._import_one(source, declaration)
            except KeyboardInterrupt as interrupt:
                self.summary.interrupted = True
                logger.warning("interrupted (%s); the demos written so far are kept",
                               interrupt or "Ctrl-C")
        self.summary.demos = len(DemoDataset(self.out_dir))
        self.summary.complete = not self.summary.skipped and not self.summary.interrupted
        return self.summary

    def _pending(self) -> list[DemoSource]:
        """The sources not imported yet; already imported ones are checked for changes."""
        pending = []
        for source in self.sources:
            stored = self.state.by_source.get(str(source.path))
            if stored is None:
                pending.append(source)
                continue
            self.summary.already_imported += 1
            seed, stored_digest = stored
            try:
                digest = source_digest(source)
            except (DemoSourceError, OSError) as error:
                digest = f"unreadable: {error}"
            if stored_digest is not None and digest != stored_digest:
                logger.warning(
                    "%s: imported earlier as seed %d but its files changed since; not "
                    "re-imported (delete %s to import it again)", source.path, seed,
                    self.out_dir / DEMOS_DIR / demo_file_name(seed),
                )
                self.summary.changed.append({"source": source.name, "seed": seed})
        return pending

    def _claim_declared_seeds(
        self, pending: list[DemoSource]
    ) -> list[tuple[DemoSource, Declaration]]:
        """Reserves the declared seeds (first come in sorted order wins); reports errors."""
        usable = []
        low, high = _split_seed_range(self.config.split)
        for source in pending:
            declaration = self.declared[source.name]
            if not isinstance(declaration, Declaration):
                self._skip(source, declaration.path, declaration.problem)
                continue
            seed = declaration.seed
            if seed is not None:
                problem = None
                if not low <= seed <= high:
                    problem = (f"seed: expected {low} <= seed <= {high} for the "
                               f"{self.config.split} split, got {seed}")
                elif seed in self.state.used_seeds:
                    problem = (f"seed: expected a seed not used in {self.out_dir}, got {seed} "
                               f"(demos/{demo_file_name(seed)} exists)")
                elif seed in self.claimed:
                    problem = (f"seed: expected a seed no other demo declares, got {seed} "
                               f"(also declared by {self.claimed[seed]})")
                if problem is not None:
                    self._skip(source, declaration.path, problem)
                    continue
                self.claimed[seed] = source.name
            usable.append((source, declaration))
        return usable

    def _free_seed(self) -> int:
        """The next seed from ``first_seed`` that no demo uses or declares (not taken)."""
        seed = self.next_seed
        while seed in self.state.used_seeds or seed in self.claimed:
            seed += 1
        low, high = _split_seed_range(self.config.split)
        if not low <= seed <= high:
            raise DemoSourceError(
                self.out_dir, f"seed: expected a free seed in {low}..{high}, got none left"
            )
        return seed

    def _import_one(self, source: DemoSource, declaration: Declaration) -> None:
        """Reads, converts and atomically writes one demo (or reports why not)."""
        units = declaration.units or self.config.units
        if units is None:  # only if a demo lost its declaration since the check
            self._skip(source, declaration.path, "units: expected m or mm (meta.json or "
                                                 "--units), got none")
            return
        try:
            loaded = load_clouds(source, units)
            digest = source_digest(source)
            seed = declaration.seed if declaration.seed is not None else self._free_seed()
            record = DemoRecord(
                task=self.config.task,
                seed=seed,
                initial_object_cloud=loaded[DEMO_INITIAL_CLOUD],
                context_cloud=loaded[DEMO_CONTEXT_CLOUD],
                final_object_cloud=loaded[DEMO_FINAL_CLOUD],
                waypoint_clouds=loaded["waypoint_clouds"],
                success_percentage=IMPORT_SUCCESS_PERCENTAGE,
                success=True,
                scene_params=self._scene_params(source, declaration, units, digest, loaded),
            )
            payload = encode_record(record, self.config.split)
        except (CloudFileError, DemoSourceError) as error:
            self._skip(source, error.path, error.problem)
            return
        except DemoRecordError as error:
            self._skip(source, source.path, str(error))
            return
        except OSError as error:
            path = Path(error.filename) if error.filename else source.path
            self._skip(source, path, f"unreadable: {error.strerror or error}")
            return
        atomic_write_bytes(self.out_dir / DEMOS_DIR / demo_file_name(seed), payload)
        self.state.used_seeds.add(seed)
        self.claimed.pop(seed, None)
        if declaration.seed is None:
            self.next_seed = seed + 1
        self.summary.new_demos += 1
        self.summary.imported.append({"source": source.name, "seed": seed})
        logger.info("imported %s as seed %d (%s, %d/%d/%d points)", source.name, seed, units,
                    len(record.initial_object_cloud), len(record.context_cloud),
                    len(record.final_object_cloud))

    def _scene_params(
        self, source: DemoSource, declaration: Declaration, units: str, digest: str,
        loaded: dict[str, Any],
    ) -> dict[str, Any]:
        """Where the demo came from, stored in the record."""
        params: dict[str, Any] = {
            "source": SOURCE_TAG,
            "source_path": str(source.path),
            "source_name": source.name,
            "source_units": units,
            "source_units_from": "demo" if declaration.units else "--units",
            "source_sha256": digest,
            "source_files": loaded["files"],
        }
        if declaration.meta:
            params["source_meta"] = declaration.meta
        return params

    def _skip(self, source: DemoSource, path: Path, problem: str) -> None:
        """Reports a demo that cannot be imported: log, summary and rejected.jsonl."""
        logger.error("skipping %s: %s: %s", source.name, path, problem)
        self.summary.skipped.append({"source": source.name, "file": str(path), "error": problem})
        key = (str(source.path), str(path), problem)
        if key in self.logged_errors or self.rejected_log is None:
            return
        self.logged_errors.add(key)
        self.rejected_log.append({"source": key[0], "file": key[1], "error": problem,
                                  "time_unix_s": time.time()})
