"""Collection workers: the per-seed job, and the local-process and Ray back-ends.

Design: workers are pure. A worker runs the demonstration function for one seed,
validates the returned :class:`DemoRecord` and encodes it into the bytes of its final
HDF5 file; it returns a small outcome dict of builtins. Only the parent process writes
into the dataset directory. That keeps one writer per directory (no races on the logs,
one place that fsyncs and renames), lets Ray workers on other machines contribute without
a shared file system, and means a worker orphaned by a SIGKILLed parent can never write a
late file into a directory that a resumed run now owns. The HDF5 encoding still runs in
the workers, in parallel. Nothing pickled is ever stored on disk.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Hashable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor
from concurrent.futures import wait as wait_futures
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

from defgoal_sys.data.demo_functions import DemoFunction, resolve_demo_function
from defgoal_sys.data.hdf5_format import encode_record
from defgoal_sys.data.record import DemoRecord

logger = logging.getLogger(__name__)

STATUS_OK = "ok"  # payload holds the demo file
STATUS_REJECTED = "rejected"  # demonstrator verdict false (training split): not stored
STATUS_FAILED = "failed"  # the demonstration raised or returned something invalid
STATUS_FATAL = "fatal"  # demo function cannot be loaded or yields another task: abort
# Object-store size of a Ray instance started with --ray-address local (bytes).
RAY_LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


@dataclass(frozen=True)
class DemoJob:
    """Everything a worker needs for one seed (plain, picklable fields).

    Attributes:
        demo_function: ``"module:function"`` of the demonstrator.
        task: Task name the record must carry.
        seed: Seed of the configuration.
        split: ``"train"`` or ``"test"`` (stored in the demo file).
        keep_unsuccessful: Store demos whose verdict is false (test split) instead of
            rejecting them.
        scenario_path: Scenario file for the demonstrator, or None.
        overrides: ``--set`` overrides (dotted key -> value); a copy reaches the function.
    """

    demo_function: str
    task: str
    seed: int
    split: str
    keep_unsuccessful: bool
    scenario_path: str | None = None
    overrides: dict[str, Any] = field(default_factory=dict)


_FUNCTION_CACHE: dict[str, DemoFunction] = {}


def _outcome(job: DemoJob, status: str, started: float, **values: Any) -> dict[str, Any]:
    """Builds the outcome dict returned by :func:`run_demo_job`."""
    outcome = {
        "seed": job.seed,
        "status": status,
        "success": None,
        "success_percentage": None,
        "payload": None,
        "error": None,
        "traceback": None,
        "elapsed_s": time.monotonic() - started,
        "pid": os.getpid(),
    }
    outcome.update(values)
    return outcome


class TaskMismatchError(ValueError):
    """The demo function produces records of another task: a configuration error."""


def _check_returned(job: DemoJob, record: Any) -> None:
    """Raises if the demonstrator's return value breaks the contract.

    Raises:
        TypeError: If it is not a DemoRecord.
        ValueError: If it carries another seed.
        TaskMismatchError: If it carries another task (fatal for the whole run).
    """
    if not isinstance(record, DemoRecord):
        raise TypeError(f"demo function returned {type(record).__name__}, expected DemoRecord")
    if record.task != job.task:
        raise TaskMismatchError(
            f"demo function {job.demo_function!r} returned task {record.task!r}, expected "
            f"{job.task!r} (the task named on the command line)"
        )
    if record.seed != job.seed:
        raise ValueError(f"demo function returned seed {record.seed}, expected {job.seed}")


def run_demo_job(job: DemoJob) -> dict[str, Any]:
    """Runs one demonstration and returns its outcome (never raises for a bad seed).

    Args:
        job: The seed and settings.

    Returns:
        Dict with ``seed``, ``status`` (``"ok"``, ``"rejected"``, ``"failed"``,
        ``"fatal"``), ``success``, ``success_percentage``, ``payload`` (the demo file's
        bytes for ``"ok"``), ``error`` and ``traceback`` (strings for failures),
        ``elapsed_s`` and ``pid``.
    """
    started = time.monotonic()
    try:
        function = _FUNCTION_CACHE.get(job.demo_function)
        if function is None:
            function = resolve_demo_function(job.demo_function)
            _FUNCTION_CACHE[job.demo_function] = function
    except Exception as error:  # noqa: BLE001 - e.g. ImportError inside the module: fatal
        return _outcome(job, STATUS_FATAL, started, error=str(error),
                        traceback=traceback.format_exc())
    try:
        record = function(
            job.seed,
            scenario_path=job.scenario_path,
            overrides=dict(job.overrides) if job.overrides else None,
        )
        _check_returned(job, record)
        verdict = {"success": record.success, "success_percentage": record.success_percentage}
        if not record.success and not job.keep_unsuccessful:
            return _outcome(job, STATUS_REJECTED, started, **verdict)
        payload = encode_record(record, job.split)
    except TaskMismatchError as error:
        return _outcome(job, STATUS_FATAL, started, error=str(error), traceback=None)
    except Exception as error:  # noqa: BLE001 - any demonstrator error fails only this seed
        return _outcome(job, STATUS_FAILED, started, error=f"{type(error).__name__}: {error}",
                        traceback=traceback.format_exc())
    return _outcome(job, STATUS_OK, started, payload=payload, **verdict)


class WorkerLostError(RuntimeError):
    """The process running a job died (crash, OOM kill) before returning an outcome.

    Attributes:
        attributed: True if the job ran alone in its process, so the death is its own;
            False if it may have been collateral (another job in the same local pool
            killed the pool), in which case the job should be re-run in isolation.
    """

    def __init__(self, message: str, *, attributed: bool) -> None:
        super().__init__(message)
        self.attributed = attributed


def _init_local_worker() -> None:
    """Initialiser of local worker processes.

    The parent handles Ctrl-C and stops the pool itself; math libraries get one thread
    per worker (set before the demonstrator's modules are imported).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for variable in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(variable, "1")


class LocalBackend:
    """Runs jobs in local worker processes (``spawn`` context; Drake/torch are not fork-safe).

    To bound leaks, the process pool is recycled: after ``max_tasks_per_child x workers``
    submissions a fresh pool takes new jobs and the old one is shut down once its jobs
    are done, so each worker process runs ``max_tasks_per_child`` jobs on average (and
    never more than ``max_tasks_per_child x workers``). ``ProcessPoolExecutor``'s own
    ``max_tasks_per_child`` is not used: on Python 3.11-3.13 replacing a worker that
    reached the limit can break the pool or hang it (CPython issue 115634); it did
    break pools here on Python 3.12.1.
    """

    name = "local"

    def __init__(self, workers: int, max_tasks_per_child: int) -> None:
        """Starts the pool.

        Args:
            workers: Number of worker processes, >= 1.
            max_tasks_per_child: Average jobs per worker process before it is replaced.
        """
        self.workers = workers
        self._jobs_per_pool = workers * max_tasks_per_child
        self._executor = self._new_executor()
        self._submitted_to_current = 0
        self._owner: dict[Future, ProcessPoolExecutor] = {}
        self._retired: list[ProcessPoolExecutor] = []
        self._isolation: ProcessPoolExecutor | None = None
        self._isolated_future: Future | None = None

    def _new_executor(self, workers: int | None = None) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=workers or self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_local_worker,
        )

    def _replace_current(self) -> None:
        """Moves new submissions to a fresh pool; the old one drains and is shut down."""
        self._retired.append(self._executor)
        self._executor = self._new_executor()
        self._submitted_to_current = 0
        self._shut_down_drained()

    def _shut_down_drained(self) -> None:
        """Shuts down retired pools none of whose jobs is still pending."""
        pending = {self._owner[f] for f in self._owner if not f.done()}
        for executor in [e for e in self._retired if e not in pending]:
            executor.shutdown(wait=False)
            self._retired.remove(executor)

    def submit(self, job: DemoJob) -> Future:
        """Queues a job; returns its handle."""
        if self._submitted_to_current >= self._jobs_per_pool:
            self._replace_current()
        try:
            future = self._executor.submit(run_demo_job, job)
        except BrokenProcessPool:
            self._replace_current()
            future = self._executor.submit(run_demo_job, job)
        self._submitted_to_current += 1
        self._owner[future] = self._executor
        return future

    def can_isolate(self) -> bool:
        """Whether :meth:`submit_isolated` may be called now (no isolated job running)."""
        return self._isolated_future is None

    def submit_isolated(self, job: DemoJob) -> Future:
        """Runs a job alone in a one-process pool, so a worker death is attributable."""
        if self._isolated_future is not None:
            raise RuntimeError("an isolated job is already running")
        if self._isolation is None:
            self._isolation = self._new_executor(workers=1)
        self._isolated_future = self._isolation.submit(run_demo_job, job)
        return self._isolated_future

    def wait(self, handles: Sequence[Hashable], timeout_s: float) -> list[Hashable]:
        """Handles among ``handles`` that finished (blocks up to ``timeout_s``)."""
        done, _ = wait_futures(handles, timeout=timeout_s, return_when=FIRST_COMPLETED)
        return list(done)

    def result(self, handle: Future) -> dict[str, Any]:
        """The outcome of a finished job (its handle is forgotten afterwards).

        Raises:
            WorkerLostError: If the worker process died; a broken pool is replaced.
        """
        isolated = handle is self._isolated_future
        if isolated:
            self._isolated_future = None
        owner = self._owner.pop(handle, None)
        try:
            return handle.result()
        except BrokenProcessPool as error:
            if isolated and self._isolation is not None:
                self._isolation.shutdown(wait=False)
                self._isolation = None
            elif owner is self._executor:
                logger.error("a worker process died; starting a new process pool")
                self._replace_current()
            raise WorkerLostError(f"worker process died: {error}", attributed=isolated) from error
        finally:
            if self._retired:
                self._shut_down_drained()

    def shutdown(self) -> None:
        """Cancels queued jobs and waits for the running ones (their results are dropped).

        Waiting, rather than terminating workers, keeps the pools' result pipes intact: a
        worker terminated while writing its result leaves a partial message that blocks
        the executor's manager thread, and with it interpreter exit. At most one job per
        worker (plus one queued) is waited for. A KeyboardInterrupt during the wait
        terminates the workers and propagates (the CLI then exits at once).
        """
        executors = [e for e in (*self._retired, self._executor, self._isolation) if e]
        running = sum(1 for future in self._owner if not future.done())
        running += int(self._isolated_future is not None and not self._isolated_future.done())
        if running:
            logger.info("waiting for up to %d running demonstration(s) to finish", running)
        try:
            for executor in executors:
                executor.shutdown(wait=True, cancel_futures=True)
        except KeyboardInterrupt:
            for executor in executors:
                _terminate_workers(executor)
            raise
        finally:
            self._retired = []
            self._owner = {}
            self._isolation = None
            self._isolated_future = None


def _terminate_workers(executor: ProcessPoolExecutor) -> None:
    """Terminates an executor's worker processes (forced abort only; see shutdown)."""
    terminate = getattr(executor, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    # Python < 3.14 has no public way to stop running workers; they only compute (the
    # parent is the only writer), so terminating them loses nothing but their jobs.
    for process in list((getattr(executor, "_processes", None) or {}).values()):
        process.terminate()


class RayBackend:
    """Runs the same jobs as Ray tasks (one CPU each).

    ``address="local"`` starts a private local Ray instance with ``workers`` CPUs; any
    other address connects to that cluster (``defgoal_sys`` and the demo function's
    module must be importable on its nodes).
    """

    name = "ray"

    def __init__(self, address: str, workers: int) -> None:
        """Connects to (or starts) Ray.

        Args:
            address: ``"local"``, ``"auto"`` or a cluster address such as
                ``"ray://head:10001"`` / ``"10.0.0.5:6379"``.
            workers: Jobs to keep in flight; with ``"local"`` also the CPUs to start.
        """
        import ray

        self._ray = ray
        self.workers = workers
        options: dict[str, Any] = {"address": address, "include_dashboard": False}
        if address == "local":
            _export_import_path()
            options.update(num_cpus=workers, object_store_memory=RAY_LOCAL_OBJECT_STORE_BYTES)
        ray.init(**options)
        self._remote = ray.remote(num_cpus=1, max_retries=1)(run_demo_job)

    def submit(self, job: DemoJob) -> Any:
        """Submits a job as a Ray task; returns its ObjectRef."""
        return self._remote.remote(job)

    def can_isolate(self) -> bool:
        """Always True: every Ray task runs alone in its worker process."""
        return True

    def submit_isolated(self, job: DemoJob) -> Any:
        """Same as :meth:`submit` (Ray attributes worker deaths to their task)."""
        return self.submit(job)

    def wait(self, handles: Sequence[Hashable], timeout_s: float) -> list[Hashable]:
        """ObjectRefs among ``handles`` that finished (blocks up to ``timeout_s``)."""
        done, _ = self._ray.wait(list(handles), num_returns=1, timeout=timeout_s)
        return done

    def result(self, handle: Any) -> dict[str, Any]:
        """The outcome of a finished task.

        Raises:
            WorkerLostError: If Ray lost the task (worker or node died).
        """
        try:
            return self._ray.get(handle)
        except self._ray.exceptions.RayError as error:
            raise WorkerLostError(f"Ray task lost: {error}", attributed=True) from error

    def shutdown(self) -> None:
        """Shuts Ray down (disconnects; a local instance is stopped)."""
        self._ray.shutdown()


def _export_import_path() -> None:
    """Lets a local Ray instance's workers import what this process imports.

    Local Ray workers inherit this process's environment; prepend the project root (the
    directory above ``defgoal_sys``) and the working directory to ``PYTHONPATH``.
    """
    import defgoal_sys

    project_root = os.path.dirname(os.path.dirname(os.path.abspath(defgoal_sys.__file__)))
    entries = [project_root, os.getcwd()]
    existing = os.environ.get("PYTHONPATH")
    if existing:
        entries.append(existing)
    os.environ["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(entries))
