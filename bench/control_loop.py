"""Latency of one learned control step on the CPU: sense -> servo inference -> IK.

    .venv/bin/python bench/control_loop.py [--steps 30] [--threads 1] [--untrained]

On a built retraction episode diagram (default resolution) it times, per control step:
``sense`` (render depth + labels, back-project, segment and downsample the tissue cloud),
``servo`` (DeformerNet pipeline: downsampling, normalisation, network), ``ik`` (one
differential-IK update) and their sum ``step``; the one-off ``goal`` (DefGoalNet) and
``grasp`` (dense predictor) inferences at the episode start are reported too. Each line
is JSON with p50/p99 in milliseconds. The shipped checkpoints are used when present.
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
import torch
from pydrake.math import RigidTransform

from defgoal_sys.diagram import InitializeTaskContext, LearnedPolicyBuilder, MakeRetractionDiagram
from defgoal_sys.episode import episode_workdir, plan_goal_and_grasp, sense_initial_clouds
from defgoal_sys.scenario import load_scenario
from defgoal_sys.services.models import load_pipelines
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist
from defgoal_sys.tasks.retraction import sample_retraction_params


def _percentiles(samples_s: list[float]) -> dict:
    values = np.array(samples_s) * 1e3
    return {"p50_ms": float(np.percentile(values, 50)), "p99_ms": float(np.percentile(values, 99)),
            "mean_ms": float(values.mean()), "n": int(len(values))}


def main(argv: list[str] | None = None) -> int:
    """Runs the benchmark and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--untrained", action="store_true", help="random networks even if weights ship")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    trained = shipped_checkpoints_exist("retraction") and not args.untrained
    pipelines = load_pipelines("retraction", CHECKPOINT_DIR, untrained=not trained)
    scenario = load_scenario(task="retraction")
    params = sample_retraction_params(scenario, 1_000_000)
    timings: dict[str, list[float]] = {"sense": [], "servo": [], "ik": [], "step": [], "goal": [], "grasp": []}
    with episode_workdir() as workdir:
        object_cloud, context_cloud = sense_initial_clouds(scenario, params, workdir)
        for _ in range(5):
            start = time.perf_counter()
            goal = pipelines["goal"].predict(object_cloud, context_cloud)
            timings["goal"].append(time.perf_counter() - start)
            start = time.perf_counter()
            p_grasp = pipelines["grasp_point"].predict(object_cloud, goal)
            timings["grasp"].append(time.perf_counter() - start)
        goal, p_grasp = plan_goal_and_grasp(pipelines["goal"], pipelines["grasp_point"], object_cloud, context_cloud)
        task = MakeRetractionDiagram(scenario, params, mesh_dir=workdir / "episode", grasp_point_W=p_grasp,
                                     policy_builder=LearnedPolicyBuilder(
                                         goal_predictor=pipelines["goal"], servo=pipelines["action"],
                                         servo_config=scenario.servo, fixed_goal_W=goal))
        context = task.diagram.CreateDefaultContext()
        InitializeTaskContext(task, context)
        extractor = task.cloud_extractor
        ik = task.diagram.GetSubsystemByName("differential_ik")
        ik_context = ik.GetMyMutableContextFromRoot(context)
        X_WE = RigidTransform(task.robot.tool_tip_frame.CalcPoseInWorld(task.plant.GetMyContextFromRoot(context)))
        for step in range(args.steps):
            context.SetTime(1e-3 * (step + 1))  # Invalidates the cached render.
            start = time.perf_counter()
            cloud = extractor.GetOutputPort("object_cloud_W").Eval(extractor.GetMyContextFromRoot(context))
            sensed = time.perf_counter()
            delta_p, _ = pipelines["action"].predict(cloud, goal, X_WE.translation()[None, :].astype(np.float32))
            inferred = time.perf_counter()
            # One IK update toward the servo's commanded pose (read through the diagram).
            ik.EvalUniquePeriodicDiscreteUpdate(ik_context)
            done = time.perf_counter()
            timings["sense"].append(sensed - start)
            timings["servo"].append(inferred - sensed)
            timings["ik"].append(done - inferred)
            timings["step"].append(done - start)
    baseline = statistics.median(timings["step"])
    for name, samples in timings.items():
        line = {"bench": "control_loop", "part": name, "weights": "shipped" if trained else "untrained",
                "threads": args.threads, "n_tetrahedra": task.tissue.num_tetrahedra, **_percentiles(samples),
                "share_of_step": statistics.median(samples) / baseline if name in ("sense", "servo", "ik") else None}
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
