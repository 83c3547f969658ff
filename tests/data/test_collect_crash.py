"""Crash safety for real: SIGKILL the collector at random moments, then resume."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from defgoal_sys.data.dataset import DEMOS_DIR
from tests.data.collect_helpers import (
    REPO_ROOT,
    check_directory,
    cli_command,
    cli_env,
    run_cli,
    summary_of,
)

TARGET = 120
KILLS = 6
# Larger clouds (up to 4,000 points, ~0.1-0.3 MB per file) widen the write window.
OVERRIDES = {"max_points": 4000, "sleep_s": 0.02}
ARGS = ("--workers", "2", "--set", "max_points=4000", "--set", "sleep_s=0.02")


def _demo_count(out: Path) -> int:
    demos = out / DEMOS_DIR
    return len(list(demos.glob("demo_*.hdf5"))) if demos.is_dir() else 0


def _kill_at_random_moment(out: Path, delay_s: float, *, after_progress: bool) -> bool:
    """Starts the collector and SIGKILLs it; True if it was still running then.

    Args:
        out: Dataset directory.
        delay_s: Seconds to wait before the kill, counted from the launch, or (with
            ``after_progress``) from the moment the run wrote its first new demo.
        after_progress: Start the clock only once the run is writing demos.
    """
    start_count = _demo_count(out)
    process = subprocess.Popen(
        cli_command(out, *ARGS, demos=TARGET), cwd=REPO_ROOT, env=cli_env(),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    deadline = time.monotonic() + 60.0
    while after_progress and _demo_count(out) == start_count and time.monotonic() < deadline:
        if process.poll() is not None:
            break
        time.sleep(0.01)
    time.sleep(delay_s)
    was_running = process.poll() is None
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    time.sleep(0.2)  # let orphaned workers notice; they never write into the directory
    try:
        os.killpg(process.pid, signal.SIGKILL)  # clean up this run's orphaned workers
    except ProcessLookupError:
        pass
    return was_running


def test_sigkill_at_random_moments_loses_only_in_flight_demos(tmp_path: Path) -> None:
    out = tmp_path / "crashed"
    generator = np.random.default_rng(20240611)
    real_kills = 0
    previous: set[int] = set()
    history = []
    for kill_index in range(KILLS):
        during_startup = kill_index == 0  # one kill while the run starts / cleans up
        real_kills += _kill_at_random_moment(
            out, float(generator.uniform(0.0, 0.6)), after_progress=not during_startup
        )
        state = check_directory(out, OVERRIDES)  # every finished demo intact, no partials
        assert previous <= state["demos"]  # nothing finished was lost
        previous = state["demos"]
        history.append(len(previous))
    assert real_kills == KILLS, history
    assert 0 < len(previous) < TARGET, history  # the kills interrupted real work

    result = run_cli(out, *ARGS, demos=TARGET)
    assert result.returncode == 0, result.stderr[-3000:]
    final = check_directory(out, OVERRIDES)
    assert len(final["demos"]) == TARGET and previous <= final["demos"]
    summary = summary_of(result)
    assert summary["demos"] == TARGET and summary["new_demos"] == TARGET - len(previous)

    again = summary_of(run_cli(out, *ARGS, demos=TARGET))
    assert again["attempts"] == 0 and again["demos"] == TARGET
    assert check_directory(out, OVERRIDES) == final
