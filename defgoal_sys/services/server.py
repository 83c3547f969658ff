"""Zenoh queryables that answer goal, action and grasp-point requests.

One :class:`ServiceServer` serves any subset of the three services of one task on one Zenoh
session. Per service it declares

* a queryable on ``defgoal/<task>/<service>/**``. The ``/**`` tail makes the service see
  (and reject with ``bad_key``) queries on longer keys or wildcards that merely intersect
  its key, instead of leaving them unanswered; only the exact key
  ``defgoal/<task>/<service>`` is served;
* a liveliness token ``defgoal/@live/<task>/<service>/<instance>`` (``<instance>``: the
  session's Zenoh id), declared once the queryable is up and undeclared before it goes
  down. A server refuses to start next to a live instance of the same service
  (:class:`DuplicateServiceError`) unless told to allow it.

The queryable's callback (a Zenoh thread) only timestamps each query, reads ``client_id``
and ``timeout_ms`` from its header and puts it in a bounded :class:`FairQueue`: one FIFO
per client id, served round-robin, so one client's backlog cannot starve another; a full
queue answers ``busy`` at once. :data:`WORKERS` worker threads per service take the
requests in turn, answer ``expired`` (without computing) those whose ``timeout_ms`` would
run out before a computation finished, and compute the rest; one client has at most one
request in computation, so a client's large requests cannot hold every worker. Every request gets exactly one reply: the result, or a ``reply_err`` with the
JSON body of :func:`defgoal_sys.services.wire.error_payload`.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from types import TracebackType
from typing import Self

import numpy as np
import zenoh

from defgoal_sys.constants import (
    KEY_PREFIX,
    LIVELINESS_CHUNK,
    SERVICE_ACTION,
    SERVICE_GOAL,
    SERVICE_GRASP_POINT,
)
from defgoal_sys.models import ActionModel, GoalModel, GraspModel
from defgoal_sys.services import wire
from defgoal_sys.services.keys import (
    SERVICES,
    check_task_and_service,
    liveliness_key,
    liveliness_query,
    parse_liveliness_instance,
    service_key,
)

_LOG = logging.getLogger(__name__)
LIVE_PREFIX = f"{KEY_PREFIX}/{LIVELINESS_CHUNK}"

QUEUE_CAPACITY = 64  # requests queued per service, all clients together
QUEUE_PER_CLIENT = 32  # requests queued per service and client id
QUEUE_MAX_BYTES = 64 * 1024 * 1024  # payload bytes queued per service
ANONYMOUS = "-"  # queue of the requests that carry no client_id
# Worker threads per service. Each client has at most one request in computation, so a
# second worker serves other clients while one client's large request runs (torch
# inference of an eval-mode module from two threads is safe; the pipelines keep no state
# between calls).
WORKERS = 2
# A request with timeout_ms is computed only if now + DEADLINE_MARGIN * (recent computation
# time) is within its deadline; otherwise it is answered "expired" without computing.
DEADLINE_MARGIN = 1.25
REJECTION_LOG_LINES_PER_S = 10  # log lines about rejected requests per service and second
# Exceptions a model may raise on bad numerics or input it dislikes; they become
# "model_error" replies. torch errors are RuntimeError subclasses.
MODEL_EXCEPTIONS: tuple[type[BaseException], ...] = (
    RuntimeError,
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    ArithmeticError,
    MemoryError,
)


Compute = Callable[[Mapping[str, np.ndarray]], Mapping[str, object]]


def to_wire_float32(name: str, value: object) -> np.ndarray:
    """A model output as float32 for the wire.

    float32 passes unchanged (bit for bit); float64 is rounded to nearest float32 (the
    DeformerNet and grasp pipelines compute their outputs in float64). Anything else is a
    ``model_error``.

    Args:
        name: Output array name for messages.
        value: ``np.ndarray`` (any shape) of float32 or float64.

    Returns:
        The float32 array.

    Raises:
        WireError: ``model_error`` for other types or dtypes.
    """
    if not isinstance(value, np.ndarray) or value.dtype not in (np.float32, np.float64):
        got = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise wire.WireError(
            "model_error",
            f"{name}: expected a float32/float64 numpy array from the model, got {got}",
        )
    return value if value.dtype == np.float32 else value.astype(np.float32)


def goal_compute(model: GoalModel) -> Compute:
    """Request arrays ``{current_W, context_W}`` -> reply arrays ``{goal_W}``."""

    def compute(arrays: Mapping[str, np.ndarray]) -> Mapping[str, object]:
        return {
            "goal_W": to_wire_float32(
                "goal_W", model.predict(arrays["current_W"], arrays["context_W"])
            )
        }

    return compute


def action_compute(model: ActionModel) -> Compute:
    """Request ``{current_W, goal_W, p_manip_W (A, 3)}`` -> reply
    ``{delta_p_W (A, 3), delta_R_W (A, 3, 3)}``.

    If the model has an int ``num_arms`` attribute, ``A`` must equal it (``bad_shape``).
    """
    num_arms = getattr(model, "num_arms", None)

    def compute(arrays: Mapping[str, np.ndarray]) -> Mapping[str, object]:
        p_manip_W = arrays["p_manip_W"]
        if isinstance(num_arms, int) and p_manip_W.shape[0] != num_arms:
            raise wire.WireError(
                "bad_shape",
                f"p_manip_W: expected ({num_arms}, 3) for this task's {num_arms}-arm model, got "
                f"{tuple(p_manip_W.shape)}",
            )
        result = model.predict(arrays["current_W"], arrays["goal_W"], p_manip_W)
        if not isinstance(result, tuple) or len(result) != 2:
            raise wire.WireError(
                "model_error", f"expected (delta_p_W, delta_R_W), got {type(result).__name__}"
            )
        delta_p_W, delta_R_W = result
        if np.shape(delta_p_W)[:1] != p_manip_W.shape[:1]:
            raise wire.WireError(
                "model_error",
                f"delta_p_W: expected {p_manip_W.shape[0]} arms, got shape {np.shape(delta_p_W)}",
            )
        return {
            "delta_p_W": to_wire_float32("delta_p_W", delta_p_W),
            "delta_R_W": to_wire_float32("delta_R_W", delta_R_W),
        }

    return compute


def grasp_compute(model: GraspModel) -> Compute:
    """Request ``{current_W, goal_W}`` -> reply ``{p_grasp_W (A, 3)}``."""

    def compute(arrays: Mapping[str, np.ndarray]) -> Mapping[str, object]:
        return {
            "p_grasp_W": to_wire_float32(
                "p_grasp_W", model.predict(arrays["current_W"], arrays["goal_W"])
            )
        }

    return compute


COMPUTE_FACTORIES: dict[str, Callable[[object], Compute]] = {
    SERVICE_GOAL: goal_compute,
    SERVICE_ACTION: action_compute,
    SERVICE_GRASP_POINT: grasp_compute,
}


@dataclasses.dataclass
class ServiceStats:
    """Counters of one service (read them after the server stops, or accept races).

    Attributes:
        ok: Requests answered with a result.
        errors: Error code -> number of error replies.
    """

    ok: int = 0
    errors: collections.Counter = dataclasses.field(default_factory=collections.Counter)


class RateLimitedLog:
    """At most ``per_second`` log lines per one-second window; the lines past that are
    counted, and the count is logged (one line) when the next window opens or on
    :meth:`flush`. Thread-safe.

    Args:
        logger: Where the lines go.
        per_second: Lines allowed per window.
        clock: Monotonic seconds (injectable for tests).
    """

    def __init__(
        self,
        logger: logging.Logger,
        per_second: int = REJECTION_LOG_LINES_PER_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._per_second = per_second
        self._clock = clock
        self._lock = threading.Lock()
        self._window_start = clock()
        self._in_window = 0
        self._suppressed = 0

    def log(self, level: int, message: str, *args: object) -> None:
        """Logs one line unless this window's budget is spent (then counts it)."""
        with self._lock:
            now = self._clock()
            if now - self._window_start >= 1.0:
                self._flush_locked(level, now - self._window_start)
                self._window_start, self._in_window = now, 0
            if self._in_window >= self._per_second:
                self._suppressed += 1
                return
            self._in_window += 1
        self._logger.log(level, message, *args)

    def flush(self, level: int = logging.INFO) -> None:
        """Logs the count of suppressed lines, if any."""
        with self._lock:
            self._flush_locked(level, self._clock() - self._window_start)

    def _flush_locked(self, level: int, span_s: float) -> None:
        if self._suppressed:
            self._logger.log(
                level,
                "%d further rejected-request lines suppressed in the last %.1f s "
                "(at most %d per second are logged)",
                self._suppressed,
                span_s,
                self._per_second,
            )
            self._suppressed = 0


def _where(error: BaseException) -> str:
    """``file:line`` of the innermost frame of ``error``'s traceback."""
    frame = error.__traceback__
    while frame is not None and frame.tb_next is not None:
        frame = frame.tb_next
    if frame is None:
        return "?"
    return f"{frame.tb_frame.f_code.co_filename.rsplit('/', 1)[-1]}:{frame.tb_lineno}"


@dataclasses.dataclass
class PendingRequest:
    """A query waiting for the worker.

    Attributes:
        query: The Zenoh query (answered exactly once, then dropped).
        data: Its payload bytes (copied once, on arrival).
        client: Queue it waits in: the request's ``client_id``, else :data:`ANONYMOUS`.
        received_s: ``time.monotonic()`` on arrival.
        deadline_s: ``received_s + timeout_ms``, or ``None`` without ``timeout_ms``.
    """

    query: zenoh.Query
    data: bytes
    client: str
    received_s: float
    deadline_s: float | None


class FairQueue:
    """Bounded request queue served round-robin over clients.

    Each client id has its own FIFO; :meth:`get` takes the oldest request of the next
    client in turn, so one client's backlog delays another client's request by at most one
    request per waiting client. Bounds: ``per_client`` requests per client, ``capacity``
    requests and ``max_bytes`` payload bytes in all. When the whole queue is full, a newcomer
    whose client has fewer queued than the busiest client pushes out that client's newest
    request; otherwise the newcomer is refused. Thread-safe.

    Args:
        capacity: Requests queued in all.
        per_client: Requests queued per client.
        max_bytes: Payload bytes queued in all.
    """

    def __init__(
        self,
        capacity: int = QUEUE_CAPACITY,
        per_client: int = QUEUE_PER_CLIENT,
        max_bytes: int = QUEUE_MAX_BYTES,
    ) -> None:
        self.capacity, self.per_client, self.max_bytes = capacity, per_client, max_bytes
        self._queues: collections.OrderedDict[str, collections.deque[PendingRequest]] = (
            collections.OrderedDict()
        )
        self._size = 0
        self._bytes = 0
        self._closed = False
        self._active: set[str] = set()  # clients with a request being computed
        self._condition = threading.Condition()

    def __len__(self) -> int:
        return self._size

    def put(self, item: PendingRequest) -> list[tuple[PendingRequest, str]]:
        """Queues ``item``; returns the requests refused or pushed out, with the reason
        (answer them ``busy``). Empty when ``item`` was queued and nothing pushed out."""
        with self._condition:
            if self._closed:
                return [(item, "the service is stopping")]
            own = self._queues.get(item.client)
            own_count = 0 if own is None else len(own)
            if own_count >= self.per_client:
                return [
                    (
                        item,
                        f"client {item.client!r} already has {own_count} requests queued "
                        f"(at most {self.per_client} per client)",
                    )
                ]
            pushed_out: list[tuple[PendingRequest, str]] = []
            while self._size >= self.capacity or self._bytes + len(item.data) > self.max_bytes:
                busiest = max(self._queues, key=lambda client: len(self._queues[client]))
                if len(self._queues[busiest]) <= own_count + 1:
                    full = (
                        f"the queue is full ({self._size} requests, {self._bytes} bytes; at "
                        f"most {self.capacity} requests and {self.max_bytes} bytes)"
                    )
                    return [*pushed_out, (item, full)]
                victim = self._queues[busiest].pop()
                self._forget(busiest, victim)
                pushed_out.append(
                    (victim, f"the queue is full and client {busiest!r} has the most queued")
                )
            if own is None:
                own = self._queues[item.client] = collections.deque()
            own.append(item)
            self._size += 1
            self._bytes += len(item.data)
            self._condition.notify()
            return pushed_out

    def get(self) -> PendingRequest | None:
        """The next request in round-robin order, waiting for one; ``None`` once closed.

        A client whose previous request is still being computed (not yet :meth:`done`) is
        skipped, so one client never holds more than one worker."""
        with self._condition:
            while True:
                client = next((name for name in self._queues if name not in self._active), None)
                if client is not None:
                    break
                if self._closed:
                    return None
                self._condition.wait()
            queue = self._queues[client]
            item = queue.popleft()
            if queue:
                self._queues.move_to_end(client)
            self._forget(client, item)
            self._active.add(client)
            return item

    def done(self, item: PendingRequest) -> None:
        """Marks ``item`` (from :meth:`get`) answered: its client may be served again."""
        with self._condition:
            self._active.discard(item.client)
            self._condition.notify_all()

    def close(self) -> list[PendingRequest]:
        """Stops accepting requests and wakes the worker; returns what was still queued."""
        with self._condition:
            self._closed = True
            left = [item for queue in self._queues.values() for item in queue]
            self._queues.clear()
            self._size = self._bytes = 0
            self._condition.notify_all()
            return left

    def _forget(self, client: str, item: PendingRequest) -> None:
        self._size -= 1
        self._bytes -= len(item.data)
        if not self._queues[client]:
            del self._queues[client]


class _Endpoint:
    """The queryable, token, request queue and worker thread of one service."""

    def __init__(
        self,
        session: zenoh.Session,
        task: str,
        service: str,
        compute: Compute,
        *,
        queue: FairQueue | None = None,
        workers: int = WORKERS,
    ) -> None:
        self.service = service
        self.key = service_key(task, service)
        self.instance = str(session.info.zid())
        self.liveliness_key = liveliness_key(task, service, self.instance)
        self.stats = ServiceStats()
        self._compute = compute
        self._rejections = RateLimitedLog(_LOG)
        self._queue = FairQueue() if queue is None else queue
        self._compute_s = 0.0  # moving average of one request's decode + model + encode time
        self._stats_lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._run, name=f"defgoal-{service}-{index}", daemon=True)
            for index in range(workers)
        ]
        for thread in self._threads:
            thread.start()
        # The callback only timestamps, peeks at the header and queues (or refuses) the
        # query, so Zenoh's threads never wait for a model.
        self._queryable = session.declare_queryable(
            f"{self.key}/**", self._on_query, complete=True
        )
        self._token = session.liveliness().declare_token(self.liveliness_key)

    def close(self, join_timeout_s: float) -> None:
        """Withdraws the token, then the queryable, answers what is still queued ``busy``,
        then joins the worker."""
        self._token.undeclare()
        self._queryable.undeclare()
        for item in self._queue.close():
            self._refuse(item, "the service is stopping")
        deadline = time.monotonic() + join_timeout_s
        for thread in self._threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        self._rejections.flush()
        if any(thread.is_alive() for thread in self._threads):
            _LOG.warning(
                "%s worker still busy after %.1f s; leaving it (daemon)", self.key, join_timeout_s
            )

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh callback: queue the query for the worker (never raises)."""
        try:
            received_s = time.monotonic()
            payload = query.payload
            data = b"" if payload is None else payload.to_bytes()
            routing = wire.peek_routing(data)
            deadline_s = (
                None if routing.timeout_ms is None else received_s + routing.timeout_ms / 1e3
            )
            item = PendingRequest(
                query, data, routing.client_id or ANONYMOUS, received_s, deadline_s
            )
            for refused, reason in self._queue.put(item):
                self._refuse(refused, reason)
        except Exception as error:  # noqa: BLE001 - a Zenoh callback must not raise
            self._rejections.log(
                logging.ERROR,
                "%s: could not queue a query (%s at %s): %s",
                self.key,
                type(error).__name__,
                _where(error),
                wire.shorten(str(error)),
            )

    def _refuse(self, item: PendingRequest, reason: str) -> None:
        with item.query:
            self._reply_error(item.query, "busy", reason, None)

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                with item.query:
                    self._answer_guarded(item)
            finally:
                self._queue.done(item)

    def _answer_guarded(self, item: PendingRequest) -> None:
        """Answers one query; no exception escapes, so the worker thread never dies."""
        query = item.query
        try:
            self._answer(item)
        except wire.WireError as error:
            self._reply_error(query, error.code, error.detail, error.request_id)
        except zenoh.ZError as error:  # the querier vanished or the session is closing
            _LOG.warning("%s: could not send reply: %s", self.key, error)
        except Exception as error:  # noqa: BLE001 - last-resort guard: log, answer, keep serving
            # One line (rate-limited like rejections); the traceback only at DEBUG level, so
            # a request that trips a fault cannot fill the log.
            self._rejections.log(
                logging.ERROR,
                "%s: unexpected fault while answering (%s at %s): %s",
                self.key,
                type(error).__name__,
                _where(error),
                wire.shorten(str(error)),
            )
            _LOG.debug("%s: traceback of the fault", self.key, exc_info=True)
            self._reply_error(
                query, "internal_error", f"{type(error).__name__}: {error}", None, log=False
            )

    def _check_deadline(self, item: PendingRequest) -> None:
        """``expired`` if the request's time runs out before a computation started now
        would finish (by the moving average of recent computations)."""
        if item.deadline_s is None:
            return
        now = time.monotonic()
        if now + self._compute_s * DEADLINE_MARGIN <= item.deadline_s:
            return
        raise wire.WireError(
            "expired",
            f"timeout_ms {round((item.deadline_s - item.received_s) * 1e3)}: waited "
            f"{(now - item.received_s) * 1e3:.0f} ms in the queue and a computation takes "
            f"~{self._compute_s * 1e3:.0f} ms; dropped without computing",
        )

    def _answer(self, item: PendingRequest) -> None:
        query = item.query
        key = str(query.key_expr)
        if key != self.key:
            raise wire.WireError(
                "bad_key",
                f"expected exactly key {self.key!r} (no wildcards or extra chunks), got {key!r}",
            )
        if not item.data:
            raise wire.WireError(
                "no_payload", f"expected a {wire.SCHEMA} {self.service} request payload, got none"
            )
        self._check_deadline(item)
        started_ns = time.perf_counter_ns()
        encoding = None if query.encoding is None else str(query.encoding)
        request = wire.decode_request(self.service, item.data, encoding)
        model_started_ns = time.perf_counter_ns()
        outputs = self._run_model(request)
        model_time_ns = time.perf_counter_ns() - model_started_ns
        try:
            reply = wire.encode_reply(self.service, outputs, request.request_id, model_time_ns)
        except wire.WireError as error:
            raise wire.WireError(
                "model_error", f"model output invalid: {error}", request.request_id
            ) from None
        elapsed_s = (time.perf_counter_ns() - started_ns) / 1e9
        self._compute_s = (
            elapsed_s if not self._compute_s else 0.7 * self._compute_s + 0.3 * elapsed_s
        )
        query.reply(self.key, reply, encoding=wire.ENCODING)
        with self._stats_lock:
            self.stats.ok += 1
        _LOG.debug(
            "%s: answered %s in %.2f ms (model)", self.key, request.request_id, model_time_ns / 1e6
        )

    def _run_model(self, request: wire.DecodedMessage) -> Mapping[str, object]:
        try:
            return self._compute(request.arrays)
        except wire.WireError as error:
            raise wire.WireError(error.code, error.detail, request.request_id) from None
        except MODEL_EXCEPTIONS as error:  # logged once, as the model_error rejection
            raise wire.WireError(
                "model_error", f"model raised {type(error).__name__}: {error}", request.request_id
            ) from None

    def _reply_error(
        self,
        query: zenoh.Query,
        code: str,
        message: str,
        request_id: str | None,
        *,
        log: bool = True,
    ) -> None:
        with self._stats_lock:
            self.stats.errors[code] += 1
        if log:
            self._rejections.log(
                logging.INFO, "%s: rejected request (%s): %s", self.key, code, wire.shorten(message)
            )
        try:
            query.reply_err(
                wire.error_payload(code, message, request_id), encoding=wire.ERROR_ENCODING
            )
        except zenoh.ZError as error:
            _LOG.warning("%s: could not send error reply: %s", self.key, error)


class DuplicateServiceError(RuntimeError):
    """Another live instance already serves one of the services (same task and service).

    Attributes:
        key: The service key, e.g. ``defgoal/retraction/goal``.
        instances: Zenoh session ids of the instances found.
    """

    def __init__(self, key: str, instances: Sequence[str]) -> None:
        super().__init__(
            f"{key} is already served by instance(s) {', '.join(instances)} (liveliness "
            f"{', '.join(f'{key.replace(KEY_PREFIX, LIVE_PREFIX, 1)}/{i}' for i in instances)}); "
            "two instances would both answer every request: stop the other one, or pass "
            "--allow-duplicate to serve it twice anyway"
        )
        self.key = key
        self.instances = list(instances)


class ServiceServer:
    """Serves the given services of one task on an open session.

    Use as a context manager: entering declares queryables and liveliness tokens and starts
    the workers; leaving withdraws them (tokens first) and joins the workers.

    Before declaring anything, :meth:`start` looks for live instances of the same task and
    service reachable through the session (their liveliness tokens) and refuses to start
    next to one, unless ``allow_duplicate``.

    Args:
        session: An open Zenoh session (not closed by the server).
        task: One of ``TASK_NAMES``.
        models: Service name (``goal``, ``action``, ``grasp_point``) to its pipeline.
        join_timeout_s: How long closing waits for a worker that is mid-request.
        allow_duplicate: Start (with a warning) even if another instance is live.
        duplicate_probe_s: How long the liveliness query for other instances waits.
        queue_capacity: Requests queued per service (:class:`FairQueue`).
        queue_per_client: Requests queued per service and client id.
        queue_max_bytes: Payload bytes queued per service.
        workers: Worker threads per service (a client's requests run one at a time).

    Raises:
        ValueError: On an unknown task or service, or no services at all.
    """

    def __init__(
        self,
        session: zenoh.Session,
        task: str,
        models: Mapping[str, object],
        *,
        join_timeout_s: float = 5.0,
        allow_duplicate: bool = False,
        duplicate_probe_s: float = 1.0,
        queue_capacity: int = QUEUE_CAPACITY,
        queue_per_client: int = QUEUE_PER_CLIENT,
        queue_max_bytes: int = QUEUE_MAX_BYTES,
        workers: int = WORKERS,
    ) -> None:
        if not models:
            raise ValueError(f"models: expected at least one of {SERVICES}, got none")
        for service in models:
            check_task_and_service(task, service)
        self.session = session
        self.task = task
        self.instance = str(session.info.zid())
        self._computes = {
            service: COMPUTE_FACTORIES[service](model) for service, model in models.items()
        }
        self._join_timeout_s = join_timeout_s
        self._allow_duplicate = allow_duplicate
        self._duplicate_probe_s = duplicate_probe_s
        self._queue_bounds = (queue_capacity, queue_per_client, queue_max_bytes)
        self._workers = workers
        self._endpoints: list[_Endpoint] = []

    @property
    def keys(self) -> dict[str, str]:
        """Service name -> served key expression."""
        return {service: service_key(self.task, service) for service in self._computes}

    @property
    def liveliness_keys(self) -> dict[str, str]:
        """Service name -> this instance's liveliness token key."""
        return {
            service: liveliness_key(self.task, service, self.instance)
            for service in self._computes
        }

    @property
    def stats(self) -> dict[str, ServiceStats]:
        """Service name -> counters (empty before :meth:`start`)."""
        return {endpoint.service: endpoint.stats for endpoint in self._endpoints}

    def live_instances(self, service: str) -> list[str]:
        """Session ids of the other live instances of ``service`` (their tokens)."""
        found = set()
        for reply in self.session.liveliness().get(
            liveliness_query(self.task, service), timeout=self._duplicate_probe_s
        ):
            if reply.ok is None:
                continue
            parsed = parse_liveliness_instance(str(reply.ok.key_expr))
            if parsed is not None and parsed[2] != self.instance:
                found.add(parsed[2] or "(unnamed)")
        return sorted(found)

    def start(self) -> None:
        """Checks for duplicates, then declares every queryable and token and starts the
        workers (idempotent).

        Raises:
            DuplicateServiceError: If another instance serves one of the services and
                ``allow_duplicate`` is false (nothing is declared then).
        """
        if self._endpoints:
            return
        for service in self._computes:
            others = self.live_instances(service)
            if not others:
                continue
            error = DuplicateServiceError(service_key(self.task, service), others)
            if not self._allow_duplicate:
                raise error
            _LOG.warning("DUPLICATE (allowed): %s", str(error).split("; two instances")[0])
        for service, compute in self._computes.items():
            endpoint = _Endpoint(
                self.session,
                self.task,
                service,
                compute,
                queue=FairQueue(*self._queue_bounds),
                workers=self._workers,
            )
            self._endpoints.append(endpoint)
            _LOG.info(
                "serving %s (liveliness %s)", service_key(self.task, service), endpoint.liveliness_key
            )

    def stop(self) -> None:
        """Withdraws every token and queryable and joins the workers (idempotent)."""
        for endpoint in self._endpoints:
            endpoint.close(self._join_timeout_s)
            _LOG.info(
                "stopped %s: %d ok, errors %s",
                endpoint.key,
                endpoint.stats.ok,
                dict(endpoint.stats.errors),
            )
        self._endpoints = []

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()


def serve_until(
    session: zenoh.Session,
    task: str,
    models: Mapping[str, object],
    stop: threading.Event,
    *,
    on_ready: Callable[[ServiceServer], None] | None = None,
    allow_duplicate: bool = False,
) -> dict[str, ServiceStats]:
    """Serves until ``stop`` is set, then shuts down cleanly.

    Args:
        session: Open Zenoh session.
        task: One of ``TASK_NAMES``.
        models: Service name -> pipeline.
        stop: Event that ends serving (set it from a signal handler or another thread).
        on_ready: Called once every queryable and token is declared.
        allow_duplicate: See :class:`ServiceServer`.

    Returns:
        Service name -> final counters.

    Raises:
        DuplicateServiceError: See :meth:`ServiceServer.start`.
    """
    with ServiceServer(session, task, models, allow_duplicate=allow_duplicate) as server:
        if on_ready is not None:
            on_ready(server)
        while not stop.wait(0.25):  # short waits keep signal delivery prompt
            pass
        stats = server.stats
    return stats


def select_services(names: Sequence[str], *, action_with_grasp_point: bool = True) -> list[str]:
    """Expands, validates and de-duplicates service names from the command line.

    ``action`` stands for the servo stage: the action service and, unless
    ``action_with_grasp_point`` is false, the grasp-point service next to it. Order is kept.

    Args:
        names: Names from ``SERVICES``, e.g. ``["goal", "action"]``.
        action_with_grasp_point: Whether ``action`` also brings ``grasp_point``.

    Returns:
        The services to serve, e.g. ``["goal", "action", "grasp_point"]``.

    Raises:
        ValueError: If a name is not a service or none is given.
    """
    if not names:
        raise ValueError(f"services: expected at least one of {SERVICES}, got none")
    unknown = [name for name in names if name not in SERVICES]
    if unknown:
        raise ValueError(f"services: expected names from {SERVICES}, got unknown {unknown}")
    expanded: list[str] = []
    for name in names:
        expanded.append(name)
        if name == SERVICE_ACTION and action_with_grasp_point:
            expanded.append(SERVICE_GRASP_POINT)
    return list(dict.fromkeys(expanded))
