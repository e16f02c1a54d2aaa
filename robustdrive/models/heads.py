"""Heads shared by the families: MLPs, Gaussian heads, the GRU waypoint decoder, dense decoders.

* :class:`GRUWaypointDecoder` is TransFuser's (cvpr2021) goal-conditioned decoder, also P-CSG's:
  ``x_0 = 0``; for each of the T steps ``h = GRUCell(x + target, h)`` (``goal="sum"``; TransFuser+
  and LateFusion concatenate instead, ``goal="concat"``), ``x <- x + Linear(h)``.
* :class:`LatentSegDecoder` is P-CSG's cross-semantics decoder: ConvTranspose layers from a
  ``z x 1 x 1`` latent to class logits at a given size (the sensor's, or a fraction of it).
* :class:`DenseDecoder` upsamples a feature map to a dense prediction (TransFuser+'s depth,
  semantics and BEV heads); :class:`ConvHead` is a CenterNet-style 3x3 + 1x1 head.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class MLP(nn.Sequential):
    """Linear layers with ReLU between them (and after the last one when ``last_act``)."""

    def __init__(self, dims: Sequence[int], last_act: bool = False, dropout: float = 0.0):
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(dims)):
            layers.append(nn.Linear(a, b))
            if i < len(dims) - 2 or last_act:
                layers.append(nn.ReLU(inplace=True))
                if dropout > 0:
                    layers.append(nn.Dropout(dropout))
        super().__init__(*layers)


class GaussianHead(nn.Module):
    """Mean and log-variance of a diagonal Gaussian over a ``z_dim`` latent."""

    def __init__(self, in_dim: int, z_dim: int):
        super().__init__()
        self.mu = nn.Linear(in_dim, z_dim)
        self.logvar = nn.Linear(in_dim, z_dim)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return self.mu(x), self.logvar(x)


def sample_gaussian(mu: Tensor, var: Tensor, sample: bool, generators: Sequence[torch.Generator] | None = None) -> Tensor:
    """Reparameterised sample ``mu + sqrt(var) * eps`` when ``sample`` (training, or a policy that
    samples in eval mode), else the mean (a deployed policy, and every attack on it, is then
    deterministic). With ``generators`` (one per row) row ``i``'s ``eps`` is drawn from
    ``generators[i]``, so it does not depend on the other rows; without, from torch's global RNG."""
    if not sample:
        return mu
    if generators is None:
        eps = torch.randn_like(mu)
    else:
        if len(generators) != mu.shape[0]:
            raise ValueError(f"{len(generators)} generators for a batch of {mu.shape[0]} rows")
        eps = torch.stack([torch.randn(mu.shape[1:], generator=g, dtype=mu.dtype) for g in generators]).to(mu.device)
    return mu + var.clamp_min(0).sqrt() * eps


class GRUWaypointDecoder(nn.Module):
    """Autoregressive waypoints from a hidden state and the goal point (TransFuser cvpr2021)."""

    def __init__(self, hidden: int = 64, n_waypoints: int = 4, goal: str = "sum"):
        super().__init__()
        if goal not in ("sum", "concat"):
            raise ValueError(f"goal must be 'sum' or 'concat', got {goal!r}")
        self.goal = goal
        self.n_waypoints = n_waypoints
        self.cell = nn.GRUCell(2 if goal == "sum" else 4, hidden)
        self.out = nn.Linear(hidden, 2)

    def forward(self, h: Tensor, target: Tensor) -> Tensor:
        """``h`` (B, hidden), ``target`` (B, 2) ego frame m -> waypoints (B, T, 2) ego frame m."""
        x = torch.zeros_like(target)
        wps = []
        for _ in range(self.n_waypoints):
            inp = x + target if self.goal == "sum" else torch.cat([x, target], dim=1)
            h = self.cell(inp, h)
            x = x + self.out(h)
            wps.append(x)
        return torch.stack(wps, dim=1)


def _up_plan(size: tuple[int, int], n_up: int) -> tuple[int, int]:
    """Seed size (h0, w0) that ``n_up`` doublings grow to at least ``size``."""
    f = 2 ** n_up
    return max(1, math.ceil(size[0] / f)), max(1, math.ceil(size[1] / f))


class LatentSegDecoder(nn.Module):
    """P-CSG's cross-semantics decoder: ``z`` -> ConvTranspose stack -> logits (B, C, H, W).

    The first ConvTranspose turns the 1x1 latent into an ``(h0, w0)`` seed, each further one doubles
    the size (kernel 4, stride 2, padding 1) with ReLU in between; a final bilinear resize lands on
    the exact output size when it is not ``seed * 2**n_up``.
    """

    def __init__(self, z_dim: int, n_classes: int, out_size: tuple[int, int], channels: Sequence[int]):
        super().__init__()
        self.out_size = (int(out_size[0]), int(out_size[1]))
        n_up = len(channels)
        h0, w0 = _up_plan(self.out_size, n_up)
        layers: list[nn.Module] = [nn.ConvTranspose2d(z_dim, channels[0], (h0, w0)), nn.ReLU(inplace=True)]
        widths = list(channels) + [n_classes]
        for i in range(n_up):
            layers.append(nn.ConvTranspose2d(widths[i], widths[i + 1], 4, 2, 1))
            if i < n_up - 1:
                layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        y = self.net(z[:, :, None, None])
        if tuple(y.shape[-2:]) != self.out_size:
            y = F.interpolate(y, size=self.out_size, mode="bilinear", align_corners=False)
        return y


class DenseDecoder(nn.Module):
    """Feature map -> dense prediction at ``out_size``: 3x3 conv, x2 upsamplings with 3x3 convs,
    a resize to the exact size, 1x1 conv to ``out_channels`` (TransFuser+'s decoders, scaled)."""

    def __init__(self, in_channels: int, mid: int, out_channels: int, out_size: tuple[int, int], n_up: int = 2):
        super().__init__()
        self.out_size = (int(out_size[0]), int(out_size[1]))
        self.inp = nn.Sequential(nn.Conv2d(in_channels, mid, 3, 1, 1), nn.ReLU(inplace=True))
        self.ups = nn.ModuleList(nn.Sequential(nn.Conv2d(mid, mid, 3, 1, 1), nn.ReLU(inplace=True)) for _ in range(n_up))
        self.out = nn.Conv2d(mid, out_channels, 1)

    def forward(self, x: Tensor) -> Tensor:
        x = self.inp(x)
        for up in self.ups:
            x = up(F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False))
        if tuple(x.shape[-2:]) != self.out_size:
            x = F.interpolate(x, size=self.out_size, mode="bilinear", align_corners=False)
        return self.out(x)


class ConvHead(nn.Sequential):
    """CenterNet-style head: 3x3 conv, ReLU, 1x1 conv to ``out_channels``."""

    def __init__(self, in_channels: int, mid: int, out_channels: int, bias_init: float = 0.0):
        super().__init__(nn.Conv2d(in_channels, mid, 3, 1, 1), nn.ReLU(inplace=True), nn.Conv2d(mid, out_channels, 1))
        nn.init.constant_(self[-1].bias, bias_init)
