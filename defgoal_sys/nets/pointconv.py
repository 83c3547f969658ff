"""PointConv set abstraction (density-weighted point convolution) and the encoder tower.

Layout: everything is channels-last. A layer maps centroid-free input
``xyz (B, N, 3)`` + ``features (B, N, C_in)`` to ``new_xyz (B, S, 3)`` +
``new_features (B, S, C_out)``; the paper's "64 x 512" output is ``C_out x S``.

One layer does, per cloud:

1. **Centroids**: ``S = npoint`` points by farthest point sampling; when ``npoint``
   equals the input size every input point is a centroid in input order (FPS would only
   permute them). The group-all layer has a single centroid, the points' mean.
2. **Grouping**: the ``k`` nearest input points of each centroid (kNN, not ball query),
   selected from the layer's squared-distance matrix; the encoder computes that matrix
   once per cloud and hands each next layer the centroid sub-matrix ("cached kNN"). The
   group-all layer takes every point. Relative coordinates ``x_j - c`` (units of ``xyz``).
3. **Density weighting**: a Gaussian kernel density estimate with the layer's bandwidth
   ``h``, ``rho_i = mean_j exp(-|x_i - x_j|^2 / (2 h^2))`` over all input points (the
   kernel's normalising constant cancels below). Each neighbour's inverse density is
   divided by the largest one in its group and passed through a small density MLP
   (1 -> 16 -> 8 -> 1, sigmoid) to give a per-neighbour scale in (0, 1).
4. **Weight net** over relative coordinates (3 -> 8 -> 8 -> 16) gives 16 weights per
   neighbour; features ``(C, K)`` of a group times weights ``(K, 16)`` are flattened to
   ``16 C`` and mapped by a Linear layer to ``C_out``.

Every normalisation is ``GroupNorm(1, C)`` (:class:`GroupNorm1`); there is no BatchNorm,
so outputs of one cloud never depend on the other clouds in the batch.

Geometry (FPS, kNN, densities, relative coordinates) carries no gradient: networks here
never learn point positions of their inputs.

Speed (CPU, one thread; see ``bench/defgoalnet.py``): the first MLP layer is applied per
input point before grouping, which equals applying it to ``[x_j - c, f_j]`` per neighbour
(it is affine), and its GroupNorm statistics are computed in closed form from per-point
and per-centroid quantities, so the ``(B, S, K, C)`` activations are written once. Without
autograd they are produced and consumed in cache-sized chunks of centroids. The small
weight and density nets run channels-first (:class:`PointwiseMLP`), the kNN selection uses
``numpy.argpartition`` on the CPU, and ``exp`` arguments are clamped to avoid denormals.

In :class:`PointConvEncoder` the first layer also receives every point's absolute
coordinates as features (see there).

**Inference.** The layers and the encoder here are the reference implementation, what
training runs. Inference without autograd on the CPU goes through
:mod:`defgoal_sys.nets.pointconv_fast` (the same function, per sample, with the compiled
kernels where they are built): the classes here take its methods as mixins
(:class:`~defgoal_sys.nets.pointconv_fast.FastLayerInference`,
:class:`~defgoal_sys.nets.pointconv_fast.FastEncoderInference`), which decide in one place
which path a call takes; :func:`reference_inference` keeps a model on this one.
"""



from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from defgoal_sys.nets.config import PointConvLayerConfig
from defgoal_sys.nets.layer_geometry import (
    DENSITY_NET_HIDDEN,
    WEIGHT_NET_HIDDEN,
    WEIGHT_NET_OUT,
    LayerGeometry,
    index_rows,
)
from defgoal_sys.nets.layers import GroupNorm1, LinearNormReLU, PointwiseMLP, mlp_stack
from defgoal_sys.nets.pointconv_fast import (
    FastEncoderInference,
    FastLayerInference,
    native_kernels,
    reference_inference,
)
from defgoal_sys.ops.farthest_point_sample import farthest_point_sample
from defgoal_sys.ops.kernel_density import inverse_kernel_density
from defgoal_sys.ops.knn import smallest_k_indices
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances

__all__ = [
    "DENSITY_NET_HIDDEN",
    "WEIGHT_NET_HIDDEN",
    "WEIGHT_NET_OUT",
    "DensityNet",
    "LayerGeometry",
    "PointConvEncoder",
    "PointConvSetAbstraction",
    "index_rows",
    "native_kernels",
    "reference_inference",
]

# Entries of one chunk of per-neighbour activations in the inference path (1 MiB float32).
_CHUNK_ENTRIES = 1 << 18


class DensityNet(nn.Module):
    """Maps normalised inverse densities ``(B, 1, L)`` to scales in (0, 1), channels-first."""

    def __init__(self, hidden: Sequence[int] = DENSITY_NET_HIDDEN) -> None:
        super().__init__()
        self.hidden = PointwiseMLP(1, hidden)
        self.out = nn.Linear(hidden[-1], 1)

    def forward(self, inverse_density: torch.Tensor) -> torch.Tensor:
        """``(B, 1, L)`` -> ``(B, 1, L)`` per-neighbour scale."""
        hidden = self.hidden(inverse_density)
        weight = self.out.weight.expand(hidden.shape[0], -1, -1)
        return torch.sigmoid(torch.baddbmm(self.out.bias.view(1, -1, 1), weight, hidden))


class PointConvSetAbstraction(FastLayerInference, nn.Module):
    """One PointConv set-abstraction layer (see the module docstring for the algorithm).

    Args:
        config: Layer sizes (npoint, k, mlp widths, bandwidth, group_all).
        in_channels: Feature channels ``C_in`` of the input points (0 for bare xyz).
    """

    def __init__(self, config: PointConvLayerConfig, in_channels: int = 0) -> None:
        super().__init__()
        self.config = config
        self.in_channels = in_channels
        # Whether no-grad CPU float32 calls take the per-sample fast path (see
        # :meth:`inference_path`); ``False`` keeps the reference path (:func:`reference_inference`).
        self.fast_inference = True
        # Whether the fast path may use the compiled kernels (:mod:`defgoal_sys.nets.native`)
        # when they are available; ``False`` keeps its torch implementation.
        self.use_native = True
        widths = config.mlp
        self.first_linear = nn.Linear(3 + in_channels, widths[0])
        self.first_norm = GroupNorm1(widths[0])
        self.mlp = mlp_stack(widths[0], widths[1:])
        self.weight_net = PointwiseMLP(3, (*WEIGHT_NET_HIDDEN, WEIGHT_NET_OUT))
        self.density_net = DensityNet()
        self.aggregate = LinearNormReLU(widths[-1] * WEIGHT_NET_OUT, widths[-1])

    @property
    def out_channels(self) -> int:
        """Output channel count ``C_out``."""
        return self.config.out_channels

    def geometry(
        self, xyz: torch.Tensor, sq_distances: torch.Tensor | None = None
    ) -> tuple[LayerGeometry, torch.Tensor | None]:
        """Centroids, kNN groups and densities of one layer (no gradient).

        Args:
            xyz: ``(B, N, 3)`` layer input coordinates.
            sq_distances: ``(B, N, N)`` squared pairwise distances of ``xyz`` if already
                known (the encoder passes them down), else ``None``.

        Returns:
            The layer's :class:`LayerGeometry` and the ``(B, S, S)`` squared distances of
            its centroids for the next layer (``None`` after group-all).
        """
        with torch.no_grad():
            xyz = xyz.detach()
            if sq_distances is None:
                sq_distances = pairwise_sq_distances(xyz, xyz)
            inverse_density = inverse_kernel_density(sq_distances, self.config.bandwidth)
            if self.config.group_all:
                new_xyz = xyz.mean(dim=1, keepdim=True)
                grouped_density = inverse_density.unsqueeze(1)  # (B, 1, N)
                geometry = LayerGeometry(
                    new_xyz=new_xyz,
                    centroid_index=None,
                    neighbour_index=None,
                    relative_xyz=(xyz - new_xyz).unsqueeze(1),
                    density_input=(grouped_density / grouped_density.amax(-1, keepdim=True)).unsqueeze(-1),
                )
                return geometry, None
            centroid_index = None
            new_xyz, centroid_rows, next_sq = xyz, sq_distances, sq_distances
            if self.config.npoint < xyz.shape[1]:
                centroid_index = farthest_point_sample(xyz, self.config.npoint)
                new_xyz = index_rows(xyz, centroid_index)
                centroid_rows = index_rows(sq_distances, centroid_index)  # (B, S, N)
                next_sq = torch.gather(
                    centroid_rows, 2, centroid_index.unsqueeze(1).expand(-1, centroid_index.shape[1], -1)
                )
            return self._grouping(xyz, new_xyz, centroid_index, centroid_rows, inverse_density), next_sq

    def _grouping(self, xyz: torch.Tensor, new_xyz: torch.Tensor, centroid_index: torch.Tensor | None,
                  centroid_rows: torch.Tensor, inverse_density: torch.Tensor) -> LayerGeometry:
        """kNN groups of the centroids and their relative coordinates and densities.

        Args:
            xyz: ``(B, N, 3)`` layer input coordinates.
            new_xyz: ``(B, S, 3)`` centroids.
            centroid_index: ``(B, S)`` centroid indices, or ``None`` when every point is one.
            centroid_rows: ``(B, S, N)`` squared distances of the centroids to every point.
            inverse_density: ``(B, N)`` inverse kernel density of every point.
        """
        neighbour_index = smallest_k_indices(centroid_rows, self.config.k)
        grouped_density = index_rows(inverse_density.unsqueeze(-1), neighbour_index).squeeze(-1)
        return LayerGeometry(
            new_xyz=new_xyz,
            centroid_index=centroid_index,
            neighbour_index=neighbour_index,
            relative_xyz=index_rows(xyz, neighbour_index) - new_xyz.unsqueeze(2),
            density_input=(grouped_density / grouped_density.amax(-1, keepdim=True)).unsqueeze(-1),
        )


    def forward(
        self,
        xyz: torch.Tensor,
        features: torch.Tensor | None = None,
        geometry: LayerGeometry | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Abstracts a cloud into centroids with features.

        Args:
            xyz: ``(B, N, 3)`` float32 coordinates.
            features: ``(B, N, C_in)`` float32 features, or ``None`` when ``C_in == 0``.
            geometry: Precomputed :meth:`geometry` for ``xyz``, or ``None`` to compute it.

        Returns:
            ``new_xyz (B, S, 3)`` centroid coordinates (``S = npoint``, or 1 for group-all,
            the mean) and ``new_features (B, S, C_out)``.
        """
        if (features is None) != (self.in_channels == 0):
            raise ValueError(
                f"PointConvSetAbstraction: expected features with {self.in_channels} "
                f"channels, got {None if features is None else tuple(features.shape)}"
            )
        if geometry is None:
            geometry, _ = self.geometry(xyz)
        point_input = xyz if features is None else torch.cat([xyz, features], dim=-1)
        if self._fast_path_applies(point_input, geometry):
            return geometry.new_xyz, self._forward_fast(point_input, geometry)
        batch_size, num_centroids, group_size, _ = geometry.relative_xyz.shape
        length = num_centroids * group_size
        relative = geometry.relative_xyz.reshape(batch_size, length, 3).transpose(1, 2).contiguous()
        weights = self.weight_net(relative)  # (B, W, S K)
        weights = weights * self.density_net(geometry.density_input.reshape(batch_size, 1, length))
        weights = weights.view(batch_size, WEIGHT_NET_OUT, num_centroids, group_size).transpose(1, 2)
        chunked = not torch.is_grad_enabled() and geometry.neighbour_index is not None and not len(self.mlp)
        if chunked:
            combined = self._combine_in_chunks(point_input, geometry, weights)  # (B, S, W, C)
        else:
            grouped = self.mlp(self._first_layer(point_input, geometry))  # (B, S, K, C)
            combined = torch.matmul(weights, grouped)  # (B, S, W, C)
        return geometry.new_xyz, self.aggregate(combined.flatten(2))  # (B, S, C_out)

    def _first_layer(self, point_input: torch.Tensor, geometry: LayerGeometry) -> torch.Tensor:
        """``ReLU(GroupNorm(Linear([x_j - c, f_j])))`` for every neighbour, fused.

        See :meth:`_first_layer_affine` for how the normalisation is folded; the
        ``(B, S, K, C)`` tensor is then written once (and rectified in place when no
        gradient is needed).

        Args:
            point_input: ``(B, N, 3 + C_in)`` coordinates and features.
            geometry: The layer's grouping.

        Returns:
            ``(B, S, K, C1)`` activations, equal (to float rounding) to the unfused
            ``GroupNorm(1, C1)`` + ReLU of the per-neighbour Linear layer.
        """
        scaled_points, centroid_shift = self._first_layer_affine(point_input, geometry)
        if geometry.neighbour_index is None:
            return torch.relu(scaled_points.unsqueeze(1) + centroid_shift.unsqueeze(2))  # (B, 1, N, C)
        grouped = index_rows(scaled_points, geometry.neighbour_index)  # (B, S, K, C)
        if torch.is_grad_enabled() and grouped.requires_grad:
            # Out of place: in-place ops on this view would make autograd copy it whole.
            return torch.relu(grouped + centroid_shift.unsqueeze(2))
        return grouped.add_(centroid_shift.unsqueeze(2)).relu_()

    def _first_layer_affine(
        self, point_input: torch.Tensor, geometry: LayerGeometry
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point scale and per-centroid shift that fold Linear + GroupNorm together.

        The Linear layer is applied per input point (``P = W [x_j, f_j] + b``) and per
        centroid (``Q = W_xyz c``); GroupNorm's per-sample mean and variance over all
        ``S K C`` entries of ``X = P[idx] - Q`` are computed from ``P``, ``Q``, the
        neighbour counts of every point and the per-centroid neighbour sums (float64), so
        that ``GroupNorm(X) = (a P)[idx] + (beta - a mu - a Q)`` with ``a = gamma / sigma``.

        Args:
            point_input: ``(B, N, 3 + C_in)`` coordinates and features.
            geometry: The layer's grouping.

        Returns:
            ``scaled_points (B, N, C1)`` (``a P``) and ``centroid_shift (B, S, C1)``.
        """
        per_point = self.first_linear(point_input)  # (B, N, C) = P
        per_centroid = F.linear(geometry.new_xyz, self.first_linear.weight[:, :3])  # (B, S, C) = Q
        batch_size, num_points, channels = per_point.shape
        num_centroids, group_size = geometry.relative_xyz.shape[1:3]
        index = geometry.neighbour_index
        if index is None:
            counts = per_point.new_ones(batch_size, num_points)
            neighbour_sums = per_point.sum(dim=1, keepdim=True)  # (B, 1, C)
        else:
            with torch.no_grad():
                incidence = per_point.new_zeros(batch_size, num_centroids, num_points)
                incidence.scatter_add_(2, index, per_point.new_ones(index.shape))
                counts = incidence.sum(dim=1)  # (B, N)
            neighbour_sums = torch.bmm(incidence, per_point)  # (B, S, C)
        p64, q64, sums64 = per_point.double(), per_centroid.double(), neighbour_sums.double()
        total = num_centroids * group_size * channels
        counts64 = counts.double()
        sum_x = (counts64.unsqueeze(1) @ p64).sum(dim=(1, 2)) - group_size * q64.sum(dim=(1, 2))
        sum_x2 = (
            (counts64 * p64.square().sum(-1)).sum(-1)
            - 2.0 * (q64 * sums64).sum(dim=(1, 2))
            + group_size * q64.square().sum(dim=(1, 2))
        )
        mean = sum_x / total
        variance = (sum_x2 / total - mean.square()).clamp_min(0.0)
        inv_std = (variance + self.first_norm.eps).rsqrt()  # (B,)
        scale = (self.first_norm.weight.double() * inv_std.unsqueeze(-1)).to(per_point.dtype)  # (B, C)
        shift = self.first_norm.bias - scale * mean.to(per_point.dtype).unsqueeze(-1)  # (B, C)
        scaled_points = per_point * scale.unsqueeze(1)
        centroid_shift = shift.unsqueeze(1) - per_centroid * scale.unsqueeze(1)  # (B, S, C)
        return scaled_points, centroid_shift

    def _combine_in_chunks(
        self, point_input: torch.Tensor, geometry: LayerGeometry, weights: torch.Tensor
    ) -> torch.Tensor:
        """Inference-only ``weights @ first_layer`` over chunks of centroids.

        Each chunk's ``(B, s, K, C)`` activations (~1 MiB) stay in the CPU cache between
        being written, rectified and multiplied, instead of streaming the whole
        ``(B, S, K, C)`` tensor through memory three times. Same values as the unchunked
        path (the normalisation statistics are global and computed beforehand).

        Args:
            point_input: ``(B, N, 3 + C_in)`` coordinates and features.
            geometry: The layer's grouping (not group-all).
            weights: ``(B, S, W, K)`` density-scaled weight-net outputs.

        Returns:
            ``(B, S, W, C1)``.
        """
        scaled_points, centroid_shift = self._first_layer_affine(point_input, geometry)
        index = geometry.neighbour_index
        num_centroids, group_size = index.shape[1:]
        chunk = max(1, _CHUNK_ENTRIES // (group_size * scaled_points.shape[-1]))
        pieces = []
        for start in range(0, num_centroids, chunk):
            stop = min(start + chunk, num_centroids)
            grouped = index_rows(scaled_points, index[:, start:stop])
            grouped.add_(centroid_shift[:, start:stop].unsqueeze(2)).relu_()
            pieces.append(torch.matmul(weights[:, start:stop], grouped))
        return pieces[0] if len(pieces) == 1 else torch.cat(pieces, dim=1)


class PointConvEncoder(FastEncoderInference, nn.Module):
    """A stack of PointConv layers ending in a group-all layer: cloud -> global vector.

    With the default layers a ``(B, 512, 3)`` cloud gives levels ``(B, 512, 64)``,
    ``(B, 128, 128)`` and a ``(B, 256)`` global feature.

    The first layer receives each point's absolute coordinates as features besides the
    relative ones (``[x_j - c, x_j, extra_j]``). Every PointConv operation is otherwise
    translation invariant, and the group-all layer centres on the mean, so without this the
    global feature would describe only shapes, not *where* the cloud lies in the
    (normalised) frame -- and where the context lies relative to the object is exactly the
    task information for DefGoalNet (and the goal's offset for DeformerNet).

    Args:
        layers: Layer configs, the last group-all (see
            :func:`defgoal_sys.nets.config.validate_encoder_layers`).
        in_channels: Extra per-point input channels ``C_in`` (e.g. DeformerNet's
            manipulation-point flags), 0 for bare coordinates.
    """

    def __init__(self, layers: Sequence[PointConvLayerConfig], in_channels: int = 0) -> None:
        super().__init__()
        self.in_channels = in_channels
        modules = []
        channels = 3 + in_channels
        for layer in layers:
            modules.append(PointConvSetAbstraction(layer, channels))
            channels = layer.out_channels
        self.layers = nn.ModuleList(modules)

    @property
    def out_channels(self) -> int:
        """Width of the global feature vector."""
        return self.layers[-1].out_channels

    def compute_geometries(self, xyz: torch.Tensor) -> list[LayerGeometry]:
        """Every layer's grouping of a cloud (no gradient), as :meth:`forward_levels` makes it.

        For a cloud that comes back translated (DeformerNet's goal, centred on each
        step's current cloud), ``[g.translated(offset) for g in geometries]`` passed to
        :meth:`forward` skips the FPS, kNN and density work.

        Args:
            xyz: ``(B, N, 3)`` float32 coordinates.

        Returns:
            One :class:`LayerGeometry` per layer.
        """
        return self._groupings(xyz)


    def forward_levels(
        self, xyz: torch.Tensor, features: torch.Tensor | None = None,
        geometries: Sequence[LayerGeometry] | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """Runs every layer and keeps each level (for feature propagation).

        Args:
            xyz: ``(B, N, 3)`` float32 coordinates.
            features: ``(B, N, C_in)`` float32 features or ``None`` when ``C_in == 0``.
            geometries: Precomputed groupings of ``xyz`` (:meth:`compute_geometries`), one
                per layer, or ``None`` to compute them.

        Returns:
            ``[(xyz, features), (xyz_1 (B, S_1, 3), f_1 (B, S_1, C_1)), ...,
            (mean (B, 1, 3), global (B, 1, C_last))]``: the input level then one level per
            layer.
        """
        if (features is None) != (self.in_channels == 0) or (
            features is not None and features.shape[-1] != self.in_channels
        ):
            got = None if features is None else tuple(features.shape)
            raise ValueError(
                f"PointConvEncoder: expected {self.in_channels} extra feature channels, got {got}"
            )
        if geometries is not None:
            geometries = list(geometries)
            if len(geometries) != len(self.layers) or geometries[0].new_xyz.shape[0] != xyz.shape[0] or (
                    geometries[0].neighbour_index is not None
                    and int(geometries[0].neighbour_index.max()) >= xyz.shape[1]):
                raise ValueError(f"PointConvEncoder: expected {len(self.layers)} geometries of this "
                                 f"(B, N) = {tuple(xyz.shape[:2])} cloud, got {len(geometries)} others")
        levels: list[tuple[torch.Tensor, torch.Tensor | None]] = [(xyz, features)]
        sq_distances = None
        if geometries is None and all(layer._fast_geometry_applies(xyz) for layer in self.layers):
            geometries = self._groupings(xyz)  # every grouping first: a smaller working set
        features = xyz if features is None else torch.cat([xyz, features], dim=-1)
        for number, layer in enumerate(self.layers):
            if geometries is not None:
                geometry = geometries[number]
            elif layer._fast_geometry_applies(xyz):
                geometry, sq_distances = layer._geometry_fast(xyz, sq_distances)
            else:
                geometry, sq_distances = layer.geometry(xyz, sq_distances)
            xyz, features = layer(xyz, features, geometry)
            levels.append((xyz, features))
        return levels

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None = None,
                geometries: Sequence[LayerGeometry] | None = None) -> torch.Tensor:
        """Encodes clouds into global features.

        One cloud without precomputed groupings, on the inference fast path with the compiled
        kernels, takes :meth:`_forward_one_native` (the same kernel calls as
        :meth:`forward_levels`, so the same result bit for bit, without its per-layer module,
        batching and geometry bookkeeping).

        Args:
            xyz: ``(B, N, 3)`` float32 coordinates.
            features: ``(B, N, C_in)`` float32 features or ``None`` when ``C_in == 0``.
            geometries: Optional precomputed groupings (see :meth:`forward_levels`).

        Returns:
            ``(B, C_last)`` global feature (256 with the default layers).
        """
        if geometries is None and self._one_native_applies(xyz, features):
            return self._forward_one_native(xyz, features)
        return self.forward_levels(xyz, features, geometries)[-1][1].squeeze(1)


