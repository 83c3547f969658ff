"""Valid requests over real loopback Zenoh sessions return exactly what the in-process
pipelines return; liveliness tokens come and go with the server; clients are thread-safe."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh

from defgoal_sys.services import wire
from defgoal_sys.services.client import (
    ActionClient,
    GoalClient,
    GraspClient,
    LiveService,
    ServiceUnavailableError,
    list_services,
)
from defgoal_sys.services.config import build_config
from defgoal_sys.services.server import ServiceServer, select_services

TASK = "retraction"


def test_goal_round_trip_is_bit_exact(
    goal_client: GoalClient, pipelines: dict, clouds: dict
) -> None:
    expected = pipelines["goal"].predict(clouds["current_W"], clouds["context_W"])
    got = goal_client.predict(clouds["current_W"], clouds["context_W"])
    assert got.shape == (512, 3) and got.dtype == np.float32
    assert np.array_equal(got, expected)
    # A different input gives a different answer (the service is not replaying a cache).
    shifted = goal_client.predict(clouds["current_W"] + np.float32(0.01), clouds["context_W"])
    assert not np.array_equal(shifted, got)
    assert np.array_equal(
        shifted,
        pipelines["goal"].predict(clouds["current_W"] + np.float32(0.01), clouds["context_W"]),
    )


def test_action_round_trip_matches_pipeline(
    action_client: ActionClient, pipelines: dict, clouds: dict
) -> None:
    args = (clouds["current_W"], clouds["goal_W"], clouds["p_manip_W"])
    delta_p, delta_R = pipelines["action"].predict(*args)
    got_p, got_R = action_client.predict(*args)
    assert got_p.shape == (1, 3) and got_R.shape == (1, 3, 3)
    assert got_p.dtype == np.float32 and got_R.dtype == np.float32
    # The wire carries float32: equal to the pipeline's output rounded to float32.
    assert np.array_equal(got_p, np.asarray(delta_p).astype(np.float32))
    assert np.array_equal(got_R, np.asarray(delta_R).astype(np.float32))


def test_grasp_round_trip_matches_pipeline(
    grasp_client: GraspClient, pipelines: dict, clouds: dict
) -> None:
    expected = pipelines["grasp_point"].predict(clouds["current_W"], clouds["goal_W"])
    got = grasp_client.predict(clouds["current_W"], clouds["goal_W"])
    assert got.shape == (1, 3)
    assert np.array_equal(got, np.asarray(expected).astype(np.float32))
    # The grasp point is one of the current cloud's points (argmax mode).
    assert np.any(np.all(clouds["current_W"] == got[0], axis=1))


def test_shared_client_is_thread_safe(
    goal_client: GoalClient, pipelines: dict, clouds: dict
) -> None:
    offsets = [np.float32(0.003 * index) for index in range(4)]
    expected = [
        pipelines["goal"].predict(clouds["current_W"] + offset, clouds["context_W"])
        for offset in offsets
    ]
    results: dict[int, np.ndarray] = {}
    failures: list[BaseException] = []

    def call(index: int) -> None:
        try:
            results[index] = goal_client.predict(
                clouds["current_W"] + offsets[index], clouds["context_W"]
            )
        except BaseException as error:  # noqa: BLE001 - surfaced by the assertion below
            failures.append(error)

    threads = [threading.Thread(target=call, args=(index,)) for index in range(len(offsets))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not failures, failures
    for index, want in enumerate(expected):
        assert np.array_equal(results[index], want), f"thread {index} got another request's reply"


def test_liveliness_tracks_server(
    service_session: zenoh.Session, client_session: zenoh.Session, pipelines: dict
) -> None:
    assert list_services(client_session, timeout=0.3) == []
    with ServiceServer(
        service_session, TASK, {"goal": pipelines["goal"], "action": pipelines["action"]}
    ):
        deadline = time.monotonic() + 10.0
        while len(list_services(client_session, timeout=0.3)) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        live = list_services(client_session, timeout=0.5)
        assert live == [LiveService(TASK, "action"), LiveService(TASK, "goal")]
        assert live[1].key_expr == "defgoal/retraction/goal"
        assert GoalClient(client_session, TASK).is_available()
        assert not GraspClient(client_session, TASK).is_available(timeout=0.3)
    deadline = time.monotonic() + 5.0
    while list_services(client_session, timeout=0.3) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list_services(client_session, timeout=0.3) == []
    with pytest.raises(
        ServiceUnavailableError, match="no service answered on 'defgoal/retraction/goal'"
    ):
        GoalClient(client_session, TASK).predict(
            np.zeros((4, 3), np.float32), np.ones((4, 3), np.float32)
        )


def test_client_owning_its_session(
    port: int, server: ServiceServer, pipelines: dict, clouds: dict
) -> None:
    config = build_config("client", connect=[f"tcp/127.0.0.1:{port}"])
    with GoalClient(config, TASK, timeout=10.0) as client:
        client.wait_until_available(timeout=10.0)
        got = client.predict(clouds["current_W"], clouds["context_W"])
        session = client.session
    assert session.is_closed()
    assert np.array_equal(got, pipelines["goal"].predict(clouds["current_W"], clouds["context_W"]))


def test_reply_carries_request_id_and_model_time(
    client_session: zenoh.Session, server: ServiceServer, clouds: dict
) -> None:
    GoalClient(client_session, TASK).wait_until_available(timeout=10.0)
    payload = wire.encode_request(
        "goal", {"current_W": clouds["current_W"], "context_W": clouds["context_W"]}, "id-42"
    )
    replies = list(
        client_session.get(
            "defgoal/retraction/goal", payload=payload, encoding=wire.ENCODING, timeout=10.0
        )
    )
    assert len(replies) == 1 and replies[0].ok is not None
    assert str(replies[0].ok.encoding) == wire.ENCODING
    assert str(replies[0].ok.key_expr) == "defgoal/retraction/goal"
    decoded = wire.decode_reply(
        "goal", replies[0].ok.payload.to_bytes(), str(replies[0].ok.encoding)
    )
    assert decoded.request_id == "id-42"
    assert decoded.model_time_ns is not None and decoded.model_time_ns > 0
    assert server.stats["goal"].ok >= 1


def test_bad_client_arguments() -> None:
    with pytest.raises(ValueError, match="task: expected one of"):
        GoalClient(None, "origami")
    with pytest.raises(TypeError, match="session_or_config"):
        GoalClient(42, TASK)
    with pytest.raises(ValueError, match="timeout"):
        GoalClient(None, TASK, timeout=0)


def test_command_line_service_selection() -> None:
    assert select_services(["goal"]) == ["goal"]
    assert select_services(["action"]) == ["action", "grasp_point"]
    assert select_services(["action"], action_with_grasp_point=False) == ["action"]
    assert select_services(["grasp_point", "goal", "action", "goal"]) == [
        "grasp_point",
        "goal",
        "action",
    ]
    with pytest.raises(ValueError, match="got unknown \\['teleport'\\]"):
        select_services(["goal", "teleport"])
    with pytest.raises(ValueError, match="expected at least one"):
        select_services([])


def test_wrapping_action_service_replies_for_both_arms(
    service_session: zenoh.Session, client_session: zenoh.Session, clouds: dict
) -> None:
    """The wrapping task's action service (untrained 2-arm DeformerNet) answers with one
    translation and rotation per arm, equal to the in-process pipeline; the grasp service
    gives two points; a 1-arm request is refused with ``bad_shape`` (expected vs got)."""
    from defgoal_sys.nets.pipelines import load_pipelines
    from defgoal_sys.services.client import ServiceError

    models = load_pipelines("wrapping", services=("action", "grasp_point"), untrained=True, seed=0)
    p_manip = clouds["current_W"][[0, -1]].copy()
    with ServiceServer(service_session, "wrapping", models):
        action = ActionClient(client_session, "wrapping", timeout=10.0)
        grasp = GraspClient(client_session, "wrapping", timeout=10.0)
        action.wait_until_available(timeout=10.0)
        grasp.wait_until_available(timeout=10.0)
        delta_p, delta_R = models["action"].predict(clouds["current_W"], clouds["goal_W"], p_manip)
        got_p, got_R = action.predict(clouds["current_W"], clouds["goal_W"], p_manip)
        assert got_p.shape == (2, 3) and got_R.shape == (2, 3, 3)
        assert np.array_equal(got_p, np.asarray(delta_p).astype(np.float32))
        assert np.array_equal(got_R, np.asarray(delta_R).astype(np.float32))
        points = grasp.predict(clouds["current_W"], clouds["goal_W"])
        assert points.shape == (2, 3)
        with pytest.raises(ServiceError) as caught:
            action.predict(clouds["current_W"], clouds["goal_W"], p_manip[:1])
        assert caught.value.code == "bad_shape"
        assert "expected (2, 3)" in caught.value.message and "got (1, 3)" in caught.value.message
