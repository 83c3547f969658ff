"""chamfer_distance against the dense naive version: values, units, gradients, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import defgoal_sys.ops.chamfer as chamfer_module
from defgoal_sys.ops import ChamferDistance, PointCloudError, chamfer_distance, mean_nn_distance_m
from defgoal_sys.ops.reference import chamfer_distance_naive


@pytest.mark.parametrize(
    ("batch", "num_a", "num_b"), [(3, 50, 40), (1, 1, 1), (2, 1, 30), (1, 64, 64)]
)
def test_values_match_naive(generator: torch.Generator, batch: int, num_a: int, num_b: int) -> None:
    a = torch.rand(batch, num_a, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(batch, num_b, 3, generator=generator, dtype=torch.float64)
    result = chamfer_distance(a, b)
    expected_sum_sq, expected_mean_nn = chamfer_distance_naive(a, b)
    assert isinstance(result, ChamferDistance)
    assert result.sum_sq_m2.shape == (batch,) and result.mean_nn_m.shape == (batch,)
    torch.testing.assert_close(result.sum_sq_m2, expected_sum_sq, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(result.mean_nn_m, expected_mean_nn, rtol=1e-12, atol=1e-14)


def test_gradients_match_naive(generator: torch.Generator) -> None:
    a = torch.rand(2, 30, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    b = torch.rand(2, 25, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    for field in (0, 1):
        got = torch.autograd.grad(chamfer_distance(a, b)[field].sum(), (a, b))
        expected = torch.autograd.grad(chamfer_distance_naive(a, b)[field].sum(), (a, b))
        for got_grad, expected_grad in zip(got, expected, strict=True):
            torch.testing.assert_close(got_grad, expected_grad, rtol=1e-10, atol=1e-12)


def test_gradcheck(generator: torch.Generator) -> None:
    a = torch.rand(2, 5, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    b = torch.rand(2, 4, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, y: tuple(chamfer_distance(x, y)), (a, b))


def test_known_value_and_units() -> None:
    a = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]], dtype=torch.float64)
    b = torch.tensor([[[0.0, 0.003, 0.0]]], dtype=torch.float64)  # 3 mm above a[0]
    result = chamfer_distance(a, b)
    # a->b: 0.003^2 + (1 + 0.003^2); b->a: 0.003^2.
    # Mean NN: 0.5 * ((0.003 + sqrt(1 + 9e-6)) / 2 + 0.003).
    torch.testing.assert_close(
        result.sum_sq_m2, torch.tensor([1.0 + 3 * 9e-6], dtype=torch.float64)
    )
    expected_mean = 0.5 * ((0.003 + (1 + 9e-6) ** 0.5) / 2 + 0.003)
    torch.testing.assert_close(result.mean_nn_m, torch.tensor([expected_mean], dtype=torch.float64))
    in_mm = chamfer_distance(a * 1000.0, b * 1000.0)
    torch.testing.assert_close(in_mm.sum_sq_m2, result.sum_sq_m2 * 1e6)
    torch.testing.assert_close(in_mm.mean_nn_m, result.mean_nn_m * 1e3)


def test_symmetric_and_zero_for_identical_or_permuted(generator: torch.Generator) -> None:
    a = torch.rand(2, 40, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(2, 33, 3, generator=generator, dtype=torch.float64)
    forward, backward = chamfer_distance(a, b), chamfer_distance(b, a)
    torch.testing.assert_close(forward.sum_sq_m2, backward.sum_sq_m2)
    torch.testing.assert_close(forward.mean_nn_m, backward.mean_nn_m)
    permuted = a[:, torch.randperm(40, generator=generator)].clone().requires_grad_(True)
    same = chamfer_distance(a, permuted)
    assert torch.equal(same.sum_sq_m2, torch.zeros(2, dtype=torch.float64))
    assert torch.equal(same.mean_nn_m, torch.zeros(2, dtype=torch.float64))
    (same.sum_sq_m2.sum() + same.mean_nn_m.sum()).backward()
    assert torch.equal(permuted.grad, torch.zeros_like(permuted))  # no NaN at coincident points


def test_float32_far_from_origin(generator: torch.Generator) -> None:
    offset = torch.tensor([40.0, 20.0, -70.0])
    a = torch.rand(2, 300, 3, generator=generator) * 0.15 + offset
    b = a + 0.002 * torch.randn(a.shape, generator=generator)
    result = chamfer_distance(a, b)
    expected_sum_sq, expected_mean_nn = chamfer_distance_naive(a.double(), b.double())
    torch.testing.assert_close(result.sum_sq_m2.double(), expected_sum_sq, rtol=1e-4, atol=0)
    torch.testing.assert_close(result.mean_nn_m.double(), expected_mean_nn, rtol=1e-4, atol=0)


def test_chunked_matches_unchunked(
    generator: torch.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    a = torch.rand(2, 90, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(2, 70, 3, generator=generator, dtype=torch.float64)
    whole = chamfer_distance(a, b)
    monkeypatch.setattr(
        chamfer_module, "_MAX_DISTANCE_ENTRIES", 2 * 70 * 8
    )  # chunks of 8 rows of a
    chunked = chamfer_distance(a, b)
    torch.testing.assert_close(chunked.sum_sq_m2, whole.sum_sq_m2, rtol=0, atol=0)
    torch.testing.assert_close(chunked.mean_nn_m, whole.mean_nn_m, rtol=0, atol=0)


def test_training_reduces_chamfer(generator: torch.Generator) -> None:
    target = torch.rand(1, 64, 3, generator=generator)
    cloud = torch.rand(1, 64, 3, generator=generator).requires_grad_(True)
    optimiser = torch.optim.Adam([cloud], lr=0.01)
    initial = chamfer_distance(cloud, target).sum_sq_m2.item()
    for _ in range(60):
        optimiser.zero_grad()
        chamfer_distance(cloud, target).sum_sq_m2.sum().backward()
        optimiser.step()
    assert chamfer_distance(cloud, target).sum_sq_m2.item() < 0.3 * initial


def test_mean_nn_distance_m_is_the_float32_mean_nn(rng) -> None:
    a = rng.normal(size=(40, 3)) * 0.05  # float64 in, computed in float32
    b = (rng.normal(size=(25, 3)) * 0.05).astype(np.float32)
    got = mean_nn_distance_m(a, b)
    assert isinstance(got, float)
    expected = chamfer_distance_naive(torch.from_numpy(a.astype(np.float32))[None], torch.from_numpy(b)[None])[1]
    assert got == pytest.approx(float(expected[0]), rel=1e-6)
    assert mean_nn_distance_m(b, b) == 0.0
    with pytest.raises(PointCloudError, match="a: expected finite coordinates"):
        mean_nn_distance_m(np.full((3, 3), np.nan), b)
