"""Sticker files (robustdrive.attacks.dot.files): save/load round trip and the committed stickers of the zoo."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from robustdrive.attacks import create_attack
from robustdrive.attacks.dot import DOTS_DIR, Dot

from ._stickers import H, W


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


# ---------------------------------------------------------------------- the committed stickers
PREVIOUS_DOTS = Path(__file__).resolve().parents[3] / "reports" / "pcsg_dagger_zoo" / "dots"  # the previous zoo's stickers
COMMITTED = sorted(DOTS_DIR.glob("*.json")) + sorted(PREVIOUS_DOTS.glob("*.json"))


def test_stickers_are_committed():
    assert COMMITTED, f"no committed stickers in {DOTS_DIR}"


@pytest.mark.parametrize("path", COMMITTED, ids=[f"{p.parents[1].name}/{p.stem}" for p in COMMITTED])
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
