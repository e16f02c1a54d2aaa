"""APGD, Square and the ``auto`` ensemble on a real shipped policy and simulator frame, and the
ensemble's per-frame choice on a scripted case."""

from __future__ import annotations

import pytest
import torch

from robustdrive.attacks import AttackState, create_attack
from robustdrive.attacks import auto as auto_module
from robustdrive.attacks.apgd import checkpoints
from robustdrive.attacks.square import window_share
from robustdrive.bench.rollout import AttackMeter, FramePlan, attack_statistics

from ._frames import clone, real_frame


def test_apgd_halves_its_step_at_the_published_checkpoints():
    # p: 0, .22, .41, .57, .70, .80, .87, .93, .99 of the budget (Croce & Hein 2020, section 3.2)
    assert checkpoints(100) == [22, 41, 57, 70, 80, 87, 93, 99]
    assert checkpoints(10) == [3, 5, 6, 7, 8, 9]


@pytest.mark.parametrize("model", ["latefusion", "pcsg"])
def test_apgd_raises_the_objective_at_least_as_much_as_its_first_step(model):
    policy, feats, priv = real_frame(model)
    res = create_attack("apgd", eps=0.01, steps=10)(policy, clone(feats), priv)
    one = create_attack("apgd", eps=0.01, steps=1)(policy, clone(feats), priv)
    assert float((res.adv - feats["rgb"]).abs().max()) <= 0.01 + 1e-6
    assert (res.objective_after >= one.objective_after).all() and (one.objective_after > res.objective_before).all()


def test_square_never_reads_a_gradient_and_returns_its_best_query(monkeypatch):
    policy, feats, priv = real_frame()

    def no_gradient(*args, **kwargs):
        raise AssertionError("a black box must not take gradients")

    monkeypatch.setattr(torch.autograd, "grad", no_gradient)
    monkeypatch.setattr(torch.Tensor, "backward", no_gradient)
    res = create_attack("square", eps=0.01, queries=30)(policy, clone(feats), priv, [AttackState.seeded(3)])
    assert float((res.adv - feats["rgb"]).abs().max()) <= 0.01 + 1e-6
    with torch.no_grad():
        at_adv = res.objective(policy({**feats, "rgb": res.adv}), res.ctx)
    assert torch.equal(at_adv, res.objective_after) and (res.objective_after > res.objective_before).all()
    assert window_share(0, 100, 0.05) == 0.05 and window_share(99, 100, 0.05) == 0.05 / 2**9  # all nine halvings passed


def test_auto_drives_each_row_on_its_most_damaging_candidate(monkeypatch):
    """Scripted components: candidate k of row i is the image filled with k / 10, its damage is
    given; auto must pick per row the largest damage, the first on ties."""
    policy, feats, priv = real_frame()
    feats = {k: v.repeat(3, *([1] * (v.dim() - 1))) for k, v in feats.items()}
    atk = create_attack("auto", eps=0.01, ensemble="cheap")
    names = [n for n, _ in atk.components]
    damage = torch.tensor([[0.1, 0.5, 0.2, 0.5, 0.3], [0.9, 0.1, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.4]])
    calls = iter(range(len(names)))

    def candidate(k: int):
        return torch.full_like(feats["rgb"], k / 10), damage[:, k]

    def fake_apgd(policy_, feats_, loss, ctx, eps, steps, eot=1, *a):
        k = next(calls)
        adv, value = candidate(k)
        return adv, value, torch.zeros(3), {"waypoints": torch.zeros(3, 4, 2)}

    def fake_square(policy_, feats_, loss, ctx, eps, queries, states, p_init=0.05, eot=1):
        return (*candidate(next(calls)), torch.zeros(3))

    monkeypatch.setattr(auto_module, "apgd", fake_apgd)
    monkeypatch.setattr(auto_module, "square", fake_square)
    monkeypatch.setattr(auto_module, "objective_value", lambda p, f, rgb, obj, ctx, eot=1: damage[:, int(round(float(rgb[0, 0, 0, 0]) * 10))])
    res = atk(policy, feats, priv, [AttackState.seeded(i) for i in range(3)])
    assert res.components == tuple(names) and names[0] == "apgd:expert_l1" and names[-1] == "square:expert_l1"
    assert res.chosen.tolist() == [1, 0, 4]  # row 0: a tie of 0.5 at components 1 and 3 goes to 1
    assert [float(res.adv[i, 0, 0, 0]) for i in range(3)] == pytest.approx([0.1, 0.0, 0.4])
    assert res.objective_after.tolist() == pytest.approx([0.5, 0.9, 0.4])
    meter = AttackMeter()
    stats = attack_statistics(policy, FramePlan(feats, policy(feats), res), priv, None)
    for i in range(3):
        meter.add({k: v[i] for k, v in stats.items()})
    summary = meter.summary()
    assert sum(summary[f"auto_chosen_{n}_mean"] for n in names) == pytest.approx(1.0)
    assert summary[f"auto_chosen_{names[4]}_mean"] == pytest.approx(1 / 3)


def test_auto_on_a_real_frame_is_at_least_as_damaging_as_each_component():
    policy, feats, priv = real_frame("pcsg")
    res = create_attack("auto", eps=0.01, ensemble="cheap")(policy, clone(feats), priv)
    assert float((res.adv - feats["rgb"]).abs().max()) <= 0.01 + 1e-6
    assert (res.objective_after >= res.damages.max(dim=1).values).all()
    fgsm = create_attack("fgsm", eps=0.01)(policy, clone(feats), priv)
    with torch.no_grad():
        fgsm_damage = fgsm.objective(policy({**feats, "rgb": fgsm.adv}), fgsm.ctx)
    assert (res.objective_after >= fgsm_damage - 1e-6).all(), "the ensemble's APGD starts with a step twice FGSM's"


@pytest.mark.parametrize("kwargs, match", [({"ensemble": "huge"}, "standard, cheap"), ({"damage": "deviation"}, "expert_l1, authors_ref")])
def test_auto_refuses_an_unknown_preset_or_damage(kwargs, match):
    with pytest.raises(ValueError, match=match):
        create_attack("auto", **kwargs)
