"""Square-Linf (Andriushchenko et al. 2020), per frame: a score-based black-box attack. It reads
the objective's values only, never a gradient: from vertical stripes of +-eps, each query redraws
one random square window of the perturbation (+-eps per channel) and keeps it where the objective
rose. The window covers a share ``p`` of the image that shrinks on the original schedule, scaled
to the query budget. A black box stronger than the white-box attacks flags gradient masking
(report/checks.py); ``auto`` carries it for that reason.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import AttackResult, AttackState, ObjectiveAttack, check_eot, check_eps, objective_value, project_linf
from robustdrive.attacks.losses import LossContext, WaypointLoss

_HALVINGS = (10, 50, 200, 500, 1000, 2000, 4000, 6000, 8000)  # the original's schedule for 10 000 queries


def window_share(query: int, queries: int, p_init: float) -> float:
    """The share of pixels query ``query`` (0-based) redraws: ``p_init`` halved at the original
    schedule's iterations, rescaled from 10 000 queries to ``queries``."""
    at = query * 10_000 / max(queries, 1)
    return p_init / 2 ** sum(at > h for h in _HALVINGS)


@dataclass(frozen=True)
class SquareConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units
    queries: int = 100  # objective evaluations (forward passes) per frame, after the initial stripes
    p_init: float = 0.05  # initial share of the image a square covers (the original's L-inf default)
    loss: str = "expert_l1"  # objective, see attacks.losses
    target: str = "left"  # directional loss only
    eot: int = 1  # draws of a randomised model's randomness per value

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        if isinstance(self.queries, bool) or not isinstance(self.queries, int) or self.queries < 1:
            raise ValueError(f"square queries must be a positive integer, got {self.queries!r}")
        if not 0.0 < self.p_init <= 1.0:
            raise ValueError(f"square p_init must be in (0, 1], got {self.p_init!r}")


def square(policy: nn.Module, feats: Mapping[str, Tensor], objective: WaypointLoss, ctx: LossContext, eps: float,
           queries: int, states: Sequence[AttackState], p_init: float = 0.05, eot: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    """Square-Linf from vertical stripes: (best image, its objective (B,), the clean objective (B,)).
    Row ``i`` draws from ``states[i]``'s generator only."""
    x = feats["rgb"].detach()
    b, ch, h, w = x.shape
    clean_value = objective_value(policy, feats, x, objective, ctx, eot)
    stripes = torch.stack([(torch.randint(0, 2, (ch, 1, w), generator=s.generator).float() * 2 - 1).expand(ch, h, w) for s in states])
    best = project_linf(x + eps * stripes.to(x.device), x, eps)
    best_value = objective_value(policy, feats, best, objective, ctx, eot)
    for q in range(queries):
        side = max(1, min(h, w, round(math.sqrt(window_share(q, queries, p_init) * h * w))))
        cand = best.clone()
        for i, s in enumerate(states):
            r = int(torch.randint(0, h - side + 1, (1,), generator=s.generator))
            c = int(torch.randint(0, w - side + 1, (1,), generator=s.generator))
            sign = torch.randint(0, 2, (ch, 1, 1), generator=s.generator).float() * 2 - 1
            cand[i, :, r:r + side, c:c + side] = x[i, :, r:r + side, c:c + side] + eps * sign.to(x.device)
        cand = project_linf(cand, x, eps)
        value = objective_value(policy, feats, cand, objective, ctx, eot)
        better = value > best_value
        best = torch.where(better.view(-1, 1, 1, 1), cand, best)
        best_value = torch.where(better, value, best_value)
    return best, best_value, clean_value


@register_attack
class Square(ObjectiveAttack):
    """Score-based black-box random search in the eps ball (Andriushchenko et al. 2020), every frame."""

    name = "square"
    Config = SquareConfig

    @property
    def tag_prefix(self) -> str:
        return f"square{self.config.queries}"

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        c = self.config
        ctx = self.objective.prepare(policy, feats, privileged)
        best, best_value, clean_value = square(policy, feats, self.objective, ctx, c.eps, c.queries, states, c.p_init, c.eot)
        return AttackResult(best, objective_before=clean_value, objective_after=best_value, objective=self.objective, ctx=ctx)
