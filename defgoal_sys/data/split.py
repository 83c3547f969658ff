"""Train/test seed split and the random training subsets of the paper's study.

Training seeds are ``0, 1, 2, ...`` (below :data:`TEST_SEED_OFFSET`). The test set is the
:data:`TEST_SET_SIZE` = 100 held-out configurations with seeds ``TEST_SEED_OFFSET + i``;
they never enter training. The 10-demo models are trained 5 times on 5 random subsets
(:func:`training_subsets`), each drawn with its own ``numpy.random.Generator`` seed.
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable

import numpy as np

from defgoal_sys.constants import TEST_SEED_OFFSET, TEST_SET_SIZE


class SplitError(ValueError):
    """An invalid split request (test seeds in training, sizes out of range, ...)."""


def _check_int(value: object, name: str, minimum: int) -> int:
    """Validates an int (not bool) ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise SplitError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise SplitError(f"{name}: expected >= {minimum}, got {value}")
    return int(value)


def is_test_seed(seed: int) -> bool:
    """True for seeds of the held-out test range (``>= TEST_SEED_OFFSET``)."""
    return seed >= TEST_SEED_OFFSET


def held_out_seeds(count: int = TEST_SET_SIZE) -> list[int]:
    """The first ``count`` held-out test seeds.

    Args:
        count: ``1 <= count <= TEST_SET_SIZE`` (default 100, the paper's test set).

    Returns:
        ``[TEST_SEED_OFFSET, ..., TEST_SEED_OFFSET + count - 1]``.
    """
    count = _check_int(count, "count", 1)
    if count > TEST_SET_SIZE:
        raise SplitError(f"count: expected <= TEST_SET_SIZE = {TEST_SET_SIZE}, got {count}")
    return list(range(TEST_SEED_OFFSET, TEST_SEED_OFFSET + count))


def spare_held_out_seeds(count: int = TEST_SET_SIZE) -> list[int]:
    """Replacement test seeds, after the :data:`TEST_SET_SIZE` regular ones.

    A held-out configuration whose rollout could not be simulated (the demonstrator's run
    raised, e.g. diverged) has no recorded outcome; the test-set collector then takes the
    next spare seed so the test set still reaches its size. Spares are test seeds too.

    Args:
        count: ``1 <= count <= TEST_SET_SIZE``.

    Returns:
        ``[TEST_SEED_OFFSET + TEST_SET_SIZE, ..., + count - 1]``.
    """
    count = _check_int(count, "count", 1)
    if count > TEST_SET_SIZE:
        raise SplitError(f"count: expected <= TEST_SET_SIZE = {TEST_SET_SIZE}, got {count}")
    first = TEST_SEED_OFFSET + TEST_SET_SIZE
    return list(range(first, first + count))


def train_seeds(count: int, start: int = 0) -> list[int]:
    """``count`` consecutive training seeds from ``start``.

    Raises:
        SplitError: If the range would reach into the test seeds.
    """
    count = _check_int(count, "count", 1)
    start = _check_int(start, "start", 0)
    if start + count > TEST_SEED_OFFSET:
        raise SplitError(
            f"training seeds {start}..{start + count - 1}: expected all < TEST_SEED_OFFSET "
            f"= {TEST_SEED_OFFSET} (the held-out test range)"
        )
    return list(range(start, start + count))


def check_train_seeds(seeds: Iterable[int]) -> list[int]:
    """Validates training seeds: non-negative ints, unique, none from the test range.

    Args:
        seeds: Candidate training seeds.

    Returns:
        The seeds, sorted.

    Raises:
        SplitError: If any seed is invalid, repeated or a held-out test seed.
    """
    values = [_check_int(seed, "seed", 0) for seed in seeds]
    if len(set(values)) != len(values):
        raise SplitError(f"training seeds: expected unique seeds, got {len(values)} with repeats")
    leaked = sorted(seed for seed in values if is_test_seed(seed))
    if leaked:
        raise SplitError(
            f"training seeds: expected none >= TEST_SEED_OFFSET = {TEST_SEED_OFFSET} (held-out "
            f"test set), got {len(leaked)}: {leaked[:10]}"
        )
    return sorted(values)


def subset_seeds(available_train_seeds: Iterable[int], n: int, subset_seed: int) -> list[int]:
    """A deterministic random subset of ``n`` training seeds (without replacement).

    The draw depends only on the sorted set of available seeds, ``n`` and ``subset_seed``
    (``numpy.random.default_rng(subset_seed)``), not on the input order.

    Args:
        available_train_seeds: Seeds present in the training dataset.
        n: Subset size, ``1 <= n <= len(available_train_seeds)``.
        subset_seed: Seed of the generator, >= 0.

    Returns:
        ``n`` seeds, sorted ascending.

    Raises:
        SplitError: If the seeds are invalid (incl. test seeds) or ``n`` is out of range.
    """
    pool = check_train_seeds(available_train_seeds)
    n = _check_int(n, "n", 1)
    subset_seed = _check_int(subset_seed, "subset_seed", 0)
    if n > len(pool):
        raise SplitError(f"n: expected <= {len(pool)} available training seeds, got {n}")
    generator = np.random.default_rng(subset_seed)
    chosen = generator.choice(len(pool), size=n, replace=False)
    return sorted(pool[index] for index in chosen)


def training_subsets(
    available_train_seeds: Iterable[int], n: int = 10, count: int = 5, base_seed: int = 0
) -> list[list[int]]:
    """``count`` random subsets of size ``n`` (the paper's 10-demo x5 study).

    Subset ``i`` is :func:`subset_seeds` with ``subset_seed = base_seed + i``; different
    subsets may share seeds (each is an independent draw, as in the paper).

    Returns:
        ``count`` sorted lists of ``n`` seeds.
    """
    pool = check_train_seeds(available_train_seeds)
    count = _check_int(count, "count", 1)
    base_seed = _check_int(base_seed, "base_seed", 0)
    return [subset_seeds(pool, n, base_seed + index) for index in range(count)]
