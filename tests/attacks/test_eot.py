"""EOT for the gradient attacks (``eot=N``): the gradient is the mean over N draws of a randomised
model's randomness (``pcsg_sampled``), each draw from the episode's attack state; ``eot=1`` is the
plain attack, and a deterministic model's N passes are the one."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import AttackState, WaypointLoss, create_attack
from robustdrive.attacks.base import input_gradient, project_linf
from robustdrive.models import load_model
from robustdrive.models.driver import drawing_from

from ._frames import clone, real_frame

GRADIENT_ATTACKS = ("fgsm", "rfgsm", "pgd")


@pytest.fixture(scope="module")
def sampled():
    """pcsg_sampled on two real frames (a batch of 2), with their expert plans."""
    frames = [real_frame("pcsg", steps) for steps in (40, 60)]
    feats = {k: torch.cat([f[1][k] for f in frames]) for k in frames[0][1]}
    privileged = {"expert_waypoints": torch.stack([torch.as_tensor(f[2]["expert_waypoints"]) for f in frames])}
    return load_model("pcsg_sampled").eval(), feats, privileged


def states(*seeds):
    return [AttackState.seeded(s) for s in seeds]


def per_draw_gradients(policy, feats, privileged, seeds, n):
    """The ``n`` per-draw objective values and input gradients, one forward/backward by hand each,
    drawing from the attack states of ``seeds`` as the attack does."""
    loss = WaypointLoss("authors_ref")
    ctx = loss.prepare(policy, feats, privileged)
    values, grads = [], []
    with drawing_from(policy, [s.noise for s in states(*seeds)]):
        for _ in range(n):
            x = feats["rgb"].clone().requires_grad_(True)
            value = loss(policy({**feats, "rgb": x}, aux=False), ctx)
            (grad,) = torch.autograd.grad(value.sum(), x)
            values.append(value.detach())
            grads.append(grad)
    return values, grads


def test_eot_gradient_is_the_mean_of_the_per_draw_gradients(sampled):
    policy, feats, priv = sampled
    values, grads = per_draw_gradients(policy, feats, priv, (3, 4), 4)
    assert not torch.equal(grads[0], grads[1]), "each pass draws afresh"
    loss = WaypointLoss("authors_ref")
    with drawing_from(policy, [s.noise for s in states(3, 4)]):
        value, grad, _ = input_gradient(policy, feats, feats["rgb"], loss, loss.prepare(policy, feats, priv), eot=4)
    assert torch.allclose(grad, sum(grads) / 4, atol=1e-9, rtol=1e-5)
    assert torch.allclose(value, sum(values) / 4, atol=0, rtol=1e-6)
    res = create_attack("fgsm", eps=0.01, loss="authors_ref", eot=4)(policy, clone(feats), priv, states(3, 4))
    x = feats["rgb"]
    assert torch.equal(res.adv, project_linf(x + 0.01 * grad.sign(), x, 0.01))
    assert torch.allclose(res.objective_before, value, atol=0, rtol=1e-6)


def test_eot_with_one_draw_is_the_plain_attack(sampled):
    policy, feats, priv = sampled
    _values, grads = per_draw_gradients(policy, feats, priv, (5, 6), 1)
    x = feats["rgb"]
    adv = create_attack("fgsm", eps=0.01, loss="authors_ref", eot=1).perturb(policy, clone(feats), priv, states(5, 6))
    assert torch.equal(adv, project_linf(x + 0.01 * grads[0].sign(), x, 0.01))
    for name in GRADIENT_ATTACKS:
        params = {"steps": 2} if name == "pgd" else {}
        plain = create_attack(name, eps=0.01, **params).perturb(policy, clone(feats), priv, states(5, 6))
        one = create_attack(name, eps=0.01, eot=1, **params).perturb(policy, clone(feats), priv, states(5, 6))
        assert torch.equal(plain, one), name


@pytest.mark.parametrize("name", GRADIENT_ATTACKS)
def test_eot_draws_are_reproducible_from_the_attack_state(sampled, name):
    policy, feats, priv = sampled
    atk = create_attack(name, eps=0.01, eot=3, **({"steps": 2} if name == "pgd" else {}))
    a = atk(policy, clone(feats), priv, states(1, 2))
    b = atk(policy, clone(feats), priv, states(1, 2))
    c = atk(policy, clone(feats), priv, states(1, 9))
    assert torch.equal(a.adv, b.adv) and torch.equal(a.objective_before, b.objective_before)
    assert torch.equal(a.objective_before[0], c.objective_before[0]), "row 0's draws do not depend on row 1's stream"
    assert not torch.equal(a.objective_before[1], c.objective_before[1])


@pytest.mark.parametrize("name", GRADIENT_ATTACKS)
def test_a_deterministic_models_eot_is_its_one_pass(name):
    policy, feats, priv = real_frame("pcsg")
    params = {"steps": 2} if name == "pgd" else {}
    one = create_attack(name, eps=0.01, **params)(policy, clone(feats), priv, states(8))
    many = create_attack(name, eps=0.01, eot=8, **params)(policy, clone(feats), priv, states(8))
    assert torch.equal(one.adv, many.adv) and torch.equal(one.objective_before, many.objective_before)


def test_eot_shows_in_the_tag_and_only_above_one_in_the_spec_and_repr():
    assert create_attack("fgsm", eps=0.01, eot=8).tag == "fgsm@0.01,eot=8"
    assert create_attack("pgd", eps=0.01, loss="authors_ref", eot=4).tag == "pgd10@0.01,loss=authors_ref,eot=4"
    assert create_attack("rfgsm", eps=0.01, eot=1).tag == "rfgsm@0.01"
    assert create_attack("fgsm").to_spec() == {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1", "target": "left"}}, \
        "a run made before EOT keeps its spec and hash"
    assert repr(create_attack("fgsm")) == "FGSM(eps=0.01, loss='expert_l1', target='left')", "an episode's record of it too"
    atk = create_attack("pgd", eps=0.02, eot=5)
    assert atk.to_spec()["params"]["eot"] == 5 and repr(atk).endswith("target='left', eot=5)")
    assert create_attack(**atk.to_spec()).tag == atk.tag == "pgd10@0.02,eot=5"


@pytest.mark.parametrize("eot", [0, -1, 1.5, True, "8"])
def test_a_bad_eot_is_refused(eot):
    for name in GRADIENT_ATTACKS:
        with pytest.raises(ValueError, match="eot must be a positive integer"):
            create_attack(name, eot=eot)
