"""Collect 2 real retraction demos (Drake, coarse mesh) through the CLI and read them back."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL
from defgoal_sys.data.dataset import DemoDataset
from defgoal_sys.data.demonstrations import run_retraction_demonstration
from tests.data.collect_helpers import REPO_ROOT, cli_env, summary_of

COARSE = {"tissue.divisions": [4, 3, 1], "task.kidney.resolution": 4}
# Wall-clock measurements inside the episode summary differ between runs of one seed.
_TIMING_KEYS = {"build_time_s", "sim_wall_time_s", "wall_time_s"}


def _without_timings(scene_params: dict) -> dict:
    episode = {k: v for k, v in scene_params["episode"].items() if k not in _TIMING_KEYS}
    return {**scene_params, "episode": episode}


def test_collect_two_real_retraction_demos(tmp_path: Path) -> None:
    out = tmp_path / "retraction"
    command = [sys.executable, "-m", "defgoal_sys.collect", "retraction", "--demos", "2",
               "--workers", "2", "--out", str(out), "--no-progress",
               "--set", "tissue.divisions=[4, 3, 1]", "--set", "task.kidney.resolution=4"]
    result = subprocess.run(command, cwd=REPO_ROOT, env=cli_env(), capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-4000:]
    summary = summary_of(result)
    assert summary["demos"] == 2 and summary["complete"]

    dataset = DemoDataset(out)
    assert len(dataset) == 2 and dataset.skipped == []
    assert dataset.meta is not None and dataset.meta.overrides == COARSE
    for record in dataset.iter_records():
        assert record.task == "retraction" and record.success
        assert record.success_percentage >= 99.0
        assert record.scene_params["tissue_divisions"] == [4, 3, 1]
        assert record.initial_object_cloud.dtype == np.float32 and record.num_waypoints >= 1
        assert record.extras["grasp_point_W"].shape == (3,)
    arrays = dataset.goal_training_arrays()
    for key in (BATCH_CURRENT, BATCH_CONTEXT, BATCH_GOAL):
        assert arrays[key].shape == (2, 512, 3) and np.isfinite(arrays[key]).all()

    # What was stored is exactly what the demonstrator returns for that seed.
    seed = dataset.seeds[0]
    stored = dataset.get(seed)
    fresh = run_retraction_demonstration(seed, overrides=dict(COARSE))
    assert _without_timings(stored.scene_params) == _without_timings(fresh.scene_params)
    for name in ("initial_object_cloud", "context_cloud", "final_object_cloud"):
        assert np.array_equal(getattr(stored, name), getattr(fresh, name)), name
    assert stored.num_waypoints == fresh.num_waypoints
    assert all(np.array_equal(a, b) for a, b in zip(stored.waypoint_clouds, fresh.waypoint_clouds))
    assert stored.success_percentage == fresh.success_percentage
    assert all(np.array_equal(stored.extras[k], fresh.extras[k]) for k in fresh.extras)
