"""Scripted-demonstrator success over random seeds at the scenario's resolution.

    .venv/bin/python bench/demonstrator.py [--task retraction|wrapping] [--seeds 20] [--first-seed 0]
        [--set key=value ...]

Prints one JSON line per episode (the episode result) and a final summary line with the
success-percentage distribution (mesh vertices and camera cloud, percent) and the wall
seconds per simulated second. ``--task wrapping`` runs the bimanual wrapping demonstrator:
the summary gives the coverage distribution (percent), the share of demos a collection
keeps (coverage >= ``task.wrapping.success_threshold_percentage``) and wall seconds per demo.
"""

import argparse
import json
import logging
import statistics
import sys

import numpy as np

from defgoal_sys.episode import run_scripted_episode
from defgoal_sys.scenario import WrappingTask, load_scenario, parse_overrides


def main(argv: list[str] | None = None) -> int:
    """Runs the episodes and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=("retraction", "wrapping"), default="retraction")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=None, metavar="KEY=VALUE")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    scenario = load_scenario(task=args.task, overrides=parse_overrides(args.overrides or []))
    results = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        result, _, _ = run_scripted_episode(scenario, seed)
        results.append(result)
        print(result.to_json(), flush=True)
    if isinstance(scenario.task, WrappingTask):
        print(json.dumps(_wrapping_summary(args, scenario, results)), flush=True)
        return 0
    mesh = np.array([r.success_percentage for r in results], float)
    cloud = np.array([r.success_percentage_cloud for r in results], float)
    speed = [r.sim_wall_time_s / r.sim_time_s for r in results if r.sim_time_s > 0]
    print(json.dumps({
        "bench": "demonstrator", "seeds": args.seeds, "n_tetrahedra": results[0].n_tetrahedra,
        "diverged": int(sum(r.diverged for r in results)),
        "success_mesh_pct": {"min": float(np.nanmin(mesh)), "median": float(np.nanmedian(mesh)),
                             "mean": float(np.nanmean(mesh)), "share_ge_90": float(np.mean(mesh >= 90))},
        "success_cloud_pct": {"min": float(np.nanmin(cloud)), "median": float(np.nanmedian(cloud)),
                              "mean": float(np.nanmean(cloud))},
        "median_wall_s_per_sim_s": statistics.median(speed),
    }), flush=True)
    return 0


def _wrapping_summary(args, scenario, results) -> dict:
    coverage = np.array([r.success_percentage for r in results], float)
    threshold = scenario.task.wrapping.success_threshold_percentage
    speed = [r.sim_wall_time_s / r.sim_time_s for r in results if r.sim_time_s > 0]
    return {
        "bench": "demonstrator", "task": "wrapping", "seeds": args.seeds, "n_tetrahedra": results[0].n_tetrahedra,
        "diverged": int(sum(r.diverged for r in results)),
        "coverage_pct": {"min": float(np.nanmin(coverage)), "median": float(np.nanmedian(coverage)),
                         "mean": float(np.nanmean(coverage)), "max": float(np.nanmax(coverage)),
                         "values": [round(float(c), 2) if np.isfinite(c) else None for c in coverage]},
        "success_threshold_pct": threshold,
        "success_rate": float(np.mean(np.nan_to_num(coverage, nan=-1.0) >= threshold)),
        "median_wall_s_per_demo": statistics.median(r.wall_time_s for r in results),
        "median_wall_s_per_sim_s": statistics.median(speed),
    }


if __name__ == "__main__":
    sys.exit(main())
