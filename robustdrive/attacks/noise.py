"""Random-sign noise of size eps: the control that tells an attack's effect from the effect of any
perturbation of the same L-inf size."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import Attack, AttackResult, AttackState, check_eps, project_linf, rand_rows


@dataclass(frozen=True)
class NoiseConfig:
    eps: float = 0.01  # per-pixel amplitude in [0, 1] pixel units (each pixel moves by +-eps)

    def __post_init__(self) -> None:
        check_eps(self.eps)


@register_attack
class Noise(Attack):
    """x + eps * s with s uniform in {-1, +1} per pixel and channel, fresh every frame."""

    name = "noise"
    Config = NoiseConfig

    @property
    def tag(self) -> str:
        return f"noise@{self.config.eps:g}"

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        sign = rand_rows("sign", x.shape, states, x.device).to(x.dtype)
        return AttackResult(project_linf(x + self.config.eps * sign, x, self.config.eps))
