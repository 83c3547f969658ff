"""The inference fast path's large matrix products: MKL's ``addmm`` or oneDNN's linear.

PyTorch's CPU ``addmm`` calls MKL. On an AMD CPU with AVX-512 (a 2-core AMD EPYC, Zen 5)
MKL ran float32 products at ~92 GFLOP/s, the rate of its AVX2 code, while oneDNN, which
PyTorch also carries (``torch.ops.mkldnn._linear_pointwise``, what ``torch.compile`` uses
for CPU linears), ran the same products 2.2x faster, in float32 too (one thread, median of
50 calls; results within 1e-6 relative of MKL's, a different summation order):

============================  ==========  ===========
``(M, K) x (K, N)``           MKL (us)    oneDNN (us)
============================  ==========  ===========
512 x 1024 -> 64 (aggregate)  742         324
128 x 2048 -> 128 (aggregate) 735         336
512 x 67 -> 128 (first layer) 95          53
512 x 3 -> 64                 6.5         15.3
1 x 4096 -> 256               62          71
============================  ==========  ===========

oneDNN's fixed cost (~10 us a call) loses on the small products, so only products of at
least :data:`MIN_MULTIPLY_ADDS` with at least :data:`MIN_ROWS` rows go to it.

The choice is made once per process: ``$DEFGOAL_SYS_ONEDNN`` = ``1`` or ``0`` forces it;
unset, oneDNN is used on CPUs with AVX-512 (where the table was measured) and MKL
elsewhere. :func:`forced_backend` overrides it inside a ``with`` block (the benchmark's
same-run comparison). Training and the reference path always use ``addmm``.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import logging
import os
from collections.abc import Iterator

import torch

from defgoal_sys.nets import native

LOGGER = logging.getLogger(__name__)

ENABLE_VARIABLE = "DEFGOAL_SYS_ONEDNN"
MIN_MULTIPLY_ADDS = 1 << 20
MIN_ROWS = 16

_FORCED: contextvars.ContextVar[bool | None] = contextvars.ContextVar("defgoal_sys_onednn_forced", default=None)


def _onednn_linear_available() -> bool:
    """Whether this torch build carries oneDNN and its dense linear operator."""
    if not torch.backends.mkldnn.is_available():
        return False
    try:
        torch.ops.mkldnn._linear_pointwise  # noqa: B018 (raises AttributeError where absent)
    except (AttributeError, RuntimeError):
        return False
    return True


@functools.cache
def onednn_enabled() -> bool:
    """Whether large fast-path products go to oneDNN in this process (see the module docstring).

    Raises:
        ValueError: ``$DEFGOAL_SYS_ONEDNN`` is set to something other than ``0`` or ``1``.
    """
    setting = os.environ.get(ENABLE_VARIABLE, "")
    if setting not in ("", "0", "1"):
        raise ValueError(f"${ENABLE_VARIABLE}: expected 0 or 1, got {setting!r}")
    if setting == "0":
        return False
    if not _onednn_linear_available():
        if setting == "1":
            LOGGER.warning("$%s=1 but this torch build has no oneDNN linear; using addmm", ENABLE_VARIABLE)
        return False
    return setting == "1" or native.cpu_description()["vector_isa"] == "avx512"


@contextlib.contextmanager
def forced_backend(onednn: bool) -> Iterator[None]:
    """Within the block, large products go to oneDNN (``True``) or ``addmm`` (``False``).

    Raises:
        ValueError: ``onednn`` is ``True`` but this torch build has no oneDNN linear.
    """
    if onednn and not _onednn_linear_available():
        raise ValueError("forced_backend(True): this torch build has no oneDNN linear")
    token = _FORCED.set(onednn)
    try:
        yield
    finally:
        _FORCED.reset(token)


def uses_onednn(rows: int, inner: int, columns: int) -> bool:
    """Whether :func:`linear_product` sends an ``(rows, inner) x (inner, columns)`` product to oneDNN."""
    if rows < MIN_ROWS or rows * inner * columns < MIN_MULTIPLY_ADDS:
        return False
    forced = _FORCED.get()
    return onednn_enabled() if forced is None else forced


def linear_product(
    features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, out: torch.Tensor | None = None
) -> torch.Tensor:
    """``bias + features @ weight.T`` in float32 on the CPU, large products through oneDNN.

    Args:
        features: ``(M, K)`` float32 CPU tensor.
        weight: ``(N, K)`` float32 (a ``Linear`` weight).
        bias: ``(N,)`` float32.
        out: Optional ``(M, N)`` buffer for the ``addmm`` case; the oneDNN case returns a
            new tensor, so callers must use the return value.

    Returns:
        ``(M, N)`` float32.

    Raises:
        ValueError: ``features``, ``weight`` and ``bias`` do not chain.
    """
    if features.ndim != 2 or weight.ndim != 2 or features.shape[1] != weight.shape[1]:
        raise ValueError(
            f"linear_product: expected (M, K) features and (N, K) weight, got "
            f"{tuple(features.shape)} and {tuple(weight.shape)}"
        )
    if bias.shape != (weight.shape[0],):
        raise ValueError(f"linear_product: expected bias of shape ({weight.shape[0]},), got {tuple(bias.shape)}")
    if uses_onednn(features.shape[0], features.shape[1], weight.shape[0]):
        return torch.ops.mkldnn._linear_pointwise(features.contiguous(), weight.contiguous(), bias, "none", [], "")
    return torch.addmm(bias, features, weight.t(), out=out)
