"""Earth mover's distance (EMD) between equal-size point clouds, exact and for training.

For clouds ``a, b`` of ``N`` points each with uniform weights, the EMD is the mean
Euclidean distance over the optimal one-to-one assignment::

    EMD(a, b) = min over permutations s of (1 / N) * sum_i |a_i - b_s(i)|      [metres]

(for equal uniform weights the optimal transport plan can always be taken to be a
permutation, so this equals the optimal-transport value with Euclidean ground cost).

* :func:`optimal_assignment` solves the assignment exactly with
  ``scipy.optimize.linear_sum_assignment`` per batch item on float64 CPU costs.
* :func:`earth_movers_distance` returns the mean matched distance: exact value.
* :func:`earth_movers_distance_approx` is the differentiable training loss. It
  differentiates through the exact assignment: once the matching is fixed, the matched
  distances are ordinary torch expressions of ``a`` and ``b``, and because the optimal
  matching is locally constant (almost everywhere) their gradient is the EMD's gradient.
  Its value is therefore exact (error 0, well within the 2% budget).

Why this and not an iterative approximation: measured on one CPU thread at B=8, N=512
(``bench/ops.py``), the exact assignment takes ~0.12-0.16 s forward + backward; POT's
network simplex (``ot.emd``, also exact) is ~1.8x slower for the solve alone; an annealed
log-domain Sinkhorn took ~14 s for 112 iterations (still ~7% off) and ~22 s for 410
iterations (within 1%), because every iteration is two dense ``(B, N, N)`` logsumexps.

Coincident matched pairs contribute value 0 and gradient 0 (no NaN).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from defgoal_sys.ops._tensor_utils import gather_points, safe_sqrt
from defgoal_sys.ops.errors import (
    PointCloudError,
    check_count,
    check_points,
    check_same_device_dtype,
)

_MAX_WORKERS = 64


def optimal_assignment(a: torch.Tensor, b: torch.Tensor, *, num_workers: int = 1) -> torch.Tensor:
    """Optimal one-to-one matching of ``a``'s points to ``b``'s for Euclidean cost.

    Args:
        a: ``(B, N, 3)`` float tensor, metres.
        b: ``(B, N, 3)`` float tensor, metres; same ``B``, ``N``, dtype and device.
        num_workers: Threads solving batch items in parallel (SciPy releases the GIL
            while solving), ``>= 1``.

    Returns:
        ``(B, N)`` int64 tensor on ``a.device``; ``a[j, i]`` is matched to
        ``b[j, result[j, i]]`` and every row is a permutation of ``0..N-1`` minimising
        the summed Euclidean distance.

    Raises:
        PointCloudError: On invalid clouds, unequal ``N``, or ``num_workers`` not an int
            in ``[1, 64]``.
    """
    _check_pair(a, b)
    check_count(
        num_workers, "num_workers", minimum=1, maximum=_MAX_WORKERS, maximum_name="thread cap"
    )
    with torch.no_grad():
        cost = torch.cdist(
            a.detach().to("cpu", torch.float64),
            b.detach().to("cpu", torch.float64),
            compute_mode="donot_use_mm_for_euclid_dist",
        ).numpy()  # (B, N, N) metres
    if num_workers == 1 or cost.shape[0] == 1:
        columns = [linear_sum_assignment(item)[1] for item in cost]
    else:
        with ThreadPoolExecutor(max_workers=num_workers) as pool:
            columns = [result[1] for result in pool.map(linear_sum_assignment, cost)]
    return torch.from_numpy(np.stack(columns).astype(np.int64)).to(a.device)


def earth_movers_distance(
    a: torch.Tensor, b: torch.Tensor, *, num_workers: int = 1
) -> torch.Tensor:
    """Exact earth mover's distance by optimal one-to-one assignment.

    Args:
        a: ``(B, N, 3)`` float tensor, metres.
        b: ``(B, N, 3)`` float tensor, metres; same ``B``, ``N``, dtype and device as ``a``.
        num_workers: Threads for the per-item assignments, ``>= 1``.

    Returns:
        ``(B,)`` tensor (dtype and device of ``a``): mean Euclidean distance in metres
        between matched points under the optimal assignment. Gradients flow through the
        matched distances (see :func:`earth_movers_distance_approx`).

    Raises:
        PointCloudError: On invalid clouds, a different ``N`` in ``b`` than in ``a``, or
            ``num_workers`` not an int in ``[1, 64]``.
    """
    matching = optimal_assignment(a, b, num_workers=num_workers)  # (B, N)
    return matched_mean_distance(a, b, matching)


def earth_movers_distance_approx(
    a: torch.Tensor, b: torch.Tensor, *, num_workers: int = 1
) -> torch.Tensor:
    """Differentiable earth mover's distance for training losses (exact-valued).

    Differentiates through the exact optimal assignment (fastest option measured that
    meets the 2% agreement requirement; see the module docstring and ``bench/ops.py``).
    The name is kept for the loss API: callers use it for the gradient, and it could be
    swapped for an approximate solver without changing call sites.

    Args:
        a: ``(B, N, 3)`` float tensor, metres.
        b: ``(B, N, 3)`` float tensor, metres; same ``B``, ``N``, dtype and device.
        num_workers: Threads for the per-item assignments, ``>= 1``.

    Returns:
        ``(B,)`` tensor: EMD in metres, differentiable w.r.t. ``a`` and ``b``. The
        gradient w.r.t. ``a_i`` is ``(a_i - b_s(i)) / (N |a_i - b_s(i)|)`` at the optimal
        matching ``s`` (0 for coincident pairs).

    Raises:
        PointCloudError: On invalid clouds, unequal ``N``, or ``num_workers`` not an int
            in ``[1, 64]``.
    """
    return earth_movers_distance(a, b, num_workers=num_workers)


def matched_mean_distance(a: torch.Tensor, b: torch.Tensor, matching: torch.Tensor) -> torch.Tensor:
    """Mean Euclidean distance between ``a`` and ``b`` under a given matching.

    Args:
        a: ``(B, N, 3)`` tensor, metres.
        b: ``(B, N, 3)`` tensor, metres.
        matching: ``(B, N)`` int64 indices into ``b``'s points, one per point of ``a``.

    Returns:
        ``(B,)`` mean of ``|a[j, i] - b[j, matching[j, i]]|`` over ``i``, in metres;
        differentiable w.r.t. ``a`` and ``b``.
    """
    matched_b = gather_points(b, matching.unsqueeze(-1)).squeeze(2)  # (B, N, 3)
    return safe_sqrt((a - matched_b).square().sum(dim=-1)).mean(dim=1)


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    """Validates two ``(B, N, 3)`` clouds of equal ``B`` and ``N`` on one device/dtype."""
    check_points(a, "a")
    check_points(b, "b", expected_batch_size=a.shape[0])
    check_same_device_dtype(a, "a", b, "b")
    if b.shape[1] != a.shape[1]:
        raise PointCloudError(
            f"b: expected N = {a.shape[1]} points (equal-size clouds, as a), got "
            f"{b.shape[1]} (shape {tuple(b.shape)})"
        )
