"""Training behaviour of the families: a few optimisation steps fit a tiny fixed batch; P-CSG's
loss applies label surgery and the penalties; the official log-variance quirk is a flag; the
TransFuser+ detection targets sit where the boxes are."""

from __future__ import annotations

import math

import pytest
import torch

from robustdrive.models import create_model
from robustdrive.models import losses as L
from robustdrive.models.transfuser import centernet_targets


def loss_at(model, batch, seed: int = 0) -> float:
    torch.manual_seed(seed)  # the same latent samples every time
    with torch.no_grad():
        return model.loss(model(batch), batch)["total"].item()


@pytest.mark.parametrize("name", ["latefusion", "pcsg"])
def test_a_few_steps_lower_the_loss_on_a_fixed_batch(name, batch_for):
    torch.manual_seed(0)
    model = create_model(name).train()
    batch = batch_for(model, 4)
    before = loss_at(model, batch)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for step in range(12):
        torch.manual_seed(step)
        terms = model.loss(model(batch), batch)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
    assert loss_at(model, batch) < 0.8 * before


def test_pcsg_loss_imitates_zero_for_expert_plans_that_run_the_red_light(batch_for):
    model = create_model("pcsg").eval()
    batch = batch_for(model, 2)
    batch["light_state"] = torch.tensor([L.LIGHT_RED, L.LIGHT_GREEN])
    batch["stop_line_x"] = torch.tensor([3.0, 1000.0])
    batch["waypoints"] = torch.tensor([[[2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]]] * 2)  # sample 0 crosses the line
    out = model(batch)
    terms = model.loss(out, batch)
    target = torch.stack([torch.zeros(4, 2), batch["waypoints"][1]])
    assert terms["wp"].item() == pytest.approx((out["waypoints"] - target).abs().mean().item())
    red = L.red_light_penalty(out["waypoints"], batch["light_state"], batch["stop_line_x"], model.config.ego_half_length_m)
    assert terms["red"].item() == pytest.approx(0.5 * red.item())
    plain = create_model("pcsg_no_penalty").eval()
    plain.load_state_dict(model.state_dict())
    plain_terms = plain.loss(plain(batch), batch)
    assert plain_terms["wp"].item() == pytest.approx((out["waypoints"] - batch["waypoints"]).abs().mean().item())
    assert plain_terms["red"].item() == 0.0


def test_official_logvar_quirk_is_a_flag_that_only_changes_the_loss(batch_for):
    torch.manual_seed(0)
    fixed = create_model("pcsg").eval()
    quirk = create_model("pcsg", official_logvar_quirk=True).eval()
    quirk.load_state_dict(fixed.state_dict())
    assert not fixed.config.official_logvar_quirk
    batch = batch_for(fixed, 3)
    a, b = fixed(batch), quirk(batch)
    assert torch.equal(a["waypoints"], b["waypoints"])
    ta, tb = fixed.loss(a, batch), quirk.loss(b, batch)
    assert ta["wp"] == tb["wp"] and ta["align"] != tb["align"]
    lv = b["logvar_lidar"]
    expected = 0.5 * (torch.nn.functional.cross_entropy(b["seg_front"], L.resize_labels(batch["seg_front"], quirk.front_size), weight=quirk.seg_w)
                      + 5e-4 * L.kl_standard_normal(b["mu_lidar"], lv.exp()))
    assert tb["front"].item() == pytest.approx(expected.item(), rel=1e-5)


def test_centernet_targets_peak_at_the_vehicle_cells():
    model = create_model("transfuser_plus")
    boxes = torch.zeros(1, 16, 7)
    boxes[0, 0] = torch.tensor([0, 9.0, 3.0, 0.5, 4.6, 2.0, 0.0])  # vehicle 9 m ahead, 3 m left
    boxes[0, 1] = torch.tensor([1, 5.0, 0.0, 0.0, 0.5, 0.5, 1.0])  # pedestrian: not a detection class
    mask = torch.tensor([[True, True] + [False] * 14])
    heat, (b, r, c), reg = centernet_targets(boxes, mask, (16, 16), model.sensors, (0,))
    # 16 rows over 32 m forward (2 m cells, far row first), 16 columns over +-16 m (left first)
    assert (b.tolist(), r.tolist(), c.tolist()) == ([0], [round((32 - 9) / 2 - 0.5)], [round((16 - 3) / 2 - 0.5)])
    assert heat[0, r[0], c[0]] == 1.0 and int((heat == 1.0).sum()) == 1
    assert reg["size"].tolist() == [[pytest.approx(4.6), 2.0]]
    assert reg["offset"][0].tolist() == pytest.approx([(32 - 9) / 2 - 0.5 - 11, (16 - 3) / 2 - 0.5 - 6])
    bin_w = 2 * math.pi / 12
    assert reg["yaw_bin"].item() * bin_w - math.pi + (0.5 * bin_w) + reg["yaw_res"].item() == pytest.approx(0.5)
