"""pairwise_sq_distances: against the dense reference, blocked form bit-identical to the
one-shot form, and the ``out`` buffer."""

from __future__ import annotations

import importlib

import pytest
import torch

from defgoal_sys.ops import pairwise_sq_distances
from defgoal_sys.ops.reference import pairwise_sq_distances_dense

# The module, not the function of the same name that defgoal_sys.ops exports.
pairwise_module = importlib.import_module("defgoal_sys.ops.pairwise_sq_distances")


def _cloud(generator: torch.Generator, batch: int, points: int, offset: float = 0.0) -> torch.Tensor:
    return torch.randn(batch, points, 3, generator=generator) * 0.05 + offset


@pytest.mark.parametrize(("batch", "num_first", "num_second"), [(1, 1, 1), (2, 30, 50), (3, 64, 17)])
def test_matches_dense_reference(generator: torch.Generator, batch: int, num_first: int, num_second: int) -> None:
    first = torch.rand(batch, num_first, 3, generator=generator, dtype=torch.float64)
    second = torch.rand(batch, num_second, 3, generator=generator, dtype=torch.float64)
    got = pairwise_sq_distances(first, second)
    assert got.shape == (batch, num_first, num_second)
    torch.testing.assert_close(got, pairwise_sq_distances_dense(first, second), rtol=1e-12, atol=1e-14)
    assert bool((got >= 0).all())


def test_float32_far_from_origin(generator: torch.Generator) -> None:
    # 100 m from the origin with ~5 cm spread: centring keeps the expansion accurate.
    cloud = _cloud(generator, 2, 50, offset=100.0)
    expected = torch.cdist(cloud.double(), cloud.double()).square()
    torch.testing.assert_close(pairwise_sq_distances(cloud, cloud).double(), expected, atol=1e-5, rtol=1e-4)


def test_gradient_matches_dense_reference(generator: torch.Generator) -> None:
    first = torch.rand(1, 6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    second = torch.rand(1, 9, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    got = torch.autograd.grad(pairwise_sq_distances(first, second).sum(), (first, second))
    expected = torch.autograd.grad(pairwise_sq_distances_dense(first, second).sum(), (first, second))
    for got_grad, expected_grad in zip(got, expected, strict=True):
        torch.testing.assert_close(got_grad, expected_grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    ("points", "columns", "batch", "offset"),
    [(512, 512, 1, 0.0), (1024, 1024, 1, 0.0), (300, 700, 2, 0.0), (257, 257, 3, 100.0)],
)
def test_blocked_is_bit_identical(
    monkeypatch: pytest.MonkeyPatch, generator: torch.Generator, points: int, columns: int, batch: int, offset: float
) -> None:
    first = _cloud(generator, batch, points, offset)
    second = _cloud(generator, batch, columns, offset)
    expected = pairwise_sq_distances(first, second)
    with torch.no_grad():
        assert torch.equal(pairwise_sq_distances(first, second, blocked=True), expected)
        monkeypatch.setattr(pairwise_module, "_BLOCK_ENTRIES", 3000)  # blocks of 48 rows, the last ragged
        assert torch.equal(pairwise_sq_distances(first, second, blocked=True), expected)


def test_blocked_writes_into_out(generator: torch.Generator) -> None:
    first, second = _cloud(generator, 2, 40), _cloud(generator, 2, 25)
    out = torch.full((2, 40, 25), float("nan"))
    with torch.no_grad():
        result = pairwise_sq_distances(first, second, blocked=True, out=out)
    assert result is out
    assert torch.equal(out, pairwise_sq_distances(first, second))


@pytest.mark.parametrize(
    ("blocked", "out", "message"),
    [
        (False, torch.empty(1, 4, 5), "expected None unless blocked=True"),
        (True, torch.empty(1, 5, 4), r"expected a \(1, 4, 5\) torch.float32 tensor"),
        (True, torch.empty(1, 4, 5, dtype=torch.float64), "got \\(1, 4, 5\\) torch.float64"),
    ],
    ids=["out_without_blocked", "wrong_shape", "wrong_dtype"],
)
def test_rejects_bad_out(generator: torch.Generator, blocked: bool, out: torch.Tensor, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        pairwise_sq_distances(_cloud(generator, 1, 4), _cloud(generator, 1, 5), blocked=blocked, out=out)
