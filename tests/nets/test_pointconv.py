"""PointConv layers: shapes, the fused first layer against a plain reference, GroupNorm
equivalences, density weighting and batch independence."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from defgoal_sys.nets.config import PointConvLayerConfig, default_encoder_layers
from defgoal_sys.nets.layers import (
    GroupNorm1,
    PointwiseMLP,
    materialise_and_initialise,
    meta_construction,
)
from defgoal_sys.nets.pointconv import (
    PointConvEncoder,
    PointConvSetAbstraction,
    index_rows,
)
from defgoal_sys.ops.kernel_density import inverse_kernel_density
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances


def _cloud(batch: int, points: int, seed: int) -> torch.Tensor:
    return torch.randn(batch, points, 3, generator=torch.Generator().manual_seed(seed))


def _layer(config: PointConvLayerConfig, in_channels: int, seed: int = 0) -> PointConvSetAbstraction:
    with meta_construction():
        layer = PointConvSetAbstraction(config, in_channels)
    materialise_and_initialise(layer, seed)
    # Non-trivial norm affine parameters so the reference comparison exercises them.
    with torch.no_grad():
        generator = torch.Generator().manual_seed(seed + 1)
        for module in layer.modules():
            if isinstance(module, nn.GroupNorm):
                module.weight.copy_(1.0 + 0.3 * torch.randn(module.weight.shape, generator=generator))
                module.bias.copy_(0.2 * torch.randn(module.bias.shape, generator=generator))
    return layer


def _reference_channels_first_mlp(mlp: PointwiseMLP, features: torch.Tensor) -> torch.Tensor:
    """(B, ..., C) channels-last reference: Linear, then nn.GroupNorm on (B, C, L), ReLU."""
    for linear, norm in zip(mlp.linears, mlp.norms, strict=True):
        features = linear(features)
        flat = features.reshape(features.shape[0], -1, features.shape[-1]).transpose(1, 2)
        features = F.relu(norm(flat)).transpose(1, 2).reshape(features.shape)
    return features


def _reference_forward(layer: PointConvSetAbstraction, xyz: torch.Tensor, features: torch.Tensor | None):
    """Unfused PointConv: materialise [x_j - c, f_j] per neighbour, then every op plainly."""
    geometry, _ = layer.geometry(xyz)
    if geometry.neighbour_index is None:
        grouped_xyz = xyz.unsqueeze(1)
        grouped_features = None if features is None else features.unsqueeze(1)
    else:
        grouped_xyz = index_rows(xyz, geometry.neighbour_index)
        grouped_features = None if features is None else index_rows(features, geometry.neighbour_index)
    relative = grouped_xyz - geometry.new_xyz.unsqueeze(2)
    torch.testing.assert_close(relative, geometry.relative_xyz)
    stacked = relative if grouped_features is None else torch.cat([relative, grouped_features], dim=-1)
    hidden = layer.first_linear(stacked)  # (B, S, K, C)
    norm = layer.first_norm
    normed = F.group_norm(hidden.permute(0, 3, 1, 2), 1, norm.weight, norm.bias, norm.eps)
    hidden = F.relu(normed.permute(0, 2, 3, 1))
    weights = _reference_channels_first_mlp(layer.weight_net, relative)  # (B, S, K, W)
    density_hidden = _reference_channels_first_mlp(layer.density_net.hidden, geometry.density_input)
    density = torch.sigmoid(layer.density_net.out(density_hidden))  # (B, S, K, 1)
    combined = torch.einsum("bskw,bskc->bswc", weights * density, hidden)
    return geometry.new_xyz, layer.aggregate(combined.flatten(2))


@pytest.mark.parametrize(
    ("config", "in_channels", "expected_s"),
    [
        (PointConvLayerConfig(npoint=64, k=16, mlp=(32,), bandwidth=0.1), 3, 64),
        (PointConvLayerConfig(npoint=20, k=8, mlp=(24,), bandwidth=0.2), 5, 20),
        (PointConvLayerConfig(npoint=None, k=None, mlp=(40,), bandwidth=0.4, group_all=True), 6, 1),
    ],
)
def test_fused_layer_matches_plain_reference(config, in_channels, expected_s):
    xyz = _cloud(2, 64, seed=3)
    features = torch.randn(2, 64, in_channels, generator=torch.Generator().manual_seed(4))
    layer = _layer(config, in_channels)
    new_xyz, out = layer(xyz, features)
    reference_xyz, reference_out = _reference_forward(layer, xyz, features)
    assert out.shape == (2, expected_s, config.mlp[-1])
    assert torch.equal(new_xyz, reference_xyz)
    torch.testing.assert_close(out, reference_out, rtol=1e-4, atol=1e-4)


def test_fused_layer_gradients_match_reference():
    config = PointConvLayerConfig(npoint=32, k=8, mlp=(16,), bandwidth=0.2)
    xyz = _cloud(2, 48, seed=5)
    features = torch.randn(2, 48, 3, generator=torch.Generator().manual_seed(6))
    layer = _layer(config, 3)
    layer(xyz, features)[1].square().sum().backward()
    fused = {name: p.grad.clone() for name, p in layer.named_parameters()}
    layer.zero_grad()
    _reference_forward(layer, xyz, features)[1].square().sum().backward()
    for name, parameter in layer.named_parameters():
        torch.testing.assert_close(fused[name], parameter.grad, rtol=1e-3, atol=1e-4, msg=name)


def test_group_norm_1_equals_torch_group_norm_channels_first():
    features = torch.randn(3, 5, 7, 6, generator=torch.Generator().manual_seed(0))
    ours = GroupNorm1(6)
    with torch.no_grad():
        ours.weight.copy_(torch.linspace(0.5, 1.5, 6))
        ours.bias.copy_(torch.linspace(-1, 1, 6))
    reference = nn.GroupNorm(1, 6)
    reference.load_state_dict(ours.state_dict())
    expected = reference(features.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
    torch.testing.assert_close(ours(features), expected, rtol=1e-5, atol=1e-5)


def test_encoder_default_levels_have_the_paper_shapes():
    encoder = PointConvEncoder(default_encoder_layers())
    materialise_and_initialise(encoder, 0)
    with torch.no_grad():
        levels = encoder.forward_levels(_cloud(2, 512, seed=0))
    shapes = [(tuple(xyz.shape), tuple(f.shape) if f is not None else None) for xyz, f in levels]
    assert shapes == [
        ((2, 512, 3), None),
        ((2, 512, 3), (2, 512, 64)),
        ((2, 128, 3), (2, 128, 128)),
        ((2, 1, 3), (2, 1, 256)),
    ]
    with torch.no_grad():
        assert encoder(_cloud(2, 512, seed=0)).shape == (2, 256)


def test_encoder_extra_channels_change_the_output_and_are_checked():
    layers = (
        PointConvLayerConfig(npoint=32, k=8, mlp=(16,), bandwidth=0.2),
        PointConvLayerConfig(npoint=None, k=None, mlp=(24,), bandwidth=0.4, group_all=True),
    )
    encoder = PointConvEncoder(layers, in_channels=2)
    materialise_and_initialise(encoder, 0)
    xyz = _cloud(1, 64, seed=1)
    flags = torch.zeros(1, 64, 2)
    flags_set = flags.clone()
    flags_set[0, :10, 0] = 1.0
    with torch.no_grad():
        assert not torch.allclose(encoder(xyz, flags), encoder(xyz, flags_set))
        with pytest.raises(ValueError, match="expected 2 extra feature channels"):
            encoder(xyz)


def test_outputs_of_one_cloud_do_not_depend_on_the_rest_of_the_batch():
    encoder = PointConvEncoder(default_encoder_layers()[1:])  # 128 centroids, then group-all
    materialise_and_initialise(encoder, 1)
    clouds = _cloud(3, 256, seed=2)
    with torch.no_grad():
        together = encoder(clouds)
        alone = encoder(clouds[1:2])
    torch.testing.assert_close(together[1:2], alone, rtol=1e-5, atol=1e-5)


def test_inverse_density_is_higher_for_isolated_points():
    dense = torch.randn(1, 63, 3, generator=torch.Generator().manual_seed(0)) * 0.05
    cloud = torch.cat([dense, torch.tensor([[[3.0, 3.0, 3.0]]])], dim=1)
    inverse = inverse_kernel_density(pairwise_sq_distances(cloud, cloud), bandwidth=0.1)
    assert inverse.shape == (1, 64)
    assert inverse[0, -1] == pytest.approx(64.0, rel=1e-4)  # only its own kernel term
    assert float(inverse[0, :-1].max()) < 10.0


def test_chunked_inference_path_equals_the_training_path():
    # 300 centroids x 32 neighbours x 64 channels: several chunks in the no-grad path.
    config = PointConvLayerConfig(npoint=300, k=32, mlp=(64,), bandwidth=0.1)
    layer = _layer(config, 3)
    xyz = _cloud(2, 400, seed=8)
    features = torch.randn(2, 400, 3, generator=torch.Generator().manual_seed(9))
    with_grad = layer(xyz, features)[1]
    with torch.inference_mode():
        without_grad = layer(xyz, features)[1]
    torch.testing.assert_close(without_grad, with_grad.detach(), rtol=1e-5, atol=1e-5)
