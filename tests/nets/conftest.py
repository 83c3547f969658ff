"""Shared settings for the network tests: one thread (the machine has two cores shared by
the whole team; thread count does not matter for these checks)."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _single_thread() -> None:
    torch.set_num_threads(1)
