"""The compiled PointConv kernels (:mod:`defgoal_sys.nets.native`) against the torch code.

The kernels are built from ``pointconv_kernels.c`` and its torch operator binding
``pointconv_ops.cpp`` with the system C and C++ compilers (the set-up script installs
them); each must compute what the torch implementation computes, to float rounding, and
the fast path must give the same layer outputs with and without them.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from defgoal_sys.nets import native
from defgoal_sys.nets.native import NativeKernelError
from defgoal_sys.nets.config import PointConvLayerConfig, scaled_encoder_layers
from defgoal_sys.nets.layers import materialise_and_initialise, meta_construction
from defgoal_sys.nets.pointconv import (
    PointConvEncoder,
    PointConvSetAbstraction,
    native_kernels,
)
from defgoal_sys.ops.kernel_density import inverse_kernel_density
from defgoal_sys.ops.farthest_point_sample import _fps_batched_numpy
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances

REPO = Path(__file__).resolve().parents[2]


def _layer(config: PointConvLayerConfig, in_channels: int, seed: int) -> PointConvSetAbstraction:
    with meta_construction():
        layer = PointConvSetAbstraction(config, in_channels)
    materialise_and_initialise(layer, seed)
    generator = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for module in layer.modules():
            if isinstance(module, nn.GroupNorm):
                module.weight.copy_(1.0 + 0.3 * torch.randn(module.weight.shape, generator=generator))
                module.bias.copy_(0.2 * torch.randn(module.bias.shape, generator=generator))
    return layer.eval()


def _torch_weights(layer: PointConvSetAbstraction, relative: torch.Tensor, density: torch.Tensor) -> torch.Tensor:
    """Reference: weight net times density-net scale, ``(L, 16)``."""
    weights = layer.weight_net(relative.unsqueeze(0))[0]  # (16, L)
    scale = layer.density_net(density.view(1, 1, -1))[0]  # (1, L)
    return (weights * scale).t()


def _native_weights(layer: PointConvSetAbstraction, relative: torch.Tensor, density: torch.Tensor) -> torch.Tensor:
    density_net = layer.density_net
    return native.neighbour_weights(
        relative.t().contiguous(), density.contiguous(),
        native.mlp_parameters(layer.weight_net, layer.weight_net.linears, layer.weight_net.norms),
        native.mlp_parameters(density_net, density_net.hidden.linears, density_net.hidden.norms),
        (density_net.out.weight.detach(), float(density_net.out.bias.detach())),
    )


def test_kernels_build_on_this_machine():
    assert native.available(), "the kernels are not built (scripts/setup.sh builds them with the system C and C++ compilers)"
    assert native.compiled_lanes() == native.cpu_description()["native_lanes"]
    paths = native.build()
    assert [path.name.split("_")[2] for path in paths] == list(native.VARIANTS)
    assert native.library_path(native.cpu_variant()) in paths
    assert all(path.exists() and path.parent == native.cache_dir() for path in paths)
    modified = [path.stat().st_mtime_ns for path in paths]
    assert native.build() == paths  # cached: the same files, not rebuilt
    assert [path.stat().st_mtime_ns for path in paths] == modified


def test_kernels_are_built_with_fixed_isa_flags_only():
    for variant in native.VARIANTS:
        flags = native.variant_flags(variant)
        assert f"-march={variant}" in flags and not any("native" in flag for flag in flags)


def test_loader_never_compiles(tmp_path):
    # An empty cache: the kernels are unavailable and nothing is built at run time.
    code = "import json\nfrom defgoal_sys.nets import native\nprint(json.dumps(native.available()))\n"
    result = _run(code, DEFGOAL_SYS_NATIVE_CACHE=str(tmp_path / "cache"))
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) is False
    assert "not built" in result.stderr and "using the torch path" in result.stderr
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").iterdir())


@pytest.mark.parametrize("length", [16, 4096, 16384])
def test_neighbour_weights_match_torch(length):
    layer = _layer(PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 3, seed=length)
    generator = torch.Generator().manual_seed(length)
    relative = 0.2 * torch.randn(3, length, generator=generator)
    density = torch.rand(length, generator=generator).clamp_min(0.05)
    with torch.no_grad():
        expected = _torch_weights(layer, relative, density)
        got = _native_weights(layer, relative, density)
    assert got.shape == (length, 16)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    assert float(expected.abs().max()) > 0.1  # not a comparison of zeros


@pytest.mark.parametrize("bias", [-120.0, -30.0, 30.0, 120.0])
def test_neighbour_weights_match_torch_at_saturated_density_scales(bias):
    # Large density-net logits of both signs: the compiled sigmoid clamps exp's argument.
    layer = _layer(PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 3, seed=7)
    with torch.no_grad():
        layer.density_net.out.bias.fill_(bias)
    generator = torch.Generator().manual_seed(7)
    relative = 0.2 * torch.randn(3, 512, generator=generator)
    density = torch.rand(512, generator=generator).clamp_min(0.05)
    with torch.no_grad():
        expected = _torch_weights(layer, relative, density)
        got = _native_weights(layer, relative, density)
    # Tolerance relative to the scale (~1e-13 at -30); below exp(-80) both are ~0.
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=max(1e-5 * float(expected.abs().max()), 1e-30))
    assert bool(torch.isfinite(got).all())


@pytest.mark.parametrize(("rows", "columns", "k"), [(512, 512, 32), (128, 512, 64), (7, 97, 12), (3, 5, 5), (4, 40, 1)])
def test_knn_select_matches_a_full_sort(rows, columns, k):
    generator = torch.Generator().manual_seed(columns + k)
    values = torch.rand(rows, columns, generator=generator) * torch.logspace(-6, 2, rows).unsqueeze(1)
    values[0, : columns // 2] -= 0.5  # negative values order correctly too
    got = native.knn_select(values, k)
    # Reference: a stable sort by value keeps the lower index first among equal values.
    expected = torch.sort(values, dim=1, stable=True).indices[:, :k]
    assert torch.equal(got.sort(dim=1).values, expected.sort(dim=1).values)


def _selection_candidates() -> int:
    """``SELECT_CANDIDATES`` as the C source defines it."""
    source = (REPO / "defgoal_sys" / "nets" / "native" / "pointconv_kernels.c").read_text()
    (value,) = re.findall(r"^#define SELECT_CANDIDATES (\d+)$", source, flags=re.MULTILINE)
    return int(value)


def _knn_order_reference(row: np.ndarray, k: int, candidates: int) -> list[int]:
    """The order the kernel lists a row's kNN in, naively: every index whose key is below
    the bisection's final bracket (ascending), then the bracket's keys sorted by (key, index).
    The weighted neighbour sums add a group's members in this order."""
    bits = row.astype(np.float32).view(np.uint32).astype(np.int64)
    keys = np.where(bits & 0x80000000, ~bits & 0xFFFFFFFF, bits | 0x80000000)
    low, high, below, at_most_high = int(keys.min()), int(keys.max()), 0, len(keys)
    while low < high and at_most_high - below > candidates:
        middle = low + (high - low) // 2
        at_most_middle = int((keys <= middle).sum())
        if at_most_middle >= k:
            high, at_most_high = middle, at_most_middle
        else:
            low, below = middle + 1, at_most_middle
    under = [int(j) for j in np.flatnonzero(keys < low)]
    if at_most_high - below > candidates:
        return under + [int(j) for j in np.flatnonzero(keys == low)][: k - len(under)]
    bracket = sorted((int(keys[j]), int(j)) for j in np.flatnonzero((keys >= low) & (keys <= high)))
    return under + [j for _, j in bracket[: k - len(under)]]


@pytest.mark.parametrize(("rows", "columns", "k"), [(512, 512, 32), (128, 512, 32), (64, 1024, 32), (9, 97, 12)])
def test_knn_select_keeps_its_member_order(rows, columns, k):
    # Distances of real clouds, and a quantised copy with many equal values.
    generator = torch.Generator().manual_seed(rows + columns)
    points = torch.rand(columns, 3, generator=generator)
    values = pairwise_sq_distances(points[:rows].unsqueeze(0), points.unsqueeze(0))[0].contiguous()
    candidates = _selection_candidates()
    for case in (values, torch.round(values * 40) / 40):
        got = native.knn_select(case, k)
        for row in range(rows):
            assert got[row].tolist() == _knn_order_reference(case[row].numpy(), k, candidates), f"row {row}"


def test_knn_select_breaks_ties_by_the_lower_index():
    values = torch.tensor([[3.0, 1.0, 1.0, 2.0, 1.0, 1.0, 0.5] + [1.0] * 40 + [0.25]])
    got = native.knn_select(values, 4).sort(dim=1).values
    assert got.tolist() == [[1, 2, 6, 47]]  # 0.25, 0.5 and the two lowest-index 1.0s
    many = torch.ones(2, 100)
    assert native.knn_select(many, 33).sort(dim=1).values.tolist() == [list(range(33))] * 2


def test_group_statistics_match_torch():
    generator = torch.Generator().manual_seed(5)
    points = torch.randn(300, 64, generator=generator) + 2.0
    offsets = torch.randn(50, 64, generator=generator)
    index = torch.randint(0, 300, (50, 32), generator=generator)
    values = (points[index] - offsets.unsqueeze(1)).double()
    total, total_sq = native.group_statistics(points, offsets, index)
    assert total == pytest.approx(float(values.sum()), rel=1e-5)
    assert total_sq == pytest.approx(float(values.square().sum()), rel=1e-5)


@pytest.mark.parametrize(("centroids", "group", "channels"), [(512, 32, 64), (128, 64, 128), (3, 5, 16), (4, 7, 48)])
def test_combine_matches_torch(centroids, group, channels):
    generator = torch.Generator().manual_seed(channels)
    points = torch.randn(200, channels, generator=generator)
    shift = torch.randn(centroids, channels, generator=generator)
    index = torch.randint(0, 200, (centroids, group), generator=generator)
    weights = torch.rand(centroids * group, 16, generator=generator)
    grouped = torch.relu(points[index] + shift.unsqueeze(1))  # (S, K, C)
    expected = weights.view(centroids, group, 16).transpose(1, 2) @ grouped  # (S, 16, C)
    got = native.combine(points, shift, index, weights, torch.empty(centroids, 16, channels))
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize(("points", "columns", "bandwidth"), [(1024, 1024, 0.1), (512, 512, 0.4), (37, 203, 0.02)])
def test_inverse_density_matches_torch(points, columns, bandwidth):
    generator = torch.Generator().manual_seed(points)
    rows = 0.05 * torch.randn(1, points, 3, generator=generator)
    cloud = 0.05 * torch.randn(1, columns, 3, generator=generator)
    sq_distances = pairwise_sq_distances(rows, cloud)  # (1, R, M); 203 columns leave a scalar tail
    expected = inverse_kernel_density(sq_distances, bandwidth)[0]
    got = native.inverse_density(sq_distances[0].contiguous(), bandwidth)
    torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)


def test_group_geometry_is_bit_identical_to_torch():
    generator = torch.Generator().manual_seed(9)
    xyz = torch.randn(300, 3, generator=generator) * 0.05 + 0.2
    new_xyz = xyz[torch.randperm(300, generator=generator)[:40]].contiguous()
    index = torch.randint(0, 300, (40, 32), generator=generator)
    inverse_density = torch.rand(300, generator=generator) * 10 + 1
    relative, density_input = torch.empty(40, 32, 3), torch.empty(40, 32)
    native.group_geometry(xyz, new_xyz, index, inverse_density, relative, density_input)
    grouped = inverse_density[index]
    assert torch.equal(relative, xyz[index] - new_xyz.unsqueeze(1))
    assert torch.equal(density_input, grouped / grouped.amax(-1, keepdim=True))


def test_inverse_density_exp_is_accurate_over_the_clamped_range():
    # One column per row: the result is 1 / exp(max(-d, -80)) with factor -1 (h = 1/sqrt(2)).
    exponents = torch.linspace(-80.0, 0.0, 200_001)
    got = native.inverse_density((-exponents).reshape(-1, 1).contiguous(), 2.0 ** -0.5).double()
    expected = torch.exp(-exponents.double())
    assert float(((got - expected).abs() / expected).max()) < 3e-7  # a few float32 ulp
    below = native.inverse_density(torch.tensor([[1e4]]), 2.0 ** -0.5)  # clamped at exp(-80)
    assert float(below) == pytest.approx(float(torch.exp(torch.tensor(80.0, dtype=torch.float64))), rel=1e-6)


@pytest.mark.parametrize(
    ("config", "in_channels"),
    [
        (PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 3),
        (PointConvLayerConfig(npoint=128, k=64, mlp=(128,), bandwidth=0.2), 64),
    ],
)
def test_fast_path_layer_same_with_and_without_kernels(config, in_channels):
    layer = _layer(config, in_channels, seed=7)
    generator = torch.Generator().manual_seed(3)
    xyz = torch.randn(2, 512, 3, generator=generator) * 0.3
    features = torch.randn(2, 512, in_channels, generator=generator)
    with torch.inference_mode():
        geometry = layer._geometry_fast(xyz)[0]
        layer.use_native = True
        assert layer._native_applies(geometry.neighbour_index.shape[1] * geometry.neighbour_index.shape[2])
        with_kernels = layer(xyz, features, geometry)[1].clone()
        layer.use_native = False
        without = layer(xyz, features, geometry)[1].clone()
    torch.testing.assert_close(with_kernels, without, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("points", "npoint", "k"), [(512, 512, 32), (512, 128, 64), (300, 120, 16), (37, 37, 5)])
def test_layer_grouping_is_bit_identical_to_the_separate_kernels(points, npoint, k):
    generator = torch.Generator().manual_seed(points + npoint)
    xyz = torch.randn(points, 3, generator=generator) * 0.3
    rows = pairwise_sq_distances(xyz[None], xyz[None])[0].contiguous()
    centroid_rows, next_sq = torch.empty(npoint, points), torch.empty(npoint, npoint)
    centroid_index, new_xyz, index, relative, density = native.layer_grouping(
        rows, xyz, npoint, k, 0.1, centroid_rows=centroid_rows, next_sq=next_sq)
    inverse = native.inverse_density(rows, 0.1)
    if npoint < points:
        expected_centroids = native.farthest_point_sample(xyz, npoint)
        assert torch.equal(centroid_index, expected_centroids)
        assert torch.equal(new_xyz, xyz[expected_centroids])
        assert torch.equal(centroid_rows, rows[expected_centroids])
        assert torch.equal(next_sq, rows[expected_centroids][:, expected_centroids])
        selected_rows = rows[expected_centroids].contiguous()
    else:
        assert centroid_index is None and new_xyz is xyz
        selected_rows = rows
    expected_index = native.knn_select(selected_rows, k)
    assert torch.equal(index, expected_index)
    expected_relative, expected_density = torch.empty(npoint, k, 3), torch.empty(npoint, k)
    native.group_geometry(xyz, new_xyz.contiguous(), expected_index, inverse, expected_relative, expected_density)
    assert torch.equal(relative, expected_relative) and torch.equal(density, expected_density)


def test_group_all_grouping_matches_the_torch_geometry():
    layer = _layer(PointConvLayerConfig(npoint=None, k=None, mlp=(256,), bandwidth=0.4, group_all=True), 128, seed=2)
    xyz = torch.randn(1, 128, 3, generator=torch.Generator().manual_seed(5)) * 0.3
    rows = pairwise_sq_distances(xyz, xyz)
    expected, _ = layer.geometry(xyz, rows)
    new_xyz, relative, density = native.group_all_grouping(rows[0].contiguous(), xyz[0], 0.4)
    torch.testing.assert_close(new_xyz, expected.new_xyz[0], rtol=0, atol=1e-7)
    torch.testing.assert_close(relative, expected.relative_xyz[0, 0], rtol=0, atol=1e-7)
    torch.testing.assert_close(density, expected.density_input[0, 0, :, 0], rtol=1e-6, atol=0)


@pytest.mark.parametrize(("points", "scale"), [(512, 0.3), (128, 3.0), (37, 0.01), (1000, 1.0)])
def test_sq_distances_match_the_torch_fast_path(points, scale):
    xyz = torch.randn(1, points, 3, generator=torch.Generator().manual_seed(points)) * scale
    expected = pairwise_sq_distances(xyz, xyz, blocked=True)[0]
    centred = (xyz - xyz.mean(dim=1, keepdim=True))[0].contiguous()
    computed = native.sq_distances(centred)
    # Bit-identical where the BLAS rounds the K = 3 product as MKL's AVX-512 kernel does (the
    # machines measured); an ulp of the entry's norms elsewhere.
    ulp = torch.finfo(torch.float32).eps * float(expected.max())
    torch.testing.assert_close(computed, expected, rtol=0, atol=2 * ulp)
    assert (computed >= 0).all() and torch.equal(torch.diagonal(computed), torch.diagonal(expected))


def test_group_all_layer_same_with_and_without_kernels():
    layer = _layer(PointConvLayerConfig(npoint=None, k=None, mlp=(256,), bandwidth=0.4, group_all=True), 128, seed=4)
    generator = torch.Generator().manual_seed(6)
    xyz = torch.randn(2, 128, 3, generator=generator) * 0.3
    features = torch.randn(2, 128, 128, generator=generator)
    with torch.inference_mode():
        layer.use_native = True
        geometry = layer._geometry_fast(xyz)[0]
        with_kernels = layer(xyz, features, geometry)[1].clone()
        layer.use_native = False
        reference_geometry = layer._geometry_fast(xyz)[0]
        without = layer(xyz, features, reference_geometry)[1].clone()
    torch.testing.assert_close(geometry.new_xyz, reference_geometry.new_xyz, rtol=0, atol=1e-7)
    torch.testing.assert_close(with_kernels, without, rtol=1e-4, atol=1e-5)


def test_fused_layer_sees_parameter_updates():
    layer = _layer(PointConvLayerConfig(npoint=128, k=64, mlp=(128,), bandwidth=0.2), 64, seed=8)
    generator = torch.Generator().manual_seed(9)
    xyz = torch.randn(1, 512, 3, generator=generator) * 0.3
    features = torch.randn(1, 512, 64, generator=generator)

    def both() -> tuple[torch.Tensor, torch.Tensor]:
        with torch.inference_mode():
            geometry = layer._geometry_fast(xyz)[0]
            layer.use_native = True
            fused = layer(xyz, features, geometry)[1].clone()
            layer.use_native = False
            unfused = layer(xyz, features, geometry)[1].clone()
        return fused, unfused

    before, _ = both()
    with torch.no_grad():  # in place, as an optimiser step or load_state_dict
        layer.density_net.out.weight.mul_(-2.0)
        layer.density_net.out.bias.add_(1.0)  # a value the parameter block holds by value
        layer.first_norm.weight.add_(0.5)
    updated, unfused = both()
    assert not torch.allclose(updated, before, atol=1e-3)
    torch.testing.assert_close(updated, unfused, rtol=1e-4, atol=1e-5)
    layer.weight_net.linears[0].weight = nn.Parameter(layer.weight_net.linears[0].weight.detach() * 1.5)  # replaced
    replaced, unfused = both()
    assert not torch.allclose(replaced, updated, atol=1e-3)
    torch.testing.assert_close(replaced, unfused, rtol=1e-4, atol=1e-5)
    layer.aggregate.norm.weight.data = layer.aggregate.norm.weight.data * 0.5  # new memory, same parameter
    moved, unfused = both()
    assert not torch.allclose(moved, replaced, atol=1e-3)
    torch.testing.assert_close(moved, unfused, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(("points", "in_channels"), [(512, 0), (256, 2)])
def test_one_cloud_encoder_path_is_bit_identical_to_forward_levels(points, in_channels):
    layers = scaled_encoder_layers(points)
    with meta_construction():
        encoder = PointConvEncoder(layers, in_channels=in_channels)
    materialise_and_initialise(encoder, 11)
    generator = torch.Generator().manual_seed(points)
    xyz = torch.randn(1, points, 3, generator=generator) * 0.3
    features = torch.randn(1, points, in_channels, generator=generator) if in_channels else None
    with torch.inference_mode():
        assert encoder._one_native_applies(xyz, features)
        one = encoder(xyz, features)
        levels = encoder.forward_levels(xyz, features)[-1][1].squeeze(1)
        assert torch.equal(one, levels)
        batched = encoder(torch.cat([xyz, xyz]), None if features is None else torch.cat([features, features]))
        assert not encoder._one_native_applies(torch.cat([xyz, xyz]), features)
        torch.testing.assert_close(batched, torch.cat([one, one]), rtol=0, atol=0)
        with native_kernels(encoder, False):
            assert not encoder._one_native_applies(xyz, features)
            torch.testing.assert_close(encoder(xyz, features), one, rtol=1e-4, atol=1e-5)
    assert not encoder._one_native_applies(xyz, features)  # autograd on: the reference path


@pytest.mark.parametrize(("points", "k", "start", "duplicates"),
                         [(512, 128, 0, False), (1024, 512, 0, False), (37, 37, 5, False), (300, 120, 7, True),
                          (20, 1, 3, False)])
def test_farthest_point_sample_matches_the_numpy_loop(points, k, start, duplicates):
    generator = np.random.default_rng(points + k)
    cloud = (generator.normal(size=(points, 3)) * [0.1, 0.05, 0.01]).astype(np.float32)
    if duplicates:  # half the points repeat others: ties at zero, never an index twice
        cloud[generator.integers(0, points, points // 2)] = cloud[generator.integers(0, points, points // 2)]
    expected = _fps_batched_numpy(cloud[None], k, start)[0]
    got = native.farthest_point_sample(torch.from_numpy(cloud), k, start).numpy()
    np.testing.assert_array_equal(got, expected)
    assert len(set(got.tolist())) == k


def test_kernels_reject_bad_buffers():
    layer = _layer(PointConvLayerConfig(npoint=512, k=32, mlp=(64,), bandwidth=0.1), 3, seed=0)
    with pytest.raises(ValueError, match="multiple of 16"):
        _native_weights(layer, torch.zeros(3, 20), torch.ones(20))
    with pytest.raises(ValueError, match=r"expected \(L, 3\)"):
        _native_weights(layer, torch.zeros(32, 3), torch.ones(32))
    with pytest.raises(ValueError, match="contiguous CPU"):
        _native_weights(layer, torch.zeros(3, 32, dtype=torch.float64), torch.ones(32))
    density_net = layer.density_net
    weight_arguments = (
        native.mlp_parameters(layer.weight_net, layer.weight_net.linears, layer.weight_net.norms),
        native.mlp_parameters(density_net, density_net.hidden.linears, density_net.hidden.norms),
        (density_net.out.weight.detach(), 0.0),
    )
    with pytest.raises(ValueError, match="work of at least"):
        native.neighbour_weights(torch.zeros(32, 3), torch.ones(32), *weight_arguments, work=torch.empty(32))
    with pytest.raises(ValueError, match="weight net"):  # the nets swapped
        native.neighbour_weights(
            torch.zeros(32, 3), torch.ones(32),
            native.mlp_parameters(density_net, density_net.hidden.linears, density_net.hidden.norms),
            native.mlp_parameters(layer.weight_net, layer.weight_net.linears, layer.weight_net.norms),
            (density_net.out.weight.detach(), 0.0),
        )
    with pytest.raises(ValueError, match="chained blocks"):
        native.MlpParameters([nn.Linear(3, 8), nn.Linear(4, 8)], [nn.GroupNorm(1, 8), nn.GroupNorm(1, 8)])
    points, shift = torch.zeros(10, 24), torch.zeros(2, 24)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        native.combine(points, shift, torch.zeros(2, 4, dtype=torch.int64), torch.zeros(8, 16), torch.empty(2, 16, 24))
    with pytest.raises(ValueError, match="contiguous CPU"):
        native.combine(torch.zeros(10, 16), torch.zeros(2, 16), torch.zeros(2, 4, dtype=torch.int32),
                       torch.zeros(8, 16), torch.empty(2, 16, 16))
    with pytest.raises(ValueError, match="0 <= start < N"):
        native.farthest_point_sample(torch.zeros(10, 3), 4, start=10)
    with pytest.raises(ValueError, match="contiguous CPU"):
        native.farthest_point_sample(torch.zeros(10, 3, dtype=torch.float64), 4)
    with pytest.raises(ValueError, match="1 <= k <= N"):
        native.knn_select(torch.zeros(3, 5), 6)
    with pytest.raises(ValueError, match="contiguous CPU"):
        native.knn_select(torch.zeros(5, 3).t(), 2)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        native.group_statistics(torch.zeros(10, 16), torch.zeros(3, 16), torch.zeros(2, 4, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"expected \(R, M\) distances"):
        native.inverse_density(torch.zeros(4), 0.1)
    with pytest.raises(ValueError, match="bandwidth > 0"):
        native.inverse_density(torch.zeros(4, 4), 0.0)
    with pytest.raises(ValueError, match="contiguous CPU"):
        native.inverse_density(torch.zeros(4, 4, dtype=torch.float64), 0.1)
    with pytest.raises(ValueError, match=r"sq_distances: expected \(N, 3\)"):
        native.sq_distances(torch.zeros(10, 2))
    with pytest.raises(ValueError, match="layer_grouping: expected"):
        native.layer_grouping(torch.zeros(10, 10), torch.zeros(10, 3), 4, 3, 0.1)  # S < N without buffers
    with pytest.raises(ValueError, match="layer_grouping: expected"):
        native.layer_grouping(torch.zeros(10, 10), torch.zeros(10, 3), 10, 11, 0.1)
    with pytest.raises(ValueError, match="group_all_grouping: expected"):
        native.group_all_grouping(torch.zeros(10, 9), torch.zeros(10, 3), 0.1)
    parameters = layer._native_parameters()
    index = torch.zeros(4, 4, dtype=torch.int64)
    with pytest.raises(ValueError, match="layer_features: inconsistent shapes"):
        native.layer_features(parameters, torch.zeros(10, 6), torch.zeros(4, 3), index, torch.zeros(16, 3),
                              torch.zeros(16), torch.empty(10, 64), torch.empty(10**5), torch.empty(512),
                              torch.empty(16, 16), torch.empty(4, 16, 32))
    with pytest.raises(ValueError, match="layer_features: inconsistent shapes"):  # 5 input channels, not 3 + 3
        native.layer_features(parameters, torch.zeros(10, 5), torch.zeros(4, 3), index, torch.zeros(16, 3),
                              torch.zeros(16), torch.empty(10, 64), torch.empty(10**5), torch.empty(512),
                              torch.empty(16, 16), torch.empty(4, 16, 64))
    with pytest.raises(ValueError, match="group_all_features: inconsistent shapes"):
        native.group_all_features(parameters, torch.zeros(16, 6), torch.zeros(3), torch.zeros(16, 3),
                                  torch.zeros(16), torch.empty(16, 64), torch.empty(10**5), torch.empty(16, 16),
                                  torch.empty(16, 64))
    with pytest.raises(ValueError, match=r"aggregate_norm_relu: expected \(R, 64\)"):
        native.aggregate_norm_relu(parameters, torch.zeros(4, 32))
    with pytest.raises(ValueError, match="multiple of 16"):
        native.LayerParameters((layer.weight_net.linears, layer.weight_net.norms),
                               (layer.density_net.hidden.linears, layer.density_net.hidden.norms),
                               layer.density_net.out, nn.Linear(6, 24), nn.GroupNorm(1, 24), nn.GroupNorm(1, 64))
    with pytest.raises(NativeKernelError, match="layer_features"):  # an index outside the cloud
        native.layer_features(parameters, torch.zeros(10, 6), torch.zeros(4, 3), index + 10, torch.zeros(16, 3),
                              torch.ones(16), torch.empty(10, 64), torch.empty(10**5), torch.empty(512),
                              torch.empty(16, 16), torch.empty(4, 16, 64))
    with pytest.raises(ValueError, match="group_geometry: inconsistent shapes"):
        native.group_geometry(torch.zeros(10, 3), torch.zeros(2, 3), torch.zeros(2, 4, dtype=torch.int64),
                              torch.ones(9), torch.empty(2, 4, 3), torch.empty(2, 4))


def _run(code: str, **environment: str) -> subprocess.CompletedProcess:
    env = {**os.environ, **environment}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env,
                          timeout=300, check=False)


def test_failed_build_reports_the_compiler_and_falls_back(tmp_path):
    code = (
        "import json, torch\n"
        "from defgoal_sys.nets import native\n"
        "try:\n"
        "    native.build()\n"
        "    error = None\n"
        "except native.NativeKernelError as caught:\n"
        "    error = str(caught)\n"
        "print(json.dumps({'error': error, 'available': native.available()}))\n"
    )
    result = _run(code, CC="false", DEFGOAL_SYS_NATIVE_CACHE=str(tmp_path / "cache"))
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["available"] is False
    assert "failed" in report["error"] and "false" in report["error"]
    assert "using the torch path" in result.stderr


def test_kernel_variant_follows_the_cpu_flags():
    flags = set(native._cpu_flags().split())
    expected = ("x86-64-v4" if {"avx512f", "avx512bw", "avx512dq", "avx512vl"} <= flags
                else "x86-64-v3" if {"avx2", "fma"} <= flags else None)
    assert native.cpu_variant() == expected


def test_kernels_built_with_the_other_lane_count_pass_the_same_checks(tmp_path):
    # The variant this CPU does not pick, forced: 16 float lanes on AVX2 machines (GCC
    # emulates the wide vectors there), 8 on AVX-512 ones (the generic partition and sort
    # instead of the AVX-512 compress and rank code), so both are checked wherever the suite runs.
    other = "8" if native.compiled_lanes() == 16 else "16"
    environment = {**os.environ, native.LANES_VARIABLE: other, "DEFGOAL_SYS_NATIVE_CACHE": str(tmp_path / "cache")}
    built = subprocess.run([sys.executable, "-m", "defgoal_sys.nets.native"], capture_output=True, text=True,
                           cwd=REPO, env=environment, timeout=300, check=False)  # the install step
    assert built.returncode == 0, built.stderr
    checks = ("match_torch or full_sort or numpy_loop or bit_identical or ties or same_with_and_without or accurate"
              " or member_order or match_the or parameter_updates or bit_identical_to_forward_levels")
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k", checks],
        capture_output=True, text=True, cwd=REPO, env=environment, timeout=600, check=False,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    assert " passed" in result.stdout and "failed" not in result.stdout
    assert int(result.stdout.split(" passed")[0].split()[-1]) >= 36  # the selection ran
    assert list((tmp_path / "cache").glob("pointconv_kernels_*.so"))  # built for this run
    report = _run(
        "import json\nfrom defgoal_sys.nets import native\n"
        "print(json.dumps([native.compiled_lanes(), native.cpu_description()['native_lanes']]))",
        **{native.LANES_VARIABLE: other, "DEFGOAL_SYS_NATIVE_CACHE": str(tmp_path / "cache")},
    )
    assert json.loads(report.stdout.strip().splitlines()[-1]) == [int(other), int(other)], report.stderr


def test_disabled_kernels_give_the_same_network_output(tmp_path):
    code = (
        "import json, torch\n"
        "from defgoal_sys.nets import native\n"
        "from defgoal_sys.nets.defgoalnet import DefGoalNet, DefGoalNetConfig\n"
        "model = DefGoalNet(DefGoalNetConfig()).eval()\n"
        "generator = torch.Generator().manual_seed(0)\n"
        "current, context = torch.randn(2, 1, 512, 3, generator=generator) * 0.3\n"
        "with torch.inference_mode():\n"
        "    out = model(current, context)\n"
        "print(json.dumps({'available': native.available(), 'out': out.flatten().tolist()}))\n"
    )
    reports = {}
    for flag in ("1", "0"):
        result = _run(code, DEFGOAL_SYS_NATIVE=flag)
        assert result.returncode == 0, result.stderr
        reports[flag] = json.loads(result.stdout.strip().splitlines()[-1])
    assert reports["1"]["available"] is True and reports["0"]["available"] is False
    torch.testing.assert_close(torch.tensor(reports["1"]["out"]), torch.tensor(reports["0"]["out"]),
                               rtol=1e-4, atol=1e-5)
