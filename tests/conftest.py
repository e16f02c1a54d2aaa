"""Fixtures of every test: torch on one thread (the machine is shared; small models run fastest
on one thread of a busy 2-core machine), restored afterwards."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
