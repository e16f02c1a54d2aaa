"""The WOR-like family: its action layout, speed-bin interpolation, distillation loss, controller
(WOR's action selection, no PID), the ego model's waypoints, and a checkpoint round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from robustdrive.models import create_model, load_model
from robustdrive.models.wor import ActionSpace, EgoModel, EgoModelConfig, WORController, WORControllerConfig, speed_weights
from robustdrive.models.zoo import save_checkpoint

TRUE_EGO = EgoModelConfig(front_wb_m=2.3, rear_wb_m=2.3, steer_gain_rad=1.0, throttle_accel_mps2=4.0, throttle_speed_per_s=-0.2,
                          drag_per_s=0.05, brake_accel_mps2=-8.0)  # the simulator's vehicle (robustdrive.training.rails.true_ego_model)


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_both_presets_run_forward_and_backward_with_the_contract_shapes(preset, batch_for):
    model = create_model("wor", preset=preset)
    batch = batch_for(model, 2)
    out = model(batch)
    assert out["waypoints"].shape == (2, 4, 2)
    assert out["action_logits"].shape == (2, 28) and out["command_logits"].shape == (2, 4, 28) and out["control"].shape == (2, 3)
    terms = model.loss(out, batch)
    assert set(terms) == {"kl", "total"} and terms["total"] > 0
    terms["total"].backward()
    assert all(p.grad is not None for p in model.parameters())


def test_joint_logits_are_steer_plus_throttle_then_brake():
    model = create_model("wor")
    parts = torch.zeros(1, 13)
    parts[0, 2] = 1.0  # steer index 2
    parts[0, 9 + 1] = 0.5  # throttle index 1
    parts[0, 12] = -3.0  # brake
    joint = model.joint_logits(parts)[0]
    controls = ActionSpace().controls()
    assert joint.shape == (28,) and joint[-1] == -3.0
    assert joint[2 * 3 + 1] == pytest.approx(1.5) and joint.argmax() == 2 * 3 + 1
    assert tuple(controls[2 * 3 + 1]) == (ActionSpace().steer[2], 0.5, 0.0) and tuple(controls[-1]) == (0.0, 0.0, 1.0)


def test_the_logits_are_interpolated_between_speed_bins():
    bins = torch.tensor([0.0, 8 / 3, 16 / 3, 8.0])
    w = speed_weights(torch.tensor([0.0, 4.0, 8 / 3, 12.0]), bins)
    assert torch.allclose(w, torch.tensor([[1.0, 0, 0, 0], [0, 0.5, 0.5, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]]), atol=1e-6)


def test_the_distillation_loss_vanishes_at_the_target_and_grows_away_from_it():
    model = create_model("wor")
    q = torch.randn(3, 4, 28)
    target = q / model.config.temperature
    batch = {"q_values": q}
    assert model.loss({"command_logits": target + 7.0}, batch)["kl"] == pytest.approx(0.0, abs=1e-5)  # logits up to a constant
    assert model.loss({"command_logits": torch.zeros(3, 4, 28)}, batch)["kl"] > 0.1
    with pytest.raises(ValueError, match="robustdrive.training.rails"):
        model.loss({"command_logits": target}, {"waypoints": torch.zeros(3, 4, 2)})


def _logits(p: dict[int, float]) -> dict[str, np.ndarray]:
    probs = np.full(28, 1e-9)
    for k, v in p.items():
        probs[k] = v
    return {"action_logits": np.log(probs / probs.sum()), "turning": np.array(0.0)}


def test_the_controller_acts_as_wor_brake_expectation_argmax_and_speed_cut():
    actions = ActionSpace()
    idx = {(s, t): i * 3 + j for i, s in enumerate(actions.steer) for j, t in enumerate(actions.throttle)}
    ctl = WORController(WORControllerConfig(), actions)
    assert list(ctl.step(_logits({27: 0.6, idx[(0.2, 1.0)]: 0.4}), 3.0)) == [0.0, 0.0, 1.0]  # P(brake) > 0.5: full brake
    steer, throttle, brake = ctl.step(_logits({27: 0.4, idx[(0.2, 1.0)]: 0.3, idx[(-0.4, 0.5)]: 0.3}), 3.0)
    assert (steer, throttle, brake) == pytest.approx((-0.1, 0.75, 0.0), abs=1e-6)  # expectation over the non-brake actions
    argmax = WORController(WORControllerConfig(act="argmax"), actions)
    assert argmax.step(_logits({idx[(0.4, 0.5)]: 0.5, idx[(-0.2, 1.0)]: 0.3, 27: 0.2}), 3.0) == pytest.approx((0.4, 0.5, 0.0))
    fast = _logits({idx[(0.0, 1.0)]: 1.0})
    assert ctl.step(fast, 6.0)[1] == 1.0 and ctl.step(fast, 7.5)[1] == 0.0  # throttle cut above 7 m/s ...
    assert ctl.step({**fast, "turning": np.array(1.0)}, 5.5)[1] == 0.0  # ... and above 5 m/s on a turn command


def test_the_waypoints_are_the_ego_model_under_the_expected_control(batch_for):
    model = create_model("wor", ego=dataclasses.asdict(TRUE_EGO)).eval()
    batch = batch_for(model, 2)
    with torch.no_grad():
        out = model(batch)
    c = out["control"]
    held = torch.stack([c[:, 0], c[:, 1] * (1 - c[:, 2]), c[:, 2]], -1)
    start = torch.zeros(2, 4)
    start[:, 3] = batch["speed"]
    want = EgoModel(TRUE_EGO).rollout(start, held, 4, 0.5)[..., :2]
    assert torch.allclose(out["waypoints"], want, atol=1e-5)
    straight = torch.tensor([[[3.0, 0.0], [6.0, 0.0], [9.0, 0.0], [12.0, 0.0]]])
    steady = model.nearest_action(straight, torch.tensor([6.0]))
    assert tuple(model.config.actions.controls()[int(steady)]) == (0.0, 0.0, 0.0)  # 6 m/s held: coast straight (drag is small)


def test_a_checkpoint_round_trip_keeps_the_fitted_ego_model_and_the_outputs(tmp_path, batch_for):
    model = create_model("wor", ego=dataclasses.asdict(TRUE_EGO)).eval()
    for p in model.parameters():
        p.data.normal_(0, 0.05)
    save_checkpoint(model, tmp_path)
    loaded = load_model(str(tmp_path / "wor.safetensors"))
    assert loaded.config.ego == TRUE_EGO
    batch = batch_for(model, 2)
    with torch.no_grad():
        a, b = model(batch), loaded(batch)
    for key in ("waypoints", "action_logits", "control"):
        assert torch.equal(a[key], b[key]), key
