"""Fixtures for the service tests: real Zenoh sessions on loopback, real (untrained or
shipped) networks, one free TCP port per test."""

from __future__ import annotations

import socket
from collections.abc import Iterator

import numpy as np
import pytest
import torch
import zenoh

from defgoal_sys.nets.pipelines import DEFAULT_CHECKPOINT_DIR, load_pipelines
from defgoal_sys.services.client import ActionClient, GoalClient, GraspClient
from defgoal_sys.services.config import build_config
from defgoal_sys.services.server import ServiceServer

TASK = "retraction"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@pytest.fixture(scope="session", autouse=True)
def _one_torch_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def pipelines() -> dict[str, object]:
    """Goal, action and grasp pipelines of the retraction task: the shipped checkpoints
    where they exist, otherwise real networks initialised from seed 0."""
    return load_pipelines(TASK, DEFAULT_CHECKPOINT_DIR, allow_untrained=True, seed=0)


@pytest.fixture(scope="session")
def clouds() -> dict[str, np.ndarray]:
    """Deterministic float32 inputs in metres: a 12 x 8 cm sheet with some relief above a
    kidney-sized blob."""
    rng = np.random.default_rng(1234)
    sheet = rng.uniform([-0.06, -0.04, 0.0], [0.06, 0.04, 0.004], size=(700, 3)).astype(np.float32)
    context = (rng.normal(size=(300, 3)) * [0.05, 0.03, 0.015] - [0.0, 0.0, 0.02]).astype(
        np.float32
    )
    goal = (sheet + np.array([0.0, 0.0, 0.03], np.float32)).astype(np.float32)
    return {"current_W": sheet, "context_W": context, "goal_W": goal, "p_manip_W": sheet[:1].copy()}


@pytest.fixture()
def port() -> int:
    return free_port()


@pytest.fixture()
def service_session(port: int) -> Iterator[zenoh.Session]:
    with zenoh.open(build_config("service", listen=[endpoint(port)])) as session:
        yield session


# Zenoh's open() waits up to 0.5 s for a peer's initial declarations when the peer has
# none yet (our service session before the server starts); the tests wait for liveliness
# explicitly instead, so they skip that wait.
FAST_OPEN = {"open/return_conditions/declares": "false"}


@pytest.fixture()
def client_session(port: int, service_session: zenoh.Session) -> Iterator[zenoh.Session]:
    with zenoh.open(
        build_config("client", connect=[endpoint(port)], overrides=FAST_OPEN)
    ) as session:
        yield session


@pytest.fixture()
def server(service_session: zenoh.Session, pipelines: dict[str, object]) -> Iterator[ServiceServer]:
    """All three retraction services on this test's port, workers in background threads."""
    with ServiceServer(service_session, TASK, pipelines) as running:
        yield running


@pytest.fixture()
def goal_client(client_session: zenoh.Session, server: ServiceServer) -> GoalClient:
    client = GoalClient(client_session, TASK, timeout=10.0)
    client.wait_until_available(timeout=10.0)
    return client


@pytest.fixture()
def action_client(client_session: zenoh.Session, server: ServiceServer) -> ActionClient:
    client = ActionClient(client_session, TASK, timeout=10.0)
    client.wait_until_available(timeout=10.0)
    return client


@pytest.fixture()
def grasp_client(client_session: zenoh.Session, server: ServiceServer) -> GraspClient:
    client = GraspClient(client_session, TASK, timeout=10.0)
    client.wait_until_available(timeout=10.0)
    return client


@pytest.fixture()
def new_port() -> object:
    """Callable returning a further free port (for tests needing several)."""
    return free_port
