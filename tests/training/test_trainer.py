"""The trainer on the tiny test policy: learning, metrics, resumable checkpoints, the model card."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader

from robustdrive.models.zoo import file_sha256
from robustdrive.training.dataset import DrivingDataset
from robustdrive.training.shards import DataDirError
from robustdrive.training.trainer import (
    TrainConfig,
    TrainConfigMismatch,
    evaluate_policy,
    train,
)

from ._tiny import TinyPolicy, make_tiny

CARD_FIELDS = {"format", "parameters", "name", "model", "weights", "sha256", "training", "data", "command", "validation",
               "history", "closed_loop", "created"}


def config(smoke_data, out, **kw) -> TrainConfig:
    return TrainConfig(**{"model": "tiny_test", "data": str(smoke_data), "epochs": 3, "batch": 8, "lr": 1e-2, "out": str(out), **kw})


@pytest.fixture(scope="module")
def trained(smoke_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    return train(config(smoke_data, out), progress=False, model_fn=make_tiny)


def test_training_lowers_the_validation_loss(smoke_data, trained):
    torch.manual_seed(0)
    fresh = evaluate_policy(TinyPolicy(), DataLoader(DrivingDataset(smoke_data, "val"), batch_size=8))
    history = trained.history
    assert [h["epoch"] for h in history] == [1, 2, 3]
    assert history[-1]["val"]["loss"] < 0.7 * fresh["loss"]
    assert history[-1]["val"]["ade_m"] < fresh["ade_m"]
    assert history[-1]["train"]["loss"] < history[0]["train"]["loss"]


def test_validation_metrics_cover_the_model_outputs(trained):
    val = trained.card["validation"]
    assert val["samples"] == 20
    for key in ("loss", "loss_wp", "loss_light", "loss_stop_sign", "loss_seg_bev", "ade_m", "fde_m", "light_accuracy",
                "stop_sign_accuracy", "seg_bev_miou"):
        assert key in val, key
    assert 0 <= val["light_accuracy"] <= 1 and 0 <= val["stop_sign_accuracy"] <= 1 and 0 < val["seg_bev_miou"] <= 1
    assert val["fde_m"] >= 0 and val["ade_m"] >= 0 and "seg_front_miou" not in val  # the tiny model has no front head


def test_model_card_and_weights(smoke_data, trained):
    card = json.loads(trained.card_path.read_text())
    assert CARD_FIELDS <= set(card) and card == trained.card
    assert trained.card_path.name == "tiny_test.json" and trained.weights.name == "tiny_test.safetensors"
    assert card["closed_loop"] is None and card["model"] == "tiny_test" and card["weights"] == "tiny_test.safetensors"
    assert card["sha256"] == file_sha256(trained.weights)
    assert card["training"]["config"] == json.loads(json.dumps(dataclasses.asdict(config(smoke_data, trained.weights.parent))))
    assert card["training"]["epochs"] == 3 and card["training"]["time_s"] > 0 and card["training"]["samples_per_s"] > 0
    data = card["data"]
    assert data["dir"] == str(smoke_data) and data["frames"] == 40 and data["train_frames"] == data["val_frames"] == 20
    assert data["manifest_sha256"] == file_sha256(smoke_data / "manifest.json")
    assert data["data_hash"] == json.loads((smoke_data / "manifest.json").read_text())["data_hash"]
    assert not set(data["train_routes"]) & set(data["val_routes"])
    assert card["command"].startswith("robustdrive.training.train(")
    model = TinyPolicy()
    model.load_state_dict(load_file(trained.weights))
    ck = torch.load(trained.checkpoint, weights_only=True)
    assert ck["epoch"] == 3 and all(torch.equal(v, ck["model"][k]) for k, v in model.state_dict().items())
    assert ck["optimizer"]["state"]


def test_resume_continues_at_the_next_epoch_and_matches_a_straight_run(smoke_data, trained, tmp_path):
    first = train(config(smoke_data, tmp_path, epochs=2), progress=False, model_fn=make_tiny)
    assert first.start_epoch == 0 and len(first.history) == 2
    resumed = train(config(smoke_data, tmp_path, epochs=3), progress=False, model_fn=make_tiny)
    assert resumed.start_epoch == 2 and [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert resumed.history[:2] == first.history
    a, b = load_file(resumed.weights), load_file(trained.weights)
    assert all(torch.equal(a[k], b[k]) for k in a)  # deterministic, and resuming changes nothing
    assert resumed.history[-1]["val"] == trained.history[-1]["val"]
    done = train(config(smoke_data, tmp_path, epochs=3), progress=False, model_fn=make_tiny)
    assert done.start_epoch == 3 and len(done.history) == 3
    with pytest.raises(TrainConfigMismatch, match="lr"):
        train(config(smoke_data, tmp_path, lr=1e-3), progress=False, model_fn=make_tiny)


def test_bad_data_and_config_are_refused(tmp_path):
    with pytest.raises(DataDirError, match="does not exist"):
        train(config(tmp_path / "nope", tmp_path / "out"), progress=False, model_fn=make_tiny)
    with pytest.raises(ValueError, match="epochs must be a positive integer"):
        config(tmp_path, tmp_path, epochs=0)
    with pytest.raises(ValueError, match="lr must be a positive number"):
        config(tmp_path, tmp_path, lr=0.0)


def test_a_zoo_model_trains_and_load_model_reads_its_checkpoint(smoke_data, tmp_path):
    from robustdrive.models import load_model

    res = train(TrainConfig(model="latefusion", data=str(smoke_data), epochs=1, batch=8, out=str(tmp_path)), progress=False)
    assert res.weights == tmp_path / "latefusion.safetensors" and res.card["preset"] == "cpu"
    model = load_model("latefusion", zoo_dir=tmp_path)
    batch = next(iter(DataLoader(DrivingDataset(smoke_data, "val"), batch_size=4)))
    ck = torch.load(res.checkpoint, weights_only=True)
    assert all(torch.equal(v, ck["model"][k]) for k, v in model.state_dict().items())
    assert model(model.preprocess(batch))["waypoints"].shape == (4, 4, 2)


def test_light_accuracy_scores_a_light_head_against_the_label_it_learns():
    """InterFuser's head learns "red within 15 m of the stop line": a red light 40 m ahead is not
    its positive, so predicting "no" there is right by its own label and wrong by red-at-any-range."""
    from robustdrive.models import create_model
    from robustdrive.models import losses as L
    from robustdrive.training.trainer import _Metrics

    policy = create_model("interfuser")
    batch = {"light_state": torch.tensor([L.LIGHT_RED, L.LIGHT_RED]), "stop_line_x": torch.tensor([40.0, 5.0]),
             "speed": torch.zeros(2), "waypoints": torch.zeros(2, 4, 2), "stop_sign": torch.zeros(2)}
    out = {"waypoints": torch.zeros(2, 4, 2), "light": torch.tensor([[5.0, 0.0], [0.0, 5.0]])}
    own, generic = _Metrics(policy.light_target), _Metrics()
    for m in (own, generic):
        m.update(out, batch, {})
    assert own.result()["light_accuracy"] == 1.0 and generic.result()["light_accuracy"] == 0.5
