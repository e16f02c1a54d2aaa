"""Random-sign noise of size eps: the control that tells an attack's effect from the effect of any
perturbation of the same L-inf size."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import Attack, check_eps, project_linf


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

    def perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None = None) -> Tensor:
        x = feats["rgb"].detach()
        sign = torch.randint(0, 2, x.shape, generator=self.generator).to(x.device, x.dtype) * 2 - 1
        return project_linf(x + self.config.eps * sign, x, self.config.eps)
