"""Inverse Gaussian kernel density of every point of a cloud, from its squared distances.

``rho_i = mean_j exp(-|x_i - x_j|^2 / (2 h^2))`` over all ``N`` points (the kernel's
normalising constant is left out: PointConv divides each inverse density by its group's
largest, so it cancels), and the op returns ``1 / rho_i``, in ``[1, N]``. ``exp``
arguments are clamped at -80 (``exp(-80) ~ 1.8e-35`` is still a normal float32; denormal
results, below about -87, are over 30x slower on x86 CPUs). The blocked form computes the
same values row block by row block (cache-sized blocks, for inference); the naive reference
is :func:`defgoal_sys.ops.reference.inverse_kernel_density_naive`.
"""

from __future__ import annotations

import torch

MIN_EXP_ARGUMENT = -80.0
# Entries per block of rows in the blocked form (512 KiB float32).
BLOCK_ENTRIES = 1 << 17


def inverse_kernel_density(
    sq_distances: torch.Tensor, bandwidth: float, *, blocked: bool = False, workspace: torch.Tensor | None = None
) -> torch.Tensor:
    """Inverse Gaussian kernel density at every point (unnormalised kernel).

    Args:
        sq_distances: ``(B, N, M)`` squared distances of every point to the ``M`` points of
            the cloud (units of the coordinates squared; ``M = N`` for a cloud's own matrix).
        bandwidth: Kernel bandwidth ``h`` (units of the coordinates).
        blocked: Compute the values in blocks of rows of about :data:`BLOCK_ENTRIES`
            entries (no gradient; the same values as the one-shot form).
        workspace: With ``blocked``, a float tensor of at least :func:`workspace_entries`
            entries to hold the blocks (allocated here if ``None``).

    Returns:
        ``(B, N)`` values ``1 / mean_j exp(-d_ij / (2 h^2))``, in ``[1, M]`` where
        ``d_ii = 0``.
    """
    factor = -0.5 / (bandwidth * bandwidth)
    if not blocked:
        return (sq_distances * factor).clamp_min_(MIN_EXP_ARGUMENT).exp_().mean(-1).reciprocal()
    batch_size, num_rows, num_columns = sq_distances.shape
    rows = _block_rows(batch_size, num_columns)
    shape = (batch_size, min(rows, num_rows), num_columns)
    entries = shape[0] * shape[1] * shape[2]
    if workspace is None or workspace.numel() < entries:
        workspace = sq_distances.new_empty(entries)
    scratch = workspace[:entries].view(shape)
    result = sq_distances.new_empty(batch_size, num_rows)
    for start in range(0, num_rows, rows):
        stop = min(start + rows, num_rows)
        block = torch.mul(sq_distances[:, start:stop], factor, out=scratch[:, : stop - start])
        torch.mean(block.clamp_min_(MIN_EXP_ARGUMENT).exp_(), -1, out=result[:, start:stop])
    return result.reciprocal_()


def workspace_entries(batch_size: int, num_rows: int, num_columns: int) -> int:
    """Entries the blocked form needs in its ``workspace`` for ``(B, N, M)`` distances."""
    return batch_size * min(_block_rows(batch_size, num_columns), num_rows) * num_columns


def _block_rows(batch_size: int, num_columns: int) -> int:
    return max(1, BLOCK_ENTRIES // max(1, batch_size * num_columns))
