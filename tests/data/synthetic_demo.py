"""A fast, deterministic demonstration function for testing the collector.

The thing under test in ``tests/data`` is the collector and the dataset, not the
simulator, so this stand-in generates synthetic clouds from the seed (after a short
sleep) following the demonstration-function contract. Its behaviour per seed is fully
determined by the seed and the overrides, so tests can predict every outcome:

* ``seed % reject_every == 3``: the demonstrator's verdict is false (rejected);
* ``seed % fail_every == 7``: it raises ``RuntimeError``;
* ``seed in crash_seeds``: the worker process dies (``os._exit``), like a segfault;
* ``seed in slow_seeds``: it sleeps ``slow_sleep_s`` instead of ``sleep_s``; with
  ``slow_until_demos`` > 0 it instead waits until that many demo files exist under
  ``gate_dir`` (``slow_sleep_s`` is then the ceiling of the wait), so a test can order
  a slow seed after other seeds' results without depending on the machine's speed.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from defgoal_sys.data.record import DemoRecord

TASK = "synthetic"
DEMO_FUNCTION = "tests.data.synthetic_demo:run_demonstration"
DEFAULTS: dict[str, Any] = {
    "sleep_s": 0.005,
    "reject_every": 5,
    "fail_every": 11,
    "crash_seeds": [],
    "slow_seeds": [],
    "slow_sleep_s": 3.0,
    "slow_until_demos": 0,
    "gate_dir": "",
    "max_points": 600,
}


def options(overrides: dict[str, Any] | None) -> dict[str, Any]:
    """The defaults updated with ``overrides``."""
    merged = dict(DEFAULTS)
    merged.update(overrides or {})
    return merged


def outcome_of(seed: int, overrides: dict[str, Any] | None = None) -> str:
    """The predicted outcome: ``"crash"``, ``"failed"``, ``"rejected"`` or ``"ok"``."""
    opts = options(overrides)
    if seed in opts["crash_seeds"]:
        return "crash"
    if opts["fail_every"] and seed % opts["fail_every"] == 7:
        return "failed"
    if opts["reject_every"] and seed % opts["reject_every"] == 3:
        return "rejected"
    return "ok"


def _cloud(generator: np.random.Generator, max_points: int, centre: float) -> np.ndarray:
    """A random ``(N, 3)`` float32 cloud in metres, ``1 <= N < max_points``."""
    count = int(generator.integers(1, max_points))
    points = centre + 0.05 * generator.standard_normal((count, 3))
    return points.astype(np.float32)


def expected_record(seed: int, overrides: dict[str, Any] | None = None) -> DemoRecord:
    """The record :func:`run_demonstration` returns for ``seed`` (no sleep, no raise).

    Args:
        seed: Configuration seed.
        overrides: Same overrides as given to the collector.

    Returns:
        A record with clouds ``(N, 3)``, ``(M, 3)``, ``(K, 3)`` and 0..3 waypoint clouds,
        all float32 metres, plus extras ``p_grasp_W`` ``(3,)`` and ``steps`` ``()``.
    """
    opts = options(overrides)
    generator = np.random.default_rng(seed)
    max_points = int(opts["max_points"])
    success = outcome_of(seed, overrides) != "rejected"
    percentage = float(generator.uniform(90.0, 100.0) if success else generator.uniform(0, 80))
    num_waypoints = int(generator.integers(0, 4))
    return DemoRecord(
        task=TASK,
        seed=seed,
        initial_object_cloud=_cloud(generator, max_points, 0.0),
        context_cloud=_cloud(generator, max_points, -0.1),
        final_object_cloud=_cloud(generator, max_points, 0.1),
        waypoint_clouds=[_cloud(generator, max_points, 0.05) for _ in range(num_waypoints)],
        success_percentage=percentage,
        success=success,
        scene_params={"seed": seed, "tissue_size_m": [0.1, 0.08, 0.01], "E_Pa": 3e4},
        extras={
            "p_grasp_W": generator.standard_normal(3).astype(np.float32),
            "steps": np.array(num_waypoints, dtype=np.int64),
        },
    )


def _wait_for_demos(directory: Path, count: int, ceiling_s: float) -> None:
    """Polls (every 20 ms) until ``count`` finished demo files are in ``directory``.

    Raises:
        RuntimeError: If they are not there within ``ceiling_s`` seconds.
    """
    deadline = time.monotonic() + ceiling_s
    while len(list(directory.glob("demo_*.hdf5"))) < count:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{count} demo(s) did not appear in {directory} within {ceiling_s} s")
        time.sleep(0.02)


def run_demonstration(
    seed: int, *, scenario_path: str | None = None, overrides: dict[str, Any] | None = None
) -> DemoRecord:
    """Demonstration function following the collector's contract.

    Args:
        seed: Configuration seed.
        scenario_path: Ignored (accepted for the contract).
        overrides: See :data:`DEFAULTS`.

    Returns:
        :func:`expected_record` of the seed.

    Raises:
        RuntimeError: For seeds whose predicted outcome is ``"failed"``.
    """
    opts = options(overrides)
    if seed in opts["slow_seeds"] and int(opts["slow_until_demos"]) > 0:
        _wait_for_demos(Path(opts["gate_dir"]), int(opts["slow_until_demos"]), float(opts["slow_sleep_s"]))
    else:
        time.sleep(float(opts["slow_sleep_s"] if seed in opts["slow_seeds"] else opts["sleep_s"]))
    outcome = outcome_of(seed, overrides)
    if outcome == "crash":
        os._exit(17)
    if outcome == "failed":
        raise RuntimeError(f"synthetic failure for seed {seed}")
    return expected_record(seed, overrides)
