"""K nearest neighbours between batched point clouds, and gathering of neighbour features.

:func:`knn_points` finds neighbours in two stages.

1. Selection, without gradient: squared distances from the expansion
   ``|q|^2 + |p|^2 - 2 q.p`` (one batched matmul per chunk of queries) after subtracting
   the mean of ``points`` from both clouds, which keeps float32 cancellation error near
   ``1e-7 * extent^2`` instead of ``1e-7 * |position|^2`` for clouds far from the origin;
   then the ``k`` smallest (``numpy.argpartition`` on CPU, ``topk`` elsewhere).
2. Exact distances, with gradient: the selected neighbours are gathered and
   ``sum((q - p)^2)`` is recomputed from coordinate differences, then the ``k``
   candidates are sorted by that exact value (exact ties: lower index first).

Gradients flow to both ``query`` and ``points``. Candidates whose distances tie to within
float rounding may be chosen or ordered either way.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from defgoal_sys.ops._tensor_utils import centred_sq_distance_chunks, gather_points
from defgoal_sys.ops.errors import (
    PointCloudError,
    check_count,
    check_points,
    check_same_device_dtype,
)

# Largest number of (B, chunk, N) distance entries materialised at once (128 MiB float32).
_MAX_DISTANCE_ENTRIES = 1 << 25


class KnnResult(NamedTuple):
    """Result of :func:`knn_points`; unpacks as ``sq_dists, idx``.

    Attributes:
        sq_dists: ``(B, M, k)`` squared Euclidean distances (m^2 for inputs in metres),
            ascending along the last dimension; differentiable w.r.t. both clouds.
        idx: ``(B, M, k)`` int64 indices into the ``N`` points of ``points``.
    """

    sq_dists: torch.Tensor
    idx: torch.Tensor


def knn_points(query: torch.Tensor, points: torch.Tensor, k: int) -> KnnResult:
    """Finds the ``k`` nearest ``points`` of every query point.

    Args:
        query: ``(B, M, 3)`` float tensor, metres.
        points: ``(B, N, 3)`` float tensor, metres; same dtype, device and ``B`` as
            ``query``.
        k: Neighbours per query point, ``1 <= k <= N``.

    Returns:
        :class:`KnnResult` ``(sq_dists (B, M, k) in m^2, ascending; idx (B, M, k) int64)``.
        ``sq_dists[b, m, j] == |query[b, m] - points[b, idx[b, m, j]]|^2``.

    Raises:
        PointCloudError: On invalid clouds (shape, dtype, non-finite, empty, batch,
            device/dtype mismatch) or ``k`` outside ``[1, N]``.
    """
    check_points(query, "query")
    check_points(points, "points", expected_batch_size=query.shape[0])
    check_same_device_dtype(query, "query", points, "points")
    check_count(k, "k", minimum=1, maximum=points.shape[1], maximum_name="N (points per cloud)")
    with torch.no_grad():
        # Ascending index order first, so the stable sort below breaks exact ties by index.
        candidate_idx = (
            _select_neighbours(query.detach(), points.detach(), int(k)).sort(dim=-1).values
        )
    neighbours = gather_points(points, candidate_idx)  # (B, M, k, 3)
    exact_sq = (query.unsqueeze(2) - neighbours).square().sum(dim=-1)
    sq_dists, order = exact_sq.sort(dim=-1, stable=True)
    return KnnResult(sq_dists=sq_dists, idx=candidate_idx.gather(-1, order))


def knn_gather(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gathers per-point features at neighbour indices.

    Args:
        features: ``(B, N, C)`` tensor (any dtype; e.g. coordinates in metres or learned
            features), ``C >= 1``.
        idx: ``(B, M, k)`` int64 tensor of indices into ``N`` (e.g. from
            :func:`knn_points`), same ``B`` and device as ``features``.

    Returns:
        ``(B, M, k, C)`` tensor with ``out[b, m, j] = features[b, idx[b, m, j]]``;
        differentiable w.r.t. ``features``.

    Raises:
        PointCloudError: On wrong ndim, empty dimensions, non-int64 ``idx``, mismatched
            batch size or device, or indices outside ``[0, N)``.
    """
    if not isinstance(features, torch.Tensor) or features.ndim != 3:
        got = (
            tuple(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        )
        raise PointCloudError(f"features: expected a tensor of shape (B, N, C), got {got}")
    if not isinstance(idx, torch.Tensor) or idx.ndim != 3:
        got = tuple(idx.shape) if isinstance(idx, torch.Tensor) else type(idx).__name__
        raise PointCloudError(f"idx: expected a tensor of shape (B, M, k), got {got}")
    if idx.dtype != torch.long:
        raise PointCloudError(f"idx: expected dtype torch.int64, got {idx.dtype}")
    if min(features.shape) == 0:
        raise PointCloudError(
            f"features: expected non-empty (B, N, C), got {tuple(features.shape)}"
        )
    if idx.shape[0] != features.shape[0]:
        raise PointCloudError(
            f"idx: expected batch size B = {features.shape[0]} (matching features), got "
            f"{idx.shape[0]}"
        )
    if idx.device != features.device:
        raise PointCloudError(f"idx: expected device {features.device}, got {idx.device}")
    if idx.numel() > 0:
        low, high = int(idx.min()), int(idx.max())
        if low < 0 or high >= features.shape[1]:
            raise PointCloudError(
                f"idx: expected indices in [0, {features.shape[1]}) (N of features), got "
                f"range [{low}, {high}]"
            )
    return gather_points(features, idx)


def smallest_k_indices(values: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` smallest entries along the last dimension, in no set order.

    The selection step of every kNN here (:func:`knn_points`, the PointConv layers'
    groups). CPU tensors use ``numpy.argpartition`` (introselect; measured ~2-3x faster
    than ``torch.topk`` at B=8, M=N=512, k=32 on one thread, and ~2x for the encoder's
    ``(512, 512)`` and ``(128, 512)`` selections); other devices use ``torch.topk``.
    ``k == N`` gives ``0..N-1`` in order. Deterministic for a given input; entries tied
    at the ``k``-th value may be chosen either way. No gradient flows.

    Args:
        values: ``(..., N)`` float tensor, e.g. squared distances in m^2 (no NaN),
            ``N >= 1``.
        k: Entries to select, ``1 <= k <= N``.

    Returns:
        ``(..., k)`` int64 indices into ``N`` on ``values.device``.

    Raises:
        PointCloudError: If ``values`` has no dimension or ``k`` is out of range.
    """
    if values.ndim == 0:
        raise PointCloudError("values: expected a tensor of shape (..., N), got a scalar")
    size = values.shape[-1]
    check_count(k, "k", minimum=1, maximum=size, maximum_name="N (last dimension)")
    if k == size:
        return torch.arange(size, device=values.device).expand(values.shape).contiguous()
    if values.device.type != "cpu":
        return values.topk(k, dim=-1, largest=False, sorted=False).indices
    order = np.argpartition(values.detach().numpy(), k - 1, axis=-1)[..., :k]
    return torch.from_numpy(np.ascontiguousarray(order, dtype=np.int64))


def _select_neighbours(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` nearest points per query, chunked over queries.

    Args:
        query: ``(B, M, 3)`` detached tensor, metres.
        points: ``(B, N, 3)`` detached tensor, metres.
        k: Number of neighbours.

    Returns:
        ``(B, M, k)`` int64 indices of the ``k`` smallest approximate distances, in no
        particular order.
    """
    pieces = [
        smallest_k_indices(sq, k)
        for _start, sq in centred_sq_distance_chunks(query, points, _MAX_DISTANCE_ENTRIES)
    ]
    return pieces[0] if len(pieces) == 1 else torch.cat(pieces, dim=1)
