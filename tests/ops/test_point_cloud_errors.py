"""Every op rejects bad input with PointCloudError naming the argument, expected and got."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch

from defgoal_sys.ops import (
    PointCloudError,
    chamfer_distance,
    check_points,
    earth_movers_distance,
    earth_movers_distance_approx,
    farthest_point_sample,
    knn_gather,
    knn_points,
    optimal_assignment,
)


def _good(batch: int = 2, num: int = 6) -> torch.Tensor:
    generator = torch.Generator().manual_seed(7)
    return torch.rand(batch, num, 3, generator=generator, dtype=torch.float64)


def _with_value(value: float) -> torch.Tensor:
    cloud = _good().clone()
    cloud[1, 2, 0] = value
    return cloud


# Each entry calls one op with ``bad`` in the position of the argument named ``arg``.
PAIRWISE_OPS: dict[str, Callable[[torch.Tensor, torch.Tensor], object]] = {
    "knn_points": lambda first, second: knn_points(first, second, 2),
    "chamfer_distance": chamfer_distance,
    "earth_movers_distance": earth_movers_distance,
    "earth_movers_distance_approx": earth_movers_distance_approx,
    "optimal_assignment": optimal_assignment,
}
FIRST_NAMES = {"knn_points": "query"}
SECOND_NAMES = {"knn_points": "points"}

BAD_CLOUDS = {
    "unbatched": (torch.rand(6, 3, dtype=torch.float64), "expected shape (B, N, 3)"),
    "last_dim_2": (torch.rand(2, 6, 2, dtype=torch.float64), "expected shape (B, N, 3)"),
    "four_dims": (torch.rand(1, 2, 6, 3, dtype=torch.float64), "expected shape (B, N, 3)"),
    "int_dtype": (torch.ones(2, 6, 3, dtype=torch.int64), "expected dtype"),
    "bool_dtype": (torch.ones(2, 6, 3, dtype=torch.bool), "expected dtype"),
    "nan": (_with_value(float("nan")), "1 NaN and 0 inf"),
    "inf": (_with_value(float("inf")), "0 NaN and 1 inf"),
    "neg_inf": (_with_value(float("-inf")), "0 NaN and 1 inf"),
    "empty_points": (torch.rand(2, 0, 3, dtype=torch.float64), "at least 1 point"),
    "empty_batch": (torch.rand(0, 6, 3, dtype=torch.float64), "batch size B >= 1"),
    "not_a_tensor": ([[[0.0, 0.0, 0.0]]], "expected a torch.Tensor or numpy.ndarray"),
}


def test_point_cloud_error_is_a_value_error() -> None:
    assert issubclass(PointCloudError, ValueError)


@pytest.mark.parametrize("op_name", sorted(PAIRWISE_OPS))
@pytest.mark.parametrize("case", sorted(BAD_CLOUDS))
@pytest.mark.parametrize("position", ["first", "second"])
def test_pairwise_ops_reject_bad_clouds(op_name: str, case: str, position: str) -> None:
    bad, fragment = BAD_CLOUDS[case]
    op = PAIRWISE_OPS[op_name]
    if position == "first":
        name = FIRST_NAMES.get(op_name, "a")
        call = lambda: op(bad, _good())  # noqa: E731
    else:
        name = SECOND_NAMES.get(op_name, "b")
        call = lambda: op(_good(), bad)  # noqa: E731
    with pytest.raises(PointCloudError) as info:
        call()
    message = str(info.value)
    assert message.startswith(f"{name}:"), message
    assert fragment in message
    assert "expected" in message


@pytest.mark.parametrize("op_name", sorted(PAIRWISE_OPS))
def test_pairwise_ops_reject_mismatched_batch(op_name: str) -> None:
    with pytest.raises(PointCloudError, match=r"expected batch size B = 2 .*got 3"):
        PAIRWISE_OPS[op_name](_good(batch=2), _good(batch=3))


@pytest.mark.parametrize("op_name", sorted(PAIRWISE_OPS))
def test_pairwise_ops_reject_mismatched_dtype(op_name: str) -> None:
    with pytest.raises(PointCloudError, match=r"expected dtype torch.float64 .*got torch.float32"):
        PAIRWISE_OPS[op_name](_good(), _good().float())


@pytest.mark.parametrize(
    "op", [earth_movers_distance, earth_movers_distance_approx, optimal_assignment]
)
def test_emd_rejects_unequal_sizes(op: Callable[..., torch.Tensor]) -> None:
    with pytest.raises(PointCloudError, match=r"b: expected N = 6 .*got 5"):
        op(_good(num=6), _good(num=5))


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, 65])
def test_emd_rejects_bad_worker_counts(workers: object) -> None:
    with pytest.raises(PointCloudError, match="num_workers"):
        earth_movers_distance(_good(), _good(), num_workers=workers)


@pytest.mark.parametrize("case", sorted(BAD_CLOUDS))
def test_farthest_point_sample_rejects_bad_clouds(case: str) -> None:
    bad, fragment = BAD_CLOUDS[case]
    with pytest.raises(PointCloudError, match="^points:") as info:
        farthest_point_sample(bad, 1)
    assert fragment in str(info.value)


@pytest.mark.parametrize(
    ("k", "start_index", "fragment"),
    [
        (0, 0, "k: expected 1 <= k <= 6"),
        (7, 0, "k: expected 1 <= k <= 6 = N (points per cloud), got 7"),
        (2.0, 0, "k: expected an int, got float"),
        (True, 0, "k: expected an int, got bool"),
        (2, 6, "start_index: expected 0 <= start_index <= 5"),
        (2, -1, "start_index: expected 0 <= start_index <= 5"),
    ],
)
def test_farthest_point_sample_rejects_bad_counts(
    k: object, start_index: int, fragment: str
) -> None:
    with pytest.raises(PointCloudError) as info:
        farthest_point_sample(_good(), k, start_index=start_index)
    assert fragment in str(info.value)


@pytest.mark.parametrize("k", [0, 7, -3, 2.5])
def test_knn_points_rejects_bad_k(k: object) -> None:
    with pytest.raises(PointCloudError, match="^k: expected"):
        knn_points(_good(num=4), _good(num=6), k)


def test_knn_gather_rejects_bad_arguments() -> None:
    features = torch.rand(2, 5, 4)
    good_idx = torch.zeros(2, 3, 2, dtype=torch.long)
    cases = [
        (features[0], good_idx, "features: expected a tensor of shape (B, N, C), got (5, 4)"),
        (features, good_idx[0], "idx: expected a tensor of shape (B, M, k), got (3, 2)"),
        (features, good_idx.int(), "idx: expected dtype torch.int64, got torch.int32"),
        (features, torch.zeros(3, 3, 2, dtype=torch.long), "idx: expected batch size B = 2"),
        (
            features,
            good_idx + 5,
            "idx: expected indices in [0, 5) (N of features), got range [5, 5]",
        ),
        (features, good_idx - 1, "got range [-1, -1]"),
        (torch.rand(2, 0, 4), good_idx, "features: expected non-empty (B, N, C), got (2, 0, 4)"),
        ("features", good_idx, "got str"),
    ]
    for bad_features, bad_idx, fragment in cases:
        with pytest.raises(PointCloudError) as info:
            knn_gather(bad_features, bad_idx)
        assert fragment in str(info.value)


@pytest.mark.parametrize(
    ("cloud", "kwargs", "just_outside"),
    [
        (_good(), {}, {"expected_batch_size": 3}),
        (_good().float(), {"min_points": 6}, {"min_points": 7}),
        (_good().half(), {}, {"expected_batched": False}),
        (np.zeros((4, 3), np.float32), {"expected_batched": False}, {"expected_batched": True}),
        (np.zeros((2, 4, 3), np.float64), {"min_points": 4, "expected_batch_size": 2}, {"min_points": 5}),
    ],
    ids=["float64", "float32_at_min_points", "float16", "numpy_unbatched", "numpy_at_both_limits"],
)
def test_check_points_accepts_valid_clouds_up_to_the_limits(cloud, kwargs: dict, just_outside: dict) -> None:
    before = cloud.clone() if isinstance(cloud, torch.Tensor) else cloud.copy()
    assert check_points(cloud, "points", **kwargs) is None
    # Untouched (no cast, no copy written back), and the next setting over is refused.
    assert type(cloud) is type(before) and cloud.dtype == before.dtype and (cloud == before).all()
    with pytest.raises(PointCloudError, match="^points: expected"):
        check_points(cloud, "points", **{**kwargs, **just_outside})


def test_check_points_numpy_and_limits() -> None:
    cases = [
        (
            np.zeros((4, 3), np.int32),
            {"expected_batched": False},
            "expected dtype numpy float32/float64, got int32",
        ),
        (np.zeros((4, 3), np.float32), {}, "expected shape (B, N, 3), got (4, 3)"),
        (
            np.zeros((2, 4, 3), np.float32),
            {"expected_batched": False},
            "expected shape (N, 3), got (2, 4, 3)",
        ),
        (np.full((4, 3), np.nan, np.float32), {"expected_batched": False}, "12 NaN and 0 inf"),
        (
            np.zeros((2, 3, 3), np.float32),
            {"min_points": 4},
            "expected at least 4 point(s) per cloud, got N = 3",
        ),
        (np.zeros((2, 3, 3), np.float32), {"expected_batch_size": 5}, "expected batch size B = 5"),
    ]
    for array, kwargs, fragment in cases:
        with pytest.raises(PointCloudError) as info:
            check_points(array, "cloud", **kwargs)
        assert str(info.value).startswith("cloud:")
        assert fragment in str(info.value)
