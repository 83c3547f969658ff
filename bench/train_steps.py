"""Benchmark of one training step of each network at the shipped sizes (sizes the CLI's
default step budgets), and of the goal evaluation's per-sample cost.

Run: ``.venv/bin/python bench/train_steps.py [--repeats 5] [--threads 1]``.

Prints one JSON line per measurement::

    {"bench": "train_steps", "what": ..., "N": ..., "B": ..., "median_ms": ..., "p90_ms": ...,
     "ratio_vs_baseline": ..., "baseline": ..., "repeats": ..., "threads": ...}

``ratio_vs_baseline`` is this median over the median of ``baseline`` measured in the same
run: the DefGoalNet step (Chamfer + exact EMD, the shipped loss) is compared with the
Chamfer-only step, the evaluation's exact EMD with the network's forward pass. Inputs are
synthetic clouds of 8 x 6 cm patches (metres); the timings do not depend on the data.
Note: on the project's shared 2-core machine other jobs inflate and scatter the numbers.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from defgoal_sys.constants import (
    BATCH_CONTEXT,
    BATCH_CURRENT,
    BATCH_GOAL,
    BATCH_MANIPULATION_POINT,
    BATCH_ROTATION,
    BATCH_TRANSLATION,
    CLOUD_SIZE,
    SERVO_CLOUD_SIZE,
)
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets.deformernet import DeformerNetConfig
from defgoal_sys.nets.dense_predictor import DensePredictorConfig
from defgoal_sys.nets.training import train_deformernet, train_dense_predictor
from defgoal_sys.ops.earth_movers_distance import earth_movers_distance

BATCH = 8


def time_call(function: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median and 90th-percentile wall time in ms (one warm-up call first)."""
    function()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append((time.perf_counter() - start) * 1e3)
    samples.sort()
    return statistics.median(samples), samples[min(len(samples) - 1, int(0.9 * len(samples)))]


def clouds(generator: np.random.Generator, count: int, num_points: int) -> np.ndarray:
    """``(count, num_points, 3)`` float32 patches (metres)."""
    flat = generator.uniform([-0.04, -0.03, 0.0], [0.04, 0.03, 0.005], (count, num_points, 3))
    return flat.astype(np.float32)


def goal_step(emd_weight: float) -> Callable[[], object]:
    """One DefGoalNet optimiser step (forward, loss, backward, Adam) at N = 512, B = 8."""
    config = DefGoalNetConfig(emd_weight=emd_weight)
    model = DefGoalNet(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    generator = np.random.default_rng(0)
    current, context, goal = (torch.from_numpy(clouds(generator, BATCH, CLOUD_SIZE) * 20) for _ in range(3))

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        loss, _ = defgoalnet_loss(model(current, context), goal, config.emd_weight)
        loss.backward()
        optimizer.step()

    return step


def servo_data(generator: np.random.Generator, count: int) -> dict[str, np.ndarray]:
    current = clouds(generator, count, SERVO_CLOUD_SIZE)
    return {BATCH_CURRENT: current, BATCH_GOAL: current + np.float32(0.01), BATCH_CONTEXT: current,
            BATCH_MANIPULATION_POINT: current[:, :1].copy(), BATCH_TRANSLATION: np.full((count, 1, 3), 0.01, np.float32),
            BATCH_ROTATION: np.tile(np.eye(3, dtype=np.float32), (count, 1, 1, 1))}


def training_run(kind: str, steps: int) -> Callable[[], object]:
    """``steps`` steps of the real training loop (DeformerNet or dense predictor)."""
    data = servo_data(np.random.default_rng(1), 16)
    if kind == "deformernet":
        return lambda: train_deformernet(data, DeformerNetConfig(), steps=steps, progress=False, log_every=steps)
    return lambda: train_dense_predictor(data, DensePredictorConfig(), steps=steps, progress=False, log_every=steps)


def emit(what: str, n: int, median: float, p90: float, repeats: int, threads: int,
         baseline: str | None = None, baseline_median: float | None = None, **extra: object) -> None:
    row = {"bench": "train_steps", "what": what, "N": n, "B": BATCH, "median_ms": round(median, 2), "p90_ms": round(p90, 2),
           "repeats": repeats, "threads": threads, **extra}
    if baseline is not None and baseline_median:
        row.update(baseline=baseline, ratio_vs_baseline=round(median / baseline_median, 3))
    print(json.dumps(row), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    r, t = args.repeats, args.threads
    chamfer_only = time_call(goal_step(0.0), r)
    emit("defgoalnet_step_chamfer_only", CLOUD_SIZE, *chamfer_only, r, t)
    full = time_call(goal_step(1.0), r)
    emit("defgoalnet_step_chamfer_plus_emd", CLOUD_SIZE, *full, r, t, "defgoalnet_step_chamfer_only", chamfer_only[0])
    model = DefGoalNet(DefGoalNetConfig()).eval()
    generator = np.random.default_rng(2)
    current, context, goal = (torch.from_numpy(clouds(generator, BATCH, CLOUD_SIZE)) for _ in range(3))
    with torch.no_grad():
        forward = time_call(lambda: model(current, context), r)
        emit("defgoalnet_forward_eval", CLOUD_SIZE, *forward, r, t)
        emd = time_call(lambda: earth_movers_distance(current.double(), goal.double()), r)
    emit("exact_emd_eval", CLOUD_SIZE, *emd, r, t, "defgoalnet_forward_eval", forward[0])
    for kind in ("deformernet", "dense_predictor"):
        steps = 3
        median, p90 = time_call(training_run(kind, steps), max(1, r // 2))
        emit(f"{kind}_step", SERVO_CLOUD_SIZE, median / steps, p90 / steps, max(1, r // 2), t,
             "defgoalnet_step_chamfer_plus_emd", full[0], note=f"median of {steps}-step runs / {steps}")


if __name__ == "__main__":
    main()
