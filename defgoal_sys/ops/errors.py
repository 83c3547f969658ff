"""Validation shared by every point-cloud op.

All ops validate their inputs first and raise :class:`PointCloudError` (a ``ValueError``)
whose message names the offending argument and states what was expected and what was got.
Clouds are ``(B, N, 3)`` (batched) or ``(N, 3)`` (unbatched) arrays of coordinates in
metres; validation itself is unit-agnostic.
"""

from __future__ import annotations

import numpy as np
import torch

_TORCH_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_NUMPY_FLOAT_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


class PointCloudError(ValueError):
    """Invalid point-cloud argument (shape, dtype, non-finite values, size or batch)."""


def check_points(
    points: torch.Tensor | np.ndarray,
    name: str,
    *,
    expected_batched: bool = True,
    min_points: int = 1,
    expected_batch_size: int | None = None,
) -> None:
    """Validates a point cloud and raises :class:`PointCloudError` on the first problem.

    Args:
        points: Cloud of shape ``(B, N, 3)`` if ``expected_batched`` else ``(N, 3)``, in
            metres. A ``torch.Tensor`` (float16/bfloat16/float32/float64) or a NumPy array
            (float32/float64).
        name: Argument name used in error messages, e.g. ``"query"``.
        expected_batched: Whether a leading batch dimension is expected.
        min_points: Smallest acceptable number of points ``N`` per cloud (>= 1).
        expected_batch_size: If given, the required batch size ``B`` (e.g. the batch size
            of the other cloud of a pairwise op).

    Raises:
        PointCloudError: If ``points`` is not a tensor/array, has the wrong number of
            dimensions, a last dimension other than 3, a non-floating dtype, an empty
            batch, fewer than ``min_points`` points, a batch size other than
            ``expected_batch_size``, or contains NaN or infinite values.
    """
    if isinstance(points, torch.Tensor):
        dtype_ok = points.dtype in _TORCH_FLOAT_DTYPES
        accepted = "torch float16/bfloat16/float32/float64"
    elif isinstance(points, np.ndarray):
        dtype_ok = points.dtype in _NUMPY_FLOAT_DTYPES
        accepted = "numpy float32/float64"
    else:
        raise PointCloudError(
            f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(points).__name__}"
        )
    expected_ndim = 3 if expected_batched else 2
    expected_shape = "(B, N, 3)" if expected_batched else "(N, 3)"
    shape = tuple(points.shape)
    if points.ndim != expected_ndim or shape[-1] != 3:
        raise PointCloudError(f"{name}: expected shape {expected_shape}, got {shape}")
    if not dtype_ok:
        raise PointCloudError(f"{name}: expected dtype {accepted}, got {points.dtype}")
    if expected_batched and shape[0] == 0:
        raise PointCloudError(f"{name}: expected batch size B >= 1, got shape {shape}")
    if expected_batch_size is not None and expected_batched and shape[0] != expected_batch_size:
        raise PointCloudError(
            f"{name}: expected batch size B = {expected_batch_size} (matching the other "
            f"cloud), got {shape[0]} (shape {shape})"
        )
    num_points = shape[-2]
    if num_points < min_points:
        raise PointCloudError(
            f"{name}: expected at least {min_points} point(s) per cloud, got N = "
            f"{num_points} (shape {shape})"
        )
    _check_finite(points, name)


def _check_finite(points: torch.Tensor | np.ndarray, name: str) -> None:
    """Raises :class:`PointCloudError` if ``points`` holds NaN or +-inf values."""
    if isinstance(points, torch.Tensor):
        with torch.no_grad():
            finite = bool(torch.isfinite(points).all())
            if finite:
                return
            num_nan = int(torch.isnan(points).sum())
            num_inf = int(torch.isinf(points).sum())
    else:
        if np.isfinite(points).all():
            return
        num_nan = int(np.isnan(points).sum())
        num_inf = int(np.isinf(points).sum())
    raise PointCloudError(
        f"{name}: expected finite coordinates, got {num_nan} NaN and {num_inf} inf value(s)"
    )


def check_same_device_dtype(
    first: torch.Tensor, first_name: str, second: torch.Tensor, second_name: str
) -> None:
    """Requires two tensors to share device and dtype.

    Args:
        first: Any tensor, e.g. a ``(B, N, 3)`` cloud.
        first_name: Its argument name for messages.
        second: Any tensor, e.g. a ``(B, M, 3)`` cloud.
        second_name: Its argument name for messages.

    Raises:
        PointCloudError: If the dtypes or devices differ.
    """
    if first.dtype != second.dtype:
        raise PointCloudError(
            f"{second_name}: expected dtype {first.dtype} (same as {first_name}), "
            f"got {second.dtype}"
        )
    if first.device != second.device:
        raise PointCloudError(
            f"{second_name}: expected device {first.device} (same as {first_name}), "
            f"got {second.device}"
        )


def check_count(value: int, name: str, *, minimum: int, maximum: int, maximum_name: str) -> None:
    """Validates an integer count such as ``k`` against ``minimum <= value <= maximum``.

    Args:
        value: The count to check (a Python ``int``; ``bool`` is rejected).
        name: Argument name for messages, e.g. ``"k"``.
        minimum: Smallest allowed value.
        maximum: Largest allowed value.
        maximum_name: What ``maximum`` is, for messages, e.g. ``"N (number of points)"``.

    Raises:
        PointCloudError: If ``value`` is not an int or lies outside the range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise PointCloudError(f"{name}: expected an int, got {type(value).__name__}")
    if not minimum <= value <= maximum:
        raise PointCloudError(
            f"{name}: expected {minimum} <= {name} <= {maximum} = {maximum_name}, got {value}"
        )
