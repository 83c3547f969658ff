"""Simulation speed of the retraction scene: one JSON line per configuration.

    .venv/bin/python bench/sim_speed.py [--sim-time 2.0] [--seeds 3] [--quick]

For each tissue resolution (tetrahedra count) with kidney contact on and off (and, for the
largest mesh, with 2 FEM threads and with dt 0.04 s) it builds the
scene, runs the scripted demonstrator for ``--sim-time`` simulated seconds and reports
the median over seeds of wall seconds per simulated second (the FEM + contact solve,
control and IK included; build time excluded), plus the median time of one render +
cloud extraction (all cameras, both clouds). The reference line (``"baseline": true``) is
the smallest mesh without contact; ``ratio_vs_baseline`` compares each to it.
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
from pydrake.systems.analysis import Simulator

from defgoal_sys.episode import episode_workdir, make_demonstration_diagram
from defgoal_sys.scenario import load_scenario
from defgoal_sys.station import InitializeStation
from defgoal_sys.tasks.retraction import sample_retraction_params

RESOLUTIONS = ([6, 5, 1], [8, 6, 2], [10, 8, 2], [12, 9, 2])


def measure(divisions: list[int], contact: bool, seed: int, sim_time_s: float, *, time_step_s: float = 0.02,
            fem_threads: int = 1) -> dict:
    """Times one configuration on one seed."""
    scenario = load_scenario(task="retraction", overrides={
        "tissue.divisions": divisions, "contact": contact, "time_step_s": time_step_s, "fem_threads": fem_threads})
    params = sample_retraction_params(scenario, seed)
    with episode_workdir() as workdir:
        task = make_demonstration_diagram(scenario, params, mesh_dir=workdir)
        simulator = Simulator(task.diagram)
        context = simulator.get_mutable_context()
        InitializeStation(task.station, context)
        simulator.Initialize()
        start = time.perf_counter()
        simulator.AdvanceTo(sim_time_s)
        sim_wall = time.perf_counter() - start
        extractor = task.station.cloud_extractor
        render_times = []
        for _ in range(5):
            # A new time invalidates the cached images, forcing a fresh render.
            context.SetTime(context.get_time() + 1e-6)
            extractor_context = extractor.GetMyContextFromRoot(context)
            start = time.perf_counter()
            extractor.GetOutputPort("object_cloud_W").Eval(extractor_context)
            extractor.GetOutputPort("context_cloud_W").Eval(extractor_context)
            render_times.append(time.perf_counter() - start)
        vertices = task.station.plant.deformable_model().GetPositions(
            task.station.plant.GetMyContextFromRoot(context), task.station.tissue.body_id)
    return {"n_tetrahedra": task.station.tissue.num_tetrahedra, "sim_wall_per_sim_s": sim_wall / sim_time_s,
            "render_cloud_ms": 1e3 * statistics.median(render_times), "finite": bool(np.isfinite(vertices).all())}


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim-time", type=float, default=2.0, help="simulated seconds per run")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per configuration")
    parser.add_argument("--quick", action="store_true", help="two smallest resolutions only")
    args = parser.parse_args(argv)
    resolutions = RESOLUTIONS[:2] if args.quick else RESOLUTIONS
    configurations = [(divisions, contact, 0.02, 1) for divisions in resolutions for contact in (False, True)]
    if not args.quick:
        # The >= 1,000-tetrahedra scene with the two levers that matter: FEM threads and dt.
        configurations += [(RESOLUTIONS[-1], True, 0.02, 2), (RESOLUTIONS[-1], True, 0.04, 1),
                           (RESOLUTIONS[-1], True, 0.04, 2)]
    baseline = None
    for divisions, contact, time_step_s, threads in configurations:
        runs = [measure(divisions, contact, seed, args.sim_time, time_step_s=time_step_s, fem_threads=threads)
                for seed in range(args.seeds)]
        line = {
            "bench": "sim_speed", "divisions": divisions, "n_tetrahedra": runs[0]["n_tetrahedra"],
            "contact": contact, "time_step_s": time_step_s, "fem_threads": threads,
            "sim_time_s": args.sim_time, "seeds": args.seeds,
            "median_wall_s_per_sim_s": statistics.median(r["sim_wall_per_sim_s"] for r in runs),
            "max_wall_s_per_sim_s": max(r["sim_wall_per_sim_s"] for r in runs),
            "median_render_cloud_ms": statistics.median(r["render_cloud_ms"] for r in runs),
            "all_finite": all(r["finite"] for r in runs),
        }
        if baseline is None:
            baseline = line["median_wall_s_per_sim_s"]
            line["baseline"] = True
        line["ratio_vs_baseline"] = line["median_wall_s_per_sim_s"] / baseline
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
