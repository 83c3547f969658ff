"""Naive reference implementations of the point-cloud ops, for tests and benchmarks.

Written for obviousness, not speed: plain loops, dense broadcasting over all pairs, and
brute force or a generic LP solver for the EMD. They share no code with the fast ops.
Units follow the ops: coordinates in metres, squared distances in m^2.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from scipy.optimize import linprog


def farthest_point_sample_naive(points: np.ndarray, k: int, start_index: int = 0) -> np.ndarray:
    """Farthest point sampling of one cloud by the textbook loop, in float64.

    Args:
        points: ``(N, 3)`` array, metres.
        k: Number of samples, ``1 <= k <= N``.
        start_index: First sample.

    Returns:
        ``(k,)`` int64 indices in selection order (ties: lowest index not yet chosen).
    """
    coords = np.asarray(points, dtype=np.float64)
    nearest_sq = np.full(coords.shape[0], np.inf)
    chosen = [int(start_index)]
    while len(chosen) < k:
        newest = coords[chosen[-1]]
        nearest_sq = np.minimum(nearest_sq, ((coords - newest) ** 2).sum(axis=1))
        candidates = np.where(np.isin(np.arange(len(coords)), chosen), -np.inf, nearest_sq)
        chosen.append(int(np.argmax(candidates)))
    return np.asarray(chosen, dtype=np.int64)


def farthest_point_sample_naive_batched(
    points: np.ndarray, k: int, start_index: int = 0
) -> np.ndarray:
    """:func:`farthest_point_sample_naive` over a batch, one cloud at a time.

    Args:
        points: ``(B, N, 3)`` array, metres.
        k: Samples per cloud.
        start_index: First sample of every cloud.

    Returns:
        ``(B, k)`` int64 indices.
    """
    return np.stack([farthest_point_sample_naive(cloud, k, start_index) for cloud in points])


def min_sq_distance_to_set(points: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    """Squared distance of every point to its nearest chosen point, by full matrix.

    Args:
        points: ``(N, 3)`` array, metres.
        chosen: ``(S,)`` int indices into ``N``, ``S >= 1``.

    Returns:
        ``(N,)`` float64 squared distances, m^2.
    """
    coords = np.asarray(points, dtype=np.float64)
    diffs = coords[:, None, :] - coords[None, np.asarray(chosen), :]
    return (diffs**2).sum(axis=-1).min(axis=1)


def pairwise_sq_distances_dense(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """All squared distances by explicit broadcasting of coordinate differences.

    Args:
        a: ``(B, N, 3)`` tensor, metres.
        b: ``(B, M, 3)`` tensor, metres.

    Returns:
        ``(B, N, M)`` squared distances, m^2 (differentiable).
    """
    return ((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(dim=-1)


def inverse_kernel_density_naive(points: np.ndarray, bandwidth: float) -> np.ndarray:
    """Inverse Gaussian kernel density of every point by a double loop, in float64.

    Args:
        points: ``(N, 3)`` coordinates.
        bandwidth: Kernel bandwidth ``h`` (units of the coordinates).

    Returns:
        ``(N,)`` values ``1 / mean_j exp(-|x_i - x_j|^2 / (2 h^2))`` (no clamp).
    """
    points = np.asarray(points, dtype=np.float64)
    result = np.empty(len(points))
    for i, point in enumerate(points):
        total = 0.0
        for other in points:
            total += math.exp(-float(np.sum((point - other) ** 2)) / (2.0 * bandwidth * bandwidth))
        result[i] = len(points) / total
    return result


def smallest_k_indices_naive(values: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the ``k`` smallest entries along the last dimension, by a full stable sort.

    Args:
        values: ``(..., N)`` tensor (e.g. squared distances, m^2).
        k: Entries to select, ``1 <= k <= N``.

    Returns:
        ``(..., k)`` int64 indices in ascending order of value (ties: lower index first).
    """
    return torch.sort(values, dim=-1, stable=True).indices[..., :k]


def knn_points_naive(
    query: torch.Tensor, points: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """k nearest neighbours by a dense distance matrix and a full stable sort.

    Args:
        query: ``(B, M, 3)`` tensor, metres.
        points: ``(B, N, 3)`` tensor, metres.
        k: Neighbours per query.

    Returns:
        ``(sq_dists (B, M, k) m^2 ascending, idx (B, M, k) int64)``; differentiable.
    """
    sq = pairwise_sq_distances_dense(query, points)
    sorted_sq, order = torch.sort(sq, dim=-1, stable=True)
    return sorted_sq[..., :k], order[..., :k]


def chamfer_distance_naive(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Chamfer distance from the dense distance matrix (paper form and mean NN distance).

    Args:
        a: ``(B, N, 3)`` tensor, metres.
        b: ``(B, M, 3)`` tensor, metres.

    Returns:
        ``(sum_sq_m2 (B,), mean_nn_m (B,))``: sum over both directions of squared nearest
        distances in m^2, and the two directions' mean nearest distances averaged, in m.
        Differentiable (the square root is not guarded at 0).
    """
    sq = pairwise_sq_distances_dense(a, b)
    a_to_b = sq.min(dim=2).values  # (B, N)
    b_to_a = sq.min(dim=1).values  # (B, M)
    sum_sq = a_to_b.sum(dim=1) + b_to_a.sum(dim=1)
    mean_nn = 0.5 * (a_to_b.sqrt().mean(dim=1) + b_to_a.sqrt().mean(dim=1))
    return sum_sq, mean_nn


def earth_movers_distance_bruteforce(a: np.ndarray, b: np.ndarray) -> tuple[float, tuple[int, ...]]:
    """Exact EMD by trying every permutation (only for ``N <= 8``).

    Args:
        a: ``(N, 3)`` array, metres.
        b: ``(N, 3)`` array, metres.

    Returns:
        ``(emd_m, best_permutation)``: minimum over permutations ``s`` of
        ``mean_i |a_i - b_s(i)|`` in metres, and one minimising ``s``.
    """
    num_points = len(a)
    if num_points > 8:
        raise ValueError(f"a: expected N <= 8 for brute force, got {num_points}")
    dist = np.sqrt(
        ((np.asarray(a, np.float64)[:, None] - np.asarray(b, np.float64)[None]) ** 2).sum(-1)
    )
    best_value, best_perm = math.inf, tuple(range(num_points))
    for perm in itertools.permutations(range(num_points)):
        value = sum(dist[i, perm[i]] for i in range(num_points)) / num_points
        if value < best_value:
            best_value, best_perm = value, perm
    return best_value, best_perm


def earth_movers_distance_linprog(a: np.ndarray, b: np.ndarray) -> float:
    """Exact EMD as the optimal-transport linear program (HiGHS), for ``N <= 64``.

    Solves ``min sum_ij P_ij |a_i - b_j|`` s.t. ``P >= 0``, row sums ``1/N``, column sums
    ``1/N``: a different formulation and solver from the assignment used by the op.

    Args:
        a: ``(N, 3)`` array, metres.
        b: ``(N, 3)`` array, metres.

    Returns:
        The EMD in metres.
    """
    num_points = len(a)
    if num_points > 64:
        raise ValueError(f"a: expected N <= 64 for the dense LP, got {num_points}")
    dist = np.sqrt(
        ((np.asarray(a, np.float64)[:, None] - np.asarray(b, np.float64)[None]) ** 2).sum(-1)
    )
    rows = np.kron(np.eye(num_points), np.ones((1, num_points)))  # sum_j P_ij
    cols = np.kron(np.ones((1, num_points)), np.eye(num_points))  # sum_i P_ij
    equality = np.vstack([rows, cols])
    target = np.full(2 * num_points, 1.0 / num_points)
    result = linprog(dist.ravel(), A_eq=equality, b_eq=target, bounds=(0, None), method="highs")
    if not result.success:
        raise RuntimeError(f"linprog failed: {result.message}")
    return float(result.fun)
