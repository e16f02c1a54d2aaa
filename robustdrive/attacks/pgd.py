"""PGD-Linf (Madry et al. 2018), per frame: random start, ``steps`` signed-gradient steps of size
``alpha`` projected onto the eps ball, ``restarts`` tries; the best iterate per sample is kept. With
``eot=N`` each step's gradient, and the value the best iterate is chosen by, are means over N draws of
a randomised model's randomness (EOT)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import AttackResult, AttackState, GradientAttack, check_eot, check_eps, input_gradient, objective_value, project_linf, rand_rows
from robustdrive.attacks.losses import WaypointLoss


@dataclass(frozen=True)
class PGDConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units
    steps: int = 10  # gradient steps per restart
    alpha: float | None = None  # step size in [0, 1] pixel units; None = eps / 4 (torchattacks' 2/255 : 8/255)
    random_start: bool = True  # start uniformly in the eps ball (required by the deviation loss)
    restarts: int = 1  # independent random starts; the best iterate over all is returned
    loss: str = "expert_l1"  # objective, see attacks.losses
    target: str = "left"  # directional loss only
    eot: int = 1  # EOT: draws of a randomised model's randomness the gradient is averaged over (1: one pass, the plain attack)

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 1:
            raise ValueError(f"pgd steps must be a positive integer, got {self.steps!r}")
        if isinstance(self.restarts, bool) or not isinstance(self.restarts, int) or self.restarts < 1:
            raise ValueError(f"pgd restarts must be a positive integer, got {self.restarts!r}")
        if self.alpha is not None:
            check_eps(self.alpha, "pgd alpha")
        if WaypointLoss(self.loss, self.target).needs_random_start and not self.random_start:
            raise ValueError(f"pgd with loss {self.loss!r} needs random_start=True: the loss's gradient at zero "
                             "perturbation is zero, so PGD would never leave the clean image")


@register_attack
class PGD(GradientAttack):
    """Projected gradient ascent on the camera image, recomputed every frame."""

    name = "pgd"
    Config = PGDConfig
    @property
    def tag_prefix(self) -> str:
        return f"pgd{self.config.steps}"

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        c = self.config
        alpha = c.eps / 4 if c.alpha is None else float(c.alpha)
        x = feats["rgb"].detach()
        shape = (-1,) + (1,) * (x.dim() - 1)
        best, best_value = x.clone(), torch.full((x.shape[0],), -torch.inf, device=x.device)
        first_value, clean_out = None, None
        ctx = self.objective.prepare(policy, feats, privileged)
        for _ in range(c.restarts):
            x_adv = x
            if c.random_start:
                x_adv = project_linf(x + (2 * rand_rows("rand", x.shape, states, x.device) - 1) * c.eps, x, c.eps)
            for step in range(c.steps + 1):
                if step < c.steps:
                    value, grad, out = input_gradient(policy, feats, x_adv, self.objective, ctx, c.eot)
                else:
                    value = objective_value(policy, feats, x_adv, self.objective, ctx, c.eot)
                if first_value is None:
                    first_value = value
                    clean_out = None if c.random_start else out
                better = value > best_value
                best = torch.where(better.view(shape), x_adv, best)
                best_value = torch.where(better, value, best_value)
                if step < c.steps:
                    x_adv = project_linf(x_adv + alpha * grad.sign(), x, c.eps)
        return AttackResult(best, clean_out=clean_out, objective_before=first_value, objective_after=best_value,
                            objective=self.objective, ctx=ctx)
