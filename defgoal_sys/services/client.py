"""Clients of the defgoal Zenoh services (goal, action, grasp point).

Construct a client once and call ``predict`` from any thread (a Drake LeafSystem's calc
callback included); each call is one Zenoh query with its own request id, the session's
Zenoh id as ``client_id`` and the call's timeout as ``timeout_ms``::

    with GoalClient(None, "retraction") as goal_client:      # opens services/zenoh_client.json5
        goal_W = goal_client.predict(current_W, context_W)    # (512, 3) float32, metres

Errors are all :class:`ClientError` subclasses (and so
:class:`defgoal_sys.models.ModelCallError`, what the episode runner catches):

* :class:`ServiceUnavailableError`: no queryable answered (service not running, not
  reachable, or just died);
* :class:`ServiceTimeoutError`: a service exists but no answer came within ``timeout``;
* :class:`ServiceError`: the service answered with an error reply (``code``, ``message``),
  e.g. ``busy`` (its queue is full: try again later) or ``expired`` (it could not have
  answered within the call's timeout, so it did not compute);
* :class:`ProtocolError`: the reply itself violates the wire format.

Bad inputs are rejected before anything is sent, with
:class:`defgoal_sys.services.wire.WireError` (a ``ValueError``), using the same validation
the server applies.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import ClassVar, Self

import numpy as np
import zenoh

from defgoal_sys.constants import SERVICE_ACTION, SERVICE_GOAL, SERVICE_GRASP_POINT
from defgoal_sys.models import ModelCallError
from defgoal_sys.services import wire
from defgoal_sys.services.config import build_config
from defgoal_sys.services.keys import (
    LIVELINESS_QUERY,
    check_task_and_service,
    liveliness_key,
    liveliness_query,
    parse_liveliness_instance,
    service_key,
)

DEFAULT_TIMEOUT_S = 1.0
_TIMEOUT_PAYLOAD = b"Timeout"  # what Zenoh puts in the ReplyError of an expired query


class ClientError(ModelCallError):
    """Base class of every failure of a service call (other than bad inputs)."""


class ServiceUnavailableError(ClientError):
    """No service answered: no matching queryable is reachable (or it just went away)."""


class ServiceTimeoutError(ClientError):
    """A service was reached but did not answer within the timeout."""


class ServiceError(ClientError):
    """The service answered with an error reply.

    Attributes:
        code: Error code from the reply (see ``wire.ERROR_CODES``).
        message: The service's explanation (expected vs. got).
        request_id: Id of the failed request, if echoed.
    """

    def __init__(self, code: str, message: str, request_id: str | None = None) -> None:
        super().__init__(f"service error {code}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id


class ProtocolError(ClientError):
    """The reply is not a valid ``defgoal/v1`` message (bad server or version mismatch)."""


@dataclasses.dataclass(frozen=True, order=True)
class LiveService:
    """A service announced by a liveliness token.

    Attributes:
        task: Task name, e.g. ``"retraction"``.
        service: ``"goal"``, ``"action"`` or ``"grasp_point"``.
        instance: Zenoh session id of the serving process (``""`` if its token does not
            say). Informational: two entries compare equal when task and service do, so
            ``LiveService("retraction", "goal")`` matches any instance.
    """

    task: str
    service: str
    instance: str = dataclasses.field(default="", compare=False)

    @property
    def key_expr(self) -> str:
        """The service's key expression ``defgoal/<task>/<service>``."""
        return service_key(self.task, self.service)


def _check_timeout(timeout: float) -> float:
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, (int, float))
        or not 0 < timeout <= 3600
    ):
        raise ValueError(f"timeout: expected seconds in (0, 3600], got {timeout!r}")
    return float(timeout)


def list_services(session: zenoh.Session, timeout: float = DEFAULT_TIMEOUT_S) -> list[LiveService]:
    """The services whose liveliness tokens are currently visible.

    Args:
        session: An open Zenoh session.
        timeout: Seconds to wait for liveliness replies.

    Returns:
        One entry per running instance, sorted by task, service and instance: a service
        served by two processes appears twice (with their ``instance`` ids), which is a
        misconfiguration (each query is answered by both; see ``--allow-duplicate``).
    """
    timeout = _check_timeout(timeout)
    found: set[tuple[str, str, str]] = set()
    for reply in session.liveliness().get(LIVELINESS_QUERY, timeout=timeout):
        if reply.ok is None:
            continue
        parsed = parse_liveliness_instance(str(reply.ok.key_expr))
        if parsed is not None:
            found.add(parsed)
    return [LiveService(*entry) for entry in sorted(found)]


def open_client_session(
    config_file: str | os.PathLike[str] | None = None, *, connect: Sequence[str] | None = None
) -> zenoh.Session:
    """Opens a Zenoh session from ``services/zenoh_client.json5`` (or ``config_file``).

    Args:
        config_file: Replacement json5 file.
        connect: Endpoints replacing ``connect/endpoints``.

    Returns:
        The open session (the caller closes it).
    """
    return zenoh.open(build_config("client", config_file=config_file, connect=connect))


class _ServiceClient:
    """Shared machinery: session ownership, request ids, one query per call."""

    service: ClassVar[str]

    def __init__(
        self,
        session_or_config: zenoh.Session | zenoh.Config | str | os.PathLike[str] | None,
        task: str,
        *,
        timeout: float = DEFAULT_TIMEOUT_S,
    ) -> None:
        check_task_and_service(task, self.service)
        self.task = task
        self.key = service_key(task, self.service)
        self.default_timeout = _check_timeout(timeout)
        if isinstance(session_or_config, zenoh.Session):
            self._session, self._owns_session = session_or_config, False
        elif isinstance(session_or_config, zenoh.Config):
            self._session, self._owns_session = zenoh.open(session_or_config), True
        elif session_or_config is None or isinstance(session_or_config, (str, Path)):
            self._session, self._owns_session = open_client_session(session_or_config), True
        else:
            raise TypeError(
                "session_or_config: expected zenoh.Session, zenoh.Config, a json5 path or None, "
                f"got {type(session_or_config).__name__}"
            )
        # The service queues requests per client id and serves the ids in turn: one id per
        # session (its Zenoh id), so all clients on one session share one fair share.
        self.client_id = str(self._session.info.zid())
        self._request_ids = itertools.count()
        self._id_lock = threading.Lock()
        self._id_prefix = f"{self.service[:1]}{os.getpid():x}{id(self) & 0xFFFF:04x}"

    @property
    def session(self) -> zenoh.Session:
        """The Zenoh session the client queries through."""
        return self._session

    def close(self) -> None:
        """Closes the session if this client opened it (idempotent)."""
        if self._owns_session and not self._session.is_closed():
            self._session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    def is_available(self, timeout: float = DEFAULT_TIMEOUT_S) -> bool:
        """Whether this service's liveliness token is visible now."""
        token = liveliness_query(self.task, self.service)
        replies = self._session.liveliness().get(token, timeout=_check_timeout(timeout))
        return any(reply.ok is not None for reply in replies)

    def wait_until_available(self, timeout: float = 10.0, poll_s: float = 0.05) -> None:
        """Blocks until the service's liveliness token is visible.

        Args:
            timeout: Seconds to wait at most.
            poll_s: Seconds between checks.

        Raises:
            ServiceUnavailableError: If it does not appear in time.
        """
        deadline = time.monotonic() + _check_timeout(timeout)
        while True:
            if self.is_available(timeout=max(poll_s, 0.05)):
                return
            if time.monotonic() >= deadline:
                raise ServiceUnavailableError(
                    f"no liveliness token {liveliness_key(self.task, self.service)!r} "
                    f"within {timeout} s"
                )
            time.sleep(poll_s)

    def _next_request_id(self) -> str:
        with self._id_lock:
            return f"{self._id_prefix}-{next(self._request_ids)}"

    def request(
        self, arrays: Mapping[str, object], timeout: float | None = None
    ) -> wire.DecodedMessage:
        """Sends one request given as wire arrays and returns the whole validated reply.

        ``predict`` is the usual entry point; this gives access to the reply metadata
        (``request_id``, ``model_time_ns``).

        Args:
            arrays: Request arrays by wire name (see ``wire.REQUEST_SPECS``), e.g.
                ``{"current_W": (N, 3), "context_W": (M, 3)}`` float32.
            timeout: Seconds; defaults to the client's timeout.

        Returns:
            The decoded reply.

        Raises:
            defgoal_sys.services.wire.WireError: On invalid inputs (nothing is sent).
            ClientError: See the module docstring.
        """
        return self._call(arrays, timeout)

    def _call(self, arrays: Mapping[str, object], timeout: float | None) -> wire.DecodedMessage:
        """Sends one request and returns the validated reply (see class docs for errors)."""
        timeout = self.default_timeout if timeout is None else _check_timeout(timeout)
        request_id = self._next_request_id()
        payload = wire.encode_request(
            self.service,
            arrays,
            request_id,
            client_id=self.client_id,
            timeout_ms=min(wire.MAX_TIMEOUT_MS, max(1, round(timeout * 1e3))),
        )
        try:
            replies = self._session.get(
                self.key, payload=payload, encoding=wire.ENCODING, timeout=timeout
            )
        except zenoh.ZError as error:  # e.g. the session was closed
            raise ClientError(f"could not query {self.key!r}: {error}") from None
        reply = next(iter(replies), None)
        if reply is None:
            raise ServiceUnavailableError(
                f"no service answered on {self.key!r}: is `python -m defgoal_sys.services "
                f"{self.service} --task {self.task}` running and reachable?"
            )
        if reply.ok is not None:
            return self._decode_ok(reply.ok, request_id)
        raise self._error_from(reply.err, timeout)

    def _decode_ok(self, sample: zenoh.Sample, request_id: str) -> wire.DecodedMessage:
        try:
            message = wire.decode_reply(
                self.service, sample.payload.to_bytes(), str(sample.encoding)
            )
        except wire.WireError as error:
            raise ProtocolError(f"invalid reply from {self.key!r}: {error}") from None
        if message.request_id != request_id:
            raise ProtocolError(
                f"reply for request {message.request_id!r}, expected {request_id!r}"
            )
        return message

    def _error_from(self, error: zenoh.ReplyError, timeout: float) -> ClientError:
        body = error.payload.to_bytes()
        if str(error.encoding) == wire.ERROR_ENCODING:
            try:
                parsed = json.loads(body.decode("utf-8"))
                return ServiceError(
                    str(parsed["error"]), str(parsed["message"]), parsed.get("request_id")
                )
            except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
                return ProtocolError(f"unparsable error reply from {self.key!r}: {body[:200]!r}")
        if body == _TIMEOUT_PAYLOAD:
            return ServiceTimeoutError(f"{self.key!r} did not answer within {timeout} s")
        return ServiceError("unknown", body.decode("utf-8", errors="replace"))


class GoalClient(_ServiceClient):
    """Client of ``defgoal/<task>/goal`` (DefGoalNet).

    Args:
        session_or_config: An open ``zenoh.Session`` (borrowed, not closed), a
            ``zenoh.Config`` or json5 path (a session is opened and owned), or ``None`` for
            ``services/zenoh_client.json5``.
        task: One of ``TASK_NAMES``.
        timeout: Default per-call timeout, seconds.
    """

    service = SERVICE_GOAL

    def predict(
        self, current: np.ndarray, context: np.ndarray, timeout: float | None = None
    ) -> np.ndarray:
        """Predicts the goal cloud.

        Args:
            current: ``(N, 3)`` float32 current object cloud, metres, world frame,
                ``1 <= N <= 100000``.
            context: ``(M, 3)`` float32 context cloud, metres, world frame.
            timeout: Seconds; defaults to the client's timeout.

        Returns:
            ``(512, 3)`` float32 goal cloud, metres, world frame.

        Raises:
            defgoal_sys.services.wire.WireError: On invalid inputs (nothing is sent).
            ClientError: See the module docstring.
        """
        message = self._call({"current_W": current, "context_W": context}, timeout)
        return message.arrays["goal_W"]


class ActionClient(_ServiceClient):
    """Client of ``defgoal/<task>/action`` (DeformerNet). Arguments as :class:`GoalClient`."""

    service = SERVICE_ACTION

    def predict(
        self,
        current: np.ndarray,
        goal: np.ndarray,
        p_manip: np.ndarray,
        timeout: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Predicts the tool-tip pose delta per arm.

        Args:
            current: ``(N, 3)`` float32 current object cloud, metres, world frame.
            goal: ``(K, 3)`` float32 goal cloud, metres, world frame.
            p_manip: ``(A, 3)`` float32 manipulation point per arm, metres, world frame
                (``A`` = 1 or 2, matching the task's model).
            timeout: Seconds; defaults to the client's timeout.

        Returns:
            ``delta_p_W (A, 3)`` float32 translation in metres and ``delta_R_W (A, 3, 3)``
            float32 rotation matrices, both in the world frame.

        Raises:
            defgoal_sys.services.wire.WireError: On invalid inputs (nothing is sent).
            ClientError: See the module docstring.
        """
        message = self._call({"current_W": current, "goal_W": goal, "p_manip_W": p_manip}, timeout)
        return message.arrays["delta_p_W"], message.arrays["delta_R_W"]


class GraspClient(_ServiceClient):
    """Client of ``defgoal/<task>/grasp_point`` (dense predictor).

    Arguments as :class:`GoalClient`.
    """

    service = SERVICE_GRASP_POINT

    def predict(
        self, current: np.ndarray, goal: np.ndarray, timeout: float | None = None
    ) -> np.ndarray:
        """Predicts the grasp point per arm.

        Args:
            current: ``(N, 3)`` float32 current object cloud, metres, world frame.
            goal: ``(K, 3)`` float32 goal cloud, metres, world frame.
            timeout: Seconds; defaults to the client's timeout.

        Returns:
            ``p_grasp_W (A, 3)`` float32 grasp points, metres, world frame.

        Raises:
            defgoal_sys.services.wire.WireError: On invalid inputs (nothing is sent).
            ClientError: See the module docstring.
        """
        message = self._call({"current_W": current, "goal_W": goal}, timeout)
        return message.arrays["p_grasp_W"]


@contextlib.contextmanager
def remote_models(
    task: str,
    *,
    config_file: str | os.PathLike[str] | None = None,
    connect: Sequence[str] | None = None,
    timeout: float = DEFAULT_TIMEOUT_S,
    wait_s: float = 10.0,
) -> Iterator[tuple[GoalClient, ActionClient, GraspClient]]:
    """The goal, action and grasp-point clients of ``task`` on one new session, once all
    three services are live (the simulator's ``--policy zenoh``).

    Args:
        task: One of ``TASK_NAMES``.
        config_file: Client json5 file (default ``services/zenoh_client.json5``).
        connect: Endpoints replacing ``connect/endpoints``.
        timeout: Default per-call timeout of each client, seconds.
        wait_s: Seconds to wait for each service's liveliness token.

    Yields:
        ``(goal, action, grasp)`` clients sharing the session, which is closed on exit.

    Raises:
        ServiceUnavailableError: If a service's token does not appear within ``wait_s``.
    """
    with open_client_session(config_file, connect=connect) as session:
        clients = tuple(cls(session, task, timeout=timeout) for cls in (GoalClient, ActionClient, GraspClient))
        for client in clients:
            client.wait_until_available(timeout=wait_s)
        yield clients
