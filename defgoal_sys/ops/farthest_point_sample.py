"""Farthest point sampling (FPS): greedy max-min subsampling of point clouds.

Starting from ``start_index``, each next sample is the point whose squared Euclidean
distance (m^2) to the nearest already-chosen sample is largest, and an index is never
chosen twice (so clouds with repeated points still give ``k`` distinct indices). The
result is a set of indices into ``N``; no gradient flows through it.

Two front-ends, :func:`farthest_point_sample` for ``(B, N, 3)`` torch tensors (used inside
networks) and :func:`farthest_point_sample_numpy` for one ``(N, 3)`` array (data
preparation), share three kernels, picked by measured speed (``bench/ops.py``, one
thread):

* compiled vanilla FPS, ``fpsample.fps_sampling``, one cloud at a time: used for float32
  input with ``B * N < 16384`` points in total, where its per-point cost is low and a
  Python-level loop's per-step overhead dominates (e.g. B=8, 512 -> 128). If a cloud has
  fewer distinct points than ``k``, fpsample repeats indices; that cloud is then redone
  by the NumPy loop.
* a batched NumPy loop over ``k`` with preallocated buffers: CPU input otherwise
  (float64, or ``B * N >= 16384``). For B=8, 5000 -> 512 it took ~25-30 ms against ~55-85
  ms for fpsample cloud by cloud and ~80 ms for the torch loop on CPU; for one cloud of
  100k points 72 vs 139 ms for fpsample.
* the same loop in torch for accelerator tensors, which stays on the device without host
  synchronisation.

fpsample's bucket/KD-tree variants (~10-14 ms for B=8, 5000 -> 512) are exact FPS too but,
in fpsample 1.0.2, interpret ``start_idx`` in their internal tree order, so the first
sample is not ``start_index``; the fixed-start front-ends do not use them.
:func:`farthest_point_sample_any_start` does: exact FPS from a start point the kernel
picks (deterministic for a given cloud), for callers to whom the start does not matter,
such as a depth sensor's downsampling (~10x faster for 3,640 -> 2,048 points).

All kernels are deterministic and compute ``dx^2 + dy^2 + dz^2`` in float32 for float32
(and float16/bfloat16, promoted) input, or float64 for float64 input, so they agree except
where candidate distances tie exactly or to within rounding: the loops take the lowest
such index, fpsample may take another (both are valid farthest points).
"""

from __future__ import annotations

import fpsample
import numpy as np
import torch

from defgoal_sys.ops.errors import check_count, check_points

# Below this many points per call (B * N), float32 clouds go through fpsample cloud by
# cloud; above it the batched NumPy loop is faster (measured crossover ~16k-20k).
_FPSAMPLE_MAX_TOTAL_POINTS = 16384


def farthest_point_sample(points: torch.Tensor, k: int, *, start_index: int = 0) -> torch.Tensor:
    """Selects ``k`` points per cloud by farthest point sampling.

    Args:
        points: ``(B, N, 3)`` float tensor of coordinates (metres; any consistent unit
            works, the result is scale-invariant).
        k: Number of samples per cloud, ``1 <= k <= N``.
        start_index: Index in ``[0, N)`` of the first sample of every cloud.

    Returns:
        ``(B, k)`` int64 tensor on ``points.device``: pairwise distinct indices into
        ``N`` in selection order, ``result[:, 0] == start_index``.

    Raises:
        PointCloudError: If ``points`` is not a valid ``(B, N, 3)`` float cloud, or ``k``
            or ``start_index`` is out of range.
    """
    check_points(points, "points")
    num_points = points.shape[1]
    check_count(k, "k", minimum=1, maximum=num_points, maximum_name="N (points per cloud)")
    check_count(start_index, "start_index", minimum=0, maximum=num_points - 1, maximum_name="N - 1")
    with torch.no_grad():
        coords = points.detach()
        if coords.dtype in (torch.float16, torch.bfloat16):
            coords = coords.float()
        if coords.device.type == "cpu":
            return torch.from_numpy(_fps_cpu(coords.numpy(), int(k), int(start_index)))
        return _fps_batched_torch(coords, int(k), int(start_index))


def farthest_point_sample_numpy(points: np.ndarray, k: int, *, start_index: int = 0) -> np.ndarray:
    """Selects ``k`` points of one cloud by farthest point sampling (NumPy front-end).

    Args:
        points: ``(N, 3)`` float32 or float64 array of coordinates in metres (distances
            are computed in this precision).
        k: Number of samples, ``1 <= k <= N``.
        start_index: Index in ``[0, N)`` of the first sample.

    Returns:
        ``(k,)`` int64 array of pairwise distinct indices into ``N`` in selection order,
        ``result[0] == start_index``.

    Raises:
        PointCloudError: If ``points`` is not a valid ``(N, 3)`` float array, or ``k`` or
            ``start_index`` is out of range.
    """
    check_points(points, "points", expected_batched=False)
    num_points = points.shape[0]
    check_count(k, "k", minimum=1, maximum=num_points, maximum_name="N (number of points)")
    check_count(start_index, "start_index", minimum=0, maximum=num_points - 1, maximum_name="N - 1")
    return _fps_cpu(points[None], int(k), int(start_index))[0]


# Height of the KD-line tree of fpsample's bucket FPS (measured fastest at 3-5 for
# 2k-4k points; 9 is several times slower).
_BUCKET_TREE_HEIGHT = 5


def farthest_point_sample_any_start(points: np.ndarray, k: int) -> np.ndarray:
    """Farthest point sampling of one cloud from a start point the kernel picks.

    Exact FPS (each next sample is the point farthest from those chosen, in selection
    order) starting at ``result[0]``, which is deterministic for a given cloud but not
    chosen by the caller: for float32 input fpsample's bucket KD-line FPS picks it (about
    10x faster than :func:`farthest_point_sample_numpy` for thousands of points). The
    result equals ``farthest_point_sample_numpy(points, k, start_index=result[0])`` up to
    exact distance ties. Clouds with fewer than ``k`` distinct points (where the bucket
    kernel repeats indices) and float64 clouds take the fixed-start path from index 0.

    Args:
        points: ``(N, 3)`` float32 or float64 array of coordinates in metres.
        k: Number of samples, ``1 <= k <= N``.

    Returns:
        ``(k,)`` int64 array of pairwise distinct indices into ``N`` in selection order.

    Raises:
        PointCloudError: If ``points`` is not a valid ``(N, 3)`` float array, or ``k`` is
            out of range.
    """
    check_points(points, "points", expected_batched=False)
    num_points = points.shape[0]
    check_count(k, "k", minimum=1, maximum=num_points, maximum_name="N (number of points)")
    if points.dtype == np.float32 and k < num_points:
        chosen = np.asarray(fpsample.bucket_fps_kdline_sampling(
            np.ascontiguousarray(points), int(k), _BUCKET_TREE_HEIGHT, start_idx=0), dtype=np.int64)
        if len(np.unique(chosen)) == k:
            return chosen
    return _fps_cpu(points[None], int(k), 0)[0]


def _fps_cpu(points: np.ndarray, k: int, start_index: int) -> np.ndarray:
    """Chooses the fastest CPU kernel (see module docstring) and runs it.

    Args:
        points: ``(B, N, 3)`` float32/float64 array (validated).
        k: Number of samples (validated).
        start_index: First sample index (validated).

    Returns:
        ``(B, k)`` int64 indices, distinct within each row.
    """
    batch_size, num_points, _ = points.shape
    if points.dtype != np.float32 or batch_size * num_points >= _FPSAMPLE_MAX_TOTAL_POINTS:
        return _fps_batched_numpy(points, k, start_index)
    indices = np.empty((batch_size, k), dtype=np.int64)
    for item, cloud in enumerate(points):
        chosen = fpsample.fps_sampling(np.ascontiguousarray(cloud), k, start_idx=start_index)
        if len(np.unique(chosen)) != k:  # fewer than k distinct points: fpsample repeats
            chosen = _fps_batched_numpy(cloud[None], k, start_index)[0]
        indices[item] = chosen
    return indices


def _fps_batched_numpy(points: np.ndarray, k: int, start_index: int) -> np.ndarray:
    """Batched FPS loop in NumPy with preallocated buffers.

    Args:
        points: ``(B, N, 3)`` float32/float64 array (validated).
        k: Number of samples (validated).
        start_index: First sample index (validated).

    Returns:
        ``(B, k)`` int64 indices.
    """
    batch_size, num_points, _ = points.shape
    coords_t = np.ascontiguousarray(points.transpose(0, 2, 1))  # (B, 3, N)
    xs, ys, zs = coords_t[:, 0], coords_t[:, 1], coords_t[:, 2]
    min_sq_dist = np.full((batch_size, num_points), np.inf, dtype=points.dtype)
    sq_dist = np.empty_like(min_sq_dist)
    scratch = np.empty_like(min_sq_dist)
    indices = np.empty((batch_size, k), dtype=np.int64)
    batch_range = np.arange(batch_size)
    current = np.full(batch_size, start_index, dtype=np.int64)
    for step in range(k):
        indices[:, step] = current
        if step == k - 1:
            break
        centre = coords_t[batch_range, :, current]  # (B, 3)
        np.subtract(xs, centre[:, 0:1], out=sq_dist)
        np.multiply(sq_dist, sq_dist, out=sq_dist)
        for axis_coords, axis in ((ys, 1), (zs, 2)):
            np.subtract(axis_coords, centre[:, axis : axis + 1], out=scratch)
            np.multiply(scratch, scratch, out=scratch)
            np.add(sq_dist, scratch, out=sq_dist)
        np.minimum(min_sq_dist, sq_dist, out=min_sq_dist)
        min_sq_dist[batch_range, current] = -np.inf  # never re-pick a chosen index
        current = min_sq_dist.argmax(axis=1)
    return indices


def _fps_batched_torch(points: torch.Tensor, k: int, start_index: int) -> torch.Tensor:
    """Batched FPS loop in torch (for accelerator tensors; no host synchronisation).

    Args:
        points: ``(B, N, 3)`` float32/float64 tensor (validated, detached).
        k: Number of samples (validated).
        start_index: First sample index (validated).

    Returns:
        ``(B, k)`` int64 indices on ``points.device``.
    """
    batch_size, num_points, _ = points.shape
    device = points.device
    coords_t = points.transpose(1, 2).contiguous()  # (B, 3, N)
    xs, ys, zs = coords_t[:, 0], coords_t[:, 1], coords_t[:, 2]
    min_sq_dist = torch.full(
        (batch_size, num_points), float("inf"), dtype=points.dtype, device=device
    )
    sq_dist = torch.empty_like(min_sq_dist)
    scratch = torch.empty_like(min_sq_dist)
    indices = torch.empty((batch_size, k), dtype=torch.long, device=device)
    current = torch.full((batch_size, 1), start_index, dtype=torch.long, device=device)
    for step in range(k):
        indices[:, step : step + 1] = current
        if step == k - 1:
            break
        centre = torch.gather(coords_t, 2, current.unsqueeze(1).expand(batch_size, 3, 1))
        torch.sub(xs, centre[:, 0], out=sq_dist)
        sq_dist.mul_(sq_dist)
        for axis_coords, axis in ((ys, 1), (zs, 2)):
            torch.sub(axis_coords, centre[:, axis], out=scratch)
            scratch.mul_(scratch)
            sq_dist.add_(scratch)
        torch.minimum(min_sq_dist, sq_dist, out=min_sq_dist)
        min_sq_dist.scatter_(1, current, float("-inf"))  # never re-pick a chosen index
        current = min_sq_dist.argmax(dim=1, keepdim=True)
    return indices
