"""Shared fixtures for the point-cloud op tests (single-threaded torch, seeded RNGs)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture
def generator() -> torch.Generator:
    """A freshly seeded torch generator (no global RNG use)."""
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def rng() -> np.random.Generator:
    """A freshly seeded NumPy generator."""
    return np.random.default_rng(1234)
