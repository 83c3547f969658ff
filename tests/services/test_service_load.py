"""Load shedding: the bounded per-client queue (round-robin, push-out of the busiest
client, ``busy`` when full), ``timeout_ms`` deadlines (``expired`` without computing), and
fairness between a flooding client and a lone one, over real loopback sessions with a
model whose run time is fixed (the queueing is under test here, not the network)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from defgoal_sys.services import wire
from defgoal_sys.services.client import GoalClient, ServiceError
from defgoal_sys.services.server import FairQueue, PendingRequest, ServiceServer

TASK = "retraction"
GOAL_KEY = "defgoal/retraction/goal"


class _SlowGoalModel:
    """Takes ``seconds`` per call and counts its calls."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.calls = 0

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        self.calls += 1
        time.sleep(self.seconds)
        return np.zeros((512, 3), np.float32)


def _cloud(points: int = 20) -> np.ndarray:
    return np.random.default_rng(0).uniform(-0.05, 0.05, size=(points, 3)).astype(np.float32)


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


def _send(session: zenoh.Session, client_id: str, timeout_ms: int | None, count: int) -> list:
    """``count`` goal queries sent at once (not waited for)."""
    payload = wire.encode_request(
        "goal", {"current_W": _cloud(), "context_W": _cloud()}, client_id=client_id,
        timeout_ms=timeout_ms,
    )
    return [
        session.get(GOAL_KEY, payload=payload, encoding=wire.ENCODING, timeout=30.0)
        for _ in range(count)
    ]


def _codes(handlers: list) -> list[str]:
    codes = []
    for handler in handlers:
        replies = list(handler)
        assert len(replies) == 1
        reply = replies[0]
        codes.append("ok" if reply.ok is not None else json.loads(reply.err.payload.to_bytes())["error"])
    return codes


def test_requests_whose_timeout_runs_out_are_not_computed(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    model = _SlowGoalModel(0.1)
    with ServiceServer(service_session, TASK, {"goal": model}) as server:
        GoalClient(client_session, TASK).wait_until_available(timeout=10.0)
        _codes(_send(client_session, "warm", None, 1))  # the service learns the compute time
        codes = _codes(_send(client_session, "c1", 350, 10))
        assert codes[:2] == ["ok", "ok"], codes
        assert "expired" in codes and set(codes) <= {"ok", "expired"}, codes
        assert model.calls == 1 + codes.count("ok") <= 5
        assert server.stats["goal"].errors["expired"] == codes.count("expired")
        # Without timeout_ms every request is computed, however long it waits.
        assert _codes(_send(client_session, "c2", None, 4)) == ["ok"] * 4


def test_full_queue_answers_busy_and_the_client_raises_it(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    model = _SlowGoalModel(0.3)
    with ServiceServer(
        service_session, TASK, {"goal": model}, queue_capacity=3, queue_per_client=2
    ) as server:
        client = GoalClient(client_session, TASK, timeout=10.0)
        client.wait_until_available(timeout=10.0)
        codes = _codes(_send(client_session, "flood", None, 6))
        # One in the model, two queued for the client, the rest refused at once.
        assert codes.count("busy") >= 3 and codes.count("ok") >= 2, codes
        assert server.stats["goal"].errors["busy"] == codes.count("busy")
        first = _send(client_session, client.client_id, None, 1)  # in the model for 0.3 s
        time.sleep(0.1)
        queued = _send(client_session, client.client_id, None, 2)  # its whole share
        time.sleep(0.1)
        with pytest.raises(ServiceError) as caught:
            client.predict(_cloud(), _cloud(), timeout=10.0)
        assert _codes(first + queued) == ["ok"] * 3
    assert caught.value.code == "busy"
    assert "already has 2 requests queued (at most 2 per client)" in caught.value.message


def test_a_lone_client_is_served_in_turn_during_another_clients_flood(
    service_session: zenoh.Session, client_session: zenoh.Session, port: int
) -> None:
    from defgoal_sys.services.config import build_config

    model = _SlowGoalModel(0.05)
    with ServiceServer(service_session, TASK, {"goal": model}), zenoh.open(
        build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
    ) as flood_session:
        lone = GoalClient(client_session, TASK, timeout=30.0)
        lone.wait_until_available(timeout=10.0)
        idle = []
        for _ in range(3):
            started = time.perf_counter()
            lone.predict(_cloud(), _cloud())
            idle.append(time.perf_counter() - started)
        flood = _send(flood_session, str(flood_session.info.zid()), None, 30)  # 1.5 s of work
        time.sleep(0.1)
        during = []
        for _ in range(3):
            started = time.perf_counter()
            lone.predict(_cloud(), _cloud())
            during.append(time.perf_counter() - started)
        flood_codes = _codes(flood)
    print(f"lone p50 idle {np.median(idle) * 1e3:.0f} ms, during flood {np.median(during) * 1e3:.0f} ms")
    assert flood_codes == ["ok"] * 30
    # At most the flood request being computed, then its own: ~2 model runs, not 30.
    assert np.median(during) <= 3 * max(np.median(idle), 0.05) + 0.05, (idle, during)


def test_client_sends_its_session_id_and_timeout(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    seen: list[wire.Routing] = []

    class _Recording(_SlowGoalModel):
        pass

    with ServiceServer(service_session, TASK, {"goal": _Recording(0.0)}):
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
