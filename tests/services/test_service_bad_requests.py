"""Every kind of bad request, sent over a real loopback Zenoh session to the real services,
gets an error reply whose JSON names the problem, and the next valid request still
succeeds. Model failures and time-outs are reported, never crash the service."""

from __future__ import annotations

import json
import logging
import struct

import numpy as np
import pytest
import zenoh
from safetensors.numpy import save as safetensors_save

from defgoal_sys.client import GoalClient, ServiceError, ServiceTimeoutError
from defgoal_sys.services import wire
from defgoal_sys.services.server import ServiceServer

TASK = "retraction"
GOAL_KEY = "defgoal/retraction/goal"
GOAL_META = {
    "schema": "defgoal/v1",
    "kind": "goal_request",
    "unit.current_W": "m",
    "unit.context_W": "m",
}


def _small() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {
        "current_W": rng.uniform(-0.05, 0.05, size=(40, 3)).astype(np.float32),
        "context_W": rng.uniform(-0.05, 0.05, size=(30, 3)).astype(np.float32),
    }


def _save(arrays: dict[str, np.ndarray], **metadata: str) -> bytes:
    return safetensors_save(arrays, metadata={**GOAL_META, **metadata})


def _raw(header: str, data: bytes = b"") -> bytes:
    """A message with a hand-written header (bypassing every encoder's checks)."""
    encoded = header.encode("utf-8")
    return struct.pack("<Q", len(encoded)) + encoded + data


def _goal_cases() -> list[tuple[str, str, bytes | None, str | None, str, str]]:
    """(id, key, payload, encoding, expected code, text the message must contain)."""
    good = _small()
    valid = wire.encode_request("goal", good, request_id="ok-1")
    nan = {**good, "current_W": good["current_W"].copy()}
    nan["current_W"][3, 1] = np.nan
    inf = {**good, "context_W": good["context_W"].copy()}
    inf["context_W"][0, 2] = -np.inf
    far = {**good, "current_W": good["current_W"].copy()}
    far["current_W"][5, 0] = np.float32(3e38)
    enc = wire.ENCODING
    return [
        (
            "deep_nesting",
            GOAL_KEY,
            _raw('{"__metadata__":' + "[" * 8000 + "]" * 8000 + "}"),
            enc,
            "malformed",
            "nesting depth <= 8, got 8001",
        ),
        (
            "huge_integer",
            GOAL_KEY,
            _raw('{"current_W":{"dtype":"F32","shape":[' + "7" * 5000 + ',3],"data_offsets":[0,12]}}'),
            enc,
            "malformed",
            "at most 20 characters, got one of 5000",
        ),
        ("nan_constant", GOAL_KEY, _raw('{"x":NaN}'), enc, "malformed", "got NaN"),
        ("far_away", GOAL_KEY, _save(far), enc, "out_of_range", "current_W: expected |coordinates| <= 10 m"),
        (
            "extra_chunk",
            GOAL_KEY + "/extra",
            valid,
            enc,
            "bad_key",
            "defgoal/retraction/goal/extra",
        ),
        (
            "wildcard_tail",
            "defgoal/retraction/goal/*",
            valid,
            enc,
            "bad_key",
            "'defgoal/retraction/goal/*'",
        ),
        ("no_payload", GOAL_KEY, None, None, "no_payload", "got none"),
        ("empty_payload", GOAL_KEY, b"", enc, "no_payload", "got none"),
        ("truncated", GOAL_KEY, valid[:-7], enc, "truncated", "data bytes"),
        ("garbage", GOAL_KEY, bytes(range(256)) * 3, enc, "malformed", "header length"),
        (
            "float64",
            GOAL_KEY,
            _save({k: v.astype(np.float64) for k, v in good.items()}),
            enc,
            "bad_dtype",
            "F64",
        ),
        (
            "int64",
            GOAL_KEY,
            _save({**good, "context_W": good["context_W"].astype(np.int64)}),
            enc,
            "bad_dtype",
            "I64",
        ),
        (
            "shape",
            GOAL_KEY,
            _save({**good, "current_W": np.zeros((40, 2), np.float32)}),
            enc,
            "bad_shape",
            "(N, 3)",
        ),
        (
            "n_zero",
            GOAL_KEY,
            _save({**good, "current_W": np.zeros((0, 3), np.float32)}),
            enc,
            "bad_count",
            "got 0",
        ),
        (
            "m_too_big",
            GOAL_KEY,
            _save({**good, "context_W": np.zeros((100_001, 3), np.float32)}),
            enc,
            "bad_count",
            "context_W: expected 1 <= M <= 100000 rows, got 100001",
        ),
        ("nan", GOAL_KEY, _save(nan), enc, "non_finite", "current_W"),
        ("inf", GOAL_KEY, _save(inf), enc, "non_finite", "context_W"),
        (
            "missing",
            GOAL_KEY,
            _save({"current_W": good["current_W"]}),
            enc,
            "missing_array",
            "context_W",
        ),
        (
            "unknown",
            GOAL_KEY,
            _save({**good, "colour": np.zeros((40, 3), np.float32)}, **{"unit.colour": "1"}),
            enc,
            "unknown_array",
            "colour",
        ),
        ("oversize", GOAL_KEY, b"\0" * (wire.MAX_PAYLOAD_BYTES + 16), enc, "oversize", "4194304"),
        ("schema_v0", GOAL_KEY, _save(good, schema="defgoal/v0"), enc, "bad_schema", "defgoal/v0"),
        (
            "kind",
            GOAL_KEY,
            _save(good, kind="grasp_point_request"),
            enc,
            "bad_kind",
            "grasp_point_request",
        ),
        (
            "units",
            GOAL_KEY,
            _save(good, **{"unit.context_W": "mm"}),
            enc,
            "bad_units",
            "unit.context_W",
        ),
        ("encoding", GOAL_KEY, valid, "application/json", "bad_encoding", "application/json"),
        (
            "request_id",
            GOAL_KEY,
            _save(good, request_id="no spaces allowed"),
            enc,
            "bad_metadata",
            "request_id",
        ),
    ]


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


CASES = _goal_cases()


@pytest.mark.parametrize(
    ("key", "payload", "encoding", "code", "needle"),
    [c[1:] for c in CASES],
    ids=[c[0] for c in CASES],
)
def test_bad_goal_request_gets_error_then_service_still_works(
    client_session: zenoh.Session,
    goal_client: GoalClient,
    server: ServiceServer,
    pipelines: dict,
    key: str,
    payload: bytes | None,
    encoding: str | None,
    code: str,
    needle: str,
) -> None:
    replies = _ask(client_session, key, payload, encoding)
    assert len(replies) == 1, f"expected exactly one reply, got {len(replies)}"
    body = _error_body(replies[0])
    assert body["error"] == code, body
    assert needle in body["message"], body
    assert body["schema"] == "defgoal/v1"
    assert server.stats["goal"].errors[code] == 1
    good = _small()
    assert np.array_equal(
        goal_client.predict(**{"current": good["current_W"], "context": good["context_W"]}),
        pipelines["goal"].predict(good["current_W"], good["context_W"]),
    )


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
    payload = _save(
        {**good, "current_W": good["current_W"].astype(np.float64)}, request_id="trace-7"
    )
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
    # A goal request sent to the action key is the wrong kind.
    goal_payload = wire.encode_request("goal", _small())
    body = _error_body(
        _ask(client_session, "defgoal/retraction/action", goal_payload, wire.ENCODING)[0]
    )
    assert body["error"] == "bad_kind" and "got 'goal_request'" in body["message"]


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


class _FailingGoalModel:
    """A goal model whose inference fails the way a broken network would (the service's
    error path is under test here, not the network)."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, current_W: np.ndarray, context_W: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls == 1:
            raise RuntimeError("CUDA out of memory (simulated)")
        if self.calls == 2:
            return np.zeros((17, 3), np.float32)  # wrong number of goal points
        if self.calls == 3:
            return np.zeros((512, 3), np.int32)
        return np.full((512, 3), 0.25, np.float32)


def test_model_failures_become_model_error_replies(
    service_session: zenoh.Session, client_session: zenoh.Session
) -> None:
    model = _FailingGoalModel()
    with ServiceServer(service_session, TASK, {"goal": model}) as server:
        client = GoalClient(client_session, TASK, timeout=5.0)
        client.wait_until_available(timeout=10.0)
        good = _small()
        messages = []
        for _ in range(3):
            with pytest.raises(ServiceError) as caught:
                client.predict(good["current_W"], good["context_W"])
            assert caught.value.code == "model_error"
            messages.append(caught.value.message)
        assert "RuntimeError: CUDA out of memory (simulated)" in messages[0]
        assert "goal_W: expected 512 <= 512 <= 512 rows, got 17" in messages[1]
        assert "int32" in messages[2]
        assert np.array_equal(
            client.predict(good["current_W"], good["context_W"]),
            np.full((512, 3), 0.25, np.float32),
        )
        assert server.stats["goal"].errors["model_error"] == 3


def test_timeout_is_reported_and_service_recovers(goal_client: GoalClient, pipelines: dict) -> None:
    good = _small()
    with pytest.raises(ServiceTimeoutError, match="did not answer within 0.001 s"):
        goal_client.predict(good["current_W"], good["context_W"], timeout=0.001)
    got = goal_client.predict(good["current_W"], good["context_W"], timeout=30.0)
    assert np.array_equal(got, pipelines["goal"].predict(good["current_W"], good["context_W"]))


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


def test_bad_requests_log_one_rate_limited_line_each_and_no_traceback(
    service_session: zenoh.Session,
    client_session: zenoh.Session,
    pipelines: dict,
    caplog: pytest.LogCaptureFixture,
) -> None:
    bad = [payload for _id, _key, payload, _enc, _code, _needle in CASES[:3]]
    caplog.set_level(logging.INFO, logger="defgoal_sys.services.server")
    with ServiceServer(service_session, TASK, {"goal": pipelines["goal"]}) as server:
        GoalClient(client_session, TASK, timeout=10.0).wait_until_available(timeout=10.0)
        for index in range(30):
            replies = _ask(client_session, GOAL_KEY, bad[index % len(bad)], wire.ENCODING)
            assert _error_body(replies[0])["error"] == "malformed"
        assert server.stats["goal"].errors["malformed"] == 30
    records = [r for r in caplog.records if r.name == "defgoal_sys.services.server"]
    assert not [r for r in records if r.exc_info], "a bad request logged a traceback"
    assert "Traceback" not in caplog.text
    lines = [r for r in records if "rejected request" in r.getMessage()]
    assert 1 <= len(lines) <= 10 + 10  # 10 per one-second window; the loop may span two
    assert all(len(r.getMessage()) < 600 for r in lines)
    summary = [r.getMessage() for r in records if "suppressed" in r.getMessage()]
    assert summary and sum(int(text.split()[0]) for text in summary) == 30 - len(lines)
