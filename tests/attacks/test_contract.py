"""Every registered attack, as the lockstep rollout calls it: a template returning an AttackResult
in [0, 1] that leaves no state on the attack, whose row for one episode depends on that episode's
frame and random stream only — not on the frames and streams of the other rows of the batch."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from robustdrive.attacks import AttackResult, attack_params, create_attack, list_attacks

from ._frames import real_frame


def _batch(feats, privileged, others: int):
    """A batch of 3: the real frame in slot 1, altered frames (mirrored, darker, other speed) around it."""
    rows = []
    for k in range(3):
        if k == 1:
            rows.append((feats, privileged))
            continue
        f = {key: v.clone() for key, v in feats.items()}
        f["rgb"] = (f["rgb"].flip(-1) * (0.6 + 0.1 * (k + others))).clamp(0, 1)
        f["speed"] = f["speed"] + 1.0 + others
        p = {**privileged, "expert_waypoints": np.asarray(privileged["expert_waypoints"]) * (1.2 + 0.1 * others)}
        rows.append((f, p))
    feats_b = {key: torch.cat([r[0][key] for r in rows]) for key in feats}
    priv_b = {key: np.stack([np.asarray(r[1][key]) for r in rows]) for key in ("expert_waypoints", "depth_front")}
    return feats_b, priv_b


@pytest.mark.parametrize("name", list_attacks())
def test_an_attacks_row_depends_on_its_own_frame_and_stream_only(name):
    policy, feats, privileged = real_frame()
    atk = create_attack(name)
    before = dataclasses.asdict(atk.config)
    flags = [p.requires_grad for p in policy.parameters()]
    results = []
    for others in (0, 1):
        fb, pb = _batch(feats, privileged, others)
        states = [atk.new_state(100 + others), atk.new_state(7), atk.new_state(200 + others)]
        res = atk(policy, fb, pb, states)
        assert isinstance(res, AttackResult) and res.adv.shape == fb["rgb"].shape
        assert float(res.adv.min()) >= 0.0 and float(res.adv.max()) <= 1.0 and not res.adv.requires_grad
        results.append(res)
    a, b = results
    assert torch.equal(a.adv[1], b.adv[1])
    for field in ("objective_before", "objective_after"):
        if getattr(a, field) is not None:
            assert torch.equal(getattr(a, field)[1], getattr(b, field)[1])
    assert dataclasses.asdict(atk.config) == before  # nothing left on the attack
    assert [p.requires_grad for p in policy.parameters()] == flags  # the template restored the policy


@pytest.mark.parametrize("name", [n for n in list_attacks() if "eps" in attack_params(n)])
def test_a_zero_budget_returns_the_clean_image(name):
    policy, feats, privileged = real_frame()
    params = {"eps": 0.0} if name != "pgd" else {"eps": 0.0, "steps": 2}
    adv = create_attack(name, **params).perturb(policy, feats, privileged)
    assert torch.equal(adv, feats["rgb"])


@pytest.mark.parametrize("name", list_attacks())
def test_the_spec_rebuilds_the_attack_and_a_seeded_stream_repeats_it_within_its_budget(name):
    policy, feats, privileged = real_frame()
    atk = create_attack(name)
    again = create_attack(**json.loads(json.dumps(atk.to_spec())))  # the spec survives JSON, as run headers store it
    assert repr(again) == repr(atk) and again.tag == atk.tag
    first = atk(policy, feats, privileged, [atk.new_state(11)]).adv
    assert torch.equal(again(policy, feats, privileged, [again.new_state(11)]).adv, first), "same spec, same seed: same image"
    if "eps" in attack_params(name):
        assert float((first - feats["rgb"]).abs().max()) <= atk.config.eps + 1e-6, "the L-inf budget holds"
