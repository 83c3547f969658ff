"""Earth mover's distance: exact value vs brute force / LP, the training form vs exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from defgoal_sys.ops import (
    chamfer_distance,
    earth_movers_distance,
    earth_movers_distance_approx,
    matched_mean_distance,
    optimal_assignment,
)
from defgoal_sys.ops.reference import (
    earth_movers_distance_bruteforce,
    earth_movers_distance_linprog,
)

RELATIVE_BUDGET = 0.02  # the differentiable form must agree with the exact EMD within 2%


@pytest.mark.parametrize("num", [1, 2, 5, 7])
def test_exact_matches_brute_force(generator: torch.Generator, num: int) -> None:
    a = torch.rand(3, num, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(3, num, 3, generator=generator, dtype=torch.float64)
    got = earth_movers_distance(a, b)
    matching = optimal_assignment(a, b)
    for item in range(3):
        expected, _ = earth_movers_distance_bruteforce(a[item].numpy(), b[item].numpy())
        assert got[item].item() == pytest.approx(expected, rel=1e-12, abs=1e-15)
        assert sorted(matching[item].tolist()) == list(range(num))


def test_exact_matches_linear_program(generator: torch.Generator) -> None:
    a = torch.rand(2, 40, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(2, 40, 3, generator=generator, dtype=torch.float64) + 0.3
    got = earth_movers_distance(a, b)
    for item in range(2):
        expected = earth_movers_distance_linprog(a[item].numpy(), b[item].numpy())
        assert got[item].item() == pytest.approx(expected, rel=1e-7)


def _assert_within_budget(approx: torch.Tensor, exact: torch.Tensor, absolute_m: float) -> None:
    error = (approx.double() - exact.double()).abs()
    assert bool((error <= RELATIVE_BUDGET * exact.double().abs() + absolute_m).all()), (
        approx,
        exact,
    )


def test_training_form_agrees_on_random_clouds(generator: torch.Generator) -> None:
    a = torch.rand(2, 512, 3, generator=generator) * 0.1  # 10 cm cubes, metres
    b = torch.rand(2, 512, 3, generator=generator) * 0.1
    exact = earth_movers_distance(a, b)
    approx = earth_movers_distance_approx(a, b)
    _assert_within_budget(approx, exact, absolute_m=0.0)
    # Independent bounds: every matched distance >= that point's nearest-neighbour distance,
    # and the optimum is no worse than the identity matching.
    nn_a = chamfer_distance(a, b)
    identity = (a - b).norm(dim=-1).mean(dim=1)
    assert bool((exact >= 0.9999 * nn_a.mean_nn_m).all())
    assert bool((exact <= identity).all()) and bool((exact < 0.8 * identity).all())


def test_training_form_agrees_on_near_identical_clouds(generator: torch.Generator) -> None:
    a = torch.rand(2, 512, 3, generator=generator) * 0.1
    noise = 1e-4 * torch.randn(a.shape, generator=generator)  # 0.1 mm << point spacing
    b = a + noise
    exact = earth_movers_distance(a, b)
    approx = earth_movers_distance_approx(a, b)
    _assert_within_budget(approx, exact, absolute_m=0.0)
    # With noise far below the spacing the optimal matching is the identity.
    expected = noise.norm(dim=-1).mean(dim=1)
    torch.testing.assert_close(exact, expected, rtol=1e-4, atol=1e-9)
    assert torch.equal(optimal_assignment(a, b), torch.arange(512).expand(2, 512))


def test_training_form_on_permuted_copy(generator: torch.Generator) -> None:
    a = torch.rand(2, 512, 3, generator=generator, dtype=torch.float64)
    permutation = torch.randperm(512, generator=generator)
    b = a[:, permutation]
    exact = earth_movers_distance(a, b)
    approx = earth_movers_distance_approx(a, b)
    assert torch.equal(exact, torch.zeros(2, dtype=torch.float64))
    _assert_within_budget(approx, exact, absolute_m=1e-12)
    matching = optimal_assignment(a, b)
    assert torch.equal(b.gather(1, matching[..., None].expand(-1, -1, 3)), a)


def test_gradient_matches_brute_force_matching(generator: torch.Generator) -> None:
    a = torch.rand(2, 6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    b = torch.rand(2, 6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    got = torch.autograd.grad(earth_movers_distance_approx(a, b).sum(), (a, b))
    expected_value = torch.zeros((), dtype=torch.float64)
    for item in range(2):
        _, perm = earth_movers_distance_bruteforce(
            a[item].detach().numpy(), b[item].detach().numpy()
        )
        expected_value = expected_value + (a[item] - b[item, list(perm)]).norm(dim=-1).mean()
    expected = torch.autograd.grad(expected_value, (a, b))
    for got_grad, expected_grad in zip(got, expected, strict=True):
        torch.testing.assert_close(got_grad, expected_grad, rtol=1e-12, atol=1e-14)


def test_gradcheck(generator: torch.Generator) -> None:
    a = torch.rand(2, 5, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    b = torch.rand(2, 5, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(earth_movers_distance_approx, (a, b))


def test_coincident_points_give_zero_not_nan_gradient(generator: torch.Generator) -> None:
    a = torch.rand(1, 20, 3, generator=generator, requires_grad=True)
    b = a.detach().clone().requires_grad_(True)
    earth_movers_distance_approx(a, b).sum().backward()
    assert torch.equal(a.grad, torch.zeros_like(a)) and torch.equal(b.grad, torch.zeros_like(b))


def test_training_reduces_emd(generator: torch.Generator) -> None:
    target = torch.rand(1, 64, 3, generator=generator)
    cloud = torch.rand(1, 64, 3, generator=generator).requires_grad_(True)
    optimiser = torch.optim.Adam([cloud], lr=0.01)
    initial = earth_movers_distance(cloud, target).item()
    for _ in range(60):
        optimiser.zero_grad()
        earth_movers_distance_approx(cloud, target).sum().backward()
        optimiser.step()
    assert earth_movers_distance(cloud, target).item() < 0.3 * initial


def test_workers_dtype_and_inputs(generator: torch.Generator) -> None:
    a = torch.rand(4, 50, 3, generator=generator)
    b = torch.rand(4, 50, 3, generator=generator)
    a_copy, b_copy = a.clone(), b.clone()
    serial = earth_movers_distance(a, b)
    parallel = earth_movers_distance(a, b, num_workers=2)
    assert serial.dtype == torch.float32 and serial.shape == (4,)
    assert torch.equal(serial, parallel)
    assert torch.equal(a, a_copy) and torch.equal(b, b_copy)
    torch.testing.assert_close(
        serial.double(), earth_movers_distance(a.double(), b.double()), rtol=1e-6, atol=0
    )
    torch.testing.assert_close(matched_mean_distance(a, b, optimal_assignment(a, b)), serial)


def test_symmetric_and_translation_equivariant(generator: torch.Generator) -> None:
    a = torch.rand(2, 30, 3, generator=generator, dtype=torch.float64)
    b = torch.rand(2, 30, 3, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(earth_movers_distance(a, b), earth_movers_distance(b, a))
    shift = torch.tensor([0.0, 0.0, 0.25], dtype=torch.float64)
    # Translating one copy of a cloud by d gives EMD = |d| exactly.
    np.testing.assert_allclose(
        earth_movers_distance(a, a + shift).numpy(), [0.25, 0.25], rtol=1e-12
    )
