"""DefGoalNet benchmark: single-sample inference latency, training step time, training-time
estimate.

Run: ``.venv/bin/python bench/defgoalnet.py [--repeats 200] [--train-repeats 5]``.

Prints JSON lines (one per measurement), all at one torch thread on the CPU. The network
is the shipped ``models/checkpoints/retraction_defgoalnet.pt`` when present (``--untrained``:
a freshly initialised one; timings hardly depend on the weights).

* ``before_after``: single-sample DefGoalNet inference on the **reference** path (the
  batched PointConv implementation, as before the per-sample fast path; selected with
  :func:`defgoal_sys.nets.pointconv.reference_inference`) and the **fast** path (the
  default), measured alternately in the same run: ``reference``/``fast`` with
  ``p50_ms``/``p99_ms``/``cpu_p50_ms``, ``ratio_p50`` (reference / fast) and
  ``max_abs_diff_m`` between the two goal clouds; one line each for ``net_only`` (the
  forward on prepared ``(1, 512, 3)`` inputs), ``pipeline_presampled`` (clouds that already
  have 512 points, as the sim's cloud extractor and goal service hand them over; no FPS) and
  ``pipeline_raw`` (3,000 + 2,000-point clouds, FPS included).
* ``machine``: the CPU model, its widest vector extension (``vector_isa``) and the lanes the
  compiled kernels use there; timings from different CPUs are not comparable.
* ``native_kernels``: the fast path with the compiled C kernels
  (:mod:`defgoal_sys.nets.native`: weight net x density net, weighted neighbour sum) and
  with its torch implementation of the same steps, in alternating blocks in the same run:
  ``torch``/``native`` timings, ``ratio_p50`` (torch / native), ``max_abs_diff`` of the
  outputs, ``available`` (false when the kernels could not be built: both then run torch).
  Cases ``net_only`` and ``pipeline_presampled`` as above.
* ``matrix_products``: the fast path with its large matrix products on oneDNN and on
  MKL's ``addmm`` (:func:`defgoal_sys.nets.matrix_products.forced_backend`), alternating
  blocks in the same run: ``addmm``/``onednn`` timings, ``ratio_p50`` (addmm / onednn),
  ``max_abs_diff`` of the goal clouds, ``default`` (the backend this process picks
  unforced), ``available`` (false where torch has no oneDNN linear: no line is measured);
  cases ``net_only`` and ``pipeline_presampled``. Also one line per product shape
  (``what`` = ``matrix_product``) with both backends' medians in microseconds.
* ``native_part``: each compiled kernel (``knn_select`` on 512 x 512 distances with
  k = 32, ``neighbour_weights`` on 16,384 neighbours, ``combine`` with 64 channels,
  ``inverse_density`` on 512 x 512 distances, ``sq_distances`` of the 512-point cloud; the
  shipped network's first layer) beside the torch/NumPy code it replaces, same run. The
  fast path calls them inside its fused per-layer entry points (see
  :mod:`defgoal_sys.nets.native`).
* ``flop_floor``: the forward's arithmetic counted from the layer sizes
  (``multiply_adds_m``: matrix products, weighted neighbour sums, weight and density nets;
  ``forward_mflop`` = 2 x their sum) at the best rate this core reaches on float32 matrix
  products in the same run (``matrix_product_gflop_per_s``, three shapes, two of them the
  aggregate products', on MKL's ``addmm`` and on oneDNN): ``floor_ms`` is the forward's
  time if every operation ran at that rate and nothing else took any; ``net_only`` is measured beside it, ``net_only_vs_floor``
  their ratio and ``floor_vs_target`` the floor over the 10 ms target.
* ``first_call``: wall time of the first ``predict`` after loading, in a fresh process per
  path (no compilation or caches are involved; the first call pays one-off allocations).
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
ratios measured in the same run. ``--skip-train`` omits the training lines.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.constants import BATCH_CONTEXT, BATCH_CURRENT, BATCH_GOAL, CLOUD_SIZE
from defgoal_sys.nets.baselines import NearestNeighbourDemoBaseline
from defgoal_sys.nets.datasets import GoalDataset
from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig, defgoalnet_loss
from defgoal_sys.nets import matrix_products, native
from defgoal_sys.nets.pointconv import (
    WEIGHT_NET_OUT,
    native_kernels,
    reference_inference,
)
from defgoal_sys.nets.processor import GoalPredictorPipeline
from defgoal_sys.nets.synthetic import box_surface_points
from defgoal_sys.ops.kernel_density import inverse_kernel_density
from defgoal_sys.ops.knn import smallest_k_indices
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances

TARGET_MS = 10.0
CHECKPOINT = Path(__file__).resolve().parents[1] / "models" / "checkpoints" / "retraction_defgoalnet.pt"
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


def _stats(wall: list[float], cpu: list[float]) -> dict[str, float]:
    return {
        "p50_ms": round(statistics.median(wall), 3),
        "p99_ms": round(float(np.percentile(wall, 99)), 3),
        "cpu_p50_ms": round(statistics.median(cpu), 3),
        "repeats": len(wall),
    }


def measure_pair(
    reference: Callable[[], object], fast: Callable[[], object], repeats: int, warmup: int = 3
) -> tuple[dict[str, float], dict[str, float]]:
    """Timings (ms) of two functions called alternately, so both see the same load."""
    for _ in range(warmup):
        reference()
        fast()
    samples: dict[str, tuple[list[float], list[float]]] = {"reference": ([], []), "fast": ([], [])}
    for repeat in range(repeats):
        order = (("reference", reference), ("fast", fast))
        for name, function in order if repeat % 2 == 0 else order[::-1]:
            start_wall, start_cpu = time.perf_counter(), time.thread_time()
            function()
            samples[name][1].append((time.thread_time() - start_cpu) * 1e3)
            samples[name][0].append((time.perf_counter() - start_wall) * 1e3)
    return _stats(*samples["reference"]), _stats(*samples["fast"])


def load_pipeline(untrained: bool) -> tuple[GoalPredictorPipeline, str]:
    """The shipped DefGoalNet pipeline (or a freshly initialised one) and its label."""
    if not untrained and CHECKPOINT.exists():
        return GoalPredictorPipeline.from_checkpoint(CHECKPOINT), "shipped"
    return GoalPredictorPipeline(DefGoalNet(DefGoalNetConfig())), "untrained"


def bench_before_after(repeats: int, rng: np.random.Generator, untrained: bool) -> None:
    """Prints the ``before_after`` lines (reference vs fast path, same run)."""
    pipeline, weights = load_pipeline(untrained)
    current_W, context_W = raw_scene(rng, 3000, 2000)
    current_512, context_512 = raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE)
    current_n, context_n, _ = pipeline.prepare(current_512, context_512)

    def net() -> torch.Tensor:
        with torch.inference_mode():
            return pipeline.model(current_n, context_n)

    cases = {
        "net_only": lambda: net().numpy(),
        "pipeline_presampled": lambda: pipeline.predict(current_512, context_512),
        "pipeline_raw": lambda: pipeline.predict(current_W, context_W),
    }
    for name, function in cases.items():

        def reference(function: Callable[[], object] = function) -> object:
            with reference_inference(pipeline.model):
                return function()

        before, after = measure_pair(reference, function, repeats)
        difference = float(np.abs(np.asarray(reference()) - np.asarray(function())).max())
        print(
            json.dumps(
                {
                    "bench": "defgoalnet",
                    "what": "before_after",
                    "case": name,
                    "weights": weights,
                    "threads": torch.get_num_threads(),
                    "reference": before,
                    "fast": after,
                    "ratio_p50": round(before["p50_ms"] / after["p50_ms"], 3),
                    "ratio_cpu_p50": round(before["cpu_p50_ms"] / after["cpu_p50_ms"], 3),
                    "target_ms": TARGET_MS,
                    "max_abs_diff_m" if name != "net_only" else "max_abs_diff_normalised": difference,
                }
            ),
            flush=True,
        )


_FIRST_CALL_SNIPPET = """
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, {bench_dir!r})
from defgoalnet import load_pipeline, raw_scene
from defgoal_sys.constants import CLOUD_SIZE
pipeline, weights = load_pipeline({untrained!r})
current, context = raw_scene(np.random.default_rng(0), CLOUD_SIZE, CLOUD_SIZE)
if {reference!r}:
    for layer in pipeline.model.modules():
        if hasattr(layer, "fast_inference"):
            layer.fast_inference = False
times = []
for _ in range(3):
    start = time.perf_counter()
    pipeline.predict(current, context)
    times.append((time.perf_counter() - start) * 1e3)
print(json.dumps({{"weights": weights, "first_ms": round(times[0], 3), "second_ms": round(times[1], 3),
                  "third_ms": round(times[2], 3)}}))
"""


def bench_first_call(untrained: bool) -> None:
    """Prints the ``first_call`` lines (fresh process per path, presampled clouds)."""
    for path in ("reference", "fast"):
        snippet = _FIRST_CALL_SNIPPET.format(
            bench_dir=str(Path(__file__).resolve().parent), untrained=untrained, reference=path == "reference"
        )
        result = subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, check=True)
        line = json.loads(result.stdout.strip().splitlines()[-1])
        print(json.dumps({"bench": "defgoalnet", "what": "first_call", "path": path, **line}), flush=True)


def measure_blocks(
    variants: dict[str, Callable[[], object]], repeats: int, rounds: int = 5, warmup: int = 3
) -> dict[str, dict[str, float]]:
    """Timings (ms) of several functions in alternating blocks of ``repeats / rounds`` calls.

    Each block runs one function back to back (so it keeps its caches); the blocks take
    turns, in reversed order every other round, so that a slow phase of a shared or
    virtual machine falls on every variant alike.
    """
    samples: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in variants}
    block = max(1, repeats // rounds)
    names = list(variants)
    for round_index in range(rounds):
        for name in names if round_index % 2 == 0 else names[::-1]:
            function = variants[name]
            for _ in range(warmup):
                function()
            for _ in range(block):
                start_wall, start_cpu = time.perf_counter(), time.thread_time()
                function()
                samples[name][1].append((time.thread_time() - start_cpu) * 1e3)
                samples[name][0].append((time.perf_counter() - start_wall) * 1e3)
    return {name: _stats(*values) for name, values in samples.items()}


def bench_switch(
    what: str,
    labels: tuple[str, str],
    switch: Callable[[GoalPredictorPipeline, bool], contextlib.AbstractContextManager[None]],
    repeats: int,
    rng: np.random.Generator,
    untrained: bool,
    extra: dict[str, object],
) -> None:
    """Prints one ``what`` line per case: the fast path with ``switch(pipeline, False)``
    (``labels[0]``) and with ``switch(pipeline, True)`` (``labels[1]``).

    The two variants run in alternating blocks (:func:`measure_blocks`): within a block one
    variant runs back to back, so neither evicts the other's caches between calls.
    """
    pipeline, weights = load_pipeline(untrained)
    current_512, context_512 = raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE)
    current_n, context_n, _ = pipeline.prepare(current_512, context_512)

    def net() -> np.ndarray:
        with torch.inference_mode():
            return pipeline.model(current_n, context_n).numpy().copy()

    def switched(function: Callable[[], object], enabled: bool) -> Callable[[], object]:
        def run() -> object:
            with switch(pipeline, enabled):
                return function()
        return run

    off, on = labels
    cases = {"net_only": net, "pipeline_presampled": lambda: pipeline.predict(current_512, context_512)}
    for name, function in cases.items():
        timings = measure_blocks({off: switched(function, False), on: switched(function, True)}, repeats)
        difference = np.abs(np.asarray(switched(function, False)()) - np.asarray(switched(function, True)()))
        print(
            json.dumps(
                {
                    "bench": "defgoalnet",
                    "what": what,
                    "case": name,
                    "weights": weights,
                    **extra,
                    "threads": torch.get_num_threads(),
                    off: timings[off],
                    on: timings[on],
                    "ratio_p50": round(timings[off]["p50_ms"] / timings[on]["p50_ms"], 3),
                    "target_ms": TARGET_MS,
                    "max_abs_diff": float(difference.max()),
                }
            ),
            flush=True,
        )


def bench_native(repeats: int, rng: np.random.Generator, untrained: bool) -> None:
    """Prints the ``native_kernels`` lines: the fast path with and without the C kernels."""
    bench_switch(
        "native_kernels", ("torch", "native"), lambda pipeline, enabled: native_kernels(pipeline.model, enabled),
        repeats, rng, untrained, {"available": native.available()},
    )


def with_backend(function: Callable[[], object], onednn: bool) -> Callable[[], object]:
    """``function`` run with its large products forced onto oneDNN or ``addmm``."""
    def run() -> object:
        with matrix_products.forced_backend(onednn):
            return function()
    return run


def bench_matrix_products(repeats: int, rng: np.random.Generator, untrained: bool) -> None:
    """Prints the ``matrix_products`` and ``matrix_product`` lines: oneDNN against ``addmm``."""
    if not matrix_products._onednn_linear_available():
        print(json.dumps({"bench": "defgoalnet", "what": "matrix_products", "available": False}), flush=True)
        return
    default = "onednn" if matrix_products.onednn_enabled() else "addmm"
    bench_switch(
        "matrix_products", ("addmm", "onednn"), lambda _pipeline, onednn: matrix_products.forced_backend(onednn),
        repeats, rng, untrained, {"available": True, "default": default},
    )
    shapes = {"aggregate_sa1": (512, 1024, 64), "aggregate_sa2": (128, 2048, 128),
              "first_layer_sa1": (512, 67, 128), "first_layer_group_all": (128, 131, 256)}
    for label, (rows, inner, columns) in shapes.items():
        features = torch.from_numpy(rng.standard_normal((rows, inner), dtype=np.float32))
        weight = torch.from_numpy(rng.standard_normal((columns, inner), dtype=np.float32))
        bias = torch.from_numpy(rng.standard_normal(columns, dtype=np.float32))
        timings = measure_blocks(
            {
                "addmm": lambda: torch.addmm(bias, features, weight.t()),
                "onednn": with_backend(lambda: matrix_products.linear_product(features, weight, bias), True),
            },
            repeats,
        )
        print(
            json.dumps(
                {
                    "bench": "defgoalnet",
                    "what": "matrix_product",
                    "product": label,
                    "shape": [rows, inner, columns],
                    "addmm_p50_us": round(timings["addmm"]["p50_ms"] * 1e3, 1),
                    "onednn_p50_us": round(timings["onednn"]["p50_ms"] * 1e3, 1),
                    "ratio_p50": round(timings["addmm"]["p50_ms"] / timings["onednn"]["p50_ms"], 3),
                    "gflop_per_s_onednn": round(2 * rows * inner * columns / (timings["onednn"]["p50_ms"] * 1e6), 1),
                }
            ),
            flush=True,
        )


def bench_native_parts(repeats: int, rng: np.random.Generator, untrained: bool) -> None:
    """Prints the ``native_part`` lines: each compiled kernel beside the torch/NumPy code it
    replaces, on the first encoder layer of the shipped network (512 centroids, k = 32,
    16,384 neighbours, 64 channels)."""
    if not native.available():
        return
    pipeline, weights = load_pipeline(untrained)
    current_512, _ = raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE)
    current_n = pipeline.prepare(current_512, current_512)[0]
    layer = pipeline.model.current_encoder.layers[0]
    with torch.inference_mode():
        geometry = layer._geometry_fast(current_n)[0]
        rows = pairwise_sq_distances(current_n, current_n)[0].contiguous()
        length = geometry.neighbour_index[0].numel()
        relative = geometry.relative_xyz[0].reshape(length, 3).contiguous()  # as the kernel takes it
        relative_channels_first = relative.t().contiguous()  # as the torch weight net takes it
        density = geometry.density_input[0].reshape(length).contiguous()
        wn = native.mlp_parameters(layer.weight_net, layer.weight_net.linears, layer.weight_net.norms)
        dn = native.mlp_parameters(layer.density_net, layer.density_net.hidden.linears, layer.density_net.hidden.norms)
        out_layer = (layer.density_net.out.weight.detach(), float(layer.density_net.out.bias.detach()))
        index = geometry.neighbour_index[0].contiguous()
        channels = layer.first_linear.out_features
        points = torch.randn(CLOUD_SIZE, channels, generator=torch.Generator().manual_seed(0))
        shift = torch.randn(index.shape[0], channels, generator=torch.Generator().manual_seed(1))
        neighbour_weights = torch.rand(length, 16, generator=torch.Generator().manual_seed(2))
        combined = torch.empty(index.shape[0], 16, channels)
        k = layer.config.k

        def torch_combine() -> torch.Tensor:
            grouped = torch.index_select(points, 0, index.reshape(-1)).view(*index.shape, channels)
            grouped.add_(shift.unsqueeze(1)).relu_()
            return torch.bmm(neighbour_weights.view(*index.shape, 16).transpose(1, 2), grouped)

        parts = {
            "knn_select": (lambda: native.knn_select(rows, k), lambda: smallest_k_indices(rows[None], k)),
            "neighbour_weights": (
                lambda: native.neighbour_weights(relative, density, wn, dn, out_layer),
                lambda: layer.weight_net(relative_channels_first[None]) * layer.density_net(density.view(1, 1, -1)),
            ),
            "combine": (lambda: native.combine(points, shift, index, neighbour_weights, combined), torch_combine),
            "inverse_density": (
                lambda: native.inverse_density(rows, layer.config.bandwidth),
                lambda: inverse_kernel_density(rows[None], layer.config.bandwidth, blocked=True),
            ),
            "sq_distances": (
                lambda: native.sq_distances((current_n[0] - current_n[0].mean(dim=0)).contiguous()),
                lambda: pairwise_sq_distances(current_n, current_n, blocked=True),
            ),
        }
        for name, (compiled, replaced) in parts.items():
            torch_path = measure(replaced, repeats)
            native_path = measure(compiled, repeats)
            print(json.dumps({"bench": "defgoalnet", "what": "native_part", "part": name, "weights": weights,
                              "torch": torch_path, "native": native_path,
                              "ratio_p50": round(torch_path["p50_ms"] / native_path["p50_ms"], 3)}), flush=True)


def forward_multiply_adds(model: DefGoalNet) -> dict[str, int]:
    """Multiply-adds of one single-sample DefGoalNet forward, counted from its layer sizes.

    Returns:
        ``matrix_products`` (each layer's first Linear per point and per centroid, its
        aggregate Linear, the decoder), ``weighted_sums`` (each centroid's 16 weight columns
        times its ``K x C1`` neighbour features) and ``weight_density_nets`` (the per-neighbour
        weight and density MLPs).
    """
    first_layer = model.current_encoder.layers[0]
    weight_net = sum(linear.in_features * linear.out_features for linear in first_layer.weight_net.linears)
    density = first_layer.density_net
    density_net = sum(linear.in_features * linear.out_features for linear in density.hidden.linears)
    density_net += density.out.in_features
    counts = {"matrix_products": 0, "weighted_sums": 0, "weight_density_nets": 0}
    for encoder in (model.current_encoder, model.context_encoder):
        points = model.config.num_points
        for layer in encoder.layers:
            config = layer.config
            centroids, group = (1, points) if config.group_all else (config.npoint, config.k)
            width = layer.first_linear.out_features
            counts["matrix_products"] += points * layer.first_linear.in_features * width + centroids * 3 * width
            aggregate = layer.aggregate.linear
            counts["matrix_products"] += centroids * aggregate.in_features * aggregate.out_features
            counts["weighted_sums"] += centroids * group * WEIGHT_NET_OUT * width
            counts["weight_density_nets"] += centroids * group * (weight_net + density_net)
            points = centroids
    decoder = [module for module in model.modules() if isinstance(module, torch.nn.Linear)
               and module not in set(model.current_encoder.modules()) | set(model.context_encoder.modules())]
    counts["matrix_products"] += sum(linear.in_features * linear.out_features for linear in decoder)
    return counts


def bench_floor(repeats: int, rng: np.random.Generator, untrained: bool) -> None:
    """Prints the ``flop_floor`` line: the forward's arithmetic at this core's matrix-product
    rate, measured in the same run, against the measured forward and the 10 ms target."""
    pipeline, weights = load_pipeline(untrained)
    counts = forward_multiply_adds(pipeline.model)
    flop = 2 * sum(counts.values())
    current_512, context_512 = raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE)
    current_n, context_n, _ = pipeline.prepare(current_512, context_512)
    generator = torch.Generator().manual_seed(3)
    rates: dict[str, dict[str, float]] = {"addmm": {}, "onednn": {}}
    for rows, inner, columns in ((512, 1024, 64), (128, 2048, 128), (1024, 1024, 1024)):
        left, right = torch.randn(rows, inner, generator=generator), torch.randn(inner, columns, generator=generator)
        product = torch.empty(rows, columns)
        variants = {"addmm": lambda left=left, right=right, product=product: torch.mm(left, right, out=product)}
        if matrix_products._onednn_linear_available():
            weight, bias = right.t().contiguous(), torch.zeros(columns)
            variants["onednn"] = with_backend(
                lambda left=left, weight=weight, bias=bias: matrix_products.linear_product(left, weight, bias), True
            )
        for backend, function in variants.items():
            timing = measure(function, max(20, repeats // 4))
            rates[backend][f"{rows}x{inner}x{columns}"] = round(2 * rows * inner * columns / timing["p50_ms"] / 1e6, 1)

    def net_only() -> None:
        with torch.inference_mode():
            pipeline.model(current_n, context_n)

    net = measure(net_only, repeats)
    best = max(rate for backend in rates.values() for rate in backend.values())
    floor_ms = flop / best / 1e6
    print(json.dumps({
        "bench": "defgoalnet", "what": "flop_floor", "weights": weights, "threads": torch.get_num_threads(),
        "multiply_adds_m": {name: round(count / 1e6, 2) for name, count in counts.items()},
        "forward_mflop": round(flop / 1e6, 1), "matrix_product_gflop_per_s": rates,
        "floor_ms": round(floor_ms, 2), "net_only": net, "net_only_vs_floor": round(net["p50_ms"] / floor_ms, 2),
        "target_ms": TARGET_MS, "floor_vs_target": round(floor_ms / TARGET_MS, 2),
    }), flush=True)


def demo_arrays(rng: np.random.Generator, count: int) -> dict[str, np.ndarray]:
    """``count`` synthetic demos of 512 points (timings do not depend on the content)."""
    pairs = [raw_scene(rng, CLOUD_SIZE, CLOUD_SIZE) for _ in range(count)]
    current = np.stack([p[0] for p in pairs])
    context = np.stack([p[1] for p in pairs])
    return {BATCH_CURRENT: current, BATCH_CONTEXT: context, BATCH_GOAL: current[:, ::-1] + np.float32(0.02)}


def bench_inference(repeats: int, rng: np.random.Generator, untrained: bool) -> float:
    """Prints the inference lines (fast path); returns the pipeline p50 (ms)."""
    pipeline, _ = load_pipeline(untrained)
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
    parser.add_argument("--untrained", action="store_true", help="random weights even if a checkpoint ships")
    parser.add_argument("--skip-train", action="store_true", help="omit the training-step lines")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(args.seed)
    print(json.dumps({"bench": "defgoalnet", "what": "machine", **native.cpu_description(),
                      "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    bench_before_after(args.repeats, rng, args.untrained)
    bench_native(args.repeats, rng, args.untrained)
    bench_matrix_products(args.repeats, rng, args.untrained)
    bench_native_parts(args.repeats, rng, args.untrained)
    bench_first_call(args.untrained)
    bench_floor(args.repeats, rng, args.untrained)
    bench_inference(args.repeats, rng, args.untrained)
    if not args.skip_train:
        bench_training(args.train_repeats, rng)


if __name__ == "__main__":
    main()
