"""``python -m defgoal_sys.sim retraction --policy zenoh``: the closed loop across processes."""

import contextlib
import json
import socket
import subprocess
import sys

import pytest

from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def _served(*arguments: str):
    """A ``python -m defgoal_sys.services ARGUMENTS --listen ENDPOINT`` process; yields ENDPOINT."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    process = subprocess.Popen(
        [sys.executable, "-m", "defgoal_sys.services", *arguments, "--threads", "1", "--listen", endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield endpoint
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


@pytest.fixture()
def service_endpoint():
    with _served("goal", "action", "--task", "retraction", "--allow-untrained") as endpoint:
        yield endpoint


def test_sim_runs_the_loop_with_goals_and_actions_from_the_services(service_endpoint):
    command = [sys.executable, "-m", "defgoal_sys.sim", "retraction", "--policy", "zenoh", "--seed", "2",
               "--zenoh-connect", service_endpoint, "--json", "--no-progress",
               "--set", "tissue.divisions=[6,5,1]", "--set", "task.kidney.resolution=6", "--set", "servo.max_steps=3"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stderr[-3000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert result["policy"] == "zenoh"
    assert result["goal_source"] == "predicted"
    assert not result["reason"].startswith("policy_error"), result["reason"]
    if shipped_checkpoints_exist("retraction", CHECKPOINT_DIR):
        # Untrained networks may command nonsense the divergence check then stops; with
        # the shipped weights the loop must run cleanly.
        assert not result["diverged"], result["reason"]
    assert result["steps"] <= 3


def test_sim_reports_missing_services_clearly():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    command = [sys.executable, "-m", "defgoal_sys.sim", "retraction", "--policy", "zenoh", "--zenoh-connect",
               endpoint, "--no-progress", "--set", "tissue.divisions=[6,5,1]"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)
    assert completed.returncode == 2
    assert "not reachable" in completed.stderr


def test_sim_wrapping_runs_the_bimanual_loop_over_the_services():
    """``sim wrapping --policy zenoh``: untrained 2-arm models served; both arms commanded."""
    with _served("goal", "action", "grasp_point", "--task", "wrapping", "--untrained") as endpoint:
        command = [sys.executable, "-m", "defgoal_sys.sim", "wrapping", "--policy", "zenoh", "--seed", "3",
                   "--zenoh-connect", endpoint, "--json", "--no-progress", "--set", "tissue.divisions=[4,8,1]",
                   "--set", "servo.max_steps=2"]
        completed = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert completed.returncode == 0, completed.stderr[-3000:]
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert result["task"] == "wrapping" and result["policy"] == "zenoh"
    assert not result["reason"].startswith("policy_error"), result["reason"]
    assert result["steps"] <= 2 and set(result["p_grasp_W"]) == {"left", "right"}
