"""Small unvalidated tensor helpers shared by the ops (callers validate first)."""

from __future__ import annotations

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
