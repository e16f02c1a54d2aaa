"""A tiny data set collected once per session: 40 frames at 2 Hz, 20 from each smoke route, traffic on."""

from __future__ import annotations

from pathlib import Path

import pytest

from robustdrive.training.collect import CollectConfig, Collection, collect

SMOKE = CollectConfig(suite="smoke", frames=40, shard_frames=20, seed=0, noise=0.2, every=5)


@pytest.fixture(scope="session")
def smoke_collection(tmp_path_factory) -> Collection:
    return collect(SMOKE, tmp_path_factory.mktemp("data") / "smoke", executor="serial", progress=False)


@pytest.fixture(scope="session")
def smoke_data(smoke_collection) -> Path:
    """The data directory (treat as read-only: copy it for tests that write)."""
    return smoke_collection.root
