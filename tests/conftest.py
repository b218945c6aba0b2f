"""Fixtures shared by the whole test suite."""

from __future__ import annotations

import pytest


@pytest.fixture
def one_thread():
    """Run torch on one thread for the test: the tests use small batches, where one thread is as
    fast and does not fight the other processes of a 2-core machine. Use it in a test module with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
