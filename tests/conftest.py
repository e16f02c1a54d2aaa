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


@pytest.fixture(scope="session")
def train_data(tmp_path_factory):
    """A tiny training-town data set: 48 frames, 12 from each of 4 routes of the train suite."""
    from robustdrive.training.collect import CollectConfig, collect

    cfg = CollectConfig(suite="train", frames=48, shard_frames=12, seed=0, noise=0.2, every=2)
    return collect(cfg, tmp_path_factory.mktemp("dotdata") / "train", executor="serial", progress=False).root

