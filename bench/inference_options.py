"""Same-run comparison of the ways to run DefGoalNet inference on the CPU.

    .venv/bin/python bench/inference_options.py [--rounds 7] [--block 10] [--threads 1] [--untrained]

One process, the shipped DefGoalNet (or an untrained one), one sample of two 512-point
clouds in the normalised frame, the network only (``net_only``: the pipeline's FPS and
normalisation excluded). The options:

* ``reference``: the batched torch implementation
  (:func:`defgoal_sys.nets.pointconv.reference_inference`), what training runs;
* ``torch_fast``: the per-sample torch fast path, compiled kernels off;
* ``compiled``: the fast path with the C kernels of :mod:`defgoal_sys.nets.native`, the
  library of the fixed ISA level this CPU loads (built at install time; the ``what:
  machine`` line names it as ``kernel_variant``);
* ``onnxruntime``: the reference model's feature graph exported to ONNX
  (``torch.onnx.export``) and run by ONNX Runtime (one thread), the geometry (FPS by
  ``fpsample``, kNN, densities) computed by the torch fast path per call; only when
  ``onnxruntime`` and ``onnx`` import (they are not dependencies of the package: install
  them beside it, e.g. ``pip install --target DIR onnxruntime onnx`` and ``PYTHONPATH=DIR``,
  to time this option).

Options are timed in rounds; in each round every option runs ``--block`` calls, in an order
rotated from round to round, so all see the same load. Each line is JSON: ``p50_ms`` over
all calls, ``ratio_p50_vs_reference`` (reference p50 / option p50) and
``ratio_median_of_rounds`` (the median over rounds of the per-round p50 ratio), and
``max_abs_diff_normalised`` against the reference output. The first line (``what:
machine``) names the CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from defgoal_sys.nets import native
from defgoal_sys.nets.pointconv import LayerGeometry, PointConvEncoder, native_kernels, reference_inference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defgoalnet import load_pipeline, raw_scene  # noqa: E402  (a sibling benchmark module)

from defgoal_sys.constants import CLOUD_SIZE  # noqa: E402

def _flat(geometries: list[LayerGeometry]) -> list[torch.Tensor]:
    tensors = []
    for geometry in geometries:
        tensors += [geometry.new_xyz, geometry.relative_xyz, geometry.density_input]
        if geometry.neighbour_index is not None:
            tensors.append(geometry.neighbour_index)
    return tensors


def _unflat(tensors: tuple[torch.Tensor, ...], encoder: PointConvEncoder) -> list[LayerGeometry]:
    remaining = iter(tensors)
    geometries = []
    for layer in encoder.layers:
        new_xyz, relative, density = next(remaining), next(remaining), next(remaining)
        index = None if layer.config.group_all else next(remaining)
        geometries.append(LayerGeometry(new_xyz, None, index, relative, density))
    return geometries


class FeatureGraph(torch.nn.Module):
    """DefGoalNet's forward given both encoders' groupings (the exportable part)."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model
        self.split = sum(3 if layer.config.group_all else 4 for layer in model.current_encoder.layers)

    def forward(self, current: torch.Tensor, context: torch.Tensor, *geometry: torch.Tensor) -> torch.Tensor:
        """Goal cloud ``(B, N, 3)`` from the clouds and the flattened groupings."""
        model = self.model
        first = model.current_encoder.forward_levels(current, None, _unflat(geometry[: self.split],
                                                                            model.current_encoder))
        second = model.context_encoder.forward_levels(context, None, _unflat(geometry[self.split:],
                                                                             model.context_encoder))
        features = torch.cat([first[-1][1].squeeze(1), second[-1][1].squeeze(1)], dim=-1)
        return model.decoder_out(model.decoder_hidden(features)).view(current.shape[0], -1, 3)


def onnxruntime_option(model: torch.nn.Module, current: torch.Tensor, context: torch.Tensor,
                       workdir: Path) -> Callable[[], np.ndarray] | str:
    """The ``onnxruntime`` call, or why it cannot run."""
    try:
        import onnxruntime
    except ImportError as error:
        return f"onnxruntime not importable: {error}"

    def geometry() -> list[torch.Tensor]:
        with torch.inference_mode(), native_kernels(model, False):
            return (_flat(model.current_encoder.compute_geometries(current))
                    + _flat(model.context_encoder.compute_geometries(context)))

    graph = FeatureGraph(model)
    arguments = (current, context, *[tensor.clone() for tensor in geometry()])
    path = workdir / "defgoalnet.onnx"
    with torch.no_grad(), reference_inference(model), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about Python ints in the graph
        torch.onnx.export(graph, arguments, str(path), dynamo=False, opset_version=18)
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [node.name for node in session.get_inputs()]

    def run() -> np.ndarray:
        feed = {name: tensor.numpy() for name, tensor in zip(names, (current, context, *geometry()), strict=True)}
        return session.run(None, feed)[0]

    return run


def main(argv: list[str] | None = None) -> int:
    """Runs the comparison and prints JSON lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--block", type=int, default=10, help="calls per option per round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--untrained", action="store_true", help="random weights even if a checkpoint ships")
    args = parser.parse_args(argv)
    if not native.available():
        parser.error("the compiled kernels are not built (scripts/setup.sh builds them)")
    torch.set_num_threads(args.threads)
    print(json.dumps({"bench": "inference_options", "what": "machine", **native.cpu_description(),
                      "torch": torch.__version__, "threads": args.threads}), flush=True)
    pipeline, weights = load_pipeline(args.untrained)
    model = pipeline.model.eval()
    current_512, context_512 = raw_scene(np.random.default_rng(0), CLOUD_SIZE, CLOUD_SIZE)
    current, context, _ = pipeline.prepare(current_512, context_512)

    def net(switch: Callable[[], contextlib.AbstractContextManager]) -> Callable[[], np.ndarray]:
        def run() -> np.ndarray:
            with torch.inference_mode(), switch():
                return model(current, context).numpy()
        return run

    options: dict[str, Callable[[], np.ndarray]] = {
        "reference": net(lambda: reference_inference(model)),
        "torch_fast": net(lambda: native_kernels(model, False)),
        "compiled": net(lambda: native_kernels(model, True)),
    }
    with tempfile.TemporaryDirectory() as workdir:
        onnx = onnxruntime_option(model, current, context, Path(workdir))
        if isinstance(onnx, str):
            print(json.dumps({"bench": "inference_options", "option": "onnxruntime", "unavailable": onnx}))
        else:
            options["onnxruntime"] = onnx
        expected = options["reference"]()
        differences = {name: float(np.abs(function() - expected).max()) for name, function in options.items()}
        samples: dict[str, list[float]] = {name: [] for name in options}
        round_p50: dict[str, list[float]] = {name: [] for name in options}
        names = list(options)
        for number in range(args.rounds):
            order = names[number % len(names):] + names[: number % len(names)]
            for name in order:
                options[name]()  # warm-up after the switch
                block = []
                for _ in range(args.block):
                    start = time.perf_counter()
                    options[name]()
                    block.append((time.perf_counter() - start) * 1e3)
                samples[name] += block
                round_p50[name].append(statistics.median(block))
    reference_p50 = statistics.median(samples["reference"])
    for name in names:
        p50 = statistics.median(samples[name])
        ratios = [r / o for r, o in zip(round_p50["reference"], round_p50[name], strict=True)]
        print(json.dumps({
            "bench": "inference_options", "what": "net_only", "option": name, "weights": weights,
            "p50_ms": round(p50, 3), "p99_ms": round(float(np.percentile(samples[name], 99)), 3),
            "calls": len(samples[name]), "ratio_p50_vs_reference": round(reference_p50 / p50, 3),
            "ratio_median_of_rounds": round(statistics.median(ratios), 3),
            "max_abs_diff_normalised": differences[name],
        }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
