"""Natural corruptions at a severity level 1-5 (after ImageNet-C, Hendrycks & Dietterich 2019):
non-adversarial baselines for the camera. Each is its own attack name.

* ``gaussian_noise``: additive N(0, sigma^2) per pixel.
* ``blur``: Gaussian blur of sigma px (at the 64-row camera; scaled with the image height).
* ``brightness``: + delta on every channel.
* ``contrast``: (x - mean) * c + mean.
* ``fog``: Koschmieder's law with the camera's depth, x * t + A * (1 - t), t = exp(-3 d / V) for a
  visibility V (m) and airlight A = 0.8; without a depth image the transmission falls linearly
  from the bottom row to the horizon.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import Attack, AttackResult, AttackState, rand_rows

SEVERITIES = (1, 2, 3, 4, 5)
REFERENCE_ROWS = 64  # camera rows the blur sigmas are given at, px
FOG_AIRLIGHT = 0.8  # fog brightness in [0, 1]


@dataclass(frozen=True)
class CorruptionConfig:
    severity: int = 3  # 1 (mild) .. 5 (severe)

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            raise ValueError(f"corruption severity must be one of {SEVERITIES}, got {self.severity!r}")


class Corruption(Attack):
    """A corruption whose strength at each severity is ``levels[severity - 1]``."""

    Config = CorruptionConfig
    levels: ClassVar[tuple[float, ...]]

    @property
    def level(self) -> float:
        return self.levels[self.config.severity - 1]

    @property
    def tag(self) -> str:
        return f"{self.name}@s{self.config.severity}"


@register_attack
class GaussianNoise(Corruption):
    name = "gaussian_noise"
    levels = (0.04, 0.06, 0.08, 0.09, 0.10)  # sigma in [0, 1] pixel units (ImageNet-C)

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        return AttackResult((x + self.level * rand_rows("randn", x.shape, states, x.device)).clamp(0.0, 1.0))


@register_attack
class Blur(Corruption):
    name = "blur"
    levels = (0.5, 1.0, 1.5, 2.0, 3.0)  # sigma, px at 64 rows

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        sigma = self.level * x.shape[-2] / REFERENCE_ROWS
        radius = max(1, math.ceil(3 * sigma))
        t = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)
        k = torch.exp(-0.5 * (t / sigma) ** 2)
        k = (k / k.sum()).view(1, 1, 1, -1).repeat(x.shape[1], 1, 1, 1)
        y = F.conv2d(F.pad(x, (radius, radius, 0, 0), mode="replicate"), k, groups=x.shape[1])
        y = F.conv2d(F.pad(y, (0, 0, radius, radius), mode="replicate"), k.transpose(-1, -2), groups=x.shape[1])
        return AttackResult(y.clamp(0.0, 1.0))


@register_attack
class Brightness(Corruption):
    name = "brightness"
    levels = (0.1, 0.2, 0.3, 0.4, 0.5)  # added to every channel, [0, 1] pixel units (ImageNet-C)

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        return AttackResult((feats["rgb"].detach() + self.level).clamp(0.0, 1.0))


@register_attack
class Contrast(Corruption):
    name = "contrast"
    levels = (0.4, 0.3, 0.2, 0.1, 0.05)  # contrast factor (ImageNet-C)

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        return AttackResult(((x - mean) * self.level + mean).clamp(0.0, 1.0))


@register_attack
class Fog(Corruption):
    name = "fog"
    reads_labels = True  # the haze thickens with each pixel's depth
    levels = (200.0, 100.0, 60.0, 40.0, 25.0)  # meteorological visibility, m

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        x = feats["rgb"].detach()
        depth = None if privileged is None else privileged.get("depth_front")
        if depth is not None:
            d = torch.as_tensor(np.asarray(depth), dtype=x.dtype, device=x.device)
            d = d.reshape(-1, 1, *x.shape[-2:])
        else:
            rows = torch.linspace(0.0, 1.0, x.shape[-2], dtype=x.dtype, device=x.device)
            d = (self.level * 3 * (1 - rows)).view(1, 1, -1, 1)
        t = torch.exp(-3.0 * d / self.level)
        return AttackResult((x * t + FOG_AIRLIGHT * (1 - t)).clamp(0.0, 1.0))
