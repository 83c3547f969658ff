"""Cost of MeshCat inspection on a scripted retraction episode: one JSON line per mode.

    .venv/bin/python bench/meshcat.py [--repeats 3] [--divisions 6 5 1] [--seed 0]

Modes, each run ``--repeats`` times on the same scene (medians reported):

* ``none`` (the baseline, ``"baseline": true``): no Meshcat.
* ``live``: Drake's MeshcatVisualizer plus the overlays (clouds, plane, point) at 10 Hz.
* ``record``: ``live`` plus the recording (tissue and cloud frames at 10 Hz) and writing
  the self-contained HTML (``finish_s`` is that last step alone; ``html_mb`` its size).

``episode_wall_s`` is the wall time of ``run_episode`` + build (s); ``ratio_vs_baseline``
compares it with ``none`` measured in the same run.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from defgoal_sys.episode import run_scripted_retraction
from defgoal_sys.scenario import load_scenario
from defgoal_sys.visualization import make_meshcat, start_episode_recording


def run_once(scenario, seed: int, mode: str, meshcat, out_dir: Path) -> dict:
    """One episode in ``mode``; returns its timings (s) and, when recording, the HTML size."""
    recording = start_episode_recording(meshcat) if mode == "record" else None
    start = time.perf_counter()
    result, _, _ = run_scripted_retraction(scenario, seed, meshcat=None if mode == "none" else meshcat)
    wall = time.perf_counter() - start
    row = {"episode_wall_s": wall, "sim_time_s": result.sim_time_s, "reason": result.reason}
    if recording is not None:
        start = time.perf_counter()
        summary = recording.finish(out_dir / "episode.html")
        row.update(finish_s=time.perf_counter() - start, html_mb=summary.size_bytes / 1e6,
                   tissue_frames=summary.frames["tissue"])
    return row


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--divisions", type=int, nargs=3, default=[6, 5, 1])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    scenario = load_scenario(None, task="retraction", overrides={"tissue.divisions": list(args.divisions)})
    meshcat = make_meshcat(0)
    rows: dict[str, list[dict]] = {"none": [], "live": [], "record": []}
    with tempfile.TemporaryDirectory(prefix="bench_meshcat_") as out_dir:
        for _ in range(args.repeats):  # interleaved, so load drifts hit every mode alike
            for mode in rows:
                rows[mode].append(run_once(scenario, args.seed, mode, meshcat, Path(out_dir)))
    baseline = statistics.median(row["episode_wall_s"] for row in rows["none"])
    for mode, runs in rows.items():
        line = {"bench": "meshcat", "mode": mode, "divisions": list(args.divisions), "repeats": args.repeats,
                "baseline": mode == "none", "reason": runs[0]["reason"], "sim_time_s": runs[0]["sim_time_s"]}
        for key in ("episode_wall_s", "finish_s", "html_mb", "tissue_frames"):
            if key in runs[0]:
                line[key] = statistics.median(row[key] for row in runs)
        line["ratio_vs_baseline"] = line["episode_wall_s"] / baseline
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
