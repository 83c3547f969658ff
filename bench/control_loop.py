"""Latency of one learned control step on the CPU: sense -> servo inference -> IK.

    .venv/bin/python bench/control_loop.py [--steps 30] [--threads 1] [--untrained] [--no-reference]

On a built retraction episode diagram (default resolution) it times, per control step:
``sense`` (render depth + labels, back-project, segment and downsample the tissue cloud;
on the reference path with the FPS from index 0 the extractor ran before it used
``farthest_point_sample_any_start``, timed on the same rendered cloud),
``servo`` (DeformerNet pipeline: downsampling, normalisation, network), ``ik`` (one
differential-IK update) and their sum ``step``; the one-off ``goal`` (DefGoalNet) and
``grasp`` (dense predictor) inferences at the episode start are reported too. Each line
is JSON with p50/p99 in milliseconds and ``path``: ``fast`` is what the sim runs (the
PointConv per-sample inference path, the sensor's and the servo's any-start FPS); unless
``--no-reference``, the same steps then run again on the **reference** path (the batched
PointConv implementation, as before the fast path; the goal downsampled on every call,
as before the per-goal cache; both servo clouds and the sensor's cloud downsampled by FPS
from index 0, as before the any-start FPS), one path after the other in the same process
(interleaving them step by step made each evict the other's caches), and lines with
``path: reference`` report ``sense``, ``servo``, ``ik``, ``step``, ``goal`` and ``grasp``
that way, with ``ratio_p50_vs_fast``; ``servo_max_abs_diff_m`` is the largest difference
between the two paths' translations (metres; the paths see different FPS subsets of the
same cloud, so it is not zero). The servo lines also carry ``cpu_p50_ms`` (thread CPU
time, less disturbed by other jobs and by the renderer's threads). The shipped checkpoints are used when present.
The first line (``what: machine``) names the CPU and its vector extension, and whether the
compiled kernels run (``DEFGOAL_SYS_NATIVE=0`` times the fast path on its torch code).
"""

import argparse
import json
import statistics
import sys
import time

import numpy as np
import torch
from pydrake.math import RigidTransform

from defgoal_sys.diagram import AddLearnedPolicy, MakeTaskDiagram
from defgoal_sys.episode import episode_workdir, plan_goal_and_grasp, sense_initial_clouds
from defgoal_sys.nets import native
from defgoal_sys.nets.deformernet import ServoPipeline
from defgoal_sys.nets.pipelines import load_pipelines
from defgoal_sys.nets.pointconv import reference_inference
from defgoal_sys.ops.farthest_point_sample import farthest_point_sample_any_start, farthest_point_sample_numpy
from defgoal_sys.scenario import load_scenario
from defgoal_sys.station import InitializeStation
from defgoal_sys.sim import CHECKPOINT_DIR, shipped_checkpoints_exist
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params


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
    parser.add_argument("--no-reference", action="store_true", help="skip the reference-path timings")
    args = parser.parse_args(argv)
    compare = not args.no_reference
    torch.set_num_threads(args.threads)
    print(json.dumps({"bench": "control_loop", "what": "machine", **native.cpu_description(),
                      "compiled_kernels": native.available(), "torch": torch.__version__,
                      "threads": args.threads}), flush=True)
    trained = shipped_checkpoints_exist("retraction") and not args.untrained
    pipelines = load_pipelines("retraction", CHECKPOINT_DIR, untrained=not trained)
    scenario = load_scenario(task="retraction")
    params = sample_retraction_params(scenario, 1_000_000)
    timings: dict[str, list[float]] = {"sense": [], "servo": [], "ik": [], "step": [], "goal": [], "grasp": []}
    reference: dict[str, list[float]] = {"sense": [], "servo": [], "step": [], "goal": [], "grasp": []}
    servo_cpu: dict[str, list[float]] = {"fast": [], "reference": []}  # thread CPU seconds
    servo_diff = 0.0
    fast_delta: list[np.ndarray] = []
    with episode_workdir() as workdir:
        layout = make_retraction_layout(scenario, params)
        object_cloud, context_cloud = sense_initial_clouds(scenario, layout, workdir / "sensing")
        for repeat in range(5):
            for path in ("reference", "fast") if repeat % 2 else ("fast", "reference"):
                if path == "reference" and not compare:
                    continue
                target = reference if path == "reference" else timings
                with _path(pipelines, path):
                    start = time.perf_counter()
                    goal = pipelines["goal"].predict(object_cloud, context_cloud)
                    target["goal"].append(time.perf_counter() - start)
                    start = time.perf_counter()
                    p_grasp = pipelines["grasp_point"].predict(object_cloud, goal)
                    target["grasp"].append(time.perf_counter() - start)
        goal, p_grasp = plan_goal_and_grasp(pipelines["goal"], pipelines["grasp_point"], object_cloud, context_cloud)
        task = MakeTaskDiagram(scenario, layout, mesh_dir=workdir / "episode", grasp_points_W=p_grasp,
                               add_policy=lambda builder, station: AddLearnedPolicy(
                                   builder, station, servo=pipelines["action"], servo_config=scenario.servo,
                                   goal_W=goal))
        context = task.diagram.CreateDefaultContext()
        InitializeStation(task.station, context)
        extractor = task.station.cloud_extractor
        ik = task.diagram.GetSubsystemByName("differential_ik")
        ik_context = ik.GetMyMutableContextFromRoot(context)
        X_WE = RigidTransform(task.station.robot.tool_tip_frame.CalcPoseInWorld(task.station.plant.GetMyContextFromRoot(context)))
        # The paths run one after the other (all fast steps, then all reference steps), not
        # interleaved: alternating them step by step let each evict the other's caches and
        # buffers, which made both slower than the sim (one path) runs.
        for path in ("fast", "reference") if compare else ("fast",):
            target = timings if path == "fast" else reference
            for step in range(args.steps):
                context.SetTime(1e-3 * (step + 1))  # Invalidates the cached render.
                start = time.perf_counter()
                cloud = extractor.GetOutputPort("object_cloud_W").Eval(extractor.GetMyContextFromRoot(context))
                sensed_at = time.perf_counter()
                sense_s = sensed_at - start
                if path == "reference":
                    sense_s += _fps_difference_s(extractor, context)
                grasp_W = X_WE.translation()[None, :].astype(np.float32)
                if path == "reference":
                    servo_s, delta_p = _timed_reference_servo(pipelines, cloud, goal, grasp_W, servo_cpu)
                    servo_diff = max(servo_diff, float(np.abs(fast_delta[step] - delta_p).max()))
                else:
                    sensed, sensed_cpu = time.perf_counter(), time.thread_time()
                    delta_p, _ = pipelines["action"].predict(cloud, goal, grasp_W)
                    servo_s = time.perf_counter() - sensed
                    servo_cpu["fast"].append(time.thread_time() - sensed_cpu)
                    fast_delta.append(delta_p)
                # One IK update toward the servo's commanded pose (read through the diagram).
                ik_start = time.perf_counter()
                ik.EvalUniquePeriodicDiscreteUpdate(ik_context)
                ik_s = time.perf_counter() - ik_start
                target["sense"].append(sense_s)
                target["servo"].append(servo_s)
                target.setdefault("ik", []).append(ik_s)
                target["step"].append(sense_s + servo_s + ik_s)
    common = {"bench": "control_loop", "weights": "shipped" if trained else "untrained", "threads": args.threads,
              "n_tetrahedra": task.station.tissue.num_tetrahedra}
    baseline = statistics.median(timings["step"])
    for name, samples in timings.items():
        line = {**common, "part": name, "path": "fast", **_percentiles(samples),
                "share_of_step": statistics.median(samples) / baseline if name in ("sense", "servo", "ik") else None}
        if name == "servo":
            line["cpu_p50_ms"] = _percentiles(servo_cpu["fast"])["p50_ms"]
        print(json.dumps(line), flush=True)
    if compare:
        for name, samples in reference.items():
            fast_p50 = statistics.median(timings[name]) * 1e3
            line = {**common, "part": name, "path": "reference", **_percentiles(samples),
                    "ratio_p50_vs_fast": round(_percentiles(samples)["p50_ms"] / fast_p50, 3)}
            if name == "servo":
                line["servo_max_abs_diff_m"] = servo_diff
                line["cpu_p50_ms"] = _percentiles(servo_cpu["reference"])["p50_ms"]
            print(json.dumps(line), flush=True)
    return 0


def _path(pipelines: dict, path: str):
    """Context in which every pipeline's networks run on ``path`` (``fast``/``reference``)."""
    import contextlib

    stack = contextlib.ExitStack()
    if path == "reference":
        for pipeline in pipelines.values():
            stack.enter_context(reference_inference(pipeline.model))
    return stack


def _fps_difference_s(extractor, context) -> float:
    """Seconds the sensor's downsampling took longer before ``farthest_point_sample_any_start``.

    On the tissue cloud just rendered (the images are cached, so nothing is re-rendered):
    the time of FPS from index 0 (the extractor before the change) minus that of the
    any-start FPS it runs now, so ``sense`` on the reference path is the measured sense
    plus this difference.
    """
    raw = extractor.RawObjectCloud(extractor.GetMyContextFromRoot(context))
    size = min(len(raw), extractor.max_points)
    if size == len(raw):
        return 0.0
    start = time.perf_counter()
    farthest_point_sample_numpy(raw, size)
    middle = time.perf_counter()
    farthest_point_sample_any_start(raw, size)
    return (middle - start) - (time.perf_counter() - middle)


def _timed_reference_servo(pipelines: dict, cloud, goal, grasp_W, cpu: dict) -> tuple[float, np.ndarray]:
    """Seconds for one reference-path servo inference and its translation (CPU time into ``cpu``).

    The reference is the servo as it was before both speed-ups: the batched PointConv
    path and the goal downsampled on every call (no per-goal cache).
    """
    uncached = ServoPipeline(pipelines["action"].model, cache_goal=False, fast_downsampling=False)
    with _path(pipelines, "reference"):
        start, start_cpu = time.perf_counter(), time.thread_time()
        delta_p, _ = uncached.predict(cloud, goal, grasp_W)
        cpu["reference"].append(time.thread_time() - start_cpu)
        return time.perf_counter() - start, delta_p


if __name__ == "__main__":
    sys.exit(main())
