"""``auto``: a fixed, parameter-free ensemble of camera attacks for driving policies, every frame
(after AutoAttack, Croce & Hein 2020, for closed loop).

A threat model is an L-inf budget ``eps`` on the camera and a *damage* objective, the one number
every candidate image is judged by: ``expert_l1`` (informed: the plan's L1 error from the
expert's plan, in metres) or ``authors_ref`` (label-free: the distance from the authors' fixed
reference trajectory). Every frame, each component attack proposes an image: APGD (step-size free,
momentum) on the damage objective and on the preset's other objectives (the authors' reference,
steering left and right, speeding up and stopping: each pushes the plan towards another failure),
and the score-based black box Square on the damage objective. The frame is driven on the
candidate of the highest damage (per batch row, the first on ties).

Why per frame, by damage: the episode stays one trajectory, so its DS is one sample of the route
under one adversary, comparable with a single attack's; a worst case over separately driven
episodes would also pick the luckiest of several noisy drives. Each component's objective finds a
different direction, the common damage scale decides between them, and a component that masks
its own gradient (or a black box that beats the white boxes) shows in the per-component gains
the episode records (``auto_gain_<component>_mean``, ``auto_chosen_<component>``), which the
report's sanity checks read.

Presets (named in results, as the attack's ``ensemble`` parameter): ``standard`` (APGD 10 steps on
six objectives, Square 50 queries) and ``cheap`` (APGD 5 steps on four, Square 10 queries).
``eot=N`` averages every gradient and value over N draws of a randomised model's randomness.

Examples::

    >>> atk = create_attack("auto", eps=0.01, ensemble="cheap")
    >>> res = atk(policy, feats, info["privileged"])
    >>> res.components, res.chosen                        # ("apgd:expert_l1", ...), (B,) indices
    >>> res.damages                                       # (B, K): each component's damage
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.apgd import apgd
from robustdrive.attacks.base import Attack, AttackResult, AttackState, check_eot, check_eps, objective_value
from robustdrive.attacks.losses import WaypointLoss
from robustdrive.attacks.square import square

DAMAGES = ("expert_l1", "authors_ref")  # the threat models' damage objectives


@dataclass(frozen=True)
class AutoPreset:
    """One fixed ensemble: APGD's steps and objectives ((loss, target) pairs), Square's queries."""

    apgd_steps: int
    objectives: tuple[tuple[str, str], ...]
    square_queries: int


PRESETS = {
    "standard": AutoPreset(10, (("expert_l1", "left"), ("authors_ref", "left"), ("directional", "left"),
                                ("directional", "right"), ("directional", "fast"), ("directional", "stop")), 50),
    "cheap": AutoPreset(5, (("expert_l1", "left"), ("authors_ref", "left"), ("directional", "left"),
                            ("directional", "right")), 10),
}


def components(preset: str, damage: str) -> tuple[tuple[str, WaypointLoss], ...]:
    """(name, objective) of each component of ``preset`` under ``damage``, in the order ties are
    broken: APGD on each objective (the informed one only where the damage is informed, the damage
    objective always), then Square on the damage."""
    objectives = [o for o in PRESETS[preset].objectives if o[0] != "expert_l1" or damage == "expert_l1"]
    if not any(loss == damage for loss, _ in objectives):
        objectives.insert(0, (damage, "left"))
    apgds = tuple((f"apgd:{target if loss == 'directional' else loss}", WaypointLoss(loss, target)) for loss, target in objectives)
    return (*apgds, (f"square:{damage}", WaypointLoss(damage)))


@dataclass(frozen=True)
class AutoConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units
    ensemble: str = "standard"  # the preset ensemble: standard or cheap
    damage: str = "expert_l1"  # what the candidates are judged by: expert_l1 (informed) or authors_ref (label-free)
    eot: int = 1  # EOT: draws of a randomised model's randomness per gradient and value

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        if self.ensemble not in PRESETS:
            raise ValueError(f"unknown auto ensemble {self.ensemble!r}; valid presets: {', '.join(PRESETS)}")
        if self.damage not in DAMAGES:
            raise ValueError(f"unknown auto damage objective {self.damage!r}; valid: {', '.join(DAMAGES)}")


@dataclass
class AutoResult(AttackResult):
    """An :class:`AttackResult` with the ensemble's bookkeeping."""

    components: tuple[str, ...] = ()  # the component attacks, in tie-break order
    chosen: Tensor | None = None  # (B,) index of the component each row was driven on
    damages: Tensor | None = None  # (B, K) each component's damage at its image


@register_attack
class Auto(Attack):
    """The per-frame worst case over a fixed ensemble of white-box and black-box attacks."""

    name = "auto"
    Config = AutoConfig
    needs_gradient = True
    unlisted_defaults = {"eot": 1}  # one pass, as the other attacks

    def __init__(self, config: AutoConfig):
        super().__init__(config)
        self.objective = WaypointLoss(config.damage)  # the damage every candidate is judged by
        self.components = components(config.ensemble, config.damage)

    @property
    def tag(self) -> str:
        damage = "" if self.config.damage == "expert_l1" else f",damage={self.config.damage}"
        eot = f",eot={self.config.eot}" if self.config.eot > 1 else ""
        return f"auto@{self.config.eps:g},ensemble={self.config.ensemble}{damage}{eot}"

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        c, p = self.config, PRESETS[self.config.ensemble]
        ctx = self.objective.prepare(policy, feats, privileged)
        images, damages, clean_out = [], [], None
        for name, loss in self.components:
            same = loss.name == c.damage
            if name.startswith("apgd"):
                lctx = ctx if same else loss.prepare(policy, feats, privileged)
                adv, value, _, out = apgd(policy, feats, loss, lctx, c.eps, p.apgd_steps, c.eot)
                clean_out = out if clean_out is None else clean_out
            else:
                adv, value, _ = square(policy, feats, loss, ctx, c.eps, p.square_queries, states, eot=c.eot)
            images.append(adv)
            damages.append(value if same else objective_value(policy, feats, adv, self.objective, ctx, c.eot))
        damage = torch.stack(damages, dim=1)
        chosen = damage.argmax(dim=1)  # the first of equal maxima
        adv = torch.stack(images, dim=1)[torch.arange(len(chosen)), chosen]
        return AutoResult(adv, clean_out=clean_out, objective_before=self.objective(clean_out, ctx),
                          objective_after=damage.max(dim=1).values, objective=self.objective, ctx=ctx,
                          components=tuple(n for n, _ in self.components), chosen=chosen, damages=damage)
