"""Shared test fixtures."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """The test machine's cores are shared: one intra-op thread keeps the many tiny torch ops fast."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
