"""The fair zoo's checkpoints (reports/fair_zoo/models, shipped in models/): each model trained on
DAgger rounds that it drove itself, as its card and the committed round cards and manifests record."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from robustdrive.models import load_model
from robustdrive.models._zoo import file_sha256, read_card
from robustdrive.sim.env import TownEnv

FAIR = Path(__file__).resolve().parents[2] / "reports" / "fair_zoo"
MODELS = sorted(p.stem for p in (FAIR / "models").glob("*.json"))


def test_the_fair_zoo_has_checkpoints():
    assert MODELS, f"no model cards in {FAIR / 'models'}"


@pytest.mark.parametrize("name", MODELS)
def test_each_round_was_driven_by_the_models_own_previous_round(name):
    card = read_card(name, FAIR / "models")
    rounds = card["data"]["extra"]
    assert [r["frames"] for r in rounds] == [9600, 14400] and card["data"]["frames"] == 38400, "the zoo's budget"
    for k, rnd in enumerate(rounds, start=1):
        driver_card = json.loads((FAIR / "dagger" / name / f"r{k - 1}.json").read_text())
        manifest_path = FAIR / "dagger" / name / f"round{k}.manifest.json"
        manifest = json.loads(manifest_path.read_text())
        assert driver_card["name"] == name and Path(rnd["driver"]).parts[-3:] == (name, f"r{k - 1}", f"{name}.safetensors")
        assert manifest["identity"]["driver_sha256"] == driver_card["sha256"], "the round's driver is the committed round card's weights"
        assert file_sha256(manifest_path) == rnd["manifest_sha256"] and manifest["data_hash"] == rnd["data_hash"]
        assert [r["data_hash"] for r in driver_card["data"].get("extra", [])] == [r["data_hash"] for r in rounds[:k - 1]]


def test_every_fair_model_starts_from_the_same_expert_round():
    round0 = {name: json.loads((FAIR / "dagger" / name / "r0.json").read_text())["data"]["data_hash"] for name in MODELS}
    assert len(set(round0.values())) == 1, round0


@pytest.fixture(scope="module")
def frame():
    return TownEnv(config={"suite": "smoke", "route": 0}).reset(seed=0)


@pytest.mark.parametrize("name", MODELS)
def test_a_fair_checkpoint_loads_from_its_directory_and_plans(name, frame):
    obs, _info = frame
    model = load_model(name, zoo_dir=FAIR / "models")  # checks the weights against the card's SHA-256
    with torch.no_grad():
        wp = model(model.preprocess(obs))["waypoints"]
    assert wp.shape == (1, 4, 2) and torch.isfinite(wp).all()
    assert float(wp[0, -1, 0]) > abs(float(wp[0, -1, 1])), "at the start of smoke_00 the road ahead is straight"


STICKERS = sorted((FAIR / "dots").glob("*.json"))


@pytest.mark.parametrize("path", STICKERS, ids=[p.stem for p in STICKERS])
def test_each_fair_sticker_was_fitted_to_the_fair_checkpoint(path):
    model = json.loads(path.read_text())["model"]
    assert model["sha256"] == read_card(model["name"], FAIR / "models")["sha256"], "a sticker of another checkpoint"


def test_the_shipped_zoo_is_the_fair_zoo():
    """models/ and attacks/dots/ ship the fair zoo's checkpoints, cards and stickers byte for byte
    (reports/fair_zoo keeps its copies, the home its cells were driven from), and nothing else."""
    root = FAIR.parents[1]
    for shipped, fair in ((root / "models", FAIR / "models"), (root / "attacks" / "dots", FAIR / "dots")):
        files = sorted(p.name for p in shipped.iterdir() if p.name != "README.md")
        assert files == sorted(p.name for p in fair.iterdir()), shipped
        for name in files:
            assert (shipped / name).read_bytes() == (fair / name).read_bytes(), shipped / name
