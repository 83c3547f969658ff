"""DefGoalNet benchmark: single-sample inference latency, training step time, training-time
estimate.

Run: ``.venv/bin/python bench/defgoalnet.py [--repeats 200] [--train-repeats 5]``.

Prints JSON lines (one per measurement), all at one torch thread on the CPU:

* ``pipeline_inference``: :class:`GoalPredictorPipeline.predict` on raw clouds (3,000-point
  object, 2,000-point context, metres): ``p50_ms``/``p99_ms`` wall time, ``cpu_p50_ms``
  (thread CPU time, less disturbed by other jobs on a shared machine), ``target_ms`` 10 and
  ``ratio_vs_target``.
* ``pipeline_inference_presampled``: the same with clouds that already have 512 points
  (as the cloud extractor delivers them), so no FPS runs.
* ``net_only``: the network forward alone on prepared ``(1, 512, 3)`` inputs.
* ``fps_normalise``: validation + FPS to 512 + normalisation alone (``prepare``).
* ``nn_demo_baseline``: the nearest-demo baseline's ``predict`` over 100 demos, the
  baseline every model must beat (same interface), with ``ratio`` = pipeline p50 / its p50.
* ``train_step``: one optimisation step at batch 8, N = 512 (forward, Chamfer + exact EMD
  loss, backward, fused Adam): ``median_ms``; also the Chamfer-only step as the in-run
  baseline with ``ratio_vs_chamfer_only``.
* ``train_estimate``: seconds to train a 100-demo model for the recommended step count
  (``recommended_steps``, 3,000 steps = 240 epochs of 100 demos at batch 8; the synthetic
  fold task needed ~75 epochs of 16 demos), from the measured median step time.

Numbers on the project's shared 2-core machine scatter with other jobs' load; compare
ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, CLOUD_SIZE
from defgoal_sys.nets.baselines import NearestNeighbourDemoBaseline
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.nets.synthetic import box_surface_points
from defgoal_sys.nets.training import GoalDataset

TARGET_MS = 10.0
RECOMMENDED_STEPS_100_DEMOS = 3000
TRAIN_BATCH = 8


def measure(function: Callable[[], object], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Wall and thread-CPU timings of ``function`` in ms.

    Returns:
        ``p50_ms``, ``p99_ms``, ``cpu_p50_ms``, ``repeats``.
    """
    for _ in range(warmup):
        function()
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.thread_time()
        function()
        cpu.append((time.thread_time() - start_cpu) * 1e3)
        wall.append((time.perf_counter() - start_wall) * 1e3)
    return {
        "p50_ms": round(statistics.median(wall), 3),
        "p99_ms": round(float(np.percentile(wall, 99)), 3),
        "cpu_p50_ms": round(statistics.median(cpu), 3),
        "repeats": repeats,
    }


def raw_scene(
    rng: np.random.Generator, object_points: int, context_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """A tissue-like box cloud and a kidney-like blob beside it, float32 metres."""
    current = box_surface_points(np.array([0.12, 0.08, 0.02]), object_points, rng) + np.array(
        [0.0, 0.0, 0.05]
    )
    context = rng.normal(size=(context_points, 3)) * np.array([0.05, 0.03, 0.02]) + np.array([0.1, 0.0, 0.02])
    return current.astype(np.float32), context.astype(np.float32)


def demo_arrays(rng: np.random.Generator, count: int) -> dict[str, np.ndarray]:
    """``count`` synthetic demos of 512 points (timings do not depend on the content)."""
    pairs = [raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE) for _ in range(count)]
    current = np.stack([p[0] for p in pairs])
    context = np.stack([p[1] for p in pairs])
    return {BATCH_CURRENT: current, BATCH_CONTEXT: context, BATCH_GOAL: current[:, ::-1] + np.float32(0.02)}


def bench_inference(repeats: int, rng: np.random.Generator) -> float:
    """Prints the inference lines; returns the pipeline p50 (ms)."""
    pipeline = GoalPredictorPipeline(DefGoalNet(DefGoalNetConfig()))
    current_W, context_W = raw_scene(rng, 3000, 2000)
    full = measure(lambda: pipeline.predict(current_W, context_W), repeats)
    print(
        json.dumps(
            {
                "bench": "defgoalnet",
                "what": "pipeline_inference",
                **full,
                "target_ms": TARGET_MS,
                "ratio_vs_target": round(full["p50_ms"] / TARGET_MS, 3),
                "raw_points": [3000, 2000],
            }
        )
    )
    current_512, context_512 = raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE)
    presampled = measure(lambda: pipeline.predict(current_512, context_512), repeats)
    print(
        json.dumps(
            {
                "bench": "defgoalnet",
                "what": "pipeline_inference_presampled",
                **presampled,
                "target_ms": TARGET_MS,
                "ratio_vs_target": round(presampled["p50_ms"] / TARGET_MS, 3),
                "raw_points": [CLOUD_SIZE, CLOUD_SIZE],
            }
        )
    )
    current_n, context_n, _ = pipeline.prepare(current_W, context_W)

    def net_only() -> None:
        with torch.inference_mode():
            pipeline.model(current_n, context_n)

    print(json.dumps({"bench": "defgoalnet", "what": "net_only", **measure(net_only, repeats)}))
    prepare = measure(lambda: pipeline.prepare(current_W, context_W), repeats)
    print(json.dumps({"bench": "defgoalnet", "what": "fps_normalise", **prepare}))
    baseline = NearestNeighbourDemoBaseline.fit(demo_arrays(rng, 100))
    nearest = measure(lambda: baseline.predict(current_W, context_W), max(10, repeats // 10))
    print(
        json.dumps(
            {
                "bench": "defgoalnet",
                "what": "nn_demo_baseline",
                **nearest,
                "demos": 100,
                "ratio": round(full["p50_ms"] / nearest["p50_ms"], 3),
            }
        )
    )
    return full["p50_ms"]


def bench_training(repeats: int, rng: np.random.Generator) -> None:
    """Prints the training-step and training-time-estimate lines."""
    config = DefGoalNetConfig()
    data = GoalDataset.from_arrays(demo_arrays(rng, TRAIN_BATCH), CLOUD_SIZE)
    batch = data.batch(torch.arange(TRAIN_BATCH))
    model = DefGoalNet(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, fused=True)

    def step(emd_weight: float) -> None:
        predicted = model(batch[BATCH_CURRENT], batch[BATCH_CONTEXT])
        loss, _ = defgoalnet_loss(predicted, batch[BATCH_GOAL], emd_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    shipped = measure(lambda: step(config.emd_weight), repeats, warmup=1)
    chamfer_only = measure(lambda: step(0.0), repeats, warmup=1)
    print(
        json.dumps(
            {
                "bench": "defgoalnet",
                "what": "train_step",
                "batch": TRAIN_BATCH,
                "num_points": CLOUD_SIZE,
                "median_ms": shipped["p50_ms"],
                "cpu_median_ms": shipped["cpu_p50_ms"],
                "chamfer_only_median_ms": chamfer_only["p50_ms"],
                "ratio_vs_chamfer_only": round(shipped["p50_ms"] / chamfer_only["p50_ms"], 3),
                "repeats": repeats,
            }
        )
    )
    print(
        json.dumps(
            {
                "bench": "defgoalnet",
                "what": "train_estimate",
                "demos": 100,
                "recommended_steps": RECOMMENDED_STEPS_100_DEMOS,
                "batch": TRAIN_BATCH,
                "estimated_s": round(RECOMMENDED_STEPS_100_DEMOS * shipped["p50_ms"] / 1e3, 1),
                "estimated_cpu_s": round(RECOMMENDED_STEPS_100_DEMOS * shipped["cpu_p50_ms"] / 1e3, 1),
            }
        )
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200, help="inference repetitions")
    parser.add_argument("--train-repeats", type=int, default=5, help="training-step repetitions")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    bench_inference(args.repeats, rng)
    bench_training(args.train_repeats, rng)


if __name__ == "__main__":
    main()
