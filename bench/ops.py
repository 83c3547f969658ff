"""Benchmark of the point-cloud ops against naive references and alternatives.

Run: ``.venv/bin/python bench/ops.py [--repeats 7] [--threads 1] [--skip-sinkhorn]``.

Prints one JSON line per measurement::

    {"bench": "ops", "op": ..., "impl": ..., "B": 8, "N": ..., "median_ms": ...,
     "p90_ms": ..., "ratio_vs_baseline": ..., "baseline": ..., "repeats": ..., ...}

``ratio_vs_baseline`` is this implementation's median divided by the median of the
``baseline`` implementation of the same op measured in the same run (< 1: faster).
Inputs are float32 clouds of uniform random points in a 10 cm cube (metres). Extra keys:
``max_rel_error`` (EMD estimates vs the exact value), ``note``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from defgoal_sys.ops import (
    chamfer_distance,
    earth_movers_distance,
    earth_movers_distance_approx,
    farthest_point_sample,
    farthest_point_sample_numpy,
    knn_points,
)
from defgoal_sys.ops.farthest_point_sample import (
    _FPSAMPLE_MAX_TOTAL_POINTS,
    _fps_batched_numpy,
    _fps_batched_torch,
)
from defgoal_sys.ops.reference import (
    chamfer_distance_naive,
    farthest_point_sample_naive_batched,
    knn_points_naive,
)

BATCH = 8


def time_call(
    function: Callable[[], object], repeats: int, warm_up: bool = True
) -> tuple[float, float]:
    """Median and 90th-percentile wall time of ``function`` in milliseconds."""
    if warm_up:
        function()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append((time.perf_counter() - start) * 1e3)
    p90 = float(np.percentile(samples, 90)) if len(samples) > 1 else samples[0]
    return statistics.median(samples), p90


def report(
    op: str, num_points: int, results: dict[str, dict], baseline: str, batch: int = BATCH
) -> None:
    """Prints one JSON line per implementation of ``op`` with ratios vs ``baseline``."""
    base_ms = results[baseline]["median_ms"]
    for impl, fields in results.items():
        line = {"bench": "ops", "op": op, "impl": impl, "B": batch, "N": num_points}
        line.update({key: fields[key] for key in ("median_ms", "p90_ms")})
        measured = fields["median_ms"] is not None
        line["ratio_vs_baseline"] = round(fields["median_ms"] / base_ms, 4) if measured else None
        line["baseline"] = baseline
        line.update({key: value for key, value in fields.items() if key not in line})
        print(json.dumps(line), flush=True)


def measure(
    function: Callable[[], object], repeats: int, *, warm_up: bool = True, **extra: object
) -> dict:
    """Times ``function`` and returns its result fields (ms rounded to 0.001)."""
    median_ms, p90_ms = time_call(function, repeats, warm_up)
    return {
        "median_ms": round(median_ms, 3),
        "p90_ms": round(p90_ms, 3),
        "repeats": repeats,
        **extra,
    }


def skipped(reason: str) -> dict:
    """Result fields of an alternative that could not be measured."""
    return {"median_ms": None, "p90_ms": None, "note": f"skipped: {reason}"}


def fps_alternatives(points: torch.Tensor, k: int, repeats: int) -> dict[str, dict]:
    """Times the FPS kernels and alternatives on one ``(B, N, 3)`` float32 batch."""
    import fpsample

    points_np = points.numpy()
    results = {
        "naive_reference_numpy_float64": measure(
            lambda: farthest_point_sample_naive_batched(points_np, k), max(1, repeats // 2)
        ),
        "farthest_point_sample": measure(
            lambda: farthest_point_sample(points, k),
            repeats,
            note="kernel: fpsample per cloud"
            if points_np.shape[0] * points_np.shape[1] < _FPSAMPLE_MAX_TOTAL_POINTS
            else "kernel: batched numpy loop",
        ),
        "batched_numpy_loop": measure(lambda: _fps_batched_numpy(points_np, k, 0), repeats),
        "torch_loop_cpu": measure(lambda: _fps_batched_torch(points, k, 0), repeats),
        "fpsample_fps_sampling_vanilla_per_cloud": measure(
            lambda: [fpsample.fps_sampling(cloud, k, start_idx=0) for cloud in points_np], repeats
        ),
    }
    first = int(fpsample.bucket_fps_kdline_sampling(points_np[0], k, 5, start_idx=0)[0])
    results["fpsample_bucket_kdline_h5_per_cloud"] = measure(
        lambda: [fpsample.bucket_fps_kdline_sampling(c, k, 5, start_idx=0) for c in points_np],
        repeats,
        note=f"not used: first index {first} != start_index 0 (fpsample 1.0.2 bucket "
        "variants index start_idx in KD-tree order)",
    )
    results["open3d"] = skipped("open3d is not installed (not in the venv; a ~400 MB wheel)")
    return results


def bench_fps(repeats: int, generator: torch.Generator) -> None:
    """FPS 5000 -> 512 at B = 8 (brief), the networks' 512 -> 128 at B = 8, and one cloud."""
    for num_points, k in ((5000, 512), (512, 128)):
        points = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1
        results = fps_alternatives(points, k, repeats)
        report(
            f"farthest_point_sample_{num_points}_to_{k}",
            num_points,
            results,
            "naive_reference_numpy_float64",
        )
    for num_points in (5000, 100000):
        points = torch.rand(1, num_points, 3, generator=generator) * 0.1
        results = fps_alternatives(points, 512, repeats)
        cloud = points[0].numpy()
        results["farthest_point_sample_numpy"] = measure(
            lambda cloud=cloud: farthest_point_sample_numpy(cloud, 512), repeats
        )
        report(
            f"farthest_point_sample_one_cloud_{num_points}_to_512",
            num_points,
            results,
            "naive_reference_numpy_float64",
            1,
        )


def bench_knn(repeats: int, generator: torch.Generator) -> None:
    """kNN k = 32 of a 512-point cloud against itself, forward and forward+backward."""
    num_points, k = 512, 32
    base = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1

    def forward_backward(function: Callable) -> Callable[[], None]:
        def run() -> None:
            query = base.clone().requires_grad_(True)
            points = base.clone().requires_grad_(True)
            function(query, points, k)[0].sum().backward()

        return run

    def cdist_topk(query: torch.Tensor, points: torch.Tensor, neighbours: int) -> tuple:
        sq = torch.cdist(query, points).square()
        return sq.topk(neighbours, dim=-1, largest=False)

    with torch.no_grad():
        forward = {
            "naive_dense_sort": measure(lambda: knn_points_naive(base, base, k), repeats),
            "knn_points": measure(lambda: knn_points(base, base, k), repeats),
            "torch_cdist_topk": measure(lambda: cdist_topk(base, base, k), repeats),
        }
    report("knn_forward_k32", num_points, forward, "naive_dense_sort")
    backward = {
        "naive_dense_sort": measure(forward_backward(knn_points_naive), repeats),
        "knn_points": measure(forward_backward(knn_points), repeats),
        "torch_cdist_topk": measure(forward_backward(cdist_topk), repeats),
    }
    report("knn_forward_backward_k32", num_points, backward, "naive_dense_sort")


def bench_chamfer(repeats: int, generator: torch.Generator) -> None:
    """Chamfer forward + backward of both fields, B = 8, N = M = 512."""
    num_points = 512
    a_base = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1
    b_base = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1

    def forward_backward(function: Callable) -> Callable[[], None]:
        def run() -> None:
            a = a_base.clone().requires_grad_(True)
            b = b_base.clone().requires_grad_(True)
            sum_sq, mean_nn = function(a, b)
            (sum_sq.sum() + mean_nn.sum()).backward()

        return run

    def two_knn_calls(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a_to_b = knn_points(a, b, 1).sq_dists[..., 0]
        b_to_a = knn_points(b, a, 1).sq_dists[..., 0]
        mean_nn = 0.5 * (
            a_to_b.clamp_min(1e-18).sqrt().mean(1) + b_to_a.clamp_min(1e-18).sqrt().mean(1)
        )
        return a_to_b.sum(1) + b_to_a.sum(1), mean_nn

    def cdist_min(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dist = torch.cdist(a, b)
        a_to_b, b_to_a = dist.min(dim=2).values, dist.min(dim=1).values
        return a_to_b.square().sum(1) + b_to_a.square().sum(1), 0.5 * (
            a_to_b.mean(1) + b_to_a.mean(1)
        )

    results = {
        "naive_dense": measure(forward_backward(chamfer_distance_naive), repeats),
        "chamfer_distance_shared_argmin_gather": measure(
            forward_backward(chamfer_distance), repeats
        ),
        "two_knn_points_calls": measure(forward_backward(two_knn_calls), repeats),
        "torch_cdist_min": measure(forward_backward(cdist_min), repeats),
    }
    report("chamfer_forward_backward", num_points, results, "naive_dense")


def sinkhorn_emd(a: torch.Tensor, b: torch.Tensor, schedule: list[float]) -> torch.Tensor:
    """Annealed log-domain Sinkhorn EMD (bench alternative): plan cost, envelope gradient.

    Args:
        a: ``(B, N, 3)`` metres. b: ``(B, N, 3)`` metres.
        schedule: Relative epsilon (fraction of the largest pairwise distance) per iteration.

    Returns:
        ``(B,)`` transport cost in metres of the final plan, differentiable.
    """
    with torch.no_grad():
        cost = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
        scale = cost.amax(dim=(1, 2), keepdim=True)
        log_mass = -math.log(a.shape[1])
        f = torch.zeros_like(cost[:, :, :1])
        g = torch.zeros_like(cost[:, :1, :])
        for relative in schedule:
            eps = scale * relative
            f = eps * (log_mass - torch.logsumexp((g - cost) / eps, dim=2, keepdim=True))
            g = eps * (log_mass - torch.logsumexp((f - cost) / eps, dim=1, keepdim=True))
        plan = torch.exp((f + g - cost) / eps)
    diffs = a.unsqueeze(2) - b.unsqueeze(1)
    distances = diffs.square().sum(-1).clamp_min(1e-18).sqrt()
    return (plan * distances).sum(dim=(1, 2))


def annealed_schedule(final: float, decay: float, per_stage: int, extra: int) -> list[float]:
    """Relative epsilons from 1 down to ``final`` by ``decay``, ``per_stage`` each, + extra."""
    schedule, relative = [], 1.0
    while relative > final:
        schedule += [relative] * per_stage
        relative *= decay
    return schedule + [final] * (per_stage + extra)


def bench_emd(repeats: int, generator: torch.Generator, run_sinkhorn: bool) -> None:
    """Exact EMD and the differentiable training form, B = 8, N = 512."""
    num_points = 512
    a_base = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1
    b_base = torch.rand(BATCH, num_points, 3, generator=generator) * 0.1
    exact_value = earth_movers_distance(a_base, b_base).double()

    def rel_error(estimate: torch.Tensor) -> float:
        return round(float(((estimate.double() - exact_value).abs() / exact_value).max()), 6)

    exact = {
        "scipy_linear_sum_assignment": measure(
            lambda: earth_movers_distance(a_base, b_base), repeats
        ),
        "scipy_linear_sum_assignment_2_threads": measure(
            lambda: earth_movers_distance(a_base, b_base, num_workers=2), repeats
        ),
    }
    try:
        import ot

        weights = np.full(num_points, 1.0 / num_points)

        def pot_exact() -> list[float]:
            costs = torch.cdist(a_base.double(), b_base.double()).numpy()
            return [float(ot.emd2(weights, weights, cost)) for cost in costs]

        pot_error = rel_error(torch.tensor(pot_exact()))
        exact["pot_emd_network_simplex"] = measure(pot_exact, repeats, max_rel_error=pot_error)
    except ImportError:
        exact["pot_emd_network_simplex"] = skipped("pot is not installed (pip install pot)")
    report("emd_exact", num_points, exact, "scipy_linear_sum_assignment")

    def forward_backward(function: Callable) -> Callable[[], None]:
        def run() -> None:
            a = a_base.clone().requires_grad_(True)
            b = b_base.clone().requires_grad_(True)
            function(a, b).sum().backward()

        return run

    approx_error = rel_error(earth_movers_distance_approx(a_base, b_base).detach())
    training = {
        "assignment_autograd": measure(
            forward_backward(earth_movers_distance_approx),
            repeats,
            max_rel_error=approx_error,
            note="chosen: exact value, fastest measured",
        )
    }
    if run_sinkhorn:
        for schedule in (annealed_schedule(1e-3, 0.5, 8, 24), annealed_schedule(2e-3, 0.7, 20, 30)):
            label = f"sinkhorn_annealed_{len(schedule)}_iters"
            error = rel_error(sinkhorn_emd(a_base, b_base, schedule).detach())
            training[label] = measure(
                forward_backward(lambda a, b, s=schedule: sinkhorn_emd(a, b, s)),
                1,
                warm_up=False,
                max_rel_error=error,
                iterations=len(schedule),
            )
    report("emd_forward_backward", num_points, training, "assignment_autograd")


def main() -> None:
    """Parses arguments and runs every benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per measurement")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--skip-sinkhorn", action="store_true", help="skip the slow Sinkhorn rows")
    args = parser.parse_args()
    if args.repeats < 1 or args.threads < 1:
        parser.error(
            f"expected --repeats >= 1 and --threads >= 1, got {args.repeats}, {args.threads}"
        )
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    bench_fps(args.repeats, generator)
    bench_knn(args.repeats, generator)
    bench_chamfer(args.repeats, generator)
    bench_emd(args.repeats, generator, run_sinkhorn=not args.skip_sinkhorn)


if __name__ == "__main__":
    main()
