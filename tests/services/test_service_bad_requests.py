"""Every kind of bad request, sent over a real loopback Zenoh session to each of the real
services (goal, action, grasp_point), gets an error reply whose JSON names the problem, and
the next valid request still succeeds. Model failures and unexpected faults are reported,
never crash the service."""

from __future__ import annotations

import functools
import json
import logging
import struct
import threading

import numpy as np
import pytest
import zenoh
from safetensors.numpy import save as safetensors_save

from defgoal_sys.constants import SERVICE_ACTION, SERVICE_GOAL, SERVICE_GRASP_POINT
from defgoal_sys.services import server as server_module
from defgoal_sys.services import wire
from defgoal_sys.services.client import ActionClient, GoalClient, GraspClient, ServiceError, ServiceTimeoutError
from defgoal_sys.services.keys import SERVICES, service_key
from defgoal_sys.services.server import ServiceServer

TASK = "retraction"
GOAL_KEY = service_key(TASK, SERVICE_GOAL)
# A request kind each service does not take (for ``bad_kind``).
FOREIGN_KIND = {
    SERVICE_GOAL: "grasp_point_request",
    SERVICE_ACTION: "goal_request",
    SERVICE_GRASP_POINT: "action_request",
}
# The client fixture (tests/services/conftest.py) of each service.
CLIENT_FIXTURES = {
    SERVICE_GOAL: "goal_client",
    SERVICE_ACTION: "action_client",
    SERVICE_GRASP_POINT: "grasp_client",
}
CLIENT_CLASSES = {SERVICE_GOAL: GoalClient, SERVICE_ACTION: ActionClient, SERVICE_GRASP_POINT: GraspClient}
# Codes the request table below cannot produce: the model's failures (their own tests),
# the load-shedding codes busy and expired (tests/services/test_service_load.py) and ``bad_rotation``, which only a reply can carry (an action model's invalid rotation
# is answered as ``model_error`` naming it).
NOT_FROM_REQUESTS = {"model_error", "internal_error", "bad_rotation", "busy", "expired"}


def _small(service: str = SERVICE_GOAL) -> dict[str, np.ndarray]:
    """A valid request of ``service``: 40-point current cloud, 30-point second cloud and,
    for the action service, one manipulation point (the 1-arm retraction model)."""
    rng = np.random.default_rng(3)
    current = rng.uniform(-0.05, 0.05, size=(40, 3)).astype(np.float32)
    other = rng.uniform(-0.05, 0.05, size=(30, 3)).astype(np.float32)
    arrays = {}
    for spec in wire.REQUEST_SPECS[service].arrays:
        if spec.rows_label == "A":
            arrays[spec.name] = current[:1].copy()
        else:
            arrays[spec.name] = current if spec.name == "current_W" else other
    return arrays


def _metadata(service: str) -> dict[str, str]:
    spec = wire.REQUEST_SPECS[service]
    return {"schema": wire.SCHEMA, "kind": spec.kind, **{f"unit.{a.name}": a.unit for a in spec.arrays}}


def _save(service: str, arrays: dict[str, np.ndarray], **metadata: str) -> bytes:
    """``arrays`` in safetensors framing with ``service``'s request metadata, bypassing the
    encoder's checks (so any defect reaches the server)."""
    return safetensors_save(arrays, metadata={**_metadata(service), **metadata})


def _raw(header: str, data: bytes = b"") -> bytes:
    """A message with a hand-written header (bypassing every encoder's checks)."""
    encoded = header.encode("utf-8")
    return struct.pack("<Q", len(encoded)) + encoded + data


def _huge_empty_first(service: str, good: dict[str, np.ndarray]) -> bytes:
    """``good`` with its first array replaced by an empty one of shape ``(2^63, 0)``: the
    data offsets agree, but no numpy array can have that shape."""
    header: dict[str, object] = {"__metadata__": _metadata(service)}
    data = b""
    for index, spec in enumerate(wire.REQUEST_SPECS[service].arrays):
        raw = b"" if index == 0 else good[spec.name].tobytes()
        shape = [2**63, 0] if index == 0 else list(good[spec.name].shape)
        header[spec.name] = {"dtype": "F32", "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    return _raw(json.dumps(header), data)


def _cases(service: str) -> list[tuple[str, str, bytes | None, str | None, str, str]]:
    """(id, key, payload, encoding, expected code, text the message must contain)."""
    key = service_key(TASK, service)
    good = _small(service)
    first, second = wire.REQUEST_SPECS[service].arrays[:2]
    last = wire.REQUEST_SPECS[service].arrays[-1].name
    valid = wire.encode_request(service, good, request_id="ok-1")
    nan = {**good, first.name: good[first.name].copy()}
    nan[first.name][3, 1] = np.nan
    inf = {**good, second.name: good[second.name].copy()}
    inf[second.name][0, 2] = -np.inf
    far = {**good, first.name: good[first.name].copy()}
    far[first.name][5, 0] = np.float32(3e38)
    enc = wire.ENCODING
    cases = [
        ("deep_nesting", key, _raw('{"__metadata__":' + "[" * 8000 + "]" * 8000 + "}"), enc, "malformed",
         "nesting depth <= 8, got 8001"),
        ("huge_integer", key,
         _raw('{"' + first.name + '":{"dtype":"F32","shape":[' + "7" * 5000 + ',3],"data_offsets":[0,12]}}'),
         enc, "malformed", "at most 20 characters, got one of 5000"),
        ("nan_constant", key, _raw('{"x":NaN}'), enc, "malformed", "got NaN"),
        ("far_away", key, _save(service, far), enc, "out_of_range",
         f"{first.name}: expected |coordinates| <= 10 m"),
        ("extra_chunk", key + "/extra", valid, enc, "bad_key", key + "/extra"),
        ("wildcard_tail", key + "/*", valid, enc, "bad_key", f"'{key}/*'"),
        ("no_payload", key, None, None, "no_payload", "got none"),
        ("empty_payload", key, b"", enc, "no_payload", "got none"),
        ("truncated", key, valid[:-7], enc, "truncated", "data bytes"),
        ("garbage", key, bytes(range(256)) * 3, enc, "malformed", "header length"),
        ("float64", key, _save(service, {k: v.astype(np.float64) for k, v in good.items()}), enc,
         "bad_dtype", "F64"),
        ("int64", key, _save(service, {**good, last: good[last].astype(np.int64)}), enc, "bad_dtype",
         f"{last}: expected dtype 'F32'"),
        ("shape", key, _save(service, {**good, first.name: np.zeros((40, 2), np.float32)}), enc,
         "bad_shape", f"{first.name}: expected shape (N, 3)"),
        ("huge_empty", key, _huge_empty_first(service, good), enc, "bad_shape",
         f"{first.name}: expected shape (N, 3), got (9223372036854775808, 0)"),
        ("n_zero", key, _save(service, {**good, first.name: np.zeros((0, 3), np.float32)}), enc,
         "bad_count", "got 0"),
        ("too_many_points", key, _save(service, {**good, second.name: np.zeros((100_001, 3), np.float32)}),
         enc, "bad_count", f"{second.name}: expected 1 <= {second.rows_label} <= 100000 rows, got 100001"),
        ("nan", key, _save(service, nan), enc, "non_finite", first.name),
        ("inf", key, _save(service, inf), enc, "non_finite", second.name),
        ("missing", key, _save(service, {first.name: good[first.name]}), enc, "missing_array",
         f"missing {[name for name in good if name != first.name]}"),
        ("unknown", key, _save(service, {**good, "colour": np.zeros((40, 3), np.float32)},
                               **{"unit.colour": "1"}), enc, "unknown_array", "colour"),
        ("oversize", key, b"\0" * (wire.MAX_PAYLOAD_BYTES + 16), enc, "oversize", "4194304"),
        ("schema_v0", key, _save(service, good, schema="defgoal/v0"), enc, "bad_schema", "defgoal/v0"),
        ("kind", key, _save(service, good, kind=FOREIGN_KIND[service]), enc, "bad_kind",
         f"expected kind {wire.REQUEST_SPECS[service].kind!r}, got {FOREIGN_KIND[service]!r}"),
        ("units", key, _save(service, good, **{f"unit.{second.name}": "mm"}), enc, "bad_units",
         f"unit.{second.name}: expected 'm', got 'mm'"),
        ("encoding", key, valid, "application/json", "bad_encoding", "application/json"),
        ("request_id", key, _save(service, good, request_id="no spaces allowed"), enc, "bad_metadata",
         "request_id"),
    ]
    if service == SERVICE_ACTION:  # three manipulation points: more arms than any task has
        cases.append(("three_arms", key, _save(service, {**good, "p_manip_W": np.zeros((3, 3), np.float32)}),
                      enc, "bad_count", "p_manip_W: expected 1 <= A <= 2 rows, got 3"))
    return cases


def _ask(
    session: zenoh.Session, key: str, payload: bytes | None, encoding: str | None
) -> list[zenoh.Reply]:
    kwargs = {} if payload is None else {"payload": payload}
    if encoding is not None:
        kwargs["encoding"] = encoding
    return list(session.get(key, timeout=10.0, **kwargs))


def _error_body(reply: zenoh.Reply) -> dict:
    assert reply.err is not None, "expected an error reply, got a result"
    assert str(reply.err.encoding) == wire.ERROR_ENCODING
    return json.loads(reply.err.payload.to_bytes().decode("utf-8"))


def _outputs(got: object) -> list[np.ndarray]:
    """A client's or pipeline's answer as a list of float32 arrays (the wire carries
    float32; the action and grasp pipelines compute in float64)."""
    return [np.asarray(value).astype(np.float32) for value in (got if isinstance(got, tuple) else [got])]


CASES = [(service, *case) for service in SERVICES for case in _cases(service)]


def test_the_request_table_covers_every_error_code_on_every_service() -> None:
    for service in SERVICES:
        codes = {case[4] for case in _cases(service)}
        assert codes | NOT_FROM_REQUESTS == set(wire.ERROR_CODES), service
        assert not codes & NOT_FROM_REQUESTS


@pytest.mark.parametrize(
    ("service", "key", "payload", "encoding", "code", "needle"),
    [(c[0], *c[2:]) for c in CASES],
    ids=[f"{c[0]}-{c[1]}" for c in CASES],
)
def test_bad_request_gets_error_then_service_still_works(
    request: pytest.FixtureRequest,
    client_session: zenoh.Session,
    server: ServiceServer,
    pipelines: dict,
    service: str,
    key: str,
    payload: bytes | None,
    encoding: str | None,
    code: str,
    needle: str,
) -> None:
    client = request.getfixturevalue(CLIENT_FIXTURES[service])
    replies = _ask(client_session, key, payload, encoding)
    assert len(replies) == 1, f"expected exactly one reply, got {len(replies)}"
    body = _error_body(replies[0])
    assert body["error"] == code, body
    assert needle in body["message"], body
    assert body["schema"] == "defgoal/v1"
    # The addressed service answered (and counted) it; the other two saw nothing.
    for name, stats in server.stats.items():
        assert dict(stats.errors) == ({code: 1} if name == service else {}), (name, stats)
    good = _small(service)
    served = _outputs(client.predict(*good.values()))
    expected = _outputs(pipelines[service].predict(*good.values()))
    assert len(served) == len(expected) and all(map(np.array_equal, served, expected))


def test_wildcard_reaches_every_service_and_each_refuses(
    client_session: zenoh.Session, goal_client: GoalClient
) -> None:
    for key in ("defgoal/retraction/*", "defgoal/*/goal", "defgoal/**"):
        replies = _ask(client_session, key, wire.encode_request("goal", _small()), wire.ENCODING)
        expected = 1 if key == "defgoal/*/goal" else 3
        assert len(replies) == expected, key
        assert {_error_body(reply)["error"] for reply in replies} == {"bad_key"}
    # A wildcard never reaches the liveliness tokens either (verbatim "@live" chunk).
    assert list(client_session.liveliness().get("defgoal/*/retraction/goal", timeout=0.3)) == []


def test_error_keeps_request_id(client_session: zenoh.Session, goal_client: GoalClient) -> None:
    good = _small()
    payload = _save(SERVICE_GOAL, {**good, "current_W": good["current_W"].astype(np.float64)},
                    request_id="trace-7")
    body = _error_body(_ask(client_session, GOAL_KEY, payload, wire.ENCODING)[0])
    assert body["request_id"] == "trace-7"
    assert body["message"] == "current_W: expected dtype 'F32' (float32 little-endian), got 'F64'"


def test_action_arm_count_must_match_model(
    client_session: zenoh.Session, goal_client: GoalClient, clouds: dict
) -> None:
    arrays = {
        "current_W": clouds["current_W"],
        "goal_W": clouds["goal_W"],
        "p_manip_W": clouds["current_W"][:2].copy(),  # 2 arms for the 1-arm retraction model
    }
    payload = wire.encode_request("action", arrays, request_id="arms")
    body = _error_body(_ask(client_session, "defgoal/retraction/action", payload, wire.ENCODING)[0])
    assert body["error"] == "bad_shape"
    assert "expected (1, 3)" in body["message"] and "(2, 3)" in body["message"]


def test_client_raises_service_error_with_code(
    goal_client: GoalClient, client_session: zenoh.Session
) -> None:
    good = _small()
    # Client-side validation stops a bad input before sending.
    with pytest.raises(wire.WireError, match="non_finite: current_W"):
        goal_client.predict(np.full((5, 3), np.nan, np.float32), good["context_W"])
    with pytest.raises(
        wire.WireError, match="bad_dtype: context_W: expected dtype float32, got float64"
    ):
        goal_client.predict(good["current_W"], good["context_W"].astype(np.float64))
    with pytest.raises(
        wire.WireError, match=r"bad_shape: current_W: expected shape \(N, 3\), got \(3,\)"
    ):
        goal_client.predict(np.zeros(3, np.float32), good["context_W"])


class _Unexpected(Exception):
    """A fault outside the model exceptions the service expects (a bug, not bad numerics)."""


_ROTATION_SCALED = 2.0 * np.eye(3, dtype=np.float32)[None]  # not a rotation: |det R - 1| = 7
# Per service: what a scripted model returns call after call (an exception is raised), the
# text each error reply must contain, and the final valid output. Exceptions the service
# expects become ``model_error``, any other one ``internal_error``.
MODEL_SCRIPTS = {
    SERVICE_GOAL: (
        [RuntimeError("CUDA out of memory (simulated)"), np.zeros((17, 3), np.float32),
         np.zeros((512, 3), np.int32), _Unexpected("a bug")],
        ["RuntimeError: CUDA out of memory (simulated)", "goal_W: expected 512 <= 512 <= 512 rows, got 17",
         "goal_W: expected a float32/float64 numpy array from the model, got int32", "_Unexpected: a bug"],
        np.full((512, 3), 0.25, np.float32),
    ),
    SERVICE_ACTION: (
        [ValueError("bad pose (simulated)"), (np.zeros((1, 3), np.float32), _ROTATION_SCALED),
         (np.zeros((1, 3), np.int32), np.eye(3, dtype=np.float32)[None]), _Unexpected("a bug")],
        ["ValueError: bad pose (simulated)", "bad_rotation: delta_R_W: expected rotation matrices",
         "delta_p_W: expected a float32/float64 numpy array from the model, got int32", "_Unexpected: a bug"],
        (np.full((1, 3), 0.001), np.eye(3)[None]),
    ),
    SERVICE_GRASP_POINT: (
        [IndexError("index 700 is out of bounds (simulated)"), np.zeros((3, 3)), np.zeros((1, 3), np.int32),
         _Unexpected("a bug")],
        ["IndexError: index 700 is out of bounds (simulated)", "p_grasp_W: expected 1 <= A <= 2 rows, got 3",
         "p_grasp_W: expected a float32/float64 numpy array from the model, got int32", "_Unexpected: a bug"],
        np.full((1, 3), 0.02),
    ),
}


class _ScriptedModel:
    """A model that fails the way a broken network would, then answers (the service's
    error path is under test here, not the network)."""

    def __init__(self, outputs: list[object], final: object) -> None:
        self.outputs = list(outputs)
        self.final = final

    def predict(self, *inputs: np.ndarray) -> object:
        output = self.outputs.pop(0) if self.outputs else self.final
        if isinstance(output, BaseException):
            raise output
        return output


@pytest.mark.parametrize("service", SERVICES)
def test_model_failures_become_error_replies_and_the_service_goes_on(
    service_session: zenoh.Session, client_session: zenoh.Session, service: str
) -> None:
    outputs, needles, final = MODEL_SCRIPTS[service]
    with ServiceServer(service_session, TASK, {service: _ScriptedModel(outputs, final)}) as server:
        client = CLIENT_CLASSES[service](client_session, TASK, timeout=5.0)
        client.wait_until_available(timeout=10.0)
        good = _small(service)
        codes = []
        for needle in needles:
            with pytest.raises(ServiceError) as caught:
                client.predict(*good.values())
            assert needle in caught.value.message, (caught.value.code, caught.value.message)
            codes.append(caught.value.code)
        assert codes == ["model_error"] * 3 + ["internal_error"]
        served = _outputs(client.predict(*good.values()))
        assert len(served) == len(_outputs(final)) and all(map(np.array_equal, served, _outputs(final)))
        assert dict(server.stats[service].errors) == {"model_error": 3, "internal_error": 1}


HANG_GUARD_S = 60.0  # only a broken service or test waits this long


class _GatedModel:
    """The goal pipeline behind a gate: its first call blocks until the test opens the gate
    (so that request outlives any client timeout, whatever the machine's speed); later calls
    answer at once."""

    def __init__(self, pipeline: object) -> None:
        self.pipeline = pipeline
        self.entered = threading.Event()  # set once the first call is computing
        self.gate = threading.Event()
        self.calls = 0

    def predict(self, current: np.ndarray, context: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls == 1:
            self.entered.set()
            if not self.gate.wait(HANG_GUARD_S):
                raise RuntimeError(f"the test never opened the gate within {HANG_GUARD_S} s")
        return self.pipeline.predict(current, context)


def test_timeout_is_reported_and_service_recovers(
    service_session: zenoh.Session, client_session: zenoh.Session, pipelines: dict
) -> None:
    good = _small()
    model = _GatedModel(pipelines["goal"])
    with ServiceServer(service_session, TASK, {"goal": model}) as server:
        stats = server.stats["goal"]  # read once the server has stopped
        client = GoalClient(client_session, TASK, timeout=HANG_GUARD_S)
        client.wait_until_available(timeout=10.0)
        try:
            # The model holds this request until the gate opens, so no answer can come
            # within the timeout: the client must report a time-out.
            with pytest.raises(ServiceTimeoutError, match="did not answer within 0.5 s"):
                client.predict(good["current_W"], good["context_W"], timeout=0.5)
            # It timed out in computation (not refused or expired in the queue).
            assert model.entered.wait(HANG_GUARD_S)
        finally:
            model.gate.set()
        # The abandoned request finishes (its reply has no querier left) and the service
        # answers the same client again.
        got = client.predict(good["current_W"], good["context_W"], timeout=HANG_GUARD_S)
        assert np.array_equal(got, pipelines["goal"].predict(good["current_W"], good["context_W"]))
        assert model.calls == 2
    assert stats.ok == 2 and not stats.errors, stats


def test_header_length_lie_is_caught(
    client_session: zenoh.Session, goal_client: GoalClient
) -> None:
    valid = wire.encode_request("goal", _small())
    lying = struct.pack("<Q", 10_000) + valid[8:]
    body = _error_body(_ask(client_session, GOAL_KEY, lying, wire.ENCODING)[0])
    assert body["error"] == "truncated" and "10000" in body["message"]


def test_payload_above_transport_limit_is_dropped_and_service_survives(
    client_session: zenoh.Session, goal_client: GoalClient, pipelines: dict
) -> None:
    replies = _ask_with_timeout(client_session, b"\0" * (20 * 1024 * 1024), timeout_s=1.0)
    assert len(replies) == 1 and replies[0].err is not None
    assert replies[0].err.payload.to_bytes() == b"Timeout"
    good = _small()
    got = goal_client.predict(good["current_W"], good["context_W"])
    assert np.array_equal(got, pipelines["goal"].predict(good["current_W"], good["context_W"]))


def _ask_with_timeout(
    session: zenoh.Session, payload: bytes, timeout_s: float
) -> list[zenoh.Reply]:
    return list(session.get(GOAL_KEY, payload=payload, encoding=wire.ENCODING, timeout=timeout_s))


class _ManualClock:
    """A monotonic clock the test moves by hand, for the service's rejection-log rate
    limiter: its one-second windows then open where the test says, not where the
    machine's speed puts them."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_bad_requests_log_one_rate_limited_line_each_and_no_traceback(
    service_session: zenoh.Session,
    client_session: zenoh.Session,
    pipelines: dict,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bad = [payload for _id, _key, payload, _enc, _code, _needle in _cases(SERVICE_GOAL)[:3]]
    caplog.set_level(logging.INFO, logger="defgoal_sys.services.server")
    clock = _ManualClock()
    # The real limiter, on the test's clock (RateLimitedLog's injectable clock); the rest of
    # the service keeps the real one.
    monkeypatch.setattr(
        server_module, "RateLimitedLog", functools.partial(server_module.RateLimitedLog, clock=clock)
    )
    per_window = server_module.REJECTION_LOG_LINES_PER_S
    first_window, second_window = 3 * per_window, 3  # requests sent in each window
    with ServiceServer(service_session, TASK, {"goal": pipelines["goal"]}) as server:
        GoalClient(client_session, TASK, timeout=10.0).wait_until_available(timeout=10.0)
        for index in range(first_window + second_window):
            if index == first_window:
                clock.now += 1.0  # the next rejection opens a new window
            replies = _ask(client_session, GOAL_KEY, bad[index % len(bad)], wire.ENCODING)
            assert _error_body(replies[0])["error"] == "malformed"
        assert server.stats["goal"].errors["malformed"] == first_window + second_window
    records = [r for r in caplog.records if r.name == "defgoal_sys.services.server"]
    assert not [r for r in records if r.exc_info], "a bad request logged a traceback"
    assert "Traceback" not in caplog.text
    lines = [r for r in records if "rejected request" in r.getMessage()]
    assert all(len(r.getMessage()) < 600 for r in lines)
    # One line per rejection up to the window's budget, then one summary line counting the
    # rest when the next window opens; every line of the new window is logged.
    summary = [r.getMessage() for r in records if "suppressed" in r.getMessage()]
    assert len(lines) == per_window + second_window, [r.getMessage() for r in lines]
    assert len(summary) == 1, summary
    assert summary[0].startswith(f"{first_window - per_window} further rejected-request lines")
    kinds = [
        "line" if "rejected request" in r.getMessage() else "summary"
        for r in records
        if "rejected request" in r.getMessage() or "suppressed" in r.getMessage()
    ]
    assert kinds == ["line"] * per_window + ["summary"] + ["line"] * second_window
