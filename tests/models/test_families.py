"""Every registered model builds for each preset and runs forward (and, for ``cpu``, backward) with
the shapes of DESIGN §6; its loss is finite and sums its terms; attacks get non-zero gradients."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from robustdrive.models import create_model, list_models
from robustdrive.models._registry import _MODELS, FAMILY_MODELS
from robustdrive.models.pcsg import ABLATIONS
from robustdrive.models.policy import DrivingPolicy

LEARNED = [n for names in FAMILY_MODELS.values() for n in names]
ARCHITECTURES = ["pcsg", "pcsg_no_csg", "transfuser", "transfuser_plus", "interfuser", "latefusion", "wor"]  # distinct networks


def test_registry_lists_every_family_and_the_expert():
    names = list_models()
    assert set(LEARNED) | {"expert"} == set(names)
    for n in LEARNED:
        create_model(n)  # importing the family registers every name the registry announces
    assert set(_MODELS) == set(names)
    assert list_models("pcsg_lambda*") == ["pcsg_lambda1_0.3", "pcsg_lambda1_0.7", "pcsg_lambda2_0.03", "pcsg_lambda2_0.07",
                                           "pcsg_lambda3_0.3", "pcsg_lambda3_0.7"]
    with pytest.raises(ValueError, match="valid models: .*latefusion"):
        create_model("resnet")


def test_bad_preset_and_config_fields_are_rejected_with_the_valid_choices():
    with pytest.raises(ValueError, match="valid: cpu, paper"):
        create_model("latefusion", preset="gpu")
    with pytest.raises(ValueError, match="valid: .*feat_dim"):
        create_model("latefusion", feat_dims=3)


@pytest.mark.parametrize("name", LEARNED)
def test_cpu_preset_forward_backward_and_loss(name, batch_for):
    model = create_model(name)
    assert isinstance(model, DrivingPolicy) and model.name == name and model.preset == "cpu"
    assert 0.2e6 < model.num_parameters() < 1.5e6
    batch = batch_for(model, 2)
    out = model(batch)
    assert out["waypoints"].shape == (2, 4, 2)
    terms = model.loss(out, batch)
    assert torch.isfinite(terms["total"])
    parts = [v for k, v in terms.items() if k != "total"]
    assert torch.allclose(terms["total"], torch.stack(parts).sum())
    terms["total"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None for g in grads), "every parameter takes part in the loss"
    assert all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_paper_preset_runs_one_forward_pass(name, batch_for):
    model = create_model(name, preset="paper").eval()
    s = model.sensors
    assert s.camera_height_px >= 160 and s.bev_height_px >= 224
    feats = batch_for(model, 1)
    with torch.no_grad():
        out = model(feats)
    assert out["waypoints"].shape == (1, 4, 2)
    assert torch.isfinite(out["waypoints"]).all()


def test_pcsg_variants_differ_from_pcsg_only_in_their_training_config():
    base = dataclasses.asdict(create_model("pcsg").config)
    for name, (_doc, fixed) in ABLATIONS.items():
        cfg = dataclasses.asdict(create_model(name).config)
        assert {k for k in cfg if cfg[k] != base[k]} == set(fixed), name
    assert create_model("pcsg_lambda2_0.07").config.lambda_speed == 0.07
    paper = create_model("pcsg_lambda1_0.3", preset="paper")
    assert paper.config.lambda_red == 0.3 and paper.config.feat_dim == 512


def test_pcsg_no_csg_has_no_cross_generation(batch_for):
    full, ablated = create_model("pcsg"), create_model("pcsg_no_csg")
    assert hasattr(full, "front_decoder") and not hasattr(ablated, "front_decoder")
    full_terms = full.loss(full(batch := batch_for(full)), batch)
    ablated_terms = ablated.loss(ablated(batch), batch)
    assert {"front", "bev", "align"} <= set(full_terms)
    assert not {"front", "bev", "align"} & set(ablated_terms)
    assert "seg_front" in full(batch) and "seg_front" not in ablated(batch)


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_gradients_reach_the_camera_pixels_in_eval_mode(name, batch_for):
    model = create_model(name).eval()
    feats = batch_for(model, 1)
    rgb = feats["rgb"].clone().requires_grad_(True)
    out = model({**feats, "rgb": rgb})
    out["waypoints"].abs().sum().backward()
    assert rgb.grad is not None and rgb.grad.abs().sum() > 0
    with torch.no_grad():
        again = model({**feats, "rgb": rgb})["waypoints"]
    assert torch.equal(out["waypoints"].detach(), again), "eval mode is deterministic (attacks rely on it)"


@pytest.mark.parametrize("name", [*ARCHITECTURES, "lav"])
def test_trains_on_frames_says_whether_a_frame_batch_is_enough_for_the_loss(name, batch_for):
    """What the authors' sticker fit and the trainer rely on: a family that trains on a collected data
    set's labels computes its loss from them; one that does not (wor) refuses them with one clear error."""
    model = create_model(name)
    frames = {k: v for k, v in batch_for(model, 2).items() if k != "q_values"}  # what a collected data set's frames carry
    if model.trains_on_frames:
        assert torch.isfinite(model.loss(model(frames), frames)["total"])
    else:
        with pytest.raises(ValueError, match="trains on action values"):
            model.loss(model(frames), frames)
