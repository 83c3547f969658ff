"""Small unvalidated tensor helpers shared by the ops (callers validate first)."""

from __future__ import annotations

from collections.abc import Iterator

import torch


def gather_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gathers rows of ``features`` at ``idx`` per batch item, without validation.

    Args:
        features: ``(B, N, C)`` tensor.
        idx: ``(B, M, k)`` int64 indices into ``N``.

    Returns:
        ``(B, M, k, C)`` tensor, differentiable w.r.t. ``features``.
    """
    batch_size, num_queries, k = idx.shape
    channels = features.shape[-1]
    flat_idx = idx.reshape(batch_size, num_queries * k, 1).expand(-1, -1, channels)
    return features.gather(1, flat_idx).reshape(batch_size, num_queries, k, channels)


def safe_sqrt(values: torch.Tensor) -> torch.Tensor:
    """Square root with gradient 0 (not inf/NaN) at 0.

    Args:
        values: ``(...)`` non-negative tensor, e.g. squared distances in m^2.

    Returns:
        ``(...)`` square roots, e.g. distances in metres.
    """
    positive = values > 0
    safe_values = torch.where(positive, values, torch.ones_like(values))
    return torch.where(positive, safe_values.sqrt(), torch.zeros_like(values))


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype used for distance computations: half precisions promote to float32."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def centred_sq_distance_chunks(
    a: torch.Tensor, b: torch.Tensor, max_entries: int
) -> Iterator[tuple[int, torch.Tensor]]:
    """Approximate squared distances from ``a`` to ``b``, in chunks of ``a``'s points.

    Both clouds are centred on ``b``'s mean (in :func:`compute_dtype`), then each chunk is
    ``(|b|^2 - 2 a.b) + |a|^2`` from one batched matrix product: cheap, but with float
    rounding, so callers use it to select neighbours and recompute the chosen distances
    exactly. Not clamped at 0.

    Args:
        a: ``(B, N, 3)`` detached tensor, metres.
        b: ``(B, M, 3)`` detached tensor, metres.
        max_entries: Largest number of ``B * chunk * M`` entries per chunk (``chunk >= 1``).

    Yields:
        ``(start, sq)``: the chunk's first index into ``N`` and its ``(B, chunk, M)``
        squared distances in m^2.
    """
    batch_size, num_a, _ = a.shape
    num_b = b.shape[1]
    work_dtype = compute_dtype(a.dtype)
    centre = b.to(work_dtype).mean(dim=1, keepdim=True)
    a_c = a.to(work_dtype) - centre
    b_c = b.to(work_dtype) - centre
    b_sq_norm = b_c.square().sum(dim=-1).unsqueeze(1)  # (B, 1, M)
    b_c_t = b_c.transpose(1, 2)  # (B, 3, M)
    chunk = max(1, max_entries // max(1, batch_size * num_b))
    for start in range(0, num_a, chunk):
        a_chunk = a_c[:, start : start + chunk]
        sq = torch.baddbmm(b_sq_norm, a_chunk, b_c_t, alpha=-2.0)
        yield start, sq.add_(a_chunk.square().sum(dim=-1, keepdim=True))
