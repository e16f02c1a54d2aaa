"""APGD-Linf (Croce & Hein 2020), per frame: step-size-free projected gradient ascent with momentum.

The step starts at 2 eps and is halved, per sample, at fixed checkpoints of the iteration budget
when fewer than ``rho`` of the steps since the last checkpoint raised the objective, or when
neither the step nor the best value changed since then; a halving restarts the sample from its
best point. Its schedule depends only on the budget and on comparisons of the objective, never on
its scale, so one setting serves every objective (metres of waypoint error or a directional push)
and every model. The best iterate per sample is returned. With ``eot=N`` each gradient and value
is a mean over N draws of a randomised model's randomness.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import (
    AttackResult,
    AttackState,
    GradientAttack,
    check_eot,
    check_eps,
    input_gradient,
    objective_value,
    project_linf,
)
from robustdrive.attacks.losses import LossContext, WaypointLoss


def checkpoints(steps: int) -> list[int]:
    """The iterations at which APGD may halve its step: ceil(p_j * steps) for p_0 = 0, p_1 = 0.22,
    p_{j+1} = p_j + max(p_j - p_{j-1} - 0.03, 0.06) (Croce & Hein 2020, section 3.2)."""
    p = [0.0, 0.22]
    while p[-1] < 1.0:
        p.append(p[-1] + max(p[-1] - p[-2] - 0.03, 0.06))
    at = [math.ceil(round(q * steps, 9)) for q in p[1:]]  # rounded: 0.41 + 0.16 is 0.5700000000000001
    return sorted({k for k in at if k < steps})


@dataclass(frozen=True)
class APGDConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units
    steps: int = 10  # gradient steps (each one forward and one backward)
    loss: str = "expert_l1"  # objective, see attacks.losses
    target: str = "left"  # directional loss only
    eot: int = 1  # EOT: draws of a randomised model's randomness per gradient
    rho: float = 0.75  # share of improving steps below which the step is halved
    momentum: float = 0.75  # weight of the new step against the last move

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"apgd steps must be a positive integer, got {self.steps!r}")
        if not 0.0 < self.rho < 1.0 or not 0.0 < self.momentum <= 1.0:
            raise ValueError(f"apgd needs 0 < rho < 1 and 0 < momentum <= 1, got rho {self.rho!r}, momentum {self.momentum!r}")
        if WaypointLoss(self.loss, self.target).needs_random_start:
            raise ValueError(f"apgd starts at the clean image, where loss {self.loss!r} has a zero gradient; "
                             "use pgd (random start) with it")


def apgd(policy: nn.Module, feats: Mapping[str, Tensor], objective: WaypointLoss, ctx: LossContext, eps: float,
         steps: int, eot: int = 1, rho: float = 0.75, momentum: float = 0.75) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
    """APGD from the clean image: (best image, its objective (B,), the clean objective (B,), the
    clean outputs)."""
    x = feats["rgb"].detach()
    shape = (-1,) + (1,) * (x.dim() - 1)
    step = torch.full((x.shape[0],), 2.0 * eps, device=x.device)
    marks = set(checkpoints(steps))
    value, grad, clean_out = input_gradient(policy, feats, x, objective, ctx, eot)
    clean_value = value
    best, best_value, best_grad = x.clone(), value.clone(), grad
    prev, cur = x, project_linf(x + step.view(shape) * grad.sign(), x, eps)
    improved, since = torch.zeros_like(value), 0
    mark_best, mark_step = best_value.clone(), step.clone()  # at the last checkpoint
    for k in range(1, steps + 1):
        if k < steps:
            new_value, grad, _ = input_gradient(policy, feats, cur, objective, ctx, eot)
        else:
            new_value = objective_value(policy, feats, cur, objective, ctx, eot)
        improved += (new_value > value).float()
        value = new_value
        better = value > best_value
        best = torch.where(better.view(shape), cur, best)
        best_value = torch.where(better, value, best_value)
        if k == steps:
            break
        best_grad = torch.where(better.view(shape), grad, best_grad)
        since += 1
        if k in marks:
            halve = (improved < rho * since) | ((mark_step == step) & (mark_best == best_value))
            mark_best, mark_step = best_value.clone(), step.clone()
            step = torch.where(halve, step / 2, step)
            # a halved sample restarts from its best point, with its gradient there and no momentum
            cur = torch.where(halve.view(shape), best, cur)
            prev = torch.where(halve.view(shape), best, prev)
            grad = torch.where(halve.view(shape), best_grad, grad)
            value = torch.where(halve, best_value, value)
            improved, since = torch.zeros_like(value), 0
        z = project_linf(cur + step.view(shape) * grad.sign(), x, eps)
        prev, cur = cur, project_linf(cur + momentum * (z - cur) + (1 - momentum) * (cur - prev), x, eps)
    return best, best_value, clean_value, clean_out


@register_attack
class APGD(GradientAttack):
    """Step-size-free PGD with momentum (Croce & Hein 2020) on the camera image, every frame."""

    name = "apgd"
    Config = APGDConfig

    @property
    def tag_prefix(self) -> str:
        return f"apgd{self.config.steps}"

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        c = self.config
        ctx = self.objective.prepare(policy, feats, privileged)
        best, best_value, clean_value, clean_out = apgd(policy, feats, self.objective, ctx, c.eps, c.steps, c.eot, c.rho, c.momentum)
        return AttackResult(best, clean_out=clean_out, objective_before=clean_value, objective_after=best_value,
                            objective=self.objective, ctx=ctx)
