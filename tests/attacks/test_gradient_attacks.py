"""FGSM, R+FGSM and PGD on a real shipped policy and a real simulator frame."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import WaypointLoss, create_attack

from ._frames import clone, real_frame


def expert_l1(policy, feats, privileged, rgb):
    loss = WaypointLoss("expert_l1")
    with torch.no_grad():
        return float(loss(policy({**feats, "rgb": rgb}), loss.prepare(policy, feats, privileged)))


@pytest.mark.parametrize("model", ["latefusion", "pcsg", "lav"])
def test_fgsm_is_the_clipped_signed_gradient_step(model):
    policy, feats, priv = real_frame(model)
    x = feats["rgb"].clone()
    xg = x.clone().requires_grad_(True)
    loss = WaypointLoss("expert_l1")
    value = loss(policy({**feats, "rgb": xg}), loss.prepare(policy, feats, priv)).sum()
    (grad,) = torch.autograd.grad(value, xg)
    expected = (x + 0.01 * grad.sign()).clamp(0, 1)
    adv = create_attack("fgsm", eps=0.01).perturb(policy, clone(feats), priv)
    assert torch.equal(adv, expected)
    assert float((adv - x).abs().max()) == pytest.approx(0.01, abs=1e-6)
    assert torch.equal(feats["rgb"], x), "the attack must not modify the features in place"
    assert expert_l1(policy, feats, priv, adv) > expert_l1(policy, feats, priv, x)


def test_fgsm_leaves_the_policy_frozen_and_in_eval_mode():
    policy, feats, priv = real_frame()
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    create_attack("fgsm", eps=0.03).perturb(policy, clone(feats), priv)
    assert not policy.training
    assert all(p.grad is None for p in policy.parameters())
    assert all(p.requires_grad for p in policy.parameters()), "requires_grad is restored after the attack"
    assert all(torch.equal(before[n], p) for n, p in policy.named_parameters())


def test_fgsm_with_eps_zero_returns_the_clean_image_bit_for_bit():
    policy, feats, priv = real_frame()
    adv = create_attack("fgsm", eps=0.0).perturb(policy, clone(feats), priv)
    assert torch.equal(adv, feats["rgb"])


def test_deviation_loss_is_refused_without_a_random_start():
    with pytest.raises(ValueError, match="random start"):
        create_attack("fgsm", loss="deviation")
    with pytest.raises(ValueError, match="random_start"):
        create_attack("pgd", loss="deviation", random_start=False)


def test_deviation_has_zero_gradient_at_the_clean_image_and_rfgsm_moves_it():
    policy, feats, priv = real_frame()
    loss = WaypointLoss("deviation")
    ctx = loss.prepare(policy, feats, priv)
    x = feats["rgb"].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(policy({**feats, "rgb": x}), ctx).sum(), x)
    assert float(grad.abs().max()) == 0.0
    atk = create_attack("rfgsm", eps=0.02, loss="deviation")
    adv = atk.perturb(policy, clone(feats), priv)
    assert 0 < float((adv - feats["rgb"]).abs().max()) <= 0.02 + 1e-6
    with torch.no_grad():
        assert float(loss(policy({**feats, "rgb": adv}), ctx)) > 0.0


def test_pgd_stays_in_the_ball_and_beats_fgsm_and_its_start():
    policy, feats, priv = real_frame()
    pgd = create_attack("pgd", eps=0.01, steps=5)
    res = pgd(policy, clone(feats), priv)
    adv, before, after = res.adv, float(res.objective_before), float(res.objective_after)
    assert float((adv - feats["rgb"]).abs().max()) <= 0.01 + 1e-6
    assert adv.min() >= 0 and adv.max() <= 1
    assert after >= before
    assert after == pytest.approx(expert_l1(policy, feats, priv, adv), rel=1e-5)
    fgsm = create_attack("fgsm", eps=0.01).perturb(policy, clone(feats), priv)
    assert after >= expert_l1(policy, feats, priv, fgsm) - 1e-6


def test_pgd_random_start_is_reproducible_per_seed():
    policy, feats, priv = real_frame()
    pgd = create_attack("pgd", eps=0.01, steps=2)
    runs = []
    for seed in (3, 3, 4):
        runs.append(pgd.perturb(policy, clone(feats), priv, [pgd.new_state(seed)]))
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


@pytest.mark.parametrize("target,sign", [("left", 1), ("right", -1)])
def test_directional_loss_pushes_the_aim_point(target, sign):
    policy, feats, priv = real_frame()
    adv = create_attack("pgd", eps=0.03, steps=5, loss="directional", target=target, random_start=False).perturb(policy, clone(feats), priv)
    with torch.no_grad():
        w0 = policy(feats)["waypoints"][0]
        w1 = policy({**feats, "rgb": adv})["waypoints"][0]
    aim0, aim1 = 0.5 * (w0[0, 1] + w0[1, 1]), 0.5 * (w1[0, 1] + w1[1, 1])
    assert sign * float(aim1 - aim0) > 0


@pytest.mark.parametrize("model,reference", [
    # P-CSG's frame (x right, forward -y): [[-k, -2k]] is k to the left, 2k ahead
    ("pcsg", [[2.0, 1.0], [4.0, 2.0], [6.0, 3.0], [8.0, 4.0]]),
    ("interfuser_pid", [[2.0, 1.0], [4.0, 2.0], [6.0, 3.0], [8.0, 4.0]]),
    ("lav", [[2.0, 1.0], [4.0, 2.0], [6.0, 3.0], [8.0, 4.0]]),  # LAV's BEV image frame is the same
    # TransFuser+'s (CARLA's vehicle frame, x forward, y right): k behind, 2k to the left
    ("transfuser_plus", [[-1.0, 2.0], [-2.0, 4.0], [-3.0, 6.0], [-4.0, 8.0]]),
])
def test_authors_reference_is_their_trajectory_in_each_models_own_frame(model, reference):
    policy, feats, priv = real_frame(model)
    loss = WaypointLoss("authors_ref")
    ctx = loss.prepare(policy, feats, {})  # no label read
    assert ctx.reference[0].tolist() == reference
    w = torch.tensor([[[1.0, 0.0], [2.0, 0.5], [3.0, 1.0], [4.0, 1.5]]])
    expected = sum(abs(w[0, i, j].item() - reference[i][j]) for i in range(4) for j in range(2)) / 8
    assert float(loss({"waypoints": w}, ctx)[0]) == pytest.approx(expected)


def test_fgsm_with_the_authors_objective_moves_the_plan_away_from_their_reference():
    policy, feats, _ = real_frame("transfuser_plus")
    loss = WaypointLoss("authors_ref")
    ctx = loss.prepare(policy, feats, None)
    result = create_attack("fgsm", eps=0.01, loss="authors_ref")(policy, clone(feats), None)
    with torch.no_grad():
        after = float(loss(policy({**feats, "rgb": result.adv}), ctx)[0])
    assert after > float(result.objective_before[0])
