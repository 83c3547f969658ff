"""The per-sample inference fast path of the PointConv layers against the reference path.

The reference path is the batched implementation that training uses (and that inference
used before the fast path existed); :func:`reference_inference` selects it. The fast path
must compute the same function: identical centroids and kNN sets (distances bit-identical;
the compiled kNN selection lists a group's members in another order),
features equal to float rounding, and on the shipped checkpoints the same pipeline outputs
within 1e-5 m.
"""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import defgoal_sys.nets.pointconv_fast as pointconv_fast
from defgoal_sys.nets.config import PointConvLayerConfig, default_encoder_layers
from defgoal_sys.nets.layers import PointwiseMLP, materialise_and_initialise, meta_construction
from defgoal_sys.nets import native
from defgoal_sys.nets.pointconv import (
    PointConvEncoder,
    PointConvSetAbstraction,
    native_kernels,
    reference_inference,
)
from defgoal_sys.nets.synthetic import box_surface_points

CHECKPOINTS = Path(__file__).resolve().parents[2] / "models" / "checkpoints"
TOLERANCE_M = 1e-5


def _cloud(batch: int, points: int, seed: int, scale: float = 1.0, offset: float = 0.0) -> torch.Tensor:
    return torch.randn(batch, points, 3, generator=torch.Generator().manual_seed(seed)) * scale + offset


def _randomise_norms(module: nn.Module, seed: int) -> None:
    """Non-trivial GroupNorm affine parameters, so the comparisons exercise them."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for submodule in module.modules():
            if isinstance(submodule, nn.GroupNorm):
                submodule.weight.copy_(1.0 + 0.3 * torch.randn(submodule.weight.shape, generator=generator))
                submodule.bias.copy_(0.2 * torch.randn(submodule.bias.shape, generator=generator))


def _layer(config: PointConvLayerConfig, in_channels: int, seed: int = 0) -> PointConvSetAbstraction:
    with meta_construction():
        layer = PointConvSetAbstraction(config, in_channels)
    materialise_and_initialise(layer, seed)
    _randomise_norms(layer, seed + 1)
    return layer


def _encoder(layers, in_channels: int = 0, seed: int = 0) -> PointConvEncoder:
    with meta_construction():
        encoder = PointConvEncoder(layers, in_channels)
    materialise_and_initialise(encoder, seed)
    _randomise_norms(encoder, seed + 1)
    return encoder


@pytest.mark.parametrize(
    ("config", "points", "batch"),
    [
        (PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 512, 1),  # S == N
        (PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 1024, 2),  # FPS
        (PointConvLayerConfig(npoint=40, k=12, mlp=(16,), bandwidth=0.2), 97, 3),
    ],
)
@pytest.mark.parametrize("use_native", [False, True])
def test_fast_geometry_gives_the_same_grouping(config, points, batch, use_native):
    """Same centroids and kNN sets; the compiled selection may list a group in another order."""
    layer = _layer(config, 3)
    layer.use_native = use_native
    xyz = _cloud(batch, points, seed=3)
    with torch.no_grad():
        expected, expected_next = layer.geometry(xyz)
        fast, fast_next = layer._geometry_fast(xyz)
    assert torch.equal(fast.new_xyz, expected.new_xyz)
    assert (fast.centroid_index is None) == (expected.centroid_index is None)
    if expected.centroid_index is not None:
        assert torch.equal(fast.centroid_index, expected.centroid_index)
    assert torch.equal(fast_next, expected_next)

    def in_index_order(geometry):
        order = geometry.neighbour_index.argsort(dim=-1)
        def take(values):
            return torch.gather(values, 2, order.unsqueeze(-1).expand(*order.shape, values.shape[-1]))
        return geometry.neighbour_index.gather(2, order), take(geometry.relative_xyz), take(geometry.density_input)

    fast_index, fast_relative, fast_density = in_index_order(fast) if use_native else (
        fast.neighbour_index, fast.relative_xyz, fast.density_input)
    expected_index, expected_relative, expected_density = in_index_order(expected) if use_native else (
        expected.neighbour_index, expected.relative_xyz, expected.density_input)
    assert torch.equal(fast_index, expected_index)
    assert torch.equal(fast_relative, expected_relative)
    torch.testing.assert_close(fast_density, expected_density, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize(("in_width", "widths"), [(3, (8, 8, 16)), (1, (16, 8)), (16, (4, 24))])
def test_small_net_blocks_match_the_channels_first_mlp(in_width, widths):
    mlp = PointwiseMLP(in_width, widths)
    _randomise_norms(mlp, 5)
    features = torch.randn(1, in_width, 3000, generator=torch.Generator().manual_seed(6)) + 0.3
    with torch.no_grad():
        expected = mlp(features)[0]
        hidden = features[0]
        for linear, norm in zip(mlp.linears, mlp.norms, strict=True):
            hidden = pointconv_fast._linear_group_norm_relu(hidden, linear, norm)
    torch.testing.assert_close(hidden, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    ("config", "in_channels", "points", "batch"),
    [
        (PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 3, 512, 1),
        (PointConvLayerConfig(npoint=128, k=64, mlp=(128,), bandwidth=0.2), 67, 512, 2),
        (PointConvLayerConfig(npoint=300, k=32, mlp=(64,), bandwidth=0.1), 4, 400, 2),
        (PointConvLayerConfig(npoint=None, k=None, mlp=(256,), bandwidth=0.4, group_all=True), 128, 128, 2),
    ],
)
def test_fast_layer_matches_the_reference_layer(monkeypatch, config, in_channels, points, batch):
    layer = _layer(config, in_channels, seed=7)
    xyz = _cloud(batch, points, seed=8)
    features = torch.randn(batch, points, in_channels, generator=torch.Generator().manual_seed(9))
    with torch.inference_mode():
        geometry, _ = layer.geometry(xyz)
        with reference_inference(layer):
            expected = layer(xyz, features, geometry)[1]
        fast = layer(xyz, features, geometry)[1]
        monkeypatch.setattr(pointconv_fast, "_FAST_CHUNK_ENTRIES", 5000)  # many centroid chunks
        chunked = layer(xyz, features, geometry)[1]
    torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(chunked, expected, rtol=1e-5, atol=1e-5)


def test_encoder_fast_path_matches_the_reference_and_training_is_untouched():
    encoder = _encoder(default_encoder_layers(), in_channels=1, seed=2)
    xyz = _cloud(2, 1024, seed=4)
    flags = (torch.rand(2, 1024, 1, generator=torch.Generator().manual_seed(5)) < 0.05).float()
    with torch.no_grad():
        with reference_inference(encoder):
            expected = encoder(xyz, flags)
        fast = encoder(xyz, flags)
    torch.testing.assert_close(fast, expected, rtol=1e-5, atol=1e-5)
    assert all(layer.fast_inference for layer in encoder.layers)  # restored
    # With autograd on, the reference path runs (bit-identical to forcing it).
    with_grad = encoder(xyz, flags)
    with reference_inference(encoder):
        forced = encoder(xyz, flags)
    assert torch.equal(with_grad, forced)


def test_layers_with_deeper_mlps_fall_back_to_the_reference_path():
    config = PointConvLayerConfig(npoint=32, k=8, mlp=(16, 24), bandwidth=0.2)
    layer = _layer(config, 3)
    xyz = _cloud(1, 64, seed=1)
    with torch.inference_mode():
        fast = layer(xyz, xyz)[1]
        with reference_inference(layer):
            expected = layer(xyz, xyz)[1]
    assert torch.equal(fast, expected)


def test_one_dispatch_point_names_each_path():
    config = PointConvLayerConfig(npoint=32, k=16, mlp=(16,), bandwidth=0.2)
    encoder = _encoder([config, PointConvLayerConfig(npoint=None, k=None, mlp=(32,), bandwidth=0.4, group_all=True)])
    layer = encoder.layers[0]
    xyz = _cloud(1, 64, seed=3)
    assert layer.inference_path(xyz) == "reference"  # autograd on: training's path
    with torch.inference_mode():
        assert layer.inference_path(xyz) == ("compiled" if native.available() else "torch")
        assert layer.inference_path(xyz.double()) == "reference"
        with native_kernels(encoder, False):
            assert layer.inference_path(xyz) == "torch"
            torch_path = encoder(xyz)
        with reference_inference(encoder):
            assert layer.inference_path(xyz) == "reference"
            expected = encoder(xyz)
        got = encoder(xyz)
    torch.testing.assert_close(torch_path, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)


# The state-dict names of one layer, as the shipped checkpoints store them.
LAYER_KEYS = {
    f"{module}.{name}"
    for module in ("aggregate.linear", "aggregate.norm", "density_net.hidden.linears.0",
                   "density_net.hidden.linears.1", "density_net.hidden.norms.0", "density_net.hidden.norms.1",
                   "density_net.out", "first_linear", "first_norm", "weight_net.linears.0", "weight_net.linears.1",
                   "weight_net.linears.2", "weight_net.norms.0", "weight_net.norms.1", "weight_net.norms.2")
    for name in ("weight", "bias")
}


def test_the_inference_mixins_add_no_state():
    encoder = _encoder(default_encoder_layers())
    assert set(encoder.state_dict()) == {
        f"layers.{number}.{key}" for number in range(len(encoder.layers)) for key in LAYER_KEYS}


# ---- Shipped checkpoints: pipeline outputs in metres ------------------------------------------


def _scene(seed: int, object_points: int, context_points: int) -> tuple[np.ndarray, np.ndarray]:
    """A tissue-like box cloud and a kidney-like blob beside it, float32 metres."""
    rng = np.random.default_rng(seed)
    current = box_surface_points(np.array([0.12, 0.08, 0.02]), object_points, rng) + np.array([0.0, 0.0, 0.05])
    context = rng.normal(size=(context_points, 3)) * np.array([0.05, 0.03, 0.02]) + np.array([0.1, 0.0, 0.02])
    return current.astype(np.float32), context.astype(np.float32)


# Raw clouds (FPS in the pipeline), presampled 512-point clouds, and a small cloud that the
# pipeline resamples with repeats (duplicate points tie in the kNN selection).
SCENES = [(0, 3000, 2000), (1, 512, 512), (2, 2048, 700), (3, 200, 150)]


def _checkpoints(pattern: str) -> list[Path]:
    paths = sorted(CHECKPOINTS.glob(pattern))
    if not paths:
        pytest.skip(f"no shipped checkpoints matching {pattern}")
    return paths


def test_shipped_defgoalnets_give_the_reference_goals():
    from defgoal_sys.nets.processor import GoalPredictorPipeline

    for path in _checkpoints("retraction_defgoalnet*.pt"):
        pipeline = GoalPredictorPipeline.from_checkpoint(path)
        for seed, object_points, context_points in SCENES:
            current, context = _scene(seed, object_points, context_points)
            fast = pipeline.predict(current, context)
            with reference_inference(pipeline.model):
                expected = pipeline.predict(current, context)
            error = float(np.abs(fast - expected).max())
            assert error <= TOLERANCE_M, f"{path.name} scene {seed}: {error:.3g} m"


def test_shipped_deformernet_gives_the_reference_actions():
    from defgoal_sys.nets.deformernet import ServoPipeline

    (path,) = _checkpoints("retraction_deformernet.pt")
    pipeline = ServoPipeline.from_checkpoint(path)
    for seed, object_points, context_points in SCENES:
        current, other = _scene(seed, object_points, context_points)
        goal = current[::-1] + np.float32(0.01) if seed % 2 else other
        grasp = current[:1].astype(np.float64)
        fast_p, fast_r = pipeline.predict(current, goal, grasp)
        with reference_inference(pipeline.model):
            expected_p, expected_r = pipeline.predict(current, goal, grasp)
        assert float(np.abs(fast_p - expected_p).max()) <= TOLERANCE_M
        assert float(np.abs(fast_r - expected_r).max()) <= 1e-5


def test_shipped_dense_predictor_gives_the_reference_grasps():
    from defgoal_sys.nets.dense_predictor import GraspPipeline

    (path,) = _checkpoints("retraction_dense_predictor.pt")
    pipeline = GraspPipeline.from_checkpoint(path)
    for seed, object_points, context_points in SCENES[:3]:
        current, goal = _scene(seed, object_points, context_points)
        _, fast_probabilities = pipeline.probabilities(current, goal)
        fast_points = pipeline.predict(current, goal, mode="weighted")
        with reference_inference(pipeline.model):
            _, expected_probabilities = pipeline.probabilities(current, goal)
            expected_points = pipeline.predict(current, goal, mode="weighted")
        np.testing.assert_allclose(fast_probabilities, expected_probabilities, rtol=0, atol=1e-4)
        assert float(np.abs(fast_points - expected_points).max()) <= TOLERANCE_M


def test_concurrent_threads_do_not_share_buffers():
    import threading

    encoders = [_encoder(default_encoder_layers(), seed=seed) for seed in (0, 1)]
    clouds = [_cloud(1, 512, seed=10 + seed) for seed in (0, 1)]
    with torch.inference_mode():
        expected = [encoder(cloud) for encoder, cloud in zip(encoders, clouds, strict=True)]
    results: dict[int, list[torch.Tensor]] = {0: [], 1: []}

    def run(item: int) -> None:
        with torch.inference_mode():
            for _ in range(5):
                results[item].append(encoders[item](clouds[item]))

    threads = [threading.Thread(target=run, args=(item,)) for item in (0, 1)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for item in (0, 1):
        for result in results[item]:
            assert torch.equal(result, expected[item])
