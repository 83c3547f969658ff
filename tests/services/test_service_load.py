"""Load shedding: the bounded per-client queue (round-robin, push-out of the busiest
client, ``busy`` when full), ``timeout_ms`` deadlines (``expired`` without computing), and
fairness between a flooding client and a lone one, over real loopback sessions.

The queueing is under test here, not the network or the machine's speed: the model
(:class:`_GatedGoalModel`) holds the requests the test marks ``HELD`` until the test lets
them go, and records the order in which requests reach it, so every outcome is decided by
order and counts, never by how long something took."""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from types import TracebackType

import numpy as np
import pytest
import zenoh

from defgoal_sys.services import wire
from defgoal_sys.services.client import GoalClient, ServiceError
from defgoal_sys.services.server import FairQueue, PendingRequest, ServiceServer

TASK = "retraction"
GOAL_KEY = "defgoal/retraction/goal"
# Marker in current_W[0, 0] of a request: a FREE request is computed at once, a HELD one
# stays in the model until the test lets it go.
FREE, HELD = 1.0, 2.0
# Hang guard (not a time limit on anything under test): how long the model or the test
# waits for something that must happen before failing instead of hanging.
HANG_GUARD_S = 30.0
# How long a query waits for an answer that the service gives at once (``busy``): a
# hang guard as well, short so that a broken queue fails the test without a long wait.
AT_ONCE_S = 10.0


class _GatedGoalModel:
    """A goal model that records the marker of every request it computes, in the order the
    computations start (:attr:`started`), and holds each ``HELD`` request until the test
    lets it go (:meth:`release` one, :meth:`open` all; leaving the ``with`` block opens it,
    so that the server can stop)."""

    def __init__(self) -> None:
        self.started: list[float] = []
        self.held = 0  # computations waiting in the model to be let go
        self.permits = 0  # releases not yet taken by a held computation
        self._open = False
        self._changed = threading.Condition()

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        marker = float(current_W[0, 0])
        with self._changed:
            self.started.append(marker)
            if marker == HELD:
                self.held += 1
                self._changed.notify_all()
                let_go = self._changed.wait_for(lambda: self._open or self.permits > 0, HANG_GUARD_S)
                self.held -= 1
                if not let_go:
                    raise RuntimeError(f"held for {HANG_GUARD_S} s and never let go by the test")
                if not self._open:
                    self.permits -= 1
            self._changed.notify_all()
        return np.zeros((512, 3), np.float32)

    def count(self, marker: float) -> int:
        """Computations started so far with ``marker``."""
        with self._changed:
            return self.started.count(marker)

    def release(self) -> None:
        """Lets one held computation (present or next) finish."""
        with self._changed:
            self.permits += 1
            self._changed.notify_all()

    def open(self) -> None:
        """Lets every held computation, present and future, finish."""
        with self._changed:
            self._open = True
            self._changed.notify_all()

    def wait_until(self, condition: Callable[[_GatedGoalModel], bool], what: str) -> None:
        """Waits until ``condition(self)`` holds (checked whenever a computation starts or
        is let go); fails after :data:`HANG_GUARD_S` instead of hanging."""
        with self._changed:
            if not self._changed.wait_for(lambda: condition(self), HANG_GUARD_S):
                raise AssertionError(
                    f"the model never reached: {what} (started {self.started}, held {self.held})"
                )

    def __enter__(self) -> _GatedGoalModel:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.open()


def _cloud(marker: float = FREE, points: int = 20) -> np.ndarray:
    cloud = np.random.default_rng(0).uniform(-0.05, 0.05, size=(points, 3)).astype(np.float32)
    cloud[0, 0] = marker
    return cloud


def _pending(client: str, size: int = 10) -> PendingRequest:
    return PendingRequest(None, b"x" * size, client, time.monotonic(), None)  # type: ignore[arg-type]


def test_fair_queue_round_robin_bounds_and_push_out() -> None:
    queue = FairQueue(capacity=4, per_client=3, max_bytes=1000)
    items = {name: [_pending(name) for _ in range(3)] for name in "ab"}
    for item in items["a"]:
        assert queue.put(item) == []
    assert queue.put(_pending("a"))[0][1].startswith("client 'a' already has 3 requests queued")
    assert queue.put(items["b"][0]) == []  # 4 queued: full
    # b has 1 queued, a (busiest) has 3: b's newcomer pushes out a's newest.
    pushed = queue.put(items["b"][1])
    assert [(item, "has the most" in reason) for item, reason in pushed] == [(items["a"][2], True)]
    # Now a 2, b 2: a further b request is refused (no client is busier by two).
    refused = queue.put(items["b"][2])
    assert refused[0][0] is items["b"][2] and "the queue is full" in refused[0][1]
    order = []
    for _ in range(4):
        order.append(queue.get())
        queue.done(order[-1])
    assert order == [items["a"][0], items["b"][0], items["a"][1], items["b"][1]]
    # A client with a request in computation is skipped: it never holds two workers.
    for item in (_pending("a"), _pending("a"), _pending("b")):
        queue.put(item)
    first = queue.get()
    assert first.client == "a" and queue.get().client == "b"
    queue.done(first)
    assert queue.get().client == "a"
    small = FairQueue(capacity=10, per_client=10, max_bytes=25)
    assert small.put(_pending("a")) == [] and small.put(_pending("a")) == []
    assert "bytes" in small.put(_pending("a"))[0][1]
    left = small.close()
    assert len(left) == 2 and small.get() is None
    assert small.put(_pending("c"))[0][1] == "the service is stopping"


def _send(
    session: zenoh.Session,
    client_id: str,
    timeout_ms: int | None,
    count: int,
    marker: float = FREE,
    wait_s: float = HANG_GUARD_S,
) -> list:
    """``count`` goal queries marked ``marker``, sent at once (not waited for). Queries sent
    one after another on one session reach the service in that order."""
    payload = wire.encode_request(
        "goal",
        {"current_W": _cloud(marker), "context_W": _cloud()},
        client_id=client_id,
        timeout_ms=timeout_ms,
    )
    return [
        session.get(GOAL_KEY, payload=payload, encoding=wire.ENCODING, timeout=wait_s)
        for _ in range(count)
    ]


def _replies(handlers: list) -> list[zenoh.Reply]:
    """The one reply of each query (waits for them)."""
    replies = []
    for handler in handlers:
        got = list(handler)
        assert len(got) == 1, got
        replies.append(got[0])
    return replies


def _code(reply: zenoh.Reply) -> str:
    """``ok``, the service's error code, or what Zenoh said instead (e.g. no answer)."""
    if reply.ok is not None:
        return "ok"
    body = reply.err.payload.to_bytes()
    if str(reply.err.encoding) == wire.ERROR_ENCODING:
        return json.loads(body)["error"]
    return f"no service answer: {body.decode('utf-8', errors='replace')}"


def _message(reply: zenoh.Reply) -> str:
    return json.loads(reply.err.payload.to_bytes())["message"]


def _codes(handlers: list) -> list[str]:
    return [_code(reply) for reply in _replies(handlers)]


def _refused_at_once(session: zenoh.Session, client_id: str) -> None:
    """Sends one request in ``client_id``'s name that the service must refuse at once
    (``busy``: that client's share is full). Queries on one session reach the service in
    order, so its answer also shows that every request sent before it on ``session`` is
    in the queue."""
    assert _codes(_send(session, client_id, None, 1, wait_s=AT_ONCE_S)) == ["busy"]


def test_requests_whose_timeout_runs_out_are_not_computed(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    """Requests whose ``timeout_ms`` runs out while they wait in the queue, or would run out
    before a computation (by the service's estimate of its time) finished, are answered
    ``expired`` and never reach the model; requests with time to spare, or without
    ``timeout_ms``, are computed however long they waited."""
    model = _GatedGoalModel()
    with ServiceServer(
        service_session, TASK, {"goal": model}, queue_per_client=4
    ) as server, model:
        stats = server.stats["goal"]
        GoalClient(client_session, TASK).wait_until_available(timeout=10.0)
        held = _send(client_session, "c1", None, 1, HELD)
        model.wait_until(lambda m: m.held == 1, "c1's first request held in the model")
        # Queued behind it (one computation per client at a time), c1's whole share of 4.
        late = _send(client_session, "c1", 200, 2)
        patient = _send(client_session, "c1", 60_000, 1)
        untimed = _send(client_session, "c1", None, 1)
        # A fifth is refused at once: the four before it are queued.
        _refused_at_once(client_session, "c1")
        # A lower bound only: after this the late requests' 200 ms have run out for sure,
        # and the held computation (the first of this server) has taken at least 0.5 s.
        time.sleep(0.5)
        model.release()
        assert _codes(held + late + patient + untimed) == ["ok", "expired", "expired", "ok", "ok"]
        assert model.started == [HELD, FREE, FREE]
        # The service's estimate of a computation is now at least 245 ms (a moving average,
        # 0.7 old + 0.3 new: >= 0.5 s, then two quick ones), so a request allowing 200 ms
        # is answered expired when it is taken, without computing, although nothing is
        # ahead of it in the queue.
        (predicted,) = _replies(_send(client_session, "c2", 200, 1))
        assert _code(predicted) == "expired", _code(predicted)
        estimate = re.search(r"a computation takes ~(\d+) ms", _message(predicted))
        assert estimate is not None and int(estimate.group(1)) > 200, _message(predicted)
        assert _codes(_send(client_session, "c2", 60_000, 1)) == ["ok"]
        assert model.started == [HELD, FREE, FREE, FREE]
    assert dict(stats.errors) == {"expired": 3, "busy": 1}


def test_full_queue_answers_busy_and_the_client_raises_it(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    """A client with a request in computation and its whole share (2) queued gets ``busy``
    at once for every further request, saying why; ``GoalClient.predict`` raises it as a
    ``ServiceError``. The queued requests are still computed."""
    model = _GatedGoalModel()
    with ServiceServer(
        service_session, TASK, {"goal": model}, queue_capacity=3, queue_per_client=2
    ) as server, model:
        stats = server.stats["goal"]
        client = GoalClient(client_session, TASK, timeout=10.0)
        client.wait_until_available(timeout=10.0)
        # Another client floods: one request held in the model, two queued, three refused.
        flood = _send(client_session, "flood", None, 1, HELD)
        model.wait_until(lambda m: m.held == 1, "the flood's first request held in the model")
        flood += _send(client_session, "flood", None, 2)
        refused = _replies(_send(client_session, "flood", None, 3, wait_s=AT_ONCE_S))
        assert [_code(reply) for reply in refused] == ["busy"] * 3
        assert all(
            "already has 2 requests queued (at most 2 per client)" in _message(reply)
            for reply in refused
        ), [_message(reply) for reply in refused]
        model.release()
        assert _codes(flood) == ["ok"] * 3
        # The client itself: one held in the model, its whole share queued behind it.
        mine = _send(client_session, client.client_id, None, 1, HELD)
        model.wait_until(lambda m: m.held == 1, "the client's first request held in the model")
        mine += _send(client_session, client.client_id, None, 2)
        with pytest.raises(ServiceError) as caught:
            client.predict(_cloud(), _cloud(), timeout=AT_ONCE_S)
        model.release()
        assert _codes(mine) == ["ok"] * 3
        assert model.started == [HELD, FREE, FREE, HELD, FREE, FREE]
    assert caught.value.code == "busy"
    assert "already has 2 requests queued (at most 2 per client)" in caught.value.message
    assert dict(stats.errors) == {"busy": 4}


@pytest.mark.parametrize(
    ("workers", "overtaking"),
    [(1, 1), (2, 0)],
    ids=["one-worker", "two-workers"],
)
def test_a_lone_client_is_served_in_turn_during_another_clients_flood(
    service_session: zenoh.Session,
    client_session: zenoh.Session,
    port: int,
    workers: int,
    overtaking: int,
) -> None:
    """A lone client's request is computed in turn while another client (its own session)
    has a request in the model and its whole share of 30 queued: with one worker after at
    most one of the flood's queued requests (round-robin over clients), with two workers
    before any (the flood holds one worker at a time, the other serves the lone client);
    never after the flood's backlog. Checked three times in a row, by the order in which
    the model computes the requests."""
    from defgoal_sys.services.config import build_config

    share = 30
    model = _GatedGoalModel()
    with ServiceServer(
        service_session, TASK, {"goal": model}, queue_per_client=share, workers=workers
    ) as server, zenoh.open(
        build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
    ) as flood_session, model:
        stats = server.stats["goal"]
        lone_client = GoalClient(client_session, TASK)
        lone_client.wait_until_available(timeout=10.0)
        lone_id = lone_client.client_id
        flood_id = str(flood_session.info.zid())
        # Every flood request is held in the model until the test lets it go.
        flood = _send(flood_session, flood_id, None, 1, HELD)
        lone: list = []
        refusals = 0
        for turn in range(3):
            model.wait_until(lambda m: m.held == 1, "a flood request held in the model")
            # Fill the flood's share: with one request in the model and none able to start,
            # the queued ones are those accepted and not started; one more is refused.
            queued = len(flood) - model.count(HELD)
            flood += _send(flood_session, flood_id, None, share - queued, HELD)
            _refused_at_once(flood_session, flood_id)
            lone += _send(client_session, lone_id, None, 1, FREE)
            # The flood's share is still full: a request in its name from the lone client's
            # session is refused, which shows that the lone request is queued.
            _refused_at_once(client_session, flood_id)
            refusals += 2
            flood_before = model.count(HELD)
            # Let flood computations finish one at a time, only while every worker is held
            # by one (nothing else can move then), until the lone request is computed.
            while True:
                model.wait_until(
                    lambda m: m.count(FREE) > turn or (m.held == workers and m.permits == 0),
                    "the lone request computed, or every worker held",
                )
                if model.count(FREE) > turn:
                    break
                model.release()
            lone_index = [i for i, marker in enumerate(model.started) if marker == FREE][turn]
            ahead = model.started[:lone_index].count(HELD) - flood_before
            assert ahead <= overtaking, (
                f"turn {turn}: {ahead} queued flood requests computed before the lone one "
                f"(at most {overtaking}); model order {model.started}"
            )
            assert _codes(lone[turn:]) == ["ok"]
        model.open()  # let the rest of the flood go
        assert _codes(flood) == ["ok"] * len(flood)
    assert dict(stats.errors) == {"busy": refusals}


def test_client_sends_its_session_id_and_timeout(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    seen: list[wire.Routing] = []

    with ServiceServer(service_session, TASK, {"goal": _GatedGoalModel()}):
        client = GoalClient(client_session, TASK, timeout=2.5)
        client.wait_until_available(timeout=10.0)
        queryable = client_session.declare_queryable(
            "defgoal/retraction/probe",
            lambda query: seen.append(wire.peek_routing(query.payload.to_bytes())),
        )
        client.key = "defgoal/retraction/probe"  # same request, to a recording queryable
        with pytest.raises(Exception):
            client.predict(_cloud(), _cloud(), timeout=0.2)
        queryable.undeclare()
    assert seen == [wire.Routing(str(client_session.info.zid()), 200)]
    assert client.client_id == str(client_session.info.zid())
