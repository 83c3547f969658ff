"""Chamfer distance between batched point clouds, in the DefGoalNet paper's form.

For clouds ``a`` (``N`` points) and ``b`` (``M`` points)::

    sum_sq_m2 = sum_i min_j |a_i - b_j|^2 + sum_j min_i |a_i - b_j|^2        [m^2]
    mean_nn_m = 0.5 * (mean_i min_j |a_i - b_j| + mean_j min_i |a_i - b_j|)   [m]

``sum_sq_m2`` is the paper's training/evaluation Chamfer (a *sum*, so it grows with the
number of points); ``mean_nn_m`` is the human-facing mean nearest-neighbour distance
(report it in mm as ``1000 * mean_nn_m``).

Implementation: nearest neighbours in both directions come from one ``(B, N, M)`` squared
distance matrix per chunk of ``a`` (matmul expansion on mean-centred coordinates, no
gradient, row and column ``argmin``); the nearest-neighbour distances are then recomputed
exactly from coordinate differences, which carries the gradient to both clouds. The
nearest neighbour is locally constant almost everywhere, so this is the gradient of the
Chamfer distance. Distances of coincident pairs have gradient 0 in ``mean_nn_m`` (no NaN).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from defgoal_sys.ops._tensor_utils import centred_sq_distance_chunks, gather_points, safe_sqrt
from defgoal_sys.ops.errors import check_points, check_same_device_dtype

# Largest number of (B, chunk, M) distance entries materialised at once (128 MiB float32).
_MAX_DISTANCE_ENTRIES = 1 << 25


class ChamferDistance(NamedTuple):
    """Chamfer distance of a batch of cloud pairs (see module docstring for formulas).

    Attributes:
        sum_sq_m2: ``(B,)`` sum over both directions of squared nearest-neighbour
            distances, m^2 for inputs in metres (the paper's Chamfer).
        mean_nn_m: ``(B,)`` mean nearest-neighbour Euclidean distance averaged over both
            directions, metres.
    """

    sum_sq_m2: torch.Tensor
    mean_nn_m: torch.Tensor


def chamfer_distance(a: torch.Tensor, b: torch.Tensor) -> ChamferDistance:
    """Computes the Chamfer distance between ``a`` and ``b`` per batch item.

    Args:
        a: ``(B, N, 3)`` float tensor, metres.
        b: ``(B, M, 3)`` float tensor, metres; same ``B``, dtype and device (``M`` may
            differ from ``N``).

    Returns:
        :class:`ChamferDistance` with ``sum_sq_m2 (B,)`` in m^2 and ``mean_nn_m (B,)`` in
        metres, both differentiable w.r.t. ``a`` and ``b``.

    Raises:
        PointCloudError: On invalid clouds (shape, dtype, NaN/inf, empty, batch size,
            dtype/device mismatch).
    """
    check_points(a, "a")
    check_points(b, "b", expected_batch_size=a.shape[0])
    check_same_device_dtype(a, "a", b, "b")
    with torch.no_grad():
        nn_of_a, nn_of_b = _nearest_both_ways(a.detach(), b.detach())
    sq_a_to_b = (a - gather_points(b, nn_of_a.unsqueeze(-1)).squeeze(2)).square().sum(-1)  # (B, N)
    sq_b_to_a = (b - gather_points(a, nn_of_b.unsqueeze(-1)).squeeze(2)).square().sum(-1)  # (B, M)
    sum_sq = sq_a_to_b.sum(dim=1) + sq_b_to_a.sum(dim=1)
    mean_nn = 0.5 * (safe_sqrt(sq_a_to_b).mean(dim=1) + safe_sqrt(sq_b_to_a).mean(dim=1))
    return ChamferDistance(sum_sq_m2=sum_sq, mean_nn_m=mean_nn)


def mean_nn_distance_m(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two NumPy clouds (NumPy front-end).

    ``chamfer_distance(a[None], b[None]).mean_nn_m`` computed in float32, as a float; the
    servo controllers compare it with thresholds in metres.

    Args:
        a: ``(N, 3)`` float array, metres (converted to float32).
        b: ``(M, 3)`` float array, metres (converted to float32).

    Returns:
        The mean nearest-neighbour distance averaged over both directions, metres.

    Raises:
        PointCloudError: On invalid clouds (shape, NaN/inf, empty).
    """
    result = chamfer_distance(  # torch.tensor copies: read-only record arrays are fine
        torch.tensor(np.asarray(a, np.float32))[None],
        torch.tensor(np.asarray(b, np.float32))[None],
    )
    return float(result.mean_nn_m[0])


def _nearest_both_ways(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-neighbour indices ``a -> b`` and ``b -> a`` from shared distance chunks.

    Args:
        a: ``(B, N, 3)`` detached tensor.
        b: ``(B, M, 3)`` detached tensor.

    Returns:
        ``(nn_of_a (B, N), nn_of_b (B, M))`` int64: index into ``b`` of each ``a`` point's
        nearest neighbour, and index into ``a`` of each ``b`` point's.
    """
    nn_of_a_pieces = []
    best_sq_of_b = None
    nn_of_b = None
    for start, sq in centred_sq_distance_chunks(a, b, _MAX_DISTANCE_ENTRIES):  # (B, chunk, M)
        nn_of_a_pieces.append(sq.argmin(dim=2))
        chunk_best, chunk_arg = sq.min(dim=1)  # (B, M)
        chunk_arg = chunk_arg + start
        if best_sq_of_b is None:
            best_sq_of_b, nn_of_b = chunk_best, chunk_arg
        else:
            better = chunk_best < best_sq_of_b
            best_sq_of_b = torch.where(better, chunk_best, best_sq_of_b)
            nn_of_b = torch.where(better, chunk_arg, nn_of_b)
    nn_of_a = nn_of_a_pieces[0] if len(nn_of_a_pieces) == 1 else torch.cat(nn_of_a_pieces, dim=1)
    return nn_of_a, nn_of_b
