"""``pcsg_quantized``: the pcsg checkpoint behind an 8-bit rounding of its camera. It drives exactly
as pcsg (the camera's images are on the grid already) and masks every gradient: the report's sanity
checks must be able to catch it (tests/report/test_checks.py decides the verdicts)."""

from __future__ import annotations

import torch
from attacks._frames import clone, real_frame

from robustdrive.attacks import create_attack
from robustdrive.models import load_model
from robustdrive.models._zoo import checkpoint_paths, model_identity, read_card


def test_it_drives_the_pcsg_checkpoint_and_plans_exactly_as_pcsg():
    pcsg, feats, _ = real_frame("pcsg")
    quantized = load_model("pcsg_quantized")
    assert quantized.config.input_levels == 256 and pcsg.config.input_levels == 0
    assert checkpoint_paths("pcsg_quantized") == checkpoint_paths("pcsg")
    assert quantized.identity == model_identity(read_card("pcsg"))
    assert torch.equal(quantized.plan(feats)["waypoints"], pcsg.plan(feats)["waypoints"]), "a clean camera is on the 8-bit grid"


def test_its_gradient_is_zero_so_fgsm_does_nothing_while_noise_of_the_same_eps_moves_it():
    pcsg, feats, privileged = real_frame("pcsg")
    quantized = load_model("pcsg_quantized")
    fgsm = create_attack("fgsm", eps=0.01)
    masked, plain = fgsm(quantized, clone(feats), privileged), fgsm(pcsg, clone(feats), privileged)
    assert torch.equal(masked.adv, feats["rgb"]), "sign(0) = 0: no pixel moves"
    assert (plain.adv != feats["rgb"]).float().mean() > 0.9, "the same weights without the rounding have a gradient"
    noisy = create_attack("noise", eps=0.01)(quantized, clone(feats), privileged).adv
    moved = quantized.plan({**feats, "rgb": noisy})["waypoints"] - quantized.plan(feats)["waypoints"]
    assert moved.abs().max() > 1e-4, "an eps-0.01 step (2.55 levels) survives the rounding"
