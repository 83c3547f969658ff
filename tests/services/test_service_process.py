"""The real command line, ``python -m defgoal_sys.services``, as a subprocess: it announces
what it serves, answers bit-exactly, the client notices a SIGKILLed service (its calls raise
``ServiceUnavailableError``, its liveliness token goes away), a restarted service is found
again, and SIGINT/SIGTERM shut it down cleanly. How fast a death is noticed is a speed, for a
benchmark to measure; it is not asserted here."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from defgoal_sys.services.client import (
    GoalClient,
    ServiceTimeoutError,
    ServiceUnavailableError,
    list_services,
)
from defgoal_sys.services.config import build_config

REPO = Path(__file__).resolve().parents[2]
TASK = "retraction"
START_TIMEOUT_S = 90.0


def _read_json_line(process: subprocess.Popen, timeout_s: float) -> dict:
    """The next stdout line of ``process`` parsed as JSON, waiting at most ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([process.stdout], [], [], 0.1)
        if ready:
            line = process.stdout.readline()
            if line:
                return json.loads(line)
        if process.poll() is not None:
            raise AssertionError(f"service exited early with status {process.returncode}")
    raise AssertionError(f"no JSON line from the service within {timeout_s} s")


class ServiceProcess:
    """One ``python -m defgoal_sys.services`` subprocess, logs to a file."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        environment = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "defgoal_sys.services", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            env=environment,
        )

    def wait_ready(self) -> dict:
        line = _read_json_line(self.process, START_TIMEOUT_S)
        assert line["event"] == "ready", line
        return line

    def stop(self, how: int = signal.SIGKILL) -> int:
        if self.process.poll() is None:
            self.process.send_signal(how)
        status = self.process.wait(timeout=30)
        self._log.close()
        return status


@pytest.fixture()
def processes(tmp_path: Path) -> Iterator[list[ServiceProcess]]:
    started: list[ServiceProcess] = []
    yield started
    for service in started:
        service.stop(signal.SIGKILL)


def _goal_args(port: int) -> list[str]:
    return [
        "goal",
        "--task",
        TASK,
        "--allow-untrained",
        "--threads",
        "1",
        "--listen",
        f"tcp/127.0.0.1:{port}",
    ]


# Hang guard for "the client notices the service is gone": far above any real notice time
# (the kernel closes the dead process's socket at once), so only a client that never
# notices reaches it.
NOTICE_GUARD_S = 60.0


def _calls_until_unavailable(client: GoalClient, current: np.ndarray, context: np.ndarray) -> None:
    """Calls ``predict`` until one raises ServiceUnavailableError (the documented error once
    no service is reachable). Calls that time out on the way (a query that met the link as
    it closed) are allowed; an answer fails, and so does reaching :data:`NOTICE_GUARD_S`."""
    deadline = time.monotonic() + NOTICE_GUARD_S
    calls = 0
    while time.monotonic() < deadline:
        calls += 1
        try:
            client.predict(current, context, timeout=1.0)
        except ServiceUnavailableError:
            return
        except ServiceTimeoutError:
            continue
        raise AssertionError("a call was answered although the service is gone")
    raise AssertionError(
        f"the client never raised ServiceUnavailableError ({calls} calls in {NOTICE_GUARD_S} s)"
    )


def _until_no_service_listed(session: zenoh.Session) -> None:
    """Waits (at most :data:`NOTICE_GUARD_S`) until no liveliness token is visible."""
    deadline = time.monotonic() + NOTICE_GUARD_S
    while list_services(session, timeout=0.2) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list_services(session, timeout=0.2) == []


def test_kill_restart_and_clean_shutdown(
    port: int, tmp_path: Path, processes: list[ServiceProcess], pipelines: dict, clouds: dict
) -> None:
    current, context = clouds["current_W"], clouds["context_W"]
    expected = pipelines["goal"].predict(current, context)
    first = ServiceProcess(_goal_args(port), tmp_path / "first.log")
    processes.append(first)
    ready = first.wait_ready()
    assert ready["keys"] == {"goal": "defgoal/retraction/goal"}
    assert ready["liveliness"] == {"goal": f"defgoal/@live/retraction/goal/{ready['instance']}"}
    assert ready["listen"] == [f"tcp/127.0.0.1:{port}"]
    assert ready["exposure"] == []

    with GoalClient(
        build_config("client", connect=[f"tcp/127.0.0.1:{port}"]), TASK, timeout=30.0
    ) as client:
        client.wait_until_available(timeout=30.0)
        assert np.array_equal(client.predict(current, context), expected)
        assert [live.service for live in list_services(client.session, timeout=0.5)] == ["goal"]

        first.stop(signal.SIGKILL)
        _calls_until_unavailable(client, current, context)
        _until_no_service_listed(client.session)
        assert not client.is_available(timeout=0.5)
        with pytest.raises(ServiceUnavailableError):  # and it stays noticed
            client.predict(current, context, timeout=1.0)

        second = ServiceProcess(_goal_args(port), tmp_path / "second.log")
        processes.append(second)
        second.wait_ready()
        client.wait_until_available(timeout=30.0)
        assert np.array_equal(client.predict(current, context), expected)

        assert second.stop(signal.SIGTERM) == 0
        stopped = _read_json_line(second.process, 5.0)
        assert stopped["event"] == "stopped"
        assert stopped["stats"]["goal"]["ok"] == 1
        with pytest.raises(ServiceUnavailableError):
            client.predict(current, context, timeout=1.0)
    assert "received SIGTERM" in (tmp_path / "second.log").read_text()


def test_sigint_shuts_down_cleanly_and_all_services_start(
    port: int, tmp_path: Path, processes: list[ServiceProcess]
) -> None:
    service = ServiceProcess(
        [
            "goal",
            "action",  # brings grasp_point along
            "goal",
            "--task",
            "wrapping",
            "--untrained",
            "--listen",
            f"tcp/127.0.0.1:{port}",
        ],
        tmp_path / "all.log",
    )
    processes.append(service)
    ready = service.wait_ready()
    assert ready["keys"] == {
        "goal": "defgoal/wrapping/goal",
        "action": "defgoal/wrapping/action",
        "grasp_point": "defgoal/wrapping/grasp_point",
    }
    assert service.stop(signal.SIGINT) == 0
    assert _read_json_line(service.process, 5.0)["event"] == "stopped"
    log = (tmp_path / "all.log").read_text()
    assert "UNTRAINED" in log and "received SIGINT" in log


def test_port_in_use_exits_3(port: int, tmp_path: Path) -> None:
    with zenoh.open(build_config("service", listen=[f"tcp/127.0.0.1:{port}"])):
        service = ServiceProcess(_goal_args(port), tmp_path / "busy.log")
        status = service.process.wait(timeout=60)
        service.stop()
    assert status == 3
    assert "Address already in use" in (tmp_path / "busy.log").read_text()


def test_missing_checkpoint_exits_2(port: int, tmp_path: Path) -> None:
    empty = tmp_path / "no_checkpoints"
    empty.mkdir()
    args = [
        "action",
        "--task",
        TASK,
        "--checkpoint-dir",
        str(empty),
        "--listen",
        f"tcp/127.0.0.1:{port}",
    ]
    service = ServiceProcess(args, tmp_path / "missing.log")
    assert service.process.wait(timeout=120) == 2
    service.stop()
    assert (
        f"expected a checkpoint at {empty / 'retraction_deformernet.pt'}"
        in (tmp_path / "missing.log").read_text()
    )


def test_closed_stdout_gives_no_traceback(port: int, tmp_path: Path) -> None:
    service = ServiceProcess(_goal_args(port), tmp_path / "closed_stdout.log")
    try:
        service.wait_ready()
        service.process.stdout.close()  # the reader goes away: the "stopped" line has no pipe
        service.process.send_signal(signal.SIGTERM)
        status = service.process.wait(timeout=30)
    finally:
        service.stop()
    log = (tmp_path / "closed_stdout.log").read_text()
    assert status == 0, log
    assert "could not print the stopped line (stdout closed" in log
    assert "Traceback" not in log and "Exception ignored" not in log


def test_closed_stderr_and_stdout_before_ready_give_clean_exit(port: int) -> None:
    process = subprocess.Popen(
        [sys.executable, "-m", "defgoal_sys.services", *_goal_args(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        process.stderr.close()  # every log line now meets a broken pipe
        assert _read_json_line(process, START_TIMEOUT_S)["event"] == "ready"
        process.send_signal(signal.SIGTERM)
        assert _read_json_line(process, 30.0)["event"] == "stopped"
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)
    # Both closed before the ready line: the service still starts, serves and exits 0.
    process = subprocess.Popen(
        [sys.executable, "-m", "defgoal_sys.services", *_goal_args(port)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        process.stdout.close()
        process.stderr.close()
        with GoalClient(
            build_config("client", connect=[f"tcp/127.0.0.1:{port}"]), TASK, timeout=30.0
        ) as client:
            client.wait_until_available(timeout=START_TIMEOUT_S)
            current = np.zeros((10, 3), np.float32)
            assert client.predict(current, current).shape == (512, 3)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(timeout=30)


def test_default_listener_is_reported_with_its_bound_port_and_warned(tmp_path: Path) -> None:
    config = tmp_path / "no_listen.json5"  # no listen entry: Zenoh's default tcp/[::]:0
    config.write_text(
        '{ mode: "peer", scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }'
    )
    service = ServiceProcess(
        ["goal", "--task", TASK, "--untrained", "--config", str(config)], tmp_path / "exposed.log"
    )
    try:
        ready = service.wait_ready()
        (bound,) = ready["listen"]
        assert ready["listen_configured"] == ["tcp/[::]:0"]
        port = int(bound.rsplit(":", 1)[1])
        assert bound == f"tcp/[::]:{port}" and port > 0
        (warning,) = ready["exposure"]
        assert warning.startswith(f"listening on {bound} (no listen endpoint configured")
        with GoalClient(
            build_config("client", connect=[f"tcp/[::1]:{port}"]), TASK, timeout=30.0
        ) as client:
            client.wait_until_available(timeout=30.0)
            assert client.predict(np.zeros((5, 3), np.float32), np.zeros((5, 3), np.float32)).shape == (512, 3)
    finally:
        service.stop(signal.SIGTERM)
    assert f"EXPOSED: listening on {bound}" in (tmp_path / "exposed.log").read_text()


def test_tls_listener_without_certificates_exits_2_saying_what_to_set(tmp_path: Path) -> None:
    service = ServiceProcess(
        ["goal", "--task", TASK, "--untrained", "--listen", "tls/127.0.0.1:0"], tmp_path / "tls.log"
    )
    assert service.process.wait(timeout=120) == 2
    service.stop()
    log = (tmp_path / "tls.log").read_text()
    assert "transport/link/tls/listen_private_key" in log and "Traceback" not in log


def test_second_instance_of_a_service_refuses_to_start_unless_allowed(
    tmp_path: Path, processes: list[ServiceProcess], new_port: object
) -> None:
    first_port, second_port, third_port = new_port(), new_port(), new_port()
    first = ServiceProcess(_goal_args(first_port), tmp_path / "first.log")
    processes.append(first)
    first_ready = first.wait_ready()
    connect = ["--connect", f"tcp/127.0.0.1:{first_port}"]
    second = ServiceProcess([*_goal_args(second_port), *connect], tmp_path / "second.log")
    processes.append(second)
    assert second.process.wait(timeout=120) == 4
    log = (tmp_path / "second.log").read_text()
    assert (
        f"defgoal/retraction/goal is already served by instance(s) {first_ready['instance']}" in log
    )
    assert "--allow-duplicate" in log
    third = ServiceProcess(
        [*_goal_args(third_port), *connect, "--allow-duplicate"], tmp_path / "third.log"
    )
    processes.append(third)
    third_ready = third.wait_ready()
    assert "DUPLICATE (allowed)" in (tmp_path / "third.log").read_text()
    endpoints = [f"tcp/127.0.0.1:{first_port}", f"tcp/127.0.0.1:{third_port}"]
    with zenoh.open(build_config("client", connect=endpoints)) as session:
        deadline = time.monotonic() + 10.0
        while len(list_services(session, timeout=0.5)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        live = list_services(session, timeout=0.5)
    assert [(entry.task, entry.service) for entry in live] == [(TASK, "goal")] * 2
    assert {entry.instance for entry in live} == {first_ready["instance"], third_ready["instance"]}
