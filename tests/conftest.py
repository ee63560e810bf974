"""Shared test fixtures."""
from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Run every test on one intra-op thread: the tensors here are tiny, and two threads on a
    busy 2-core machine make single ops ~100x slower (see NSDConfig.num_threads)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
