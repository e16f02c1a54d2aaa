"""Fixtures of every test: torch on one thread (the machine is shared; small models run fastest
on one thread of a busy 2-core machine), restored afterwards; the small data sets collected once a
session (training-town frames for stickers; ``smoke_data``, 40 frames at 2 Hz, 20 from each smoke
route with traffic on, for the data, training and command-line tests); a user zoo holding a
retrained checkpoint, whose shipped sticker no longer fits it."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from robustdrive.config import HOME_ENV
from robustdrive.training.collect import CollectConfig, Collection, collect


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def train_data(tmp_path_factory):
    """A tiny training-town data set: 48 frames, 12 from each of 4 routes of the train suite."""
    cfg = CollectConfig(suite="train", frames=48, shard_frames=12, seed=0, noise=0.2, every=2)
    return collect(cfg, tmp_path_factory.mktemp("dotdata") / "train", executor="serial", progress=False).root


SMOKE = CollectConfig(suite="smoke", frames=40, shard_frames=20, seed=0, noise=0.2, every=5)


@pytest.fixture(scope="session")
def smoke_collection(tmp_path_factory) -> Collection:
    return collect(SMOKE, tmp_path_factory.mktemp("data") / "smoke", executor="serial", progress=False)


@pytest.fixture(scope="session")
def smoke_data(smoke_collection) -> Path:
    """The data directory (treat as read-only: copy it for tests that write)."""
    return smoke_collection.root


PREVIOUS_MODELS = Path(__file__).resolve().parents[1] / "reports" / "pcsg_dagger_zoo" / "models"  # the zoo before the fair one


@pytest.fixture
def retrained_home(tmp_path, monkeypatch):
    """A user zoo ($ROBUSTDRIVE_HOME) holding another latefusion than the shipped one (the previous zoo's
    checkpoint, which the shipped stickers were not fitted to) and no stickers."""
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    for suffix in (".json", ".safetensors"):
        shutil.copy(PREVIOUS_MODELS / f"latefusion{suffix}", home / "models")
    monkeypatch.setenv(HOME_ENV, str(home))
    return home
