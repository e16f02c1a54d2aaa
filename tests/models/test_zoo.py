"""Zoo checkpoints: a save/load round trip reproduces the outputs; corrupt, mismatched and missing
checkpoints give errors that name the file (or the command that trains the model)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from robustdrive.models import create_model, load_model
from robustdrive.models._zoo import (
    MissingCheckpointError,
    checkpoint_paths,
    read_card,
    save_checkpoint,
)


def trained_copy(name: str, **overrides):
    """A model whose BatchNorm statistics and weights are not the fresh ones."""
    torch.manual_seed(0)
    model = create_model(name, **overrides)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.01)
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
    return model.eval()


@pytest.mark.parametrize("name", ["pcsg", "interfuser"])
def test_round_trip_gives_equal_outputs(name, tmp_path, batch_for):
    model = trained_copy(name)
    weights, card_path = save_checkpoint(model, tmp_path, card={"training": {"epochs": 1}})
    assert weights == tmp_path / f"{name}.safetensors" and card_path == tmp_path / f"{name}.json"
    card = read_card(name, tmp_path)
    assert card["preset"] == "cpu" and card["parameters"] == model.num_parameters() and card["training"] == {"epochs": 1}
    loaded = load_model(name, zoo_dir=tmp_path)
    assert not loaded.training
    feats = batch_for(model, 2)
    with torch.no_grad():
        a, b = model(feats), loaded(feats)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_card_rebuilds_a_non_default_config(tmp_path, batch_for):
    model = trained_copy("latefusion", feat_dim=64, fusion="sum")
    save_checkpoint(model, tmp_path)
    loaded = load_model("latefusion", zoo_dir=tmp_path)
    assert loaded.config == model.config
    feats = batch_for(model, 1)
    with torch.no_grad():
        assert torch.equal(model(feats)["waypoints"], loaded(feats)["waypoints"])


def test_corrupt_checkpoint_names_the_file(tmp_path):
    weights, card_path = save_checkpoint(trained_copy("latefusion"), tmp_path)
    weights.write_bytes(weights.read_bytes()[:100])
    with pytest.raises(ValueError, match=f"corrupt checkpoint {weights}"):
        load_model("latefusion", zoo_dir=tmp_path)
    card = json.loads(card_path.read_text())
    del card["sha256"]  # no checksum to catch it: the safetensors parser must
    card_path.write_text(json.dumps(card))
    with pytest.raises(ValueError, match=f"corrupt checkpoint {weights}"):
        load_model("latefusion", zoo_dir=tmp_path)
    card_path.write_text("{not json")
    with pytest.raises(ValueError, match=f"corrupt model card {card_path}"):
        load_model("latefusion", zoo_dir=tmp_path)


def test_mismatched_checkpoint_names_the_file_and_the_tensors(tmp_path):
    weights, card_path = save_checkpoint(trained_copy("latefusion"), tmp_path)
    state = load_file(str(weights))
    state["join.0.weight"] = torch.zeros(3, 3)
    del state["decoder.out.bias"]
    save_file(state, str(weights))
    card = json.loads(card_path.read_text())
    del card["sha256"]
    card_path.write_text(json.dumps(card))
    with pytest.raises(ValueError, match=f"checkpoint {weights} does not match") as err:
        load_model("latefusion", zoo_dir=tmp_path)
    assert "decoder.out.bias" in str(err.value) and "join.0.weight (3, 3)" in str(err.value)


def test_missing_checkpoint_says_how_to_train_it(tmp_path):
    with pytest.raises(MissingCheckpointError, match="robustdrive train --model transfuser --data DIR"):
        load_model("transfuser", zoo_dir=tmp_path)
    with pytest.raises(ValueError, match="no trained checkpoint"):  # the CLI reports ValueErrors as usage errors
        load_model("pcsg_lambda1_0.3", zoo_dir=tmp_path)
    weights, _ = checkpoint_paths("latefusion", tmp_path)
    weights.write_bytes(b"")
    with pytest.raises(ValueError, match="has no model card"):
        load_model("latefusion", zoo_dir=tmp_path)


def test_expert_loads_without_a_checkpoint(tmp_path):
    expert = load_model("expert", zoo_dir=tmp_path)
    assert expert.name == "expert" and expert.sensors is None and not expert.attackable


def test_interfuser_pid_drives_the_interfuser_checkpoint_with_the_pid_controller(tmp_path):
    from robustdrive.attacks.dot import sticker_path
    from robustdrive.models._zoo import model_identity
    from robustdrive.models.controllers import PIDController, SafetyController
    from robustdrive.models.zoo_table import record_closed_loop, zoo_rows
    from robustdrive.training.trainer import TrainConfig

    star, own = load_model("interfuser_pid"), load_model("interfuser")
    assert isinstance(star.controller(), PIDController) and isinstance(own.controller(), SafetyController)
    assert star.name == "interfuser_pid" and star.config.drive_with == "pid" and own.config.drive_with == "safety"
    assert all(torch.equal(a, b) for a, b in zip(star.state_dict().values(), own.state_dict().values(), strict=True))
    assert checkpoint_paths("interfuser_pid") == checkpoint_paths("interfuser")
    assert model_identity(read_card("interfuser_pid")) == model_identity(read_card("interfuser"))
    assert sticker_path("interfuser_pid") == sticker_path("interfuser"), "the same network, the same sticker"
    with pytest.raises(ValueError, match="train interfuser"):
        TrainConfig(model="interfuser_pid", data=str(tmp_path))
    with pytest.raises(ValueError, match="train interfuser"):
        save_checkpoint(star, tmp_path)
    with pytest.raises(ValueError, match="cannot record a result into the card of interfuser_pid"):
        record_closed_loop("interfuser_pid", {}, "robustdrive eval")
    rows = {r["model"]: r for r in zoo_rows()}
    assert rows["interfuser_pid"]["closed_loop"] is None and rows["interfuser"]["closed_loop"], "interfuser's record stays its own"
