"""The training recipe against inertia (causal confusion): speed dropout and pull-away oversampling."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import torch

from robustdrive.models import create_model
from robustdrive.training.dataset import DrivingDataset, ShardGroupedSampler, is_pullaway
from robustdrive.training.trainer import TrainConfig, drop_speed, train, training_recipe

from ._tiny import TinyPolicy


class RecordingTiny(TinyPolicy):
    """The tiny policy, recording the speed inputs it is trained on and the labelled frames (speed,
    last waypoint x) of every training batch."""

    def __init__(self) -> None:
        super().__init__()
        self.train_speeds: list[torch.Tensor] = []
        self.eval_speeds: list[torch.Tensor] = []
        self.train_frames: list[tuple[float, float]] = []

    def forward(self, feats):
        (self.train_speeds if self.training else self.eval_speeds).append(feats["speed"].detach().clone())
        return super().forward(feats)

    def loss(self, out, batch):
        if self.training:
            self.train_frames += [(round(float(s), 4), round(float(x), 4)) for s, x in zip(batch["speed"], batch["waypoints"][:, -1, 0])]
        return super().loss(out, batch)


def test_is_pullaway_needs_standstill_and_the_expert_moving_on():
    speed = np.array([0.0, 0.4, 0.6, 0.0, 0.2])
    wp = np.zeros((5, 4, 2), np.float32)
    wp[:, -1, 0] = [3.0, 1.5, 3.0, 0.2, 1.0]  # the last: exactly 1 m is not "more than 1 m"
    assert is_pullaway(speed, wp).tolist() == [True, True, False, False, False]
    assert is_pullaway(torch.tensor(speed), torch.tensor(wp)).tolist() == [True, True, False, False, False]


def test_sampler_repeats_visit_each_frame_that_often(smoke_data):
    ds = DrivingDataset(smoke_data, "train")
    repeats = np.ones(len(ds), np.int64)
    repeats[[0, 5]] = [4, 2]
    sampler = ShardGroupedSampler(ds, seed=0, repeats=repeats)
    order = list(sampler)
    assert len(order) == len(sampler) == len(ds) + 3 + 1
    counts = Counter(order)
    assert counts[0] == 4 and counts[5] == 2 and all(counts[i] == 1 for i in range(len(ds)) if i not in (0, 5))
    sampler.set_epoch(1)
    assert sorted(list(sampler)) == sorted(order) and list(sampler) != order  # a new shuffle of the same multiset
    with pytest.raises(ValueError, match="repeats"):
        ShardGroupedSampler(ds, repeats=np.zeros(len(ds), np.int64))


def test_drop_speed_zeroes_about_p_of_the_entries():
    torch.manual_seed(0)
    speed = torch.full((4000,), 5.0)
    assert torch.equal(drop_speed(speed, 0.0), speed)
    assert torch.equal(drop_speed(speed, 1.0), torch.zeros(4000))
    dropped = drop_speed(speed, 0.5)
    assert 0.45 < float((dropped == 0).float().mean()) < 0.55
    assert set(dropped.unique().tolist()) == {0.0, 5.0}


def test_recipe_comes_from_the_model_config_unless_the_train_config_sets_it():
    cfg = TrainConfig(model="latefusion", data="unused")
    assert training_recipe(cfg, create_model("latefusion")) == {"speed_dropout": 0.5, "pullaway_repeat": 4}
    assert training_recipe(cfg, create_model("transfuser")) == {"speed_dropout": 0.5, "pullaway_repeat": 4}
    # TransFuser+ has no speed input; its shipped card was trained without the recipe.
    assert training_recipe(cfg, create_model("transfuser_plus")) == {"speed_dropout": 0.0, "pullaway_repeat": 1}
    assert training_recipe(cfg, TinyPolicy()) == {"speed_dropout": 0.0, "pullaway_repeat": 1}  # no config: neutral
    override = TrainConfig(model="latefusion", data="unused", speed_dropout=0.0, pullaway_repeat=1)
    assert training_recipe(override, create_model("latefusion")) == {"speed_dropout": 0.0, "pullaway_repeat": 1}
    for bad in ({"speed_dropout": 1.5}, {"speed_dropout": -0.1}, {"pullaway_repeat": 0}, {"pullaway_repeat": 2.0}):
        with pytest.raises(ValueError):
            TrainConfig(model="x", data="unused", **bad)


def test_training_drops_the_speed_and_repeats_the_pullaway_frames(smoke_data, tmp_path):
    ds = DrivingDataset(smoke_data, "train")
    n_pull = int(ds.pullaway_mask().sum())
    assert n_pull >= 1  # smoke_00 starts at standstill with the expert driving off
    model = RecordingTiny()
    cfg = TrainConfig(model="tiny_test", data=str(smoke_data), epochs=2, batch=8, lr=1e-2, out=str(tmp_path),
                      speed_dropout=1.0, pullaway_repeat=3)
    res = train(cfg, progress=False, model_fn=lambda name: model)
    # Every training input speed is 0; validation sees the true speeds (the car drives off at up to ~6 m/s).
    assert model.train_speeds and all(bool((s == 0).all()) for s in model.train_speeds)
    assert float(torch.cat(model.eval_speeds).max()) > 3.0
    # Each epoch visits the pull-away frames 3 times and every other frame once.
    per_epoch = len(ds) + 2 * n_pull
    assert len(model.train_frames) == 2 * per_epoch
    pulls = [f for f in model.train_frames if is_pullaway(np.array([f[0]]), np.array([[[0, 0]] * 3 + [[f[1], 0]]]))[0]]
    assert len(pulls) == 2 * 3 * n_pull
    assert [h["samples"] for h in res.history] == [per_epoch, per_epoch]
    assert res.card["training"]["recipe"] == {"speed_dropout": 1.0, "pullaway_repeat": 3}
    val = res.card["validation"]
    assert 0.0 <= val["pullaway_go"] <= 1.0 and val["pullaway_ade_m"] >= 0.0


def test_a_neutral_recipe_changes_nothing(smoke_data, tmp_path):
    model = RecordingTiny()
    cfg = TrainConfig(model="tiny_test", data=str(smoke_data), epochs=1, batch=8, lr=1e-2, out=str(tmp_path))
    res = train(cfg, progress=False, model_fn=lambda name: model)
    ds = DrivingDataset(smoke_data, "train")
    assert len(model.train_frames) == len(ds) and "samples" not in res.history[0]
    assert float(torch.cat(model.train_speeds).max()) > 3.0  # true speeds
    assert res.card["training"]["recipe"] == {"speed_dropout": 0.0, "pullaway_repeat": 1}
