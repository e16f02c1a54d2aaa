"""The checkpoints shipped in the top-level models/ directory load and drive."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robustdrive.models import list_models, load_model
from robustdrive.models._zoo import read_card
from robustdrive.sim.env import TownEnv

SHIPPED = [m for m in list_models() if m != "expert" and read_card(m) is not None]


@pytest.fixture(scope="module")
def frame():
    env = TownEnv(config={"suite": "smoke", "route": 0})
    return env.reset(seed=0)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoint_loads_and_plans(name, frame):
    obs, info = frame
    model = load_model(name)
    card = read_card(name)
    assert not model.training
    assert card["parameters"] == sum(p.numel() for p in model.parameters())
    with torch.no_grad():
        wp = model(model.preprocess(obs))["waypoints"]
    assert wp.shape == (1, 4, 2) and torch.isfinite(wp).all()
    # At the start of smoke_00 the road ahead is straight: a trained planner points forward.
    assert float(wp[0, -1, 0]) > abs(float(wp[0, -1, 1]))
    control = model.controller()
    assert control is not None
    assert np.isfinite(card["validation"]["ade_m"])


AUX_ONLY = {"pcsg": {"seg_front", "seg_bev"},
            "transfuser_plus": {"depth", "seg_front", "seg_bev", "heatmap", "size", "offset", "yaw_class", "yaw_res"}}


@pytest.mark.parametrize("name", ["pcsg", "transfuser_plus", "interfuser"])
def test_driving_skips_the_training_only_heads_and_plans_the_same(name, frame):
    obs, _info = frame
    model = load_model(name)
    feats = model.preprocess(obs)
    with torch.no_grad():
        full = model(feats)
    planned = model.plan(feats)
    assert AUX_ONLY.get(name, set()) <= set(full) and not AUX_ONLY.get(name, set()) & set(planned)
    assert set(planned) == set(full) - AUX_ONLY.get(name, set())
    for key, value in planned.items():
        assert torch.equal(value, full[key]), key
