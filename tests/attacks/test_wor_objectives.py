"""WOR's attack objectives (robustdrive.attacks.losses: action_kl, action_expert, action_ref, and the
waypoint objectives on its ego-model waypoints) move the shipped wor policy's action as intended on
a real frame of the smoke route."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import create_attack
from tests.attacks._frames import clone, real_frame


def _out(policy, feats, rgb):
    with torch.no_grad():
        return policy({**feats, "rgb": rgb}, aux=False)


@pytest.mark.parametrize("method,loss", [("fgsm", "expert_l1"), ("fgsm", "action_expert"), ("fgsm", "action_ref"),
                                         ("pgd", "expert_l1"), ("pgd", "authors_ref"), ("pgd", "action_expert"), ("pgd", "action_ref")])
def test_each_objective_rises_on_a_real_frame(method, loss):
    """(One FGSM step of 0.01 lowers authors_ref on this frame, a step of 0.002 raises it: the
    objective bends within the ball, so its FGSM row is a weaker attack than its PGD.)"""
    policy, feats, privileged = real_frame("wor")
    atk = create_attack(method, eps=0.01, loss=loss, **({"steps": 5, "random_start": False} if method == "pgd" else {}))
    res = atk(policy, clone(feats), privileged)
    after = atk.objective(_out(policy, feats, res.adv), res.ctx)
    assert (res.adv - feats["rgb"]).abs().max() <= 0.01 + 1e-6
    assert float(after.mean()) > float(res.objective_before.mean())


def test_action_expert_takes_probability_from_the_experts_action():
    policy, feats, privileged = real_frame("wor")
    atk = create_attack("pgd", eps=0.01, steps=5, loss="action_expert")
    res = atk(policy, clone(feats), privileged)
    a_star = res.ctx.action
    p_clean = _out(policy, feats, feats["rgb"])["action_logits"].softmax(-1).gather(1, a_star[:, None])
    p_adv = _out(policy, feats, res.adv)["action_logits"].softmax(-1).gather(1, a_star[:, None])
    assert float(p_adv) < float(p_clean)


def test_action_kl_needs_a_random_start_and_pgd_moves_the_distribution_and_the_control():
    policy, feats, privileged = real_frame("wor")
    with pytest.raises(ValueError, match="random start"):
        create_attack("fgsm", eps=0.01, loss="action_kl")
    res = create_attack("pgd", eps=0.01, steps=5, loss="action_kl")(policy, clone(feats), privileged)
    assert float(res.objective_after) > float(res.objective_before) >= 0.0
    clean, adv = _out(policy, feats, feats["rgb"]), _out(policy, feats, res.adv)
    assert float((adv["control"] - clean["control"]).abs().sum()) > 1e-3


def test_action_objectives_name_the_valid_losses_for_a_waypoint_policy():
    policy, feats, privileged = real_frame("latefusion")
    with pytest.raises(ValueError, match="action-value policies .*valid losses here: expert_l1"):
        create_attack("fgsm", eps=0.01, loss="action_ref")(policy, clone(feats), privileged)
