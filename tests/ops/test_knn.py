"""knn_points / knn_gather against dense naive versions, values and gradients."""

from __future__ import annotations

import pytest
import torch

import defgoal_sys.ops.knn as knn_module
from defgoal_sys.ops import PointCloudError, knn_gather, knn_points, smallest_k_indices
from defgoal_sys.ops.reference import knn_points_naive, smallest_k_indices_naive


@pytest.mark.parametrize(
    ("batch", "num_query", "num_points", "k"),
    [(2, 30, 50, 5), (1, 40, 40, 40), (3, 17, 9, 1), (1, 1, 1, 1), (2, 64, 100, 32)],
)
def test_values_and_indices_match_naive(
    generator: torch.Generator, batch: int, num_query: int, num_points: int, k: int
) -> None:
    query = torch.rand(batch, num_query, 3, generator=generator, dtype=torch.float64)
    points = torch.rand(batch, num_points, 3, generator=generator, dtype=torch.float64)
    sq_dists, idx = knn_points(query, points, k)
    expected_sq, expected_idx = knn_points_naive(query, points, k)
    assert sq_dists.shape == (batch, num_query, k) and idx.dtype == torch.int64
    torch.testing.assert_close(sq_dists, expected_sq, rtol=1e-12, atol=1e-14)
    assert torch.equal(idx, expected_idx)
    assert bool((sq_dists[..., 1:] >= sq_dists[..., :-1]).all())


def test_gradients_match_naive(generator: torch.Generator) -> None:
    query = torch.rand(2, 20, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    points = torch.rand(2, 30, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(2, 20, 4, generator=generator, dtype=torch.float64)
    got = torch.autograd.grad(
        (knn_points(query, points, 4).sq_dists * weights).sum(), (query, points)
    )
    expected = torch.autograd.grad(
        (knn_points_naive(query, points, 4)[0] * weights).sum(), (query, points)
    )
    for got_grad, expected_grad in zip(got, expected, strict=True):
        torch.testing.assert_close(got_grad, expected_grad, rtol=1e-10, atol=1e-12)
    assert got[1].abs().sum() > 0


def test_gradcheck(generator: torch.Generator) -> None:
    query = torch.rand(1, 4, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    points = torch.rand(1, 6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda q, p: knn_points(q, p, 3).sq_dists, (query, points))


def test_float32_far_from_origin(generator: torch.Generator) -> None:
    # Clouds 100 m from the origin with ~cm spacing: the centred expansion plus exact
    # recomputation must keep float32 distances accurate.
    offset = torch.tensor([100.0, -50.0, 30.0])
    query = torch.rand(2, 200, 3, generator=generator) * 0.1 + offset
    points = torch.rand(2, 300, 3, generator=generator) * 0.1 + offset
    sq_dists, idx = knn_points(query, points, 8)
    expected_sq, expected_idx = knn_points_naive(query.double(), points.double(), 8)
    torch.testing.assert_close(sq_dists.double(), expected_sq, rtol=1e-5, atol=1e-10)
    assert (idx == expected_idx).float().mean() > 0.99


def test_duplicates_have_zero_distance_and_finite_gradient(generator: torch.Generator) -> None:
    points = torch.rand(1, 10, 3, generator=generator, dtype=torch.float64)
    query = points[:, :4].clone().requires_grad_(True)
    doubled = torch.cat([points, points], dim=1).requires_grad_(True)
    sq_dists, idx = knn_points(query, doubled, 3)
    assert torch.equal(sq_dists[..., :2], torch.zeros(1, 4, 2, dtype=torch.float64))
    assert {tuple(sorted(pair)) for pair in idx[0, :, :2].tolist()} == {
        (i, i + 10) for i in range(4)
    }
    sq_dists.sum().backward()
    assert torch.isfinite(query.grad).all() and torch.isfinite(doubled.grad).all()


def test_chunked_selection_matches_unchunked(
    generator: torch.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    query = torch.rand(2, 100, 3, generator=generator, dtype=torch.float64)
    points = torch.rand(2, 80, 3, generator=generator, dtype=torch.float64)
    whole = knn_points(query, points, 6)
    monkeypatch.setattr(knn_module, "_MAX_DISTANCE_ENTRIES", 2 * 80 * 7)  # chunks of 7 queries
    chunked = knn_points(query, points, 6)
    assert torch.equal(whole.idx, chunked.idx) and torch.equal(whole.sq_dists, chunked.sq_dists)


def test_inputs_not_modified_and_float32_dtype_kept(generator: torch.Generator) -> None:
    query = torch.rand(2, 10, 3, generator=generator)
    points = torch.rand(2, 12, 3, generator=generator)
    query_copy, points_copy = query.clone(), points.clone()
    sq_dists, _ = knn_points(query, points, 3)
    assert sq_dists.dtype == torch.float32
    assert torch.equal(query, query_copy) and torch.equal(points, points_copy)


def test_knn_gather_matches_loop(generator: torch.Generator) -> None:
    features = torch.rand(2, 9, 5, generator=generator, dtype=torch.float64)
    idx = torch.randint(0, 9, (2, 4, 3), generator=generator)
    gathered = knn_gather(features, idx)
    assert gathered.shape == (2, 4, 3, 5)
    for b in range(2):
        for m in range(4):
            for j in range(3):
                assert torch.equal(gathered[b, m, j], features[b, idx[b, m, j]])


def test_knn_gather_gradient_and_coordinates(generator: torch.Generator) -> None:
    features = torch.rand(1, 6, 2, generator=generator, dtype=torch.float64, requires_grad=True)
    idx = torch.tensor([[[0, 0], [5, 2], [2, 2]]])
    assert torch.autograd.gradcheck(lambda f: knn_gather(f, idx), (features,))
    query = torch.rand(2, 5, 3, generator=generator)
    points = torch.rand(2, 7, 3, generator=generator)
    sq_dists, idx = knn_points(query, points, 2)
    neighbours = knn_gather(points, idx)
    torch.testing.assert_close((neighbours - query[:, :, None]).square().sum(-1), sq_dists)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(generator: torch.Generator) -> None:
    query = torch.rand(2, 300, 3, generator=generator, dtype=torch.float64)
    points = torch.rand(2, 400, 3, generator=generator, dtype=torch.float64)
    on_cpu = knn_points(query, points, 16)
    on_device = knn_points(query.cuda(), points.cuda(), 16)
    assert torch.equal(on_device.idx.cpu(), on_cpu.idx)
    torch.testing.assert_close(on_device.sq_dists.cpu(), on_cpu.sq_dists)


@pytest.mark.parametrize(("shape", "k"), [((2, 30, 50), 7), ((40,), 1), ((3, 5, 9), 9), ((1, 128, 512), 32)])
def test_smallest_k_indices_select_the_k_smallest(generator: torch.Generator, shape: tuple, k: int) -> None:
    values = torch.rand(shape, generator=generator)
    got = smallest_k_indices(values, k)
    assert got.shape == (*shape[:-1], k) and got.dtype == torch.int64
    # The same set as the full sort (random values: no ties), in no set order.
    assert torch.equal(got.sort(dim=-1).values, smallest_k_indices_naive(values, k).sort(dim=-1).values)


def test_smallest_k_indices_of_all_entries_are_in_order() -> None:
    values = torch.tensor([[3.0, 1.0, 2.0], [0.0, 5.0, 4.0]])
    assert smallest_k_indices(values, 3).tolist() == [[0, 1, 2], [0, 1, 2]]


@pytest.mark.parametrize(
    ("values", "k", "message"),
    [
        (torch.tensor(1.0), 1, "got a scalar"),
        (torch.zeros(2, 5), 0, r"k: expected 1 <= k <= 5"),
        (torch.zeros(2, 5), 6, r"k: expected 1 <= k <= 5"),
    ],
    ids=["scalar", "k_zero", "k_beyond_n"],
)
def test_smallest_k_indices_rejects_bad_arguments(values: torch.Tensor, k: int, message: str) -> None:
    with pytest.raises(PointCloudError, match=message):
        smallest_k_indices(values, k)
