"""Train/test split: held-out test seeds never enter training; subsets are deterministic."""

from __future__ import annotations

import pytest

from defgoal_sys.constants import TEST_SEED_OFFSET, TEST_SET_SIZE
from defgoal_sys.data.split import (
    SplitError,
    check_train_seeds,
    held_out_seeds,
    is_test_seed,
    subset_seeds,
    train_seeds,
    training_subsets,
)


def test_held_out_test_set_is_100_seeds_from_the_offset() -> None:
    seeds = held_out_seeds()
    assert len(seeds) == TEST_SET_SIZE == 100
    assert seeds[0] == TEST_SEED_OFFSET == 1_000_000 and seeds[-1] == 1_000_099
    assert all(is_test_seed(seed) for seed in seeds)
    assert held_out_seeds(3) == [1_000_000, 1_000_001, 1_000_002]
    with pytest.raises(SplitError, match="expected <= TEST_SET_SIZE = 100, got 101"):
        held_out_seeds(101)


def test_training_seeds_stay_below_the_test_range() -> None:
    assert train_seeds(3) == [0, 1, 2] and train_seeds(2, start=10) == [10, 11]
    assert not set(train_seeds(1000)) & set(held_out_seeds())
    assert train_seeds(1, start=TEST_SEED_OFFSET - 1) == [TEST_SEED_OFFSET - 1]
    with pytest.raises(SplitError, match="expected all < TEST_SEED_OFFSET"):
        train_seeds(2, start=TEST_SEED_OFFSET - 1)
    with pytest.raises(SplitError, match="got 2: \\[1000000, 1000005\\]"):
        check_train_seeds([3, 1_000_000, 1_000_005])
    with pytest.raises(SplitError, match="unique"):
        check_train_seeds([3, 3])
    with pytest.raises(SplitError, match="seed: expected >= 0, got -1"):
        check_train_seeds([-1])


def test_subsets_are_deterministic_sorted_and_order_independent() -> None:
    available = list(range(0, 300, 3))
    first = subset_seeds(available, 10, subset_seed=0)
    assert first == subset_seeds(list(reversed(available)), 10, subset_seed=0)
    assert first == sorted(first) and len(set(first)) == 10 and set(first) <= set(available)
    assert subset_seeds(available, 10, subset_seed=1) != first
    subsets = training_subsets(available, n=10, count=5, base_seed=0)
    assert len(subsets) == 5 and subsets[0] == first
    assert len({tuple(subset) for subset in subsets}) == 5
    assert subset_seeds(available, len(available), 7) == available


def test_subset_rejects_test_seeds_and_bad_sizes() -> None:
    with pytest.raises(SplitError, match="held-out"):
        subset_seeds([0, 1, TEST_SEED_OFFSET + 4], 2, 0)
    with pytest.raises(SplitError, match="n: expected <= 3 available training seeds, got 4"):
        subset_seeds([0, 1, 2], 4, 0)
    with pytest.raises(SplitError, match="n: expected >= 1, got 0"):
        subset_seeds([0, 1, 2], 0, 0)
    with pytest.raises(SplitError, match="subset_seed: expected an int, got float"):
        subset_seeds([0, 1, 2], 1, 0.5)  # type: ignore[arg-type]


def test_spare_test_seeds_follow_the_regular_ones() -> None:
    from defgoal_sys.data.split import spare_held_out_seeds

    spares = spare_held_out_seeds(3)
    assert spares == [1_000_100, 1_000_101, 1_000_102]
    assert all(is_test_seed(seed) for seed in spares)
    assert not set(spare_held_out_seeds()) & set(held_out_seeds())
    with pytest.raises(SplitError, match="expected <= TEST_SET_SIZE"):
        spare_held_out_seeds(101)
