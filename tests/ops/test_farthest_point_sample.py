"""Farthest point sampling against the naive reference and its defining properties."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from defgoal_sys.ops import PointCloudError, farthest_point_sample, farthest_point_sample_numpy
from defgoal_sys.ops.farthest_point_sample import _fps_batched_torch
from defgoal_sys.ops.reference import (
    farthest_point_sample_naive,
    farthest_point_sample_naive_batched,
    min_sq_distance_to_set,
)

# The package re-exports the function under the module's name, so fetch the module itself.
fps_module = importlib.import_module("defgoal_sys.ops.farthest_point_sample")


def assert_greedy_max_min(points: np.ndarray, chosen: np.ndarray, rtol: float = 1e-5) -> None:
    """Each chosen point (after the first) is a farthest point from those before it."""
    for step in range(1, len(chosen)):
        nearest_sq = min_sq_distance_to_set(points, chosen[:step])
        best = nearest_sq.max()
        assert nearest_sq[chosen[step]] >= best * (1 - rtol) - 1e-12, (
            step,
            nearest_sq[chosen[step]],
            best,
        )


@pytest.mark.parametrize(
    ("batch", "num", "k", "start"), [(3, 300, 40, 0), (1, 64, 64, 17), (2, 50, 1, 49)]
)
def test_torch_matches_naive_float64(
    generator: torch.Generator, batch: int, num: int, k: int, start: int
) -> None:
    points = torch.rand(batch, num, 3, generator=generator, dtype=torch.float64)
    got = farthest_point_sample(points, k, start_index=start)
    expected = farthest_point_sample_naive_batched(points.numpy(), k, start)
    assert got.dtype == torch.int64 and got.shape == (batch, k)
    np.testing.assert_array_equal(got.numpy(), expected)


def test_torch_loop_path_matches_numpy_path(generator: torch.Generator) -> None:
    # The accelerator code path, run on CPU, must agree with the CPU (NumPy) path.
    for dtype in (torch.float32, torch.float64):
        points = torch.rand(4, 500, 3, generator=generator, dtype=dtype)
        cpu_path = farthest_point_sample(points, 64, start_index=3)
        torch_path = _fps_batched_torch(points, 64, 3)
        assert torch.equal(cpu_path, torch_path)


def test_float32_properties_and_agreement(generator: torch.Generator) -> None:
    points = torch.rand(2, 1000, 3, generator=generator) * 0.2 + torch.tensor([1.0, -2.0, 0.5])
    got = farthest_point_sample(points, 128, start_index=5).numpy()
    for cloud, chosen in zip(points.numpy(), got, strict=True):
        assert chosen[0] == 5
        assert len(np.unique(chosen)) == 128
        assert_greedy_max_min(cloud, chosen)
        np.testing.assert_array_equal(chosen, farthest_point_sample_naive(cloud, 128, 5))


def test_numpy_front_end_matches_naive(rng: np.random.Generator) -> None:
    for start in (0, 11, 399):
        cloud = rng.random((400, 3)).astype(np.float32)
        got = farthest_point_sample_numpy(cloud, 50, start_index=start)
        assert got.dtype == np.int64 and got.shape == (50,)
        assert got[0] == start
        np.testing.assert_array_equal(got, farthest_point_sample_naive(cloud, 50, start))
        assert_greedy_max_min(cloud, got)


def test_numpy_front_end_agrees_with_torch(rng: np.random.Generator) -> None:
    cloud = rng.random((800, 3)).astype(np.float32)
    from_numpy = farthest_point_sample_numpy(cloud, 100, start_index=2)
    from_torch = farthest_point_sample(torch.from_numpy(cloud)[None], 100, start_index=2)[0]
    np.testing.assert_array_equal(from_numpy, from_torch.numpy())


def test_k_equals_n_is_a_permutation(generator: torch.Generator) -> None:
    points = torch.rand(2, 37, 3, generator=generator)
    got = farthest_point_sample(points, 37, start_index=4)
    for row in got:
        assert sorted(row.tolist()) == list(range(37))
    single = farthest_point_sample_numpy(points[0].numpy(), 37, start_index=4)
    assert sorted(single.tolist()) == list(range(37))


def test_k_one_returns_start(generator: torch.Generator) -> None:
    points = torch.rand(3, 10, 3, generator=generator)
    assert farthest_point_sample(points, 1, start_index=9).tolist() == [[9], [9], [9]]
    assert farthest_point_sample_numpy(points[0].numpy(), 1, start_index=9).tolist() == [9]


def test_duplicates_are_not_sampled_before_all_distinct_points(generator: torch.Generator) -> None:
    distinct = torch.rand(1, 20, 3, generator=generator, dtype=torch.float64)
    points = torch.cat([distinct, distinct, distinct[:, :5]], dim=1)  # 45 points, 20 distinct
    chosen = farthest_point_sample(points, 20)[0]
    positions = {tuple(points[0, index].tolist()) for index in chosen.tolist()}
    assert len(positions) == 20
    chosen_np = farthest_point_sample_numpy(points[0].float().numpy(), 20)
    assert len({tuple(points[0, index].tolist()) for index in chosen_np.tolist()}) == 20


def test_deterministic_and_input_untouched(generator: torch.Generator) -> None:
    points = torch.rand(2, 300, 3, generator=generator, requires_grad=True)
    before = points.detach().clone()
    first = farthest_point_sample(points, 30)
    second = farthest_point_sample(points, 30)
    assert torch.equal(first, second)
    assert torch.equal(points.detach(), before)
    assert not first.requires_grad
    cloud = before[0].numpy()
    np.testing.assert_array_equal(
        farthest_point_sample_numpy(cloud, 30), farthest_point_sample_numpy(cloud.copy(), 30)
    )


def test_non_contiguous_and_half_inputs(generator: torch.Generator) -> None:
    base = torch.rand(2, 3, 200, generator=generator)
    view = base.transpose(1, 2)  # (2, 200, 3), non-contiguous
    assert torch.equal(
        farthest_point_sample(view, 20), farthest_point_sample(view.contiguous(), 20)
    )
    half = view.half()
    assert torch.equal(farthest_point_sample(half, 20), farthest_point_sample(half.float(), 20))


def test_scale_and_translation_invariance(generator: torch.Generator) -> None:
    points = torch.rand(1, 200, 3, generator=generator, dtype=torch.float64)
    moved = points * 1000.0 + torch.tensor([5.0, -3.0, 2.0], dtype=torch.float64)
    assert torch.equal(farthest_point_sample(points, 25), farthest_point_sample(moved, 25))


@pytest.mark.parametrize(
    ("array", "k", "start", "fragment"),
    [
        (np.zeros((2, 5, 3), np.float32), 2, 0, "expected shape (N, 3)"),
        (np.zeros((5, 3), np.int64), 2, 0, "expected dtype numpy float32/float64"),
        (np.full((5, 3), np.inf, np.float32), 2, 0, "expected finite coordinates"),
        (np.zeros((0, 3), np.float32), 1, 0, "at least 1 point"),
        (np.zeros((5, 3), np.float32), 6, 0, "k: expected 1 <= k <= 5"),
        (np.zeros((5, 3), np.float32), 2, 5, "start_index: expected 0 <= start_index <= 4"),
    ],
)
def test_numpy_front_end_rejects_bad_input(
    array: np.ndarray, k: int, start: int, fragment: str
) -> None:
    with pytest.raises(PointCloudError) as info:
        farthest_point_sample_numpy(array, k, start_index=start)
    assert fragment in str(info.value)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(generator: torch.Generator) -> None:
    points = torch.rand(4, 2000, 3, generator=generator, dtype=torch.float64)
    on_device = farthest_point_sample(points.cuda(), 200, start_index=1)
    assert on_device.device.type == "cuda"
    assert torch.equal(on_device.cpu(), farthest_point_sample(points, 200, start_index=1))


def test_agrees_with_fpsample(rng: np.random.Generator) -> None:
    # An independent compiled FPS implementation (optional dependency, used by the bench).
    fpsample = pytest.importorskip("fpsample")
    for start in (0, 123):
        cloud = rng.random((3000, 3)).astype(np.float32)
        expected = fpsample.fps_sampling(cloud, 256, start_idx=start).astype(np.int64)
        np.testing.assert_array_equal(
            farthest_point_sample_numpy(cloud, 256, start_index=start), expected
        )


def test_degenerate_clouds_still_give_distinct_indices() -> None:
    identical = torch.zeros(2, 12, 3)
    got = farthest_point_sample(identical, 12, start_index=3)
    expected = [3] + [i for i in range(12) if i != 3]  # ties go to the lowest unused index
    assert got.tolist() == [expected, expected]
    assert farthest_point_sample_numpy(identical[0].numpy(), 12, start_index=3).tolist() == expected
    assert _fps_batched_torch(identical, 12, 3).tolist() == [expected, expected]
    assert farthest_point_sample_naive(identical[0].numpy(), 12, 3).tolist() == expected
    two_spots = torch.cat([torch.zeros(1, 5, 3), torch.ones(1, 5, 3)], dim=1)
    chosen = farthest_point_sample(two_spots, 10)[0].tolist()
    assert chosen[:2] == [0, 5] and sorted(chosen) == list(range(10))


@pytest.mark.parametrize("threshold", [0, 10**9])
def test_cpu_kernels_agree(
    generator: torch.Generator, monkeypatch: pytest.MonkeyPatch, threshold: int
) -> None:
    # threshold 0: always the batched NumPy loop; 10**9: always fpsample (float32).
    points = torch.rand(3, 700, 3, generator=generator)
    expected = farthest_point_sample_naive_batched(points.numpy(), 90, 4)
    monkeypatch.setattr(fps_module, "_FPSAMPLE_MAX_TOTAL_POINTS", threshold)
    got = farthest_point_sample(points, 90, start_index=4)
    np.testing.assert_array_equal(got.numpy(), expected)
    np.testing.assert_array_equal(
        farthest_point_sample_numpy(points[1].numpy(), 90, start_index=4), expected[1]
    )
    degenerate = torch.zeros(1, 9, 3)
    assert farthest_point_sample(degenerate, 9).tolist() == [list(range(9))]


@pytest.mark.parametrize(("num", "k"), [(3640, 2048), (900, 128), (64, 64)])
def test_any_start_is_exact_fps_from_its_own_first_sample(rng: np.random.Generator, num: int, k: int) -> None:
    cloud = (rng.random((num, 3)) * np.array([0.1, 0.08, 0.01])).astype(np.float32)
    got = fps_module.farthest_point_sample_any_start(cloud, k)
    assert got.dtype == np.int64 and got.shape == (k,) and len(np.unique(got)) == k
    np.testing.assert_array_equal(got, farthest_point_sample_naive(cloud, k, int(got[0])))
    np.testing.assert_array_equal(got, fps_module.farthest_point_sample_any_start(cloud, k))  # deterministic


def test_any_start_handles_repeated_points_and_rejects_bad_input(rng: np.random.Generator) -> None:
    cloud = np.repeat(rng.random((100, 3)).astype(np.float32), 3, axis=0)
    got = fps_module.farthest_point_sample_any_start(cloud, 200)
    assert len(np.unique(got)) == 200
    assert len(np.unique(cloud[got[:100]], axis=0)) == 100  # every distinct point before a repeat
    with pytest.raises(PointCloudError, match="k"):
        fps_module.farthest_point_sample_any_start(cloud, 301)
    with pytest.raises(PointCloudError):
        fps_module.farthest_point_sample_any_start(np.full((5, 3), np.nan, np.float32), 2)
