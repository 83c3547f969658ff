"""Squared Euclidean distances between every pair of points of two batched clouds.

For ``first (B, N, 3)`` and ``second (B, M, 3)`` in metres::

    result[b, i, j] = |first[b, i] - second[b, j]|^2                          [m^2]

computed as ``max(|a|^2 + |c|^2 - 2 a.c, 0)`` (``|a|^2 + |c|^2`` first, then one batched
matrix product with ``alpha = -2``, then the clamp) on coordinates centred on ``second``'s
mean, which keeps the float32 cancellation error relative to the clouds' extent instead
of their distance from the origin. The PointConv layers select their centroids' kNN
groups from this matrix.

``blocked=True`` computes the same entries in cache-sized blocks of rows, so each block
stays in the CPU cache between the sum, the product and the clamp instead of the whole
``(B, N, M)`` matrix streaming through memory three times (~2x faster at
``N = M = 1024``; the PointConv inference fast path). It is bit-identical to the one-shot
form, which matters because the kNN selection reads these values: the blocks start on
multiples of :data:`_BLOCK_ROW_ALIGNMENT` rows, where the GEMM's row panels line up. The
compiled :func:`defgoal_sys.nets.native.sq_distances` computes the same values for one
cloud.

Unlike the other ops this one does not validate its input: it runs once per layer inside
the networks' forward passes, whose clouds were validated on entry, and a finiteness
check of a torch tensor costs ~0.1 ms, a measurable share of an inference. Check
untrusted clouds with :func:`defgoal_sys.ops.errors.check_points` first.

:func:`defgoal_sys.ops.knn.knn_points` and :func:`defgoal_sys.ops.chamfer.chamfer_distance`
select neighbours from their own chunks of the same expansion summed in another order
(:func:`defgoal_sys.ops._tensor_utils.centred_sq_distance_chunks`) and then recompute the
chosen distances exactly from coordinate differences; switching them to this op would
change which of two candidates tied to within rounding they pick.
"""

from __future__ import annotations

import torch

# Entries per block of rows of the blocked form (512 KiB float32).
_BLOCK_ENTRIES = 1 << 17
# Blocks of rows start on multiples of this many rows. The CPU GEMM (MKL) rounds an entry
# differently depending on where its row falls in the kernel's row panels: on an AVX2 CPU
# (6-row panels; 8/16 in other kernels) blocks of 5 or 8 rows gave distances 1 ulp off
# the one-shot product, blocks of 24 or 48 gave bit-identical ones
# (tests/ops/test_pairwise_sq_distances.py); on an AVX-512 CPU every block size did.
_BLOCK_ROW_ALIGNMENT = 48


def pairwise_sq_distances(
    first: torch.Tensor,
    second: torch.Tensor,
    *,
    blocked: bool = False,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Squared distances between all points of ``first`` and all points of ``second``.

    Args:
        first: ``(B, N, 3)`` float tensor, metres (not validated, see the module docstring).
        second: ``(B, M, 3)`` float tensor, metres; same ``B``, dtype and device.
        blocked: Compute in cache-sized blocks of rows (bit-identical; for inference:
            the blocks are written in place, so no gradient flows).
        out: Only with ``blocked``: a ``(B, N, M)`` tensor of ``first``'s dtype and
            device that receives the result (e.g. a reused buffer); its contents are
            overwritten.

    Returns:
        ``(B, N, M)`` squared distances in m^2, clamped at 0 (``out`` if given);
        differentiable w.r.t. both clouds unless ``blocked``.

    Raises:
        ValueError: If ``out`` is given without ``blocked`` or with another shape,
            dtype or device.
    """
    centre = second.mean(dim=1, keepdim=True)
    first, second = first - centre, second - centre
    first_sq = first.square().sum(-1, keepdim=True)  # (B, N, 1)
    second_sq = second.square().sum(-1).unsqueeze(1)  # (B, 1, M)
    if not blocked:
        if out is not None:
            raise ValueError("out: expected None unless blocked=True, got a tensor")
        cross = torch.baddbmm(first_sq + second_sq, first, second.transpose(1, 2), alpha=-2.0)
        return cross.clamp_min_(0.0)
    batch_size, num_rows, _ = first.shape
    shape = (batch_size, num_rows, second.shape[1])
    if out is None:
        out = first.new_empty(shape)
    elif tuple(out.shape) != shape or out.dtype != first.dtype or out.device != first.device:
        raise ValueError(
            f"out: expected a {shape} {first.dtype} tensor on {first.device}, got "
            f"{tuple(out.shape)} {out.dtype} on {out.device}"
        )
    second_t = second.transpose(1, 2)
    rows = _BLOCK_ENTRIES // max(1, batch_size * second.shape[1])
    rows = max(_BLOCK_ROW_ALIGNMENT, rows // _BLOCK_ROW_ALIGNMENT * _BLOCK_ROW_ALIGNMENT)
    for start in range(0, num_rows, rows):
        block = out[:, start : start + rows]
        torch.add(first_sq[:, start : start + rows], second_sq, out=block)
        block.baddbmm_(first[:, start : start + rows], second_t, alpha=-2.0).clamp_min_(0.0)
    return out
