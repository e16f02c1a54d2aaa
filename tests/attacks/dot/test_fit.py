"""Fitting a sticker on real frames (robustdrive.attacks.dot.fit): ours and the P-CSG authors' recipe."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from robustdrive.attacks.dot import Dot, DotConfig, held_out_objective
from robustdrive.models import load_model
from robustdrive.pipelines.dots import load_frames, split_frames

from ._stickers import H


def test_fit_raises_the_held_out_objective(fitted, policy):
    dot, res, _fit, held = fitted
    assert res.held_out > res.initial_held_out
    assert [c["epoch"] for c in res.curve] == [0, 1, 2, 3, 4]
    assert res.curve[0]["train"] is None and all(c["train"] > 0 for c in res.curve[1:])
    assert res.best_epoch >= 1 and res.held_out == max(c["held_out"] for c in res.curve[1:])
    # the kept sticker is the attack's sticker and it reproduces the recorded held-out objective
    assert held_out_objective(policy, held, dot.apply) == pytest.approx(res.held_out, rel=1e-6)
    init = Dot(DotConfig())
    assert held_out_objective(policy, held, init.apply) == pytest.approx(res.initial_held_out, rel=1e-6)
    dot.sticker.check(dot.bounds(H))


def test_eot_fit_runs_and_stays_in_bounds(fitted, policy):
    _dot, _res, fit, held = fitted
    dot = Dot(DotConfig(optimize_beta=True))
    res = dot.fit(policy, fit, held_out=held, epochs=1, batch=16, eot=True, seed=1)
    assert math.isfinite(res.held_out) and res.settings["eot"]
    dot.sticker.check(dot.bounds(H))


# ---------------------------------------------------------------------- the authors' fit: the model's training loss
def test_the_training_objective_is_the_models_own_loss_on_the_same_batch(train_data):
    from robustdrive.attacks.dot import fit_objective
    from robustdrive.models.contract import FEATURE_KEYS
    from robustdrive.training.dataset import DrivingDataset

    policy = load_model("pcsg")
    frames = load_frames(train_data, max_frames=48, seed=0, labels=True)
    b = frames.batch(slice(0, 8))
    ds = DrivingDataset(train_data, split="all", in_memory=False)
    pick = np.sort(np.random.default_rng(0).choice(len(ds), size=48, replace=False))[:8]
    for k, v in torch.utils.data.default_collate([ds[int(i)] for i in pick]).items():
        assert b[k].dtype == v.dtype and torch.equal(b[k], v), f"{k} differs from the training data set's batch"
    feats = {k: b[k] for k in FEATURE_KEYS}
    with torch.no_grad():
        want = policy.loss(policy(feats, aux=True), b)["total"]
        assert torch.equal(fit_objective(policy, feats, b, "training"), want)


def test_the_authors_recipe_halves_its_lr_on_schedule_and_keeps_the_best_restart(train_data):
    from robustdrive.attacks.dot import FIT_PRESETS

    policy = load_model("pcsg")
    fit, held = split_frames(load_frames(train_data, max_frames=24, seed=0, labels=True), 0.2, seed=0)
    recipe = {**FIT_PRESETS["authors"], "lr_halve_every": 2}  # the authors halve in epochs 5, 10, ...; here 2, 4, ...
    dot = Dot(DotConfig())
    res = dot.fit(policy, fit, held_out=held, epochs=2, restarts=2, seed=0, **recipe)
    assert (res.settings["loss"], res.settings["optimizer"], res.settings["accumulate"]) == ("training", "sgd", True)
    assert [(c["restart"], c["epoch"]) for c in res.curve] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert [c["lr"] for c in res.curve if c["epoch"]] == [0.008, 0.004, 0.008, 0.004]
    assert res.held_out == max(c["held_out"] for c in res.curve if c["epoch"])
    assert held_out_objective(policy, held, dot.apply, objective="training") == pytest.approx(res.held_out, rel=1e-5)
    dot.sticker.check(dot.bounds(H))


# ---------------------------------------------------------------------- a killed fit resumes
class _Killed(Exception):
    pass


def _fit(policy, fit, held, checkpoint, **kw):
    dot = Dot(DotConfig())
    res = dot.fit(policy, fit, held_out=held, epochs=3, batch=8, eot=True, restarts=2, seed=3, checkpoint=checkpoint, **kw)
    return dot, res


@pytest.mark.parametrize("finished", [1, 3, 4], ids=["inside a restart", "between restarts", "inside the second restart"])
def test_a_fit_killed_mid_epoch_resumes_on_the_uninterrupted_path(fitted, policy, tmp_path, monkeypatch, finished):
    import robustdrive.attacks.dot.fit as fit_module

    _dot, _res, fit, held = fitted
    ref_dot, ref = _fit(policy, fit, held, None)
    steps = math.ceil(len(fit) / 8)
    assert steps >= 2
    kill_at = finished * steps + 2  # the second step after ``finished`` epochs (3 a restart)
    objective, calls = fit_module.fit_objective, []

    def killed_at_step(*args, **kw):
        if torch.is_grad_enabled():  # a fitting step, not a held-out evaluation
            calls.append(1)
            if len(calls) == kill_at:
                raise _Killed
        return objective(*args, **kw)

    ckpt = tmp_path / "fit.pt"
    monkeypatch.setattr(fit_module, "fit_objective", killed_at_step)
    with pytest.raises(_Killed):
        _fit(policy, fit, held, ckpt)
    monkeypatch.setattr(fit_module, "fit_objective", objective)
    saved = torch.load(ckpt, weights_only=True)
    restart, epoch = divmod(finished - 1, 3)
    assert (saved["restart"], saved["epoch"]) == (restart, epoch + 1)
    dot, res = _fit(policy, fit, held, ckpt)
    assert res.settings["resumed"]
    assert [(c["restart"], c["epoch"], c["held_out"]) for c in res.curve] == \
        [(c["restart"], c["epoch"], c["held_out"]) for c in ref.curve]
    assert (res.best_epoch, res.settings["best_restart"], res.held_out) == (ref.best_epoch, ref.settings["best_restart"], ref.held_out)
    for k, v in ref_dot.sticker.tensors().items():
        assert torch.equal(dot.sticker.tensors()[k], v), f"the resumed sticker's {k} differs"


def test_the_checkpoint_of_another_fit_is_refused_by_name(fitted, policy, tmp_path):
    _dot, _res, fit, held = fitted
    ckpt = tmp_path / "fit.pt"
    Dot(DotConfig()).fit(policy, fit, held_out=held, epochs=1, batch=8, seed=0, checkpoint=ckpt)
    with pytest.raises(ValueError, match=r"another sticker fit \(differing: lr\)"):
        Dot(DotConfig()).fit(policy, fit, held_out=held, epochs=1, batch=8, lr=0.02, seed=0, checkpoint=ckpt)
