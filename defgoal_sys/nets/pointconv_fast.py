"""The PointConv inference path: per sample, without autograd, on the CPU.

:class:`FastLayerInference` and :class:`FastEncoderInference` are the inference halves of
:class:`~defgoal_sys.nets.pointconv.PointConvSetAbstraction` and
:class:`~defgoal_sys.nets.pointconv.PointConvEncoder` (mixins: they hold no parameters, so
state dicts are the reference model's). Which path a call takes is decided by
:meth:`FastLayerInference.inference_path`: ``"reference"`` (autograd, another device or
dtype, or :func:`reference_inference`), ``"torch"`` (the fast path below in torch/NumPy)
or ``"compiled"`` (the same with the kernels of :mod:`defgoal_sys.nets.native`).

**Inference fast path.** Without autograd, on the CPU and in float32 (the pipelines run
under ``torch.inference_mode()``), layers with one first-MLP width take a per-sample path
(:meth:`PointConvSetAbstraction._forward_fast`, :meth:`PointConvSetAbstraction._geometry_fast`)
that computes the same function: the distance matrix bit for bit (so FPS, the kNN sets and
their order are identical), everything else equal to float rounding (shipped checkpoints:
pipeline outputs within ~1e-7 m, pinned at 1e-5 m by ``tests/nets/test_fast_inference.py``).
It computes distances and densities in cache-sized row blocks, avoids the incidence-matrix
product of the first layer's statistics, and keeps its large temporaries in per-thread
buffers (allocating them per call cost thousands of page faults per forward). The
batched implementation of :mod:`defgoal_sys.nets.pointconv` stays the reference path: training (autograd) always uses
it, and :func:`reference_inference` selects it for inference (benchmarks, tests).

**Compiled kernels.** Where :mod:`defgoal_sys.nets.native` could be built (C and C++
compilers are present), the fast path hands every step but the aggregate products to it,
in one operator call per layer step and cloud: the distances (the same float operations,
bit-identical where measured); each layer's grouping (the centroids' FPS with the same indices as the NumPy
FPS loop, the inverse densities, the kNN selection with the same sets, ties broken by the
lower index, members in another order, and each group's relative coordinates and
densities); each layer's features before its aggregate product (the first Linear per
point, the weight net times the density net, the first layer's GroupNorm statistics in
closed form, and the weighted sum over each group, gathering, shifting and rectifying each
centroid's neighbours into a small cache-resident block without the ``(S K, C)`` gather);
and the aggregate GroupNorm. For one cloud the encoder's :meth:`PointConvEncoder.forward`
calls them directly, without the per-layer module and geometry bookkeeping
(:meth:`PointConvEncoder._forward_one_native`, bit-identical to
:meth:`PointConvEncoder.forward_levels`). The outputs equal the torch fast path's to float
rounding
(``tests/nets/test_native_kernels.py``); ``use_native = False`` on a layer, or
:func:`native_kernels`, keeps the torch implementation.

**Matrix products.** The fast path's large products (the aggregate layers, and without the
compiled kernels the first layers' per-point products) go through
:func:`defgoal_sys.nets.matrix_products.linear_product`:
oneDNN's float32 linear on CPUs with AVX-512, where MKL ran its AVX2 code at less than half
the rate, ``addmm`` elsewhere (``$DEFGOAL_SYS_ONEDNN`` forces either). The reference path
always uses ``addmm``.
"""

from __future__ import annotations

import contextlib
import math
import operator
import threading
from collections.abc import Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from defgoal_sys.nets import native
from defgoal_sys.nets.layer_geometry import (
    DENSITY_NET_HIDDEN,
    WEIGHT_NET_HIDDEN,
    WEIGHT_NET_OUT,
    LayerGeometry,
    index_rows,
)
from defgoal_sys.nets.matrix_products import linear_product
from defgoal_sys.ops.farthest_point_sample import farthest_point_sample
from defgoal_sys.ops.kernel_density import inverse_kernel_density, workspace_entries
from defgoal_sys.ops.pairwise_sq_distances import pairwise_sq_distances

# The same for the per-sample fast path (see PointConvSetAbstraction._forward_fast).
_FAST_CHUNK_ENTRIES = 1 << 18


_WORKSPACE = threading.local()


# One :func:`_scratch` buffer shared by three temporaries whose lifetimes never overlap:
# the first layer's distance matrix (live only while an encoder computes its groupings,
# :meth:`PointConvEncoder.compute_geometries`), the weight x density nets' work space
# (live within one kernel call) and the combined ``(S, W, C)`` features (live from the
# weighted sums to the aggregate product). The encoder computes every grouping before
# any layer's features whenever it uses this buffer for the distances, so a features
# step never overwrites distances still to be read. On a 2-core Zen 5 VM the shared
# buffer (6.7 -> 3.7 MiB of scratch per forward) made the DefGoalNet forward 3-7 % faster
# in 9 of 10 alternating A/B pairs (its 32 MiB L3 is shared with the host); outputs identical.
_SHARED_BUFFER = "shared_temporaries"


def _scratch(name: str, shape: tuple[int, ...], dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A reusable CPU buffer of ``shape`` for the inference fast path (contents undefined).

    Allocating and freeing the fast path's ~0.5-4 MiB temporaries on every call made glibc
    hand the memory back to the OS and fault it in again (thousands of page faults and
    several ms of system time per DefGoalNet forward); these buffers stay allocated instead.
    They are per thread (the services run one model per worker thread) and separate for
    inference mode (inference tensors cannot be written outside it). A name must not be in
    use twice at once; no buffer is returned to callers of the public API.

    Args:
        name: Buffer identity.
        shape: Wanted shape.
        dtype: Wanted dtype.

    Returns:
        A contiguous ``shape`` view of the buffer.
    """
    mode = "inference" if torch.is_inference_mode_enabled() else "no_grad"
    store = getattr(_WORKSPACE, mode, None)
    if store is None:
        store = {}
        setattr(_WORKSPACE, mode, store)
    numel = math.prod(shape)
    buffer = store.get((name, dtype))
    if buffer is None or buffer.numel() < numel:
        buffer = torch.empty(numel, dtype=dtype)
        store[(name, dtype)] = buffer
    return buffer[:numel].view(shape)


def _float64_parameters(module: nn.Module, *names: str) -> tuple[np.ndarray, ...]:
    """Float64 NumPy copies of ``module``'s parameters, cached until one of them changes.

    The cache is keyed on each tensor's identity and version counter (in-place updates
    such as optimiser steps or ``load_state_dict`` bump it).
    """
    tensors = tuple(getattr(module, name) for name in names)
    key = tuple((id(tensor), tensor._version) for tensor in tensors)
    cache = module.__dict__.get("_float64_cache")
    if cache is None or cache[0] != key:
        arrays = tuple(tensor.detach().numpy().astype(np.float64) for tensor in tensors)
        cache = (key, arrays, tensors)  # holding the tensors keeps their ids unique
        module.__dict__["_float64_cache"] = cache
    return cache[1]


def _owned_parameters(owners: Sequence[nn.Module]) -> list[torch.Tensor]:
    """The weight and bias tensors of ``owners`` (Linear and norm modules), read from their
    parameter dictionaries (cheaper than module attribute access on a per-call path)."""
    return [tensor for owner in owners for tensor in (owner._parameters["weight"], owner._parameters["bias"])]


def _linear_group_norm_relu(
    features: torch.Tensor, linear: nn.Linear, norm: nn.GroupNorm, out: torch.Tensor | None = None
) -> torch.Tensor:
    """``ReLU(GroupNorm(1, C)(Linear(features)))`` for one channels-first sample ``(C_in, L)``.

    Equals a :class:`~defgoal_sys.nets.layers.PointwiseMLP` block on ``features[None]`` to
    float rounding. The Linear output goes into ``out`` (if given) and the native
    ``group_norm`` follows (measured faster than any hand-made normalisation here), except
    for a scalar input (``C_in = 1``, the density net's first block): there the statistics
    of ``z = w u + b`` follow exactly from ``mean(u)`` and ``mean(u^2)``,
    ``mean(w m1 + b)`` and ``mean(w^2 m2 + 2 w b m1 + b^2) - mean^2`` (float64), and the
    normalisation is folded into the weights, so ``(C, L)`` is written once.

    Args:
        features: ``(C_in, L)`` float32 ``h`` (any strides).
        linear: The block's ``Linear(C_in, C)``.
        norm: The block's ``GroupNorm(1, C)``.
        out: Optional contiguous ``(C, L)`` float32 buffer for the Linear output.

    Returns:
        ``(C, L)`` rectified, normalised activations.
    """
    in_width, length = features.shape
    if out is None:
        out = features.new_empty(linear.out_features, length)
    if in_width != 1:
        hidden = torch.addmm(linear.bias.unsqueeze(-1), linear.weight, features, out=out)
        return F.group_norm(hidden.unsqueeze(0), 1, norm.weight, norm.bias, norm.eps)[0].relu_()
    weight, bias = _float64_parameters(linear, "weight", "bias")
    gamma, beta = _float64_parameters(norm, "weight", "bias")
    values = features.reshape(-1)
    first = float(values.sum()) / length
    second = float(torch.dot(values, values)) / length
    slope = weight[:, 0]
    mean = float((slope * first + bias).mean())
    mean_sq = float((slope * slope * second + 2.0 * slope * bias * first + bias * bias).mean())
    scale = gamma / math.sqrt(max(mean_sq - mean * mean, 0.0) + norm.eps)  # (C,)
    folded_weight = torch.from_numpy((weight * scale[:, None]).astype(np.float32))
    folded_bias = torch.from_numpy((scale * (bias - mean) + beta).astype(np.float32)).unsqueeze(-1)
    return torch.addmm(folded_bias, folded_weight, features, out=out).relu_()


@contextlib.contextmanager
def _layer_flag(module: nn.Module, name: str, value: bool) -> Iterator[None]:
    """Sets the boolean attribute ``name`` of every PointConv layer in ``module`` for the block."""
    layers = [m for m in module.modules() if isinstance(m, FastLayerInference)]
    previous = [getattr(layer, name) for layer in layers]
    for layer in layers:
        setattr(layer, name, value)
    try:
        yield
    finally:
        for layer, old in zip(layers, previous, strict=True):
            setattr(layer, name, old)


def reference_inference(module: nn.Module) -> contextlib.AbstractContextManager[None]:
    """Runs every PointConv layer inside ``module`` on the reference path for the block.

    The reference path is the batched implementation used for training (and, before the
    per-sample fast path existed, for inference); benchmarks and tests compare the two.

    Args:
        module: Any module (e.g. a :class:`~defgoal_sys.nets.defgoalnet.DefGoalNet`).
    """
    return _layer_flag(module, "fast_inference", False)


def native_kernels(module: nn.Module, enabled: bool) -> contextlib.AbstractContextManager[None]:
    """Turns the compiled kernels of the fast path on or off for every layer in ``module``.

    Args:
        module: Any module (e.g. a :class:`~defgoal_sys.nets.defgoalnet.DefGoalNet`).
        enabled: Whether layers may use :mod:`defgoal_sys.nets.native` (when available).
    """
    return _layer_flag(module, "use_native", enabled)


class FastLayerInference:
    """The inference path of a PointConv layer (mixed into
    :class:`~defgoal_sys.nets.pointconv.PointConvSetAbstraction`, whose attributes it uses)."""

    def _geometry_fast(
        self, xyz: torch.Tensor, sq_distances: torch.Tensor | None = None, distance_buffer: str | None = None
    ) -> tuple[LayerGeometry, torch.Tensor | None]:
        """:meth:`geometry` for no-grad CPU float32 inference, with the same grouping.

        Distances and densities come in blocks of rows (``pairwise_sq_distances(...,
        blocked=True)``, bit-identical, so the kNN sets are the same; with the compiled
        kernels the densities come from :func:`~defgoal_sys.nets.native.inverse_density`,
        equal to a few float32 ulp), FPS runs per cloud (the compiled
        :func:`~defgoal_sys.nets.native.farthest_point_sample`, the same indices as the NumPy
        loop, or else :func:`~defgoal_sys.ops.farthest_point_sample.farthest_point_sample`
        like the reference path), and the
        centroid rows and sub-matrix are gathered into reused buffers (:func:`_scratch`). The
        returned distance matrix is such a buffer, valid until the next fast-path layer of
        that size runs; the encoder only hands it to the next layer.

        Args:
            xyz: ``(B, N, 3)`` layer input coordinates.
            sq_distances: ``(B, N, N)`` squared distances of ``xyz`` if known, else ``None``.
            distance_buffer: The :func:`_scratch` name for a distance matrix computed here;
                ``None``: a buffer of its own (``sq_N``). :data:`_SHARED_BUFFER` only where no
                features step runs before the next layers' groupings have read it.

        Returns:
            As :meth:`geometry`.
        """
        with torch.no_grad():
            native_kernels_on = self.use_native and native.available()
            if self.config.group_all and not native_kernels_on:
                return self.geometry(xyz, sq_distances)
            xyz = xyz.detach()
            batch_size, num_points, _ = xyz.shape
            if native_kernels_on:
                if sq_distances is None:
                    sq_distances = _scratch(distance_buffer or f"sq_{num_points}", (batch_size, num_points, num_points))
                    centred = xyz - xyz.mean(dim=1, keepdim=True)
                    for item in range(batch_size):
                        native.sq_distances(centred[item], out=sq_distances[item])
                return self._geometry_native(xyz.contiguous(), sq_distances)
            if sq_distances is None:
                buffer = _scratch(distance_buffer or f"sq_{num_points}", (batch_size, num_points, num_points))
                sq_distances = pairwise_sq_distances(xyz, xyz, blocked=True, out=buffer)
            inverse_density = inverse_kernel_density(
                sq_distances, self.config.bandwidth, blocked=True,
                workspace=_scratch("density_block", (workspace_entries(*sq_distances.shape),)))
            centroid_index = None
            new_xyz, centroid_rows, next_sq = xyz, sq_distances, sq_distances
            npoint = self.config.npoint
            if npoint < num_points:
                centroid_index = farthest_point_sample(xyz, npoint)
                new_xyz = index_rows(xyz, centroid_index)
                centroid_rows = _scratch("centroid_rows", (batch_size, npoint, num_points))
                # Named by size: never the buffer of this layer's input (npoint < N).
                next_sq = _scratch(f"next_sq_{npoint}", (batch_size, npoint, npoint))
                for item in range(batch_size):
                    torch.index_select(sq_distances[item], 0, centroid_index[item], out=centroid_rows[item])
                    torch.index_select(centroid_rows[item], 1, centroid_index[item], out=next_sq[item])
            geometry = self._grouping(xyz, new_xyz, centroid_index, centroid_rows, inverse_density)
            return geometry, next_sq

    def _geometry_native(
        self, xyz: torch.Tensor, sq_distances: torch.Tensor
    ) -> tuple[LayerGeometry, torch.Tensor | None]:
        """:meth:`_geometry_fast` with the compiled kernels: one call per cloud (:meth:`_grouping_native`).

        Args:
            xyz: ``(B, N, 3)`` contiguous layer input coordinates.
            sq_distances: ``(B, N, N)`` their squared distances.

        Returns:
            As :meth:`_geometry_fast`.
        """
        batch_size, num_points, _ = xyz.shape
        centroid_rows, next_sq = self._grouping_buffers(batch_size, num_points)
        parts = [
            self._grouping_native(sq_distances[item], xyz[item], None if centroid_rows is None else centroid_rows[item],
                                  None if next_sq is None else next_sq[item])
            for item in range(batch_size)
        ]
        if self.config.group_all:
            new_xyz, relative, density = (torch.stack(column) for column in zip(*parts, strict=True))
            geometry = LayerGeometry(new_xyz=new_xyz, centroid_index=None, neighbour_index=None,
                                     relative_xyz=relative.unsqueeze(1),
                                     density_input=density.view(batch_size, 1, -1, 1))
            return geometry, None
        if batch_size == 1:
            centroid_index, new_xyz, neighbour_index, relative, density = (
                None if part is None else part.unsqueeze(0) for part in parts[0])
        else:
            centroid_index, new_xyz, neighbour_index, relative, density = (
                None if column[0] is None else torch.stack(column) for column in zip(*parts, strict=True))
        geometry = LayerGeometry(new_xyz=new_xyz, centroid_index=centroid_index, neighbour_index=neighbour_index,
                                 relative_xyz=relative, density_input=density.unsqueeze(-1))
        return geometry, sq_distances if next_sq is None else next_sq

    def _grouping_buffers(self, batch_size: int, num_points: int) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The :func:`_scratch` buffers of a sampling kNN layer's centroid rows ``(B, S, N)`` and
        centroid distances ``(B, S, S)``; ``(None, None)`` when every point is a centroid or for
        group-all."""
        npoint = self.config.npoint
        if self.config.group_all or npoint >= num_points:
            return None, None
        # Named by size: never the buffer of this layer's input (npoint < N).
        return (_scratch("centroid_rows", (batch_size, npoint, num_points)),
                _scratch(f"next_sq_{npoint}", (batch_size, npoint, npoint)))

    def _grouping_native(self, sq_distances: torch.Tensor, xyz: torch.Tensor, centroid_rows: torch.Tensor | None,
                         next_sq: torch.Tensor | None) -> tuple[torch.Tensor | None, ...]:
        """One cloud's grouping in one compiled call.

        :func:`~defgoal_sys.nets.native.layer_grouping` (densities, FPS, the centroid
        sub-matrices, kNN and group geometry; the same values as the separate kernels, bit
        for bit) or, for the group-all layer, :func:`~defgoal_sys.nets.native.group_all_grouping`.

        Args:
            sq_distances: ``(N, N)`` squared distances of ``xyz``.
            xyz: ``(N, 3)`` contiguous coordinates.
            centroid_rows: ``(S, N)`` buffer when ``S < N`` (:meth:`_grouping_buffers`), else ``None``.
            next_sq: ``(S, S)`` buffer when ``S < N``, else ``None``.

        Returns:
            The kernel's tuple: ``(centroid_index, new_xyz, neighbour_index, relative,
            density_input)``, or ``(new_xyz, relative, density_input)`` for group-all.
        """
        if self.config.group_all:
            return native.group_all_grouping(sq_distances, xyz, self.config.bandwidth)
        npoint = min(self.config.npoint, xyz.shape[0])  # more centroids than points: every point, in order
        return native.layer_grouping(sq_distances, xyz, npoint, self.config.k, self.config.bandwidth,
                                     centroid_rows=centroid_rows, next_sq=next_sq)

    def inference_path(self, tensor: torch.Tensor) -> str:
        """Which implementation a call of this layer on ``tensor`` takes (the one place that decides).

        Args:
            tensor: The call's coordinates or point input.

        Returns:
            ``"reference"`` (autograd on, not a CPU float32 tensor, or
            :func:`reference_inference`), ``"compiled"`` (the fast path with the kernels of
            :mod:`defgoal_sys.nets.native`: loaded, not turned off by :func:`native_kernels`)
            or ``"torch"`` (the fast path without them). Sizes the kernels do not take fall
            back to the torch code step by step (:meth:`_kernel_sizes_fit`).
        """
        if (not self.fast_inference or torch.is_grad_enabled() or tensor.device.type != "cpu"
                or tensor.dtype != torch.float32):
            return "reference"
        return "compiled" if self.use_native and native.available() else "torch"

    def _fast_geometry_applies(self, xyz: torch.Tensor) -> bool:
        """Whether :meth:`_geometry_fast` may replace :meth:`geometry` for this call."""
        return self.inference_path(xyz) != "reference"

    def _fast_path_applies(self, point_input: torch.Tensor, geometry: LayerGeometry) -> bool:
        """Whether :meth:`forward` may use :meth:`_forward_fast` for this call (one first-MLP width)."""
        return not len(self.mlp) and self.inference_path(point_input) != "reference"

    def _forward_fast(self, point_input: torch.Tensor, geometry: LayerGeometry) -> torch.Tensor:
        """Inference-only features of a layer, one cloud at a time (see the module docstring).

        The same function as the reference path (:meth:`_first_layer_affine` +
        :meth:`_combine_in_chunks` + ``aggregate``, or the group-all branch), reorganised for
        single samples: 2-D ``addmm``/``bmm`` instead of batched broadcasts, the first
        layer's GroupNorm statistics from a 3-channel gather instead of an ``(S, N)``
        incidence product with ``(N, C1)`` (:meth:`_first_layer_affine_one`), the density
        net's scalar-input block folded (:func:`_linear_group_norm_relu`), the combined
        ``(S, W, C1)`` tensor written chunk by chunk into one buffer and aggregated by a
        single ``addmm``, and every large temporary in a reused buffer (:func:`_scratch`).

        Args:
            point_input: ``(B, N, 3 + C_in)`` coordinates and features, float32, CPU.
            geometry: The layer's grouping.

        Returns:
            ``(B, S, C_out)`` features (equal to the reference path to float rounding).
        """
        one = self._features_fast_one if geometry.neighbour_index is not None else self._group_all_fast_one
        outputs = [one(point_input[item], geometry, item) for item in range(point_input.shape[0])]
        return torch.stack(outputs) if len(outputs) > 1 else outputs[0].unsqueeze(0)

    def _features_fast_one(
        self, point_input: torch.Tensor, geometry: LayerGeometry, item: int
    ) -> torch.Tensor:
        """:meth:`_forward_fast` for batch item ``item``: ``(N, 3 + C_in)`` -> ``(S, C_out)``."""
        index = geometry.neighbour_index[item]  # (S, K)
        num_centroids, group_size = index.shape
        length = num_centroids * group_size
        if self._native_applies(length):
            return self._features_native_one(point_input, geometry, item)
        # Weight net and density net, channels-first (C, L) with L = S K (s-major).
        weights = geometry.relative_xyz[item].reshape(length, 3).t()
        weight_blocks = zip(self.weight_net.linears, self.weight_net.norms, strict=True)
        for position, (linear, norm) in enumerate(weight_blocks):
            out = _scratch(f"weight_net_{position}", (linear.out_features, length))
            weights = _linear_group_norm_relu(weights, linear, norm, out)
        density = geometry.density_input[item].reshape(1, length)
        hidden = self.density_net.hidden
        for position, (linear, norm) in enumerate(zip(hidden.linears, hidden.norms, strict=True)):
            out = _scratch(f"density_net_{position}", (linear.out_features, length))
            density = _linear_group_norm_relu(density, linear, norm, out)
        final = self.density_net.out
        scale = torch.addmm(
            final.bias.unsqueeze(-1), final.weight, density, out=_scratch("density_scale", (1, length))
        ).sigmoid_()
        # (W, S, K) -> per-centroid (W, K) matrices, a strided view (no copy).
        weights = weights.mul_(scale).view(WEIGHT_NET_OUT, num_centroids, group_size).transpose(0, 1)
        scaled_points, centroid_shift = self._first_layer_affine_one(point_input, geometry.new_xyz[item], index)
        channels = scaled_points.shape[-1]
        combined = _scratch(_SHARED_BUFFER, (num_centroids, WEIGHT_NET_OUT, channels))
        chunk = max(1, _FAST_CHUNK_ENTRIES // (group_size * channels))
        buffer = _scratch("grouped", (min(chunk, num_centroids) * group_size, channels))
        for start in range(0, num_centroids, chunk):
            stop = min(start + chunk, num_centroids)
            grouped = buffer[: (stop - start) * group_size]
            torch.index_select(scaled_points, 0, index[start:stop].reshape(-1), out=grouped)
            grouped = grouped.view(stop - start, group_size, channels)
            grouped.add_(centroid_shift[start:stop].unsqueeze(1)).relu_()
            torch.bmm(weights[start:stop], grouped, out=combined[start:stop])  # (s, W, C)
        aggregate = self.aggregate
        result = linear_product(combined.view(num_centroids, -1), aggregate.linear.weight, aggregate.linear.bias)
        return F.relu_(aggregate.norm(result.unsqueeze(0))[0])

    def _native_applies(self, length: int) -> bool:
        """Whether the compiled kernels run this layer's features for ``length`` neighbours
        (on the fast path, :meth:`inference_path`)."""
        return self.use_native and native.available() and self._kernel_sizes_fit(length)

    def _kernel_sizes_fit(self, length: int) -> bool:
        """Whether the kernels take this layer's widths and ``length`` neighbours (multiples of
        :data:`~defgoal_sys.nets.native.LANES`, nets no wider than its maximum)."""
        return (
            length % native.LANES == 0
            and self.first_linear.out_features % native.LANES == 0
            and WEIGHT_NET_OUT == native.WEIGHT_OUT
            and max(WEIGHT_NET_HIDDEN + DENSITY_NET_HIDDEN) <= native.MAX_WIDTH
        )

    def _features_native_one(self, point_input: torch.Tensor, geometry: LayerGeometry, item: int) -> torch.Tensor:
        """:meth:`_features_fast_one` with the compiled kernels (same function, float rounding)."""
        index = geometry.neighbour_index[item]
        return self._features_native(point_input, geometry.new_xyz[item], index, geometry.relative_xyz[item],
                                     geometry.density_input[item])

    def _features_native(self, point_input: torch.Tensor, new_xyz: torch.Tensor, index: torch.Tensor,
                         relative: torch.Tensor, density: torch.Tensor) -> torch.Tensor:
        """A kNN layer's features of one cloud with the compiled kernels.

        Two steps: :func:`~defgoal_sys.nets.native.layer_features` in one call (the first
        Linear per input point, the weight and density nets, the first GroupNorm's statistics
        and the weighted sum over each group, without the ``(S K, C)`` gather), then the
        aggregate product (:func:`linear_product`) and
        :func:`~defgoal_sys.nets.native.aggregate_norm_relu`.

        Args:
            point_input: ``(N, 3 + C_in)`` coordinates and features.
            new_xyz: ``(S, 3)`` centroids.
            index: ``(S, K)`` neighbour indices.
            relative: ``(S, K, 3)`` (or ``(S K, 3)``) neighbour-minus-centroid coordinates.
            density: ``(S, K)`` (or any shape of ``S K`` entries) normalised inverse densities.

        Returns:
            ``(S, C_out)`` features.
        """
        num_centroids, group_size = index.shape
        length = num_centroids * group_size
        parameters = self._native_parameters()
        channels = parameters.channels
        combined = native.layer_features(
            parameters, point_input.contiguous(), new_xyz.contiguous(), index.contiguous(),
            relative.reshape(length, 3).contiguous(), density.reshape(length).contiguous(),
            points=_scratch("per_point", (point_input.shape[0], channels)),
            work=_scratch(_SHARED_BUFFER, (native.neighbour_weights_work_size(length),)),
            centre_work=_scratch("centre_terms", (2 * num_centroids * channels,)),
            weights=_scratch("native_weights", (length, WEIGHT_NET_OUT)),
            out=_scratch(_SHARED_BUFFER, (num_centroids, WEIGHT_NET_OUT, channels)),
        )
        aggregate = self.aggregate.linear
        result = linear_product(combined.view(num_centroids, -1), aggregate.weight, aggregate.bias)
        return native.aggregate_norm_relu(parameters, result)

    def _group_all_native(self, point_input: torch.Tensor, new_xyz: torch.Tensor, relative: torch.Tensor,
                          density: torch.Tensor) -> torch.Tensor:
        """The group-all layer's features of one cloud with the compiled kernels.

        Everything before the aggregate product is one
        :func:`~defgoal_sys.nets.native.group_all_features` call (as :meth:`_features_native`).

        Args:
            point_input: ``(N, 3 + C_in)`` coordinates and features.
            new_xyz: ``(1, 3)`` the points' mean.
            relative: ``(N, 3)`` coordinates relative to it.
            density: ``N`` normalised inverse densities (any shape).

        Returns:
            ``(1, C_out)`` features.
        """
        num_points = relative.shape[0]
        parameters = self._native_parameters()
        combined = native.group_all_features(
            parameters, point_input.contiguous(), new_xyz.contiguous(), relative.contiguous(),
            density.reshape(num_points).contiguous(),
            points=_scratch("per_point", (num_points, parameters.channels)),
            work=_scratch(_SHARED_BUFFER, (native.neighbour_weights_work_size(num_points),)),
            weights=_scratch("native_weights", (num_points, WEIGHT_NET_OUT)),
            out=_scratch("group_all_combined", (WEIGHT_NET_OUT, parameters.channels)),
        )
        aggregate = self.aggregate.linear
        result = torch.addmm(aggregate.bias, combined.view(1, -1), aggregate.weight.t())
        return native.aggregate_norm_relu(parameters, result)

    def _native_parameters(self) -> native.LayerParameters:
        """The layer's :class:`~defgoal_sys.nets.native.LayerParameters`, cached until a parameter changes.

        The block views the parameters' memory where it can, so in-place updates (optimiser
        steps, ``load_state_dict``) show without a rebuild; it is rebuilt when a parameter is
        replaced (identity), gets new memory (``.data`` assigned, ``.to(...)``: its address)
        or one it holds a copy of changes (version counter). The
        parameters are read from their modules' parameter dictionaries, which costs less per
        call than module attribute access.
        """
        cache = self.__dict__.get("_native_parameters_cache")
        if cache is not None:
            owners, tensors, addresses, copied, versions, parameters = cache
            if (all(map(operator.is_, _owned_parameters(owners), tensors))
                    and [tensor.data_ptr() for tensor in tensors] == addresses
                    and [tensor._version for tensor in copied] == versions):
                return parameters
        density_net = self.density_net
        owners = (*self.weight_net.linears, *self.weight_net.norms, *density_net.hidden.linears,
                  *density_net.hidden.norms, density_net.out, self.first_linear, self.first_norm, self.aggregate.norm)
        parameters = native.LayerParameters(
            (self.weight_net.linears, self.weight_net.norms), (density_net.hidden.linears, density_net.hidden.norms),
            density_net.out, self.first_linear, self.first_norm, self.aggregate.norm,
        )
        copied, tensors = parameters.copied, _owned_parameters(owners)
        self.__dict__["_native_parameters_cache"] = (
            owners, tensors, [tensor.data_ptr() for tensor in tensors], copied,
            [tensor._version for tensor in copied], parameters)
        return parameters

    def _group_all_fast_one(self, point_input: torch.Tensor, geometry: LayerGeometry, item: int) -> torch.Tensor:
        """:meth:`_forward_fast` of a group-all layer for batch item ``item``: ``(N, C_out)`` -> ``(1, C_out)``.

        The group is every point once, so the first layer's GroupNorm statistics are taken
        directly from the ``(N, C1)`` pre-activations (no closed form needed). With the
        compiled kernels, :meth:`_group_all_native`.
        """
        relative = geometry.relative_xyz[item, 0]  # (N, 3)
        if self._native_applies(relative.shape[0]):
            return self._group_all_native(point_input, geometry.new_xyz[item], relative,
                                          geometry.density_input[item, 0])
        weights = relative.t()
        for linear, norm in zip(self.weight_net.linears, self.weight_net.norms, strict=True):
            weights = _linear_group_norm_relu(weights, linear, norm)
        density = geometry.density_input[item, 0].reshape(1, -1)
        hidden = self.density_net.hidden
        for linear, norm in zip(hidden.linears, hidden.norms, strict=True):
            density = _linear_group_norm_relu(density, linear, norm)
        final = self.density_net.out
        weights = weights.mul_(torch.addmm(final.bias.unsqueeze(-1), final.weight, density).sigmoid_())  # (W, N)
        linear, norm = self.first_linear, self.first_norm
        centre_term = linear.bias - geometry.new_xyz[item] @ linear.weight[:, :3].t()  # (1, C1): b - W_xyz c
        grouped = linear_product(point_input, linear.weight, centre_term.view(-1))  # (N, C1) = W [x - c, f] + b
        grouped = F.layer_norm(grouped, grouped.shape, eps=norm.eps)
        grouped = torch.addcmul(norm.bias, grouped, norm.weight).relu_()
        combined = weights @ grouped  # (W, C1)
        aggregate = self.aggregate
        result = torch.addmm(aggregate.linear.bias, combined.view(1, -1), aggregate.linear.weight.t())
        return F.relu_(aggregate.norm(result.unsqueeze(0))[0])

    def _first_layer_affine_one(
        self, point_input: torch.Tensor, new_xyz: torch.Tensor, index: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_first_layer_affine` for one cloud, without the incidence matrix.

        With ``P = W [x, f] + b`` per point, ``Q_s = W_xyz c_s`` per centroid and
        ``G = W_xyz^T W_xyz`` (3 x 3), the GroupNorm sums over ``X = P[idx] - Q`` are
        ``sum X = n . rowsum(P) - K (sum_s c_s) . (sum_c W_xyz[c])`` and
        ``sum X^2 = n . |P|^2 - 2 sum_{s,k} c_s . Y_idx(s,k) + K sum_s c_s^T G c_s`` with
        ``Y = P W_xyz`` (``(N, 3)``) and ``n`` the neighbour counts (``bincount``): only
        three channels per neighbour are gathered. Float64 like the reference. (The compiled
        path, :func:`~defgoal_sys.nets.native.layer_features`, sums ``X`` and ``X^2``
        directly instead: ``S K C`` vectorised terms cost less there than the closed form.)

        Args:
            point_input: ``(N, 3 + C_in)`` coordinates and features.
            new_xyz: ``(S, 3)`` centroids.
            index: ``(S, K)`` neighbour indices.

        Returns:
            ``scaled_points (N, C1)`` and ``centroid_shift (S, C1)``.
        """
        linear, norm = self.first_linear, self.first_norm
        num_points = point_input.shape[0]
        num_centroids, group_size = index.shape
        channels = linear.out_features
        per_point = linear_product(
            point_input, linear.weight, linear.bias, out=_scratch("per_point", (num_points, channels))
        )  # (N, C) = P
        per_centroid = torch.mm(
            new_xyz, linear.weight[:, :3].t(), out=_scratch("per_centroid", (num_centroids, channels))
        )  # (S, C) = Q
        sum_x, sum_x2 = self._first_layer_sums(per_point, new_xyz, index)
        gamma, beta = _float64_parameters(norm, "weight", "bias")
        total = num_centroids * group_size * channels
        mean = sum_x / total
        scale = gamma / math.sqrt(max(sum_x2 / total - mean * mean, 0.0) + norm.eps)  # (C,)
        scale_32 = torch.from_numpy(scale.astype(np.float32))
        shift = torch.from_numpy((beta - scale * mean).astype(np.float32))  # (C,)
        centroid_shift = torch.addcmul(shift, per_centroid, scale_32, value=-1.0)  # (S, C)
        return per_point.mul_(scale_32), centroid_shift

    def _first_layer_sums(
        self, per_point: torch.Tensor, new_xyz: torch.Tensor, index: torch.Tensor
    ) -> tuple[float, float]:
        """The closed-form sums of :meth:`_first_layer_affine_one` (``sum X``, ``sum X^2``)."""
        num_points = per_point.shape[0]
        num_centroids, group_size = index.shape
        flat_index = index.reshape(-1)
        counts = torch.bincount(flat_index, minlength=num_points).numpy().astype(np.float64)  # (N,)
        projected = per_point @ self.first_linear.weight[:, :3]  # (N, 3) = Y
        projected_sums = projected.index_select(0, flat_index).view(num_centroids, group_size, 3).sum(1)
        row_sums = per_point.sum(-1).numpy().astype(np.float64)  # (N,)
        row_squares = torch.linalg.vecdot(per_point, per_point).numpy().astype(np.float64)  # (N,)
        # Small float64 algebra in NumPy (S x 3 and 3 x 3 terms).
        (weight,) = _float64_parameters(self.first_linear, "weight")
        xyz_weight = weight[:, :3]  # (C, 3)
        centroids = new_xyz.numpy().astype(np.float64)  # (S, 3)
        sum_x = counts @ row_sums - group_size * (centroids.sum(0) @ xyz_weight.sum(0))
        sum_x2 = (
            counts @ row_squares
            - 2.0 * float((centroids * projected_sums.numpy()).sum())
            + group_size * float(((centroids @ (xyz_weight.T @ xyz_weight)) * centroids).sum())
        )
        return float(sum_x), float(sum_x2)


class FastEncoderInference:
    """The inference path of a PointConv encoder (mixed into
    :class:`~defgoal_sys.nets.pointconv.PointConvEncoder`)."""

    def _groupings(self, xyz: torch.Tensor) -> list[LayerGeometry]:
        """:meth:`compute_geometries` (which callers may wrap; the encoder calls this)."""
        geometries = []
        sq_distances = None
        for layer in self.layers:
            if layer._fast_geometry_applies(xyz):
                # Only groupings run in this loop, so the distances may share a buffer with
                # the features steps' temporaries (see _SHARED_BUFFER).
                geometry, sq_distances = layer._geometry_fast(xyz, sq_distances, distance_buffer=_SHARED_BUFFER)
            else:
                geometry, sq_distances = layer.geometry(xyz, sq_distances)
            geometries.append(geometry)
            xyz = geometry.new_xyz
        return geometries

    def _one_native_applies(self, xyz: torch.Tensor, features: torch.Tensor | None) -> bool:
        """Whether :meth:`_forward_one_native` computes :meth:`forward` for these inputs."""
        if xyz.ndim != 3 or xyz.shape[0] != 1 or xyz.shape[2] != 3 or (features is None) != (self.in_channels == 0):
            return False
        num_points = xyz.shape[1]
        if features is not None and (features.shape != (1, num_points, self.in_channels)
                                     or features.dtype != torch.float32 or not features.is_cpu):
            return False  # forward_levels raises the error
        for layer in self.layers:
            if layer.inference_path(xyz) != "compiled" or len(layer.mlp):
                return False
            if layer.config.group_all:
                return layer._kernel_sizes_fit(num_points)
            if not 1 <= layer.config.k <= num_points:
                return False
            num_points = min(layer.config.npoint, num_points)
            if not layer._kernel_sizes_fit(num_points * layer.config.k):
                return False
        return False

    def _forward_one_native(self, xyz: torch.Tensor, features: torch.Tensor | None) -> torch.Tensor:
        """:meth:`forward` of one cloud with the compiled kernels (see :meth:`_one_native_applies`).

        Every grouping first (the distances in the shared buffer, as :meth:`_groupings`),
        then every layer's features; per layer one grouping call, one features call, the
        aggregate product and its norm.

        Args:
            xyz: ``(1, N, 3)`` float32 coordinates.
            features: ``(1, N, C_in)`` float32 features or ``None``.

        Returns:
            ``(1, C_last)`` global feature.
        """
        cloud = xyz[0].contiguous()
        num_points = cloud.shape[0]
        sq_distances = _scratch(_SHARED_BUFFER, (num_points, num_points))
        native.sq_distances(cloud - cloud.mean(dim=0), out=sq_distances)
        groupings = []
        points = cloud
        for layer in self.layers:
            centroid_rows, next_sq = layer._grouping_buffers(1, points.shape[0])
            groupings.append(layer._grouping_native(
                sq_distances, points, None if centroid_rows is None else centroid_rows[0],
                None if next_sq is None else next_sq[0]))
            if layer.config.group_all:
                break
            points = groupings[-1][1]
            if next_sq is not None:
                sq_distances = next_sq[0]
        extra = cloud if features is None else torch.cat([cloud, features[0]], dim=-1)
        point_input = torch.cat([cloud, extra], dim=-1)  # [x_j, x_j, extra_j] (see the class docstring)
        *knn_layers, group_all = self.layers  # validate_encoder_layers: only the last is group-all
        for layer, (_, new_xyz, index, relative, density) in zip(knn_layers, groupings, strict=False):
            features_out = layer._features_native(point_input, new_xyz, index, relative, density)
            point_input = torch.cat([new_xyz, features_out], dim=-1)
        return group_all._group_all_native(point_input, *groupings[-1])
