"""FGSM (Goodfellow et al. 2015), per frame: x' = clip(x + eps * sign(grad_x L), 0, 1); with ``eot=N`` the
gradient is the mean over N draws of a randomised model's randomness (EOT)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import AttackResult, AttackState, GradientAttack, check_eot, check_eps, input_gradient, project_linf
from robustdrive.attacks.losses import WaypointLoss


@dataclass(frozen=True)
class FGSMConfig:
    eps: float = 0.01  # L-inf budget in [0, 1] pixel units (the P-CSG authors' 0.01 = 2.55/255)
    loss: str = "expert_l1"  # objective, see attacks.losses
    target: str = "left"  # directional loss only: left, right, fast, stop
    eot: int = 1  # EOT: draws of a randomised model's randomness the gradient is averaged over (1: one pass, the plain attack)

    def __post_init__(self) -> None:
        check_eps(self.eps)
        check_eot(self.eot)
        if WaypointLoss(self.loss, self.target).needs_random_start:
            raise ValueError(f"fgsm cannot use loss {self.loss!r}: its gradient at zero perturbation is zero, "
                             f"so FGSM would return the clean image; use rfgsm or pgd (random start) with it")


@register_attack
class FGSM(GradientAttack):
    """One signed-gradient step of size eps on the camera image, recomputed every frame."""

    name = "fgsm"
    Config = FGSMConfig

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        ctx = self.objective.prepare(policy, feats, privileged)
        value, grad, out = input_gradient(policy, feats, x, self.objective, ctx, self.config.eot)
        adv = project_linf(x + self.config.eps * grad.sign(), x, self.config.eps)
        return AttackResult(adv, clean_out=out, objective_before=value, objective=self.objective, ctx=ctx)
