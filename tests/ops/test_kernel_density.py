"""inverse_kernel_density: against the naive double loop, the blocked form against the
one-shot form, and the clamp that keeps exp out of denormals."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from defgoal_sys.ops import inverse_kernel_density, pairwise_sq_distances
from defgoal_sys.ops.reference import inverse_kernel_density_naive

# The module, not the function of the same name that defgoal_sys.ops exports.
density_module = importlib.import_module("defgoal_sys.ops.kernel_density")


@pytest.mark.parametrize(("points", "bandwidth"), [(1, 0.1), (40, 0.05), (97, 0.4)])
def test_matches_the_naive_loop(generator: torch.Generator, points: int, bandwidth: float) -> None:
    cloud = torch.randn(1, points, 3, generator=generator, dtype=torch.float64) * 0.1
    got = inverse_kernel_density(pairwise_sq_distances(cloud, cloud), bandwidth)
    assert got.shape == (1, points)
    np.testing.assert_allclose(got[0].numpy(), inverse_kernel_density_naive(cloud[0].numpy(), bandwidth),
                               rtol=1e-12)
    assert bool((got >= 1).all()) and bool((got <= points).all())


@pytest.mark.parametrize(
    ("points", "columns", "batch", "offset"),
    [(512, 512, 1, 0.0), (1024, 1024, 1, 0.0), (300, 700, 2, 0.0), (257, 257, 3, 100.0)],
)
def test_blocked_form_matches_the_one_shot_form(monkeypatch, generator, points, columns, batch, offset):
    first = torch.randn(batch, points, 3, generator=generator) * 0.05 + offset
    second = torch.randn(batch, columns, 3, generator=generator) * 0.05 + offset
    sq_distances = pairwise_sq_distances(first, second)
    monkeypatch.setattr(density_module, "BLOCK_ENTRIES", 3000)  # many blocks, the last ragged
    workspace = torch.empty(density_module.workspace_entries(batch, points, columns))
    for bandwidth in (0.1, 0.4):
        expected = inverse_kernel_density(sq_distances, bandwidth)
        for given in (None, workspace):
            got = inverse_kernel_density(sq_distances, bandwidth, blocked=True, workspace=given)
            torch.testing.assert_close(got, expected, rtol=1e-6, atol=0)


def test_far_points_are_clamped_not_denormal() -> None:
    # Two points 1 m apart with h = 1 cm: exp(-5000) underflows; the clamp gives exp(-80).
    cloud = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    got = inverse_kernel_density(pairwise_sq_distances(cloud, cloud), 0.01)
    expected = 2.0 / (1.0 + float(np.exp(np.float32(-80.0))))
    torch.testing.assert_close(got, torch.full((1, 2), expected), rtol=1e-6, atol=0)
