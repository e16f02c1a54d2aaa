"""R+FGSM (Tramèr et al. 2018): a random-sign step of size alpha, then one gradient step of
eps - alpha. Its random start makes the label-free ``deviation`` loss usable."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import AttackResult, AttackState, GradientAttack, check_eot, check_eps, input_gradient, project_linf, rand_rows
from robustdrive.attacks.losses import WaypointLoss


@dataclass(frozen=True)
class RFGSMConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units
    alpha: float | None = None  # random-step size in [0, eps]; None = eps / 2 (Tramèr et al.)
    loss: str = "expert_l1"  # objective, see attacks.losses
    target: str = "left"  # directional loss only
    eot: int = 1  # EOT: draws of a randomised model's randomness the gradient is averaged over (1: one pass, the plain attack)

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        WaypointLoss(self.loss, self.target)
        if self.alpha is not None and not 0.0 < float(self.alpha) <= self.eps:
            raise ValueError(f"rfgsm alpha must be in (0, eps={self.eps}], got {self.alpha!r}")


@register_attack
class RFGSM(GradientAttack):
    """Random-sign start, then a signed-gradient step; projected onto the eps ball."""

    name = "rfgsm"
    Config = RFGSMConfig

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        eps = self.config.eps
        alpha = eps / 2 if self.config.alpha is None else float(self.config.alpha)
        x = feats["rgb"].detach()
        noise = rand_rows("randn", x.shape, states, x.device)
        x0 = project_linf(x + alpha * noise.sign(), x, eps)
        ctx = self.objective.prepare(policy, feats, privileged)
        value, grad, _ = input_gradient(policy, feats, x0, self.objective, ctx, self.config.eot)
        adv = project_linf(x0 + (eps - alpha) * grad.sign(), x, eps)
        return AttackResult(adv, objective_before=value, objective=self.objective, ctx=ctx)
