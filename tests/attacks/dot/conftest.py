"""The Dot tests' fixtures: latefusion, and a sticker fitted to it on the session's training-town frames."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks.dot import Dot, DotConfig
from robustdrive.models import load_model
from robustdrive.pipelines.dots import load_frames, split_frames


@pytest.fixture(scope="module")
def policy():
    return load_model("latefusion")


@pytest.fixture(scope="module")
def fitted(train_data, policy):
    torch.set_num_threads(1)
    fit, held = split_frames(load_frames(train_data, max_frames=48, seed=0), 0.2, seed=0)
    dot = Dot(DotConfig())
    weights = {k: v.clone() for k, v in policy.state_dict().items()}
    flags = [p.requires_grad for p in policy.parameters()]
    res = dot.fit(policy, fit, held_out=held, epochs=4, batch=8, lr=0.05, seed=0)
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in weights.items()), "fit changed the policy"
    assert [p.requires_grad for p in policy.parameters()] == flags and not policy.training
    return dot, res, fit, held
