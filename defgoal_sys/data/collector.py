"""Crash-safe, resumable collection of demonstrations into a dataset directory.

The parent process is the only writer (see :mod:`defgoal_sys.data.workers` for why).
Every outcome is made durable before the next one is handled: a kept demo as an atomic
``demos/demo_<seed>.hdf5``, a rejected or failed seed as one fsynced JSONL line. A run
derives its whole state from the directory, so a SIGKILL at any moment loses at most the
demos in flight, and a re-run with the same ``out_dir`` resumes without repeating a seed.
"""

from __future__ import annotations

import fcntl
import heapq
import itertools
import json
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from tqdm import tqdm

from defgoal_sys.constants import TEST_SEED_OFFSET, TEST_SET_SIZE
from defgoal_sys.data.atomic_io import TMP_SUFFIX, JsonlAppender, atomic_write_bytes
from defgoal_sys.data.dataset import (
    COLLECT_LOG,
    DEMOS_DIR,
    FAILED_LOG,
    LOCK_FILE,
    REJECTED_LOG,
    DatasetError,
    DatasetMeta,
    DemoDataset,
    file_sha256,
    logged_seeds,
    read_meta,
    write_meta,
)
from defgoal_sys.data.demo_functions import (
    DEMO_FUNCTIONS,
    UnknownTaskError,
    current_demo_function_path,
    demo_function_path,
)
from defgoal_sys.data.hdf5_format import SPLIT_TEST, SPLIT_TRAIN, demo_file_name
from defgoal_sys.data.split import held_out_seeds, spare_held_out_seeds
from defgoal_sys.data.workers import (
    STATUS_FAILED,
    STATUS_FATAL,
    STATUS_OK,
    STATUS_REJECTED,
    DemoJob,
    LocalBackend,
    RayBackend,
    WorkerLostError,
)

logger = logging.getLogger(__name__)

# Seconds the collector blocks waiting for outcomes before re-checking its state.
_WAIT_TIMEOUT_S = 1.0


class CollectError(ValueError):
    """Invalid collection settings, unusable output directory, or a broken demo function."""


def _check_positive_int(value: Any, name: str, minimum: int = 1) -> None:
    """Raises CollectError unless ``value`` is an int >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise CollectError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise CollectError(f"{name}: expected >= {minimum}, got {value}")


@dataclass(frozen=True)
class CollectConfig:
    """Settings of one collection run.

    Attributes:
        task: Task name (a key of ``DEMO_FUNCTIONS`` unless ``demo_function`` is given).
        out_dir: Dataset directory (created if needed; an existing one is resumed).
        num_demos: Demos the directory must hold at the end. Training split: successful
            demos; test split: held-out configurations (default and maximum 100).
        workers: Parallel workers (local processes or Ray tasks in flight), >= 1.
        seed_start: First training seed tried (training split only), >= 0.
        test_set: Collect the held-out test configurations (seeds from
            ``TEST_SEED_OFFSET``), keeping rollouts regardless of success.
        scenario_path: Scenario YAML passed to the demonstrator, or None (task default).
        overrides: ``key -> value`` overrides passed to the demonstrator.
        ray_address: Run jobs on Ray (``"local"`` starts a private instance) instead of
            local processes; None for local processes.
        demo_function: Explicit ``"module:function"`` demonstrator (overrides the
            registry lookup by ``task``).
        max_attempts: Bound on attempts (seeds submitted) in this run; default
            ``10 * missing + 10``.
        max_tasks_per_child: Average jobs per local worker process before the pool is
            recycled (bounds leaks; see LocalBackend).
        retry_failed: Try seeds recorded in ``failed.jsonl`` again.
        progress: Show a tqdm progress bar on stderr.
    """

    task: str
    out_dir: Path
    num_demos: int | None = None
    workers: int = 1
    seed_start: int = 0
    test_set: bool = False
    scenario_path: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    ray_address: str | None = None
    demo_function: str | None = None
    max_attempts: int | None = None
    max_tasks_per_child: int = 20
    retry_failed: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        """Validates and normalises the settings (messages: expected vs got)."""
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        self._check_task()
        if self.num_demos is None and not self.test_set:
            raise CollectError("num_demos: expected an int >= 1 (--demos N), got none")
        target = TEST_SET_SIZE if self.num_demos is None else self.num_demos
        _check_positive_int(target, "num_demos (--demos)")
        object.__setattr__(self, "num_demos", target)
        _check_positive_int(self.workers, "workers (--workers)")
        _check_positive_int(self.seed_start, "seed_start (--seed-start)", minimum=0)
        _check_positive_int(self.max_tasks_per_child, "max_tasks_per_child")
        if self.max_attempts is not None:
            _check_positive_int(self.max_attempts, "max_attempts (--max-attempts)")
        if self.test_set:
            self._check_test_set()
        elif self.seed_start >= TEST_SEED_OFFSET:
            raise CollectError(
                f"seed_start: expected < TEST_SEED_OFFSET = {TEST_SEED_OFFSET} (training "
                f"seeds never enter the held-out range), got {self.seed_start}"
            )
        self._check_scenario_and_overrides()

    def _check_task(self) -> None:
        if not isinstance(self.task, str) or not self.task.strip():
            raise CollectError(f"task: expected a non-empty task name, got {self.task!r}")
        if self.demo_function is None and self.task not in DEMO_FUNCTIONS:
            raise CollectError(
                f"task: expected a registered task {sorted(DEMO_FUNCTIONS)} (or --demo-fn "
                f"module:function), got {self.task!r}"
            )
        try:
            demo_function_path(self.demo_function or self.task)
        except UnknownTaskError as error:
            raise CollectError(f"demo_function (--demo-fn): {error}") from error

    def _check_test_set(self) -> None:
        if self.num_demos > TEST_SET_SIZE:
            raise CollectError(
                f"num_demos: expected <= TEST_SET_SIZE = {TEST_SET_SIZE} with --test-set, "
                f"got {self.num_demos}"
            )
        if self.seed_start != 0:
            raise CollectError(
                f"seed_start: expected none with --test-set (test seeds are fixed from "
                f"{TEST_SEED_OFFSET}), got {self.seed_start}"
            )

    def _check_scenario_and_overrides(self) -> None:
        if self.scenario_path is not None:
            scenario = Path(self.scenario_path)
            if not scenario.is_file():
                raise CollectError(
                    f"scenario_path (--scenario): expected an existing file, got {scenario}"
                )
            object.__setattr__(self, "scenario_path", str(scenario.resolve()))
        if not isinstance(self.overrides, dict):
            raise CollectError(
                f"overrides: expected a dict, got {type(self.overrides).__name__}"
            )
        try:
            json.dumps(self.overrides, allow_nan=False)
        except (TypeError, ValueError) as error:
            raise CollectError(f"overrides: expected JSON-serialisable values: {error}") from error

    @property
    def split(self) -> str:
        """``"test"`` with ``test_set`` else ``"train"``."""
        return SPLIT_TEST if self.test_set else SPLIT_TRAIN

    @property
    def demo_function_path(self) -> str:
        """The ``"module:function"`` of the demonstrator."""
        return demo_function_path(self.demo_function or self.task)

    def dataset_meta(self) -> DatasetMeta:
        """The ``meta.json`` content this configuration writes / must match."""
        return DatasetMeta(
            task=self.task,
            split=self.split,
            demo_function=self.demo_function_path,
            scenario_path=self.scenario_path,
            scenario_sha256=file_sha256(self.scenario_path) if self.scenario_path else None,
            overrides=dict(self.overrides),
        )


@dataclass
class CollectSummary:
    """Result of a collection run (printed by the CLI as one JSON line).

    Attributes:
        demos: Demos in the directory now (training: successful ones).
        attempts: Outcomes handled in this run (kept + rejected + failed).
        rejected: Seeds rejected in this run (verdict false, training split).
        failed: Seeds that failed in this run (raised or worker died).
        wall_s: Wall-clock duration of the run in seconds.
        out: The dataset directory.
        target: The requested number of demos.
        new_demos: Demos written in this run.
        rejected_total: Rejected seeds recorded in the directory.
        failed_total: Failed seeds recorded in the directory.
        complete: Whether ``demos >= target``.
        stop_reason: ``"target_reached"``, ``"already_complete"``, ``"max_attempts"``,
            ``"seeds_exhausted"`` or ``"interrupted"``.
        task: Task name.
        split: ``"train"`` or ``"test"``.
        backend: ``"local"``, ``"ray"`` or ``"none"`` (nothing to do).
    """

    demos: int
    attempts: int
    rejected: int
    failed: int
    wall_s: float
    out: str
    target: int
    new_demos: int
    rejected_total: int
    failed_total: int
    complete: bool
    stop_reason: str
    task: str
    split: str
    backend: str

    def to_json(self) -> dict[str, Any]:
        """The summary as a JSON-serialisable dict."""
        return asdict(self)


def prepare_out_dir(out_dir: Path) -> Path:
    """Creates ``out_dir`` and ``out_dir/demos``; raises CollectError if unusable."""
    try:
        (out_dir / DEMOS_DIR).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CollectError(
            f"out_dir (--out): expected a creatable, writable directory, got {out_dir} "
            f"({error})"
        ) from error
    if not os.access(out_dir, os.W_OK | os.X_OK) or not os.access(
        out_dir / DEMOS_DIR, os.W_OK | os.X_OK
    ):
        raise CollectError(f"out_dir (--out): expected a writable directory, got {out_dir}")
    return out_dir


class DirectoryLock:
    """Exclusive ``flock`` on ``DIR/.lock``: one collector per directory (freed on SIGKILL)."""

    def __init__(self, directory: Path) -> None:
        self._path = directory / LOCK_FILE
        self._descriptor = -1

    def __enter__(self) -> DirectoryLock:
        try:
            self._descriptor = os.open(self._path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as error:
            raise CollectError(
                f"out_dir (--out): expected a writable directory, cannot create "
                f"{self._path} ({error})"
            ) from error
        try:
            fcntl.flock(self._descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as error:
            os.close(self._descriptor)
            raise CollectError(
                f"out_dir (--out): expected no other collector on {self._path.parent}, but "
                f"{self._path} is locked by another process"
            ) from error
        os.ftruncate(self._descriptor, 0)
        os.write(self._descriptor, f"{os.getpid()}\n".encode())
        return self

    def __exit__(self, *exc_info: object) -> None:
        os.close(self._descriptor)


class FileLogging:
    """Adds a ``DIR/collect.log`` handler to the ``defgoal_sys`` logger for one run."""

    def __init__(self, path: Path) -> None:
        self._handler = logging.FileHandler(path, encoding="utf-8")
        self._handler.setFormatter(
            logging.Formatter("%(asctime)s %(process)d %(levelname)s %(name)s: %(message)s")
        )
        self._logger = logging.getLogger("defgoal_sys")
        self._previous_level = self._logger.level

    def __enter__(self) -> FileLogging:
        self._logger.addHandler(self._handler)
        if self._logger.getEffectiveLevel() > logging.INFO:
            self._logger.setLevel(logging.INFO)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._logger.removeHandler(self._handler)
        self._logger.setLevel(self._previous_level)
        self._handler.close()


def ensure_meta(requested: DatasetMeta, out_dir: Path, error_type: type[Exception] = CollectError) -> None:
    """Writes ``meta.json`` for a new directory, or checks an existing one matches.

    Args:
        requested: The metadata this run writes.
        out_dir: The dataset directory.
        error_type: Exception raised on a mismatch (the calling CLI's error).

    Raises:
        error_type: If the directory holds demos without ``meta.json``, an unreadable
            ``meta.json``, or one made with other settings.
    """
    try:
        stored = read_meta(out_dir)
    except DatasetError as error:
        raise error_type(f"out_dir (--out): {error}; use a fresh --out") from error
    if stored is None:
        if any((out_dir / DEMOS_DIR).glob("demo_*")):
            raise error_type(
                f"out_dir (--out): expected a dataset with meta.json or an empty directory, "
                f"got demo files without meta.json in {out_dir}"
            )
        write_meta(out_dir, requested)
        return
    # A dataset made before its demonstration function moved names the old path.
    stored = replace(stored, demo_function=current_demo_function_path(stored.demo_function))
    differences = stored.differences(requested)
    if differences:
        raise error_type(
            f"out_dir (--out): {out_dir} holds a dataset made with other settings "
            f"({'; '.join(differences)}); use another --out"
        )


def remove_stale_temporaries(out_dir: Path) -> None:
    """Deletes ``.*.tmp`` files left by interrupted writes (safe: we hold the lock)."""
    stale = [
        path
        for directory in (out_dir, out_dir / DEMOS_DIR)
        for path in directory.iterdir()
        if path.name.startswith(".") and path.name.endswith(TMP_SUFFIX)
    ]
    for path in stale:
        path.unlink(missing_ok=True)
    if stale:
        logger.info("removed %d temporary file(s) of interrupted writes", len(stale))


def collect(config: CollectConfig) -> CollectSummary:
    """Collects demonstrations until ``config.out_dir`` holds ``config.num_demos``.

    A run that reaches the target while seeds in flight at a worker death still await
    their isolated re-run re-runs those first, so every worker death is attributed.

    Args:
        config: The run's settings.

    Returns:
        The run summary (``complete`` False if the attempt bound or the seeds ran out, or
        the run was interrupted).

    Raises:
        CollectError: On an unusable or incompatible output directory, a directory locked
            by another collector, or a demo function that cannot be loaded.
    """
    started = time.monotonic()
    out_dir = prepare_out_dir(config.out_dir)
    with DirectoryLock(out_dir), FileLogging(out_dir / COLLECT_LOG):
        ensure_meta(config.dataset_meta(), out_dir)
        remove_stale_temporaries(out_dir)
        return _CollectionRun(config, out_dir, started).execute()


class _CollectionRun:
    """State and loop of one collection run (holding the directory lock)."""

    def __init__(self, config: CollectConfig, out_dir: Path, started: float) -> None:
        self.config = config
        self.out_dir = out_dir
        self.started = started
        dataset = DemoDataset(out_dir)
        self.demo_seeds = set(dataset.seeds)
        self.rejected_seeds = logged_seeds(out_dir / REJECTED_LOG)
        self.failed_seeds = logged_seeds(out_dir / FAILED_LOG)
        self.counts = {"attempts": 0, "new_demos": 0, "rejected": 0, "failed": 0}
        self.submitted = 0
        self.max_attempts = config.max_attempts or 10 * self.missing + 10
        self.in_flight: dict[Any, DemoJob] = {}
        # Seeds in flight when a local pool lost a worker, a heap: re-run alone, lowest
        # seed first (the same order whatever order the lost futures were reported in).
        self.suspects: list[int] = []
        # Handles (keys of in_flight) of the suspects' isolated re-runs.
        self.reruns: set[Any] = set()
        self.seed_source = self._seed_source()
        self.stop_reason = "target_reached"
        self.backend_name = "none"
        self.logs: dict[str, JsonlAppender] = {}
        logger.info(
            "collect %s (%s split) into %s: %d demo(s) present, %d rejected and %d failed "
            "seed(s) recorded, target %d",
            config.task, config.split, out_dir, len(self.demo_seeds),
            len(self.rejected_seeds), len(self.failed_seeds), config.num_demos,
        )

    @property
    def missing(self) -> int:
        """Demos still needed to reach the target."""
        return max(0, self.config.num_demos - len(self.demo_seeds))

    def _resolved(self, seed: int) -> bool:
        """Whether a seed already has an outcome that must not be repeated."""
        if seed in self.demo_seeds or seed in self.rejected_seeds:
            return True
        return seed in self.failed_seeds and not self.config.retry_failed

    def _seed_source(self) -> Iterator[int]:
        """Yields the seeds still to try, in order."""
        if self.config.test_set:
            # Spares stand in for configurations that could not be simulated (failed).
            candidates: Iterator[int] = itertools.chain(held_out_seeds(self.config.num_demos),
                                                        spare_held_out_seeds())
        else:
            candidates = itertools.count(self.config.seed_start)
        for seed in candidates:
            if seed >= TEST_SEED_OFFSET and not self.config.test_set:
                return
            if not self._resolved(seed):
                yield seed

    def _capacity(self) -> int:
        """Jobs to keep in flight: two per worker, fewer near the end of a training run."""
        pool = 2 * self.config.workers
        if self.config.test_set:
            return min(pool, self.missing)
        attempts = self.counts["attempts"]
        rate = (self.counts["new_demos"] / attempts) if attempts else 1.0
        return min(pool, math.ceil(self.missing / max(rate, 0.05)))

    def _job(self, seed: int) -> DemoJob:
        return DemoJob(
            demo_function=self.config.demo_function_path,
            task=self.config.task,
            seed=seed,
            split=self.config.split,
            keep_unsuccessful=self.config.test_set,
            scenario_path=self.config.scenario_path,
            overrides=dict(self.config.overrides),
        )

    def _fill(self, backend: LocalBackend | RayBackend) -> None:
        """Submits jobs up to the capacity, the attempt bound and the available seeds.

        A suspect's re-run runs in its own process beside the pool, so it does not take
        one of the pool's slots: a long re-run must not leave the pool idle.
        """
        while self.suspects and backend.can_isolate():
            self._submit_suspect(backend)
        while len(self.in_flight) - len(self.reruns) < self._capacity():
            if self.submitted < self.max_attempts:
                seed = next(self.seed_source, None)
                if seed is None:
                    return
                self.submitted += 1
            else:
                return
            job = self._job(seed)
            self.in_flight[backend.submit(job)] = job

    def _submit_suspect(self, backend: LocalBackend | RayBackend) -> Any:
        """Re-runs the lowest suspect seed alone; returns its handle."""
        job = self._job(heapq.heappop(self.suspects))
        handle = backend.submit_isolated(job)
        self.in_flight[handle] = job
        self.reruns.add(handle)
        return handle

    def _make_backend(self) -> LocalBackend | RayBackend:
        config = self.config
        if config.ray_address is None:
            self.backend_name = "local"
            return LocalBackend(config.workers, config.max_tasks_per_child)
        try:
            backend = RayBackend(config.ray_address, config.workers)
        except ImportError as error:
            raise CollectError(
                "ray_address (--ray-address): the 'ray' package is needed "
                "(pip install 'defgoal_sys[cluster]' or pip install ray)"
            ) from error
        self.backend_name = "ray"
        return backend

    def execute(self) -> CollectSummary:
        """Runs the loop until the target (then the suspects' re-runs), the bound or the
        seeds are reached."""
        if self.missing == 0:
            self.stop_reason = "already_complete"
            return self._summary()
        backend = self._make_backend()
        progress = tqdm(
            total=self.config.num_demos, initial=len(self.demo_seeds), unit="demo",
            desc=f"collect {self.config.task}", disable=None if self.config.progress else True,
        )
        with JsonlAppender(self.out_dir / REJECTED_LOG) as rejected_log, JsonlAppender(
            self.out_dir / FAILED_LOG
        ) as failed_log:
            self.logs = {STATUS_REJECTED: rejected_log, STATUS_FAILED: failed_log}
            try:
                self._loop(backend, progress)
            except KeyboardInterrupt as interrupt:
                self.stop_reason = "interrupted"
                logger.warning("interrupted (%s); %d job(s) in flight are dropped",
                               interrupt or "Ctrl-C", len(self.in_flight))
            finally:
                backend.shutdown()
                progress.close()
        return self._summary()

    def _loop(self, backend: LocalBackend | RayBackend, progress: tqdm) -> None:
        while self.missing > 0:
            self._fill(backend)
            if not self.in_flight:
                bound_hit = self.submitted >= self.max_attempts
                self.stop_reason = "max_attempts" if bound_hit else "seeds_exhausted"
                logger.warning(
                    "stopping with %d of %d demos: %s", len(self.demo_seeds),
                    self.config.num_demos,
                    f"max attempts ({self.max_attempts}) reached" if bound_hit
                    else "no untried seeds left",
                )
                return
            for handle in backend.wait(list(self.in_flight), _WAIT_TIMEOUT_S):
                job = self.in_flight.pop(handle)
                self.reruns.discard(handle)
                self._consume(backend, job, handle)
                progress.n = len(self.demo_seeds)
                progress.set_postfix(
                    attempts=self.counts["attempts"], rejected=self.counts["rejected"],
                    failed=self.counts["failed"], refresh=False,
                )
                progress.refresh()
                if self.missing == 0:
                    break
        self._attribute_remaining_suspects(backend)

    def _attribute_remaining_suspects(self, backend: LocalBackend | RayBackend) -> None:
        """Re-runs alone, one at a time, the suspects left when the target is reached.

        A worker died with these seeds in flight; without their re-runs the death would
        go unrecorded and its seed be tried again by the next run. Other jobs in flight
        are not waited for here (their results are dropped at shutdown), and a re-run
        that yields a demo is dropped too, so the directory keeps exactly the target.
        """
        pending = [handle for handle in self.in_flight if handle in self.reruns]
        if self.suspects or pending:
            logger.info("target reached; re-running %d suspect seed(s) alone before stopping",
                        len(self.suspects) + len(pending))
        while self.suspects or pending:
            if self.suspects and backend.can_isolate():
                pending.append(self._submit_suspect(backend))
            for handle in backend.wait(pending, _WAIT_TIMEOUT_S):
                pending.remove(handle)
                self.reruns.discard(handle)
                self._consume(backend, self.in_flight.pop(handle), handle)

    def _consume(self, backend: LocalBackend | RayBackend, job: DemoJob, handle: Any) -> None:
        """Makes one outcome durable."""
        try:
            outcome = backend.result(handle)
        except WorkerLostError as error:
            if not error.attributed:
                logger.warning("seed %d: %s; re-running it in isolation", job.seed, error)
                heapq.heappush(self.suspects, job.seed)
                return
            outcome = {"seed": job.seed, "status": STATUS_FAILED, "traceback": None,
                       "error": f"the worker process died running this seed alone: {error}"}
        status = outcome["status"]
        if status == STATUS_FATAL:
            raise CollectError(
                f"demo function {job.demo_function!r} cannot be loaded: {outcome['error']}"
            )
        if status == STATUS_OK and self.missing == 0:  # a suspect's re-run after the target
            logger.info("seed %d: demo dropped (target already reached)", job.seed)
            return
        self.counts["attempts"] += 1
        if status == STATUS_OK:
            target = self.out_dir / DEMOS_DIR / demo_file_name(job.seed)
            atomic_write_bytes(target, outcome["payload"])
            self.demo_seeds.add(job.seed)
            self.counts["new_demos"] += 1
            return
        self._log_unkept(job, outcome)

    def _log_unkept(self, job: DemoJob, outcome: dict[str, Any]) -> None:
        """Records a rejected or failed seed in its JSONL log."""
        status = outcome["status"]
        entry = {"seed": job.seed, "time_unix_s": time.time()}
        if status == STATUS_REJECTED:
            entry["success_percentage"] = outcome["success_percentage"]
            self.rejected_seeds.add(job.seed)
            self.counts["rejected"] += 1
            logger.info("seed %d rejected (success %.1f %%)", job.seed,
                        outcome["success_percentage"])
        else:
            entry["error"] = outcome["error"]
            entry["traceback"] = outcome["traceback"]
            self.failed_seeds.add(job.seed)
            self.counts["failed"] += 1
            logger.error("seed %d failed: %s\n%s", job.seed, outcome["error"],
                         outcome["traceback"] or "")
        self.logs[status].append(entry)

    def _summary(self) -> CollectSummary:
        return CollectSummary(
            demos=len(self.demo_seeds),
            attempts=self.counts["attempts"],
            rejected=self.counts["rejected"],
            failed=self.counts["failed"],
            wall_s=round(time.monotonic() - self.started, 3),
            out=str(self.out_dir),
            target=self.config.num_demos,
            new_demos=self.counts["new_demos"],
            rejected_total=len(self.rejected_seeds),
            failed_total=len(self.failed_seeds - self.demo_seeds),
            complete=self.missing == 0,
            stop_reason=self.stop_reason,
            task=self.config.task,
            split=self.config.split,
            backend=self.backend_name,
        )
