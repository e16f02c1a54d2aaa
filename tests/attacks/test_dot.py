"""The Dot lens sticker and its random control (robustdrive.attacks.dot)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from robustdrive.attacks import create_attack, list_attacks
from robustdrive.attacks.dot import (
    DOTS_DIR,
    Dot,
    DotConfig,
    DotParametrisation,
    RandomDots,
    Sticker,
    dot_bounds,
    held_out_objective,
)
from robustdrive.models import load_model
from robustdrive.pipelines.dots import load_frames, split_frames

H, W = 64, 160  # the default camera


C = (32 / 63, 80 / 159)  # normalised centre of pixel (32, 80): c * (H - 1, W - 1)


def one_dot(center, color, alpha, radius, beta=2.0, size=(H, W)) -> dict:
    return {"image_size": list(size), "center": [list(center)], "color": [list(color)], "alpha": [alpha],
            "radius_px": [radius], "beta": [beta]}


# ---------------------------------------------------------------------- the blend
def test_registered():
    assert {"dot", "random_dots"} <= set(list_attacks())
    assert create_attack("dot").tag == "dot,preset=pcsg"  # the preset, not the model: shell-safe, no glob brackets
    assert create_attack("dot", optimize_beta=True).tag == "dot,preset=pcsg,beta"
    assert create_attack("random_dots", preset="li2019").tag == "random_dots,preset=li2019"


def test_single_dot_hand_computed_pixels():
    # one dot centred on pixel (32, 80), r = 2 px, alpha 0.3, beta 2, over a flat 0.2 image
    atk = create_attack("dot", n_dots=1, sticker=one_dot(C, (1.0, 0.0, 0.5), 0.3, 2.0))
    x = torch.full((1, 3, H, W), 0.2)
    y = atk.perturb(None, {"rgb": x})[0]
    # centre: m = 0.3 exp(-((1e-6 / 4) ** 2)) = 0.3 (to 1e-13): (1 - m) 0.2 + m g
    assert y[:, 32, 80].tolist() == pytest.approx([0.44, 0.14, 0.29], abs=1e-6)
    # one pixel right: d^2 = 1, rho^2 = 0.25, m = 0.3 exp(-0.0625) = 0.281824...
    m = 0.3 * math.exp(-(((1 + 1e-6) / 4) ** 2))
    assert m == pytest.approx(0.2818239, abs=1e-6)
    assert y[:, 32, 81].tolist() == pytest.approx([(1 - m) * 0.2 + m, (1 - m) * 0.2, (1 - m) * 0.2 + 0.5 * m], abs=1e-6)
    # two rows up: d^2 = 4, rho^2 = 1, m = 0.3 / e
    m = 0.3 * math.exp(-(((4 + 1e-6) / 4) ** 2))
    assert y[0, 30, 80].item() == pytest.approx((1 - m) * 0.2 + m, abs=1e-6)
    # diagonal (29, 77): d^2 = 9 + 9 = 18 -> rho^2 = 4.5, m = 0.3 exp(-20.25) ~ 4.8e-10
    m = 0.3 * math.exp(-(((18 + 1e-6) / 4) ** 2))
    assert y[0, 29, 77].item() == pytest.approx((1 - m) * 0.2 + m, abs=1e-7)
    # far away the image is untouched (m underflows to 0)
    assert torch.equal(y[:, :10], x[0, :, :10])


def test_beta_is_the_exponent_of_the_normalised_squared_distance():
    atk = create_attack("dot", n_dots=1, optimize_beta=True, sticker=one_dot(C, (1.0, 1.0, 1.0), 0.3, 2.0, beta=0.5))
    y = atk.apply(torch.zeros(1, 3, H, W))
    m = 0.3 * math.exp(-(((4 + 1e-6) / 4) ** 0.5))  # two columns right of the centre
    assert y[0, 0, 32, 82].item() == pytest.approx(m, abs=1e-6)


def test_dots_blend_in_sequence():
    # two dots on the same pixel: x1 = (1 - m1) x + m1 g1, x2 = (1 - m2) x1 + m2 g2 (order matters)
    s = {"image_size": [H, W], "center": [list(C), list(C)], "color": [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
         "alpha": [0.3, 0.2], "radius_px": [2.0, 3.0], "beta": [2.0, 2.0]}
    y = create_attack("dot", n_dots=2, sticker=s).apply(torch.full((1, 3, H, W), 0.5))[0, :, 32, 80]
    x1 = [0.7 * 0.5 + 0.3 * g for g in (1.0, 0.0, 0.0)]
    x2 = [0.8 * v + 0.2 * g for v, g in zip(x1, (0.0, 0.0, 1.0))]
    assert y.tolist() == pytest.approx(x2, abs=1e-6)


def test_zero_opacity_is_exactly_clean():
    k = 9
    s = Sticker.initial(k, dot_bounds("pcsg", H), (H, W)).to_dict()
    s["alpha"] = [0.0] * k
    x = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(1))
    assert torch.equal(create_attack("dot", sticker=s).perturb(None, {"rgb": x}), x)


@pytest.mark.parametrize("preset,beta", [("pcsg", False), ("pcsg", True), ("li2019", False)])
def test_output_stays_in_unit_interval(preset, beta):
    rnd = create_attack("random_dots", preset=preset, optimize_beta=beta)
    g = torch.Generator().manual_seed(0)
    for seed in range(5):
        for x in (torch.zeros(1, 3, H, W), torch.ones(1, 3, H, W), torch.rand(2, 3, H, W, generator=g)):
            y = rnd.perturb(None, {"rgb": x}, states=[rnd.new_state(seed) for _ in range(len(x))])
            assert y.shape == x.shape and float(y.min()) >= 0.0 and float(y.max()) <= 1.0
    y = create_attack("dot", preset=preset, optimize_beta=beta).apply(torch.ones(1, 3, H, W))
    assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0


def test_gradient_reaches_every_parameter():
    sticker = Sticker.initial(9, dot_bounds("pcsg", H, optimize_beta=True), (H, W))
    param = DotParametrisation(sticker, dot_bounds("pcsg", H, optimize_beta=True))
    assert param.free() == ["center", "color", "alpha", "radius_px", "beta"]
    g = torch.Generator().manual_seed(0)
    x, target = torch.rand(2, 3, H, W, generator=g), torch.rand(2, 3, H, W, generator=g)
    from robustdrive.attacks.dot import blend

    ((blend(x, **param()) - target) ** 2).sum().backward()
    for name, u in param.named_parameters():
        assert u.grad is not None and torch.isfinite(u.grad).all(), name
        assert (u.grad.abs() > 0).all(), f"{name}: no gradient on some dot"
    # li2019 fixes alpha and r: only centres and colours are fitted
    assert DotParametrisation(sticker, dot_bounds("li2019", H)).free() == ["center", "color"]


def test_initial_grid_and_bounds():
    b = dot_bounds("pcsg", H)
    assert b.alpha == (0.0, 0.3) and b.radius_px == (2.0, 10.0) and b.beta == (2.0, 2.0)
    assert dot_bounds("pcsg", 160).radius_px == (2.0, 25.0)
    assert dot_bounds("li2019", H).alpha == (0.9, 0.9) and dot_bounds("li2019", H).radius_px == (10.0, 10.0)
    s = Sticker.initial(9, b, (H, W))
    assert sorted({tuple(c) for c in s.center.tolist()}) == [(r, c) for r in (0.25, 0.5, 0.75) for c in (0.25, 0.5, 0.75)]
    assert torch.equal(s.color, torch.full((9, 3), 0.5))
    s.check(b)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="preset"):
        create_attack("dot", preset="huge")
    with pytest.raises(ValueError, match="n_dots"):
        create_attack("dot", n_dots=0)
    with pytest.raises(ValueError, match="alpha must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.5, 2.0))  # alpha_max is 0.3
    with pytest.raises(ValueError, match="radius_px must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 11.0))  # r_max is 25 * 64 / 160 = 10 px
    with pytest.raises(ValueError, match="radius_px must lie in"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 1.0))  # r_min is 2 px
    with pytest.raises(ValueError, match="1 dots, but n_dots=9"):
        create_attack("dot", sticker=one_dot(C, (1, 1, 1), 0.3, 2.0))
    with pytest.raises(ValueError, match="made for 64x160"):
        create_attack("dot", n_dots=1, sticker=one_dot(C, (1, 1, 1), 0.3, 2.0)).apply(torch.zeros(1, 3, 128, 320))


# ---------------------------------------------------------------------- the control
def test_random_dots_respect_bounds_and_are_reproducible_per_seed():
    for preset, beta in (("pcsg", False), ("pcsg", True), ("li2019", False)):
        rnd = create_attack("random_dots", preset=preset, optimize_beta=beta)
        b = dot_bounds(preset, H, beta)
        for seed in range(20):
            s = rnd.sample(H, W, rnd.new_state(seed))
            s.check(b)
        if preset == "li2019":
            assert torch.all(s.alpha == 0.9) and torch.all(s.radius_px == 10.0)
    rnd = RandomDots(RandomDots.Config())
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    episode = rnd.new_state(7)
    a1 = rnd.perturb(None, {"rgb": x}, states=[episode])
    s1 = rnd.sample(H, W, episode).to_dict()
    assert torch.equal(rnd.perturb(None, {"rgb": x}, states=[episode]), a1)  # the same sticker for the whole episode
    assert rnd.sample(H, W, rnd.new_state(8)).to_dict() != s1
    assert rnd.sample(H, W, rnd.new_state(7)).to_dict() == s1
    other = create_attack(**rnd.to_spec())
    assert torch.equal(other.perturb(None, {"rgb": x}, states=[other.new_state(7)]), a1)


# ---------------------------------------------------------------------- fitting on real frames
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


def test_save_load_round_trip(fitted, tmp_path):
    dot, res, _fit, _held = fitted
    path = dot.save(tmp_path / "lf.json", model={"name": "latefusion"})
    assert path.is_file() and path.with_suffix(".png").is_file() and (tmp_path / "lf_loss.png").is_file()
    rec = json.loads(path.read_text())
    assert rec["image_size"] == [H, W] and rec["n_dots"] == 9 and rec["preset"] == "pcsg"
    assert rec["bounds"]["alpha"] == [0.0, 0.3] and rec["bounds"]["radius_px"] == [2.0, 10.0]
    assert rec["held_out_loss"] == res.held_out and rec["initial_held_out_loss"] == res.initial_held_out
    assert len(rec["fit"]["curve"]) == 5 and rec["data"]["fit"]["routes"] and rec["data"]["held_out"]["seed"] == 0
    assert not set(rec["data"]["fit"]["routes"]) & set(rec["data"]["held_out"]["routes"])
    x = torch.rand(2, 3, H, W, generator=torch.Generator().manual_seed(3))
    want = dot.apply(x)
    loaded = Dot.load(path)
    assert torch.equal(loaded.apply(x), want) and loaded.record["held_out_loss"] == res.held_out
    assert torch.equal(create_attack("dot", path=str(path)).apply(x), want)
    # the spec alone (inline physical parameters, no file) rebuilds the sticker in another process
    spec = json.loads(json.dumps(dot.to_spec()))
    moved = tmp_path / "elsewhere" / "lf.json"  # the same sticker in another checkout: the same run identity
    moved.parent.mkdir()
    moved.write_bytes(path.read_bytes())
    assert create_attack("dot", path=str(moved)).to_spec() == create_attack("dot", path=str(path)).to_spec() == spec
    path.unlink()
    assert torch.equal(create_attack(spec["name"], spec["params"]).apply(x), want)
    assert not torch.equal(want, x)


def test_the_config_is_pure_and_the_attack_reads_its_sticker_file(tmp_path):
    """DotConfig reads no file (a path is data); Dot reads it, and a wrong or contradicting one is one clear error."""
    missing = tmp_path / "none.json"
    assert DotConfig(path=str(missing)).sticker is None  # no file read while building the config
    with pytest.raises(ValueError, match=f"dot sticker {missing} does not exist"):
        Dot(DotConfig(path=str(missing)))
    shipped = DOTS_DIR / "latefusion.json"
    dot = Dot(DotConfig(path=str(shipped)))
    assert dot.config.sticker == json.loads(shipped.read_text())["sticker"] and dot.record["attack"] == "dot"
    with pytest.raises(ValueError, match="dot n_dots=4 contradicts the sticker"):
        Dot(DotConfig(n_dots=4, path=str(shipped)))


# ---------------------------------------------------------------------- the committed stickers
COMMITTED = sorted(DOTS_DIR.glob("*.json"))


def test_stickers_are_committed():
    assert COMMITTED, f"no committed stickers in {DOTS_DIR}"


@pytest.mark.parametrize("path", COMMITTED, ids=[p.stem for p in COMMITTED])
def test_committed_sticker_loads_and_beats_its_controls(path):
    dot = Dot.load(path)
    rec = dot.record
    recipe = rec.get("fit_recipe", "robustdrive")
    assert path.stem == rec["model"]["name"] + ("" if recipe == "robustdrive" else f"-{recipe}")
    assert rec["data"]["fit"]["in_distribution"] is False
    assert rec["held_out_loss"] > rec["initial_held_out_loss"]
    c = rec["controls"] if rec["loss"] == "expert_l1" else rec["controls"]["training_loss"]  # the fit's own objective
    assert c["fitted"] == pytest.approx(rec["held_out_loss"], rel=1e-4)
    assert c["fitted"] > c["random_mean"] and len(c["random"]) >= 5
    h, w = rec["image_size"]
    dot.sticker.check(dot.bounds(h))
    y = dot.apply(torch.rand(1, 3, h, w))
    assert 0.0 <= float(y.min()) and float(y.max()) <= 1.0
    assert path.with_suffix(".png").is_file() and path.with_name(f"{path.stem}_loss.png").is_file()
    assert np.isfinite(rec["fit"]["wall_s"]) and rec["fit"]["settings"]["loss"] == rec["loss"]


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
