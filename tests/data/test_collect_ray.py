"""The same collection on a private local Ray instance (``--ray-address local``)."""

from __future__ import annotations

from pathlib import Path

from tests.data.collect_helpers import check_directory, run_cli, summary_of


def test_local_ray_collects_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "ray"
    result = run_cli(out, "--ray-address", "local", "--workers", "1", demos=4, timeout_s=180)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = summary_of(result)
    assert summary["backend"] == "ray" and summary["demos"] == 4 and summary["complete"]
    state = check_directory(out)
    # Seeds 0, 1, 2, 4 succeed first (3 is rejected); completion order decides ties.
    assert len(state["demos"]) == 4 and state["demos"] <= {0, 1, 2, 4, 5}

    resumed = run_cli(out, "--ray-address", "local", "--workers", "1", demos=6, timeout_s=180)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    grown = check_directory(out)
    assert len(grown["demos"]) == 6 and grown["demos"] > state["demos"]
    assert grown["demos"] <= {0, 1, 2, 4, 5, 6, 8} and grown["failed"] <= {7}
    assert summary_of(resumed)["new_demos"] == 2
