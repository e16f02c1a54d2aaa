"""The sticker maths of the Dot attack: K translucent dots, their bounds per preset, the alpha masks
and the sequential blend, and the sigmoid parametrisation a fit ascends on (see the package
docstring for the formula)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

PRESETS = ("pcsg", "li2019")
REFERENCE_ROWS = 160  # image rows the P-CSG authors' 25 px radius is given at
R_MAX_REF_PX = 25.0  # largest dot radius at REFERENCE_ROWS, px
R_MIN_PX = 2.0  # smallest dot radius, px (r -> 0 gives NaN, reference/attacks.md §1.4)
PCSG_ALPHA_MAX = 0.3  # pcsg: largest opacity
LI2019_ALPHA = 0.9  # li2019: the fixed opacity
BETA_DEFAULT = 2.0  # falloff exponent on the normalised squared distance
BETA_BOUNDS = (0.5, 2.0)  # its range when optimised
DIST_EPS = 1e-6  # added to the squared distance, px^2
INIT_GRID = (0.25, 0.5, 0.75)  # initial centres: this grid squared (row, col), normalised
INIT_COLOR = 0.5  # initial colour: grey
INIT_FRACTION = 0.99  # alpha, r and beta start at 99% of their range (the sigmoid reaches the top only at infinity)
PARAM_NAMES = ("center", "color", "alpha", "radius_px", "beta")


@dataclass(frozen=True)
class Bounds:
    """(lo, hi) of every dot parameter; lo == hi means fixed."""

    alpha: tuple[float, float]  # opacity
    radius_px: tuple[float, float]  # radius, px
    beta: tuple[float, float]  # falloff exponent
    center: tuple[float, float] = (0.0, 1.0)  # normalised (row, col)
    color: tuple[float, float] = (0.0, 1.0)  # RGB in [0, 1]

    def of(self, name: str) -> tuple[float, float]:
        return getattr(self, name)

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in self.of(k)] for k in PARAM_NAMES}


def dot_bounds(preset: str, height: int, optimize_beta: bool = False) -> Bounds:
    """The bounds of ``preset`` on an image of ``height`` rows: pcsg alpha in [0, 0.3], r in
    [2, 25 * H / 160] px; li2019 alpha = 0.9, r = 25 * H / 160 px; beta = 2 or [0.5, 2]."""
    if preset not in PRESETS:
        raise ValueError(f"unknown dot preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    r_max = R_MAX_REF_PX * float(height) / REFERENCE_ROWS
    beta = BETA_BOUNDS if optimize_beta else (BETA_DEFAULT, BETA_DEFAULT)
    if preset == "pcsg":
        return Bounds(alpha=(0.0, PCSG_ALPHA_MAX), radius_px=(min(R_MIN_PX, r_max), r_max), beta=beta)
    return Bounds(alpha=(LI2019_ALPHA, LI2019_ALPHA), radius_px=(r_max, r_max), beta=beta)


def _at_fraction(lo_hi: tuple[float, float], frac: float) -> float:
    lo, hi = lo_hi
    return lo + (hi - lo) * frac


@dataclass
class Sticker:
    """The physical parameters of K dots on an H x W image (tensors, K leading)."""

    image_size: tuple[int, int]  # (H, W), px
    center: Tensor  # (K, 2) row, col in [0, 1]
    color: Tensor  # (K, 3) RGB in [0, 1]
    alpha: Tensor  # (K,) opacity
    radius_px: Tensor  # (K,) px
    beta: Tensor  # (K,) falloff exponent
    _masks: dict = field(default_factory=dict, repr=False, compare=False)  # (device, dtype) -> (masks, colours), see apply

    @property
    def n_dots(self) -> int:
        return int(self.alpha.shape[0])

    @classmethod
    def initial(cls, n_dots: int, bounds: Bounds, image_size: tuple[int, int]) -> Sticker:
        """The grid initialisation: centres on {0.25, 0.5, 0.75}^2 (row-major; a ceil(sqrt K) grid
        from 0.25 to 0.75 for other K), grey, alpha/r/beta at 99% of their range."""
        n = math.ceil(math.sqrt(n_dots))
        ticks = np.linspace(INIT_GRID[0], INIT_GRID[-1], n) if n > 1 else np.array([0.5])
        grid = [(r, c) for r in ticks for c in ticks][:n_dots]

        def full(name: str) -> Tensor:
            return torch.full((n_dots,), _at_fraction(bounds.of(name), INIT_FRACTION))

        return cls((int(image_size[0]), int(image_size[1])), torch.tensor(grid, dtype=torch.float32),
                   torch.full((n_dots, 3), INIT_COLOR), full("alpha"), full("radius_px"), full("beta"))

    @classmethod
    def random(cls, n_dots: int, bounds: Bounds, image_size: tuple[int, int], generator: torch.Generator) -> Sticker:
        """K dots with every parameter uniform within ``bounds`` (centres and colours in [0, 1]),
        drawn from ``generator`` in the order centre, colour, alpha, radius, beta."""

        def uniform(name: str, *shape: int) -> Tensor:
            lo, hi = bounds.of(name)
            return lo + (hi - lo) * torch.rand(*shape, generator=generator)

        k = n_dots
        return cls((int(image_size[0]), int(image_size[1])), uniform("center", k, 2), uniform("color", k, 3),
                   uniform("alpha", k), uniform("radius_px", k), uniform("beta", k))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able physical parameters (what ``DotConfig.sticker`` takes)."""
        out: dict[str, Any] = {"image_size": list(self.image_size)}
        for k in PARAM_NAMES:  # float32 -> Python float is exact, and so is JSON's repr of it
            out[k] = getattr(self, k).detach().cpu().float().tolist()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Sticker:
        missing = [k for k in ("image_size", *PARAM_NAMES) if k not in d]
        if missing:
            raise ValueError(f"a dot sticker needs the keys image_size, {', '.join(PARAM_NAMES)}; missing {missing}")
        t = {k: torch.as_tensor(d[k], dtype=torch.float32) for k in PARAM_NAMES}
        k = t["alpha"].reshape(-1).shape[0]
        shapes = {"center": (k, 2), "color": (k, 3), "alpha": (k,), "radius_px": (k,), "beta": (k,)}
        for name, shape in shapes.items():
            if tuple(t[name].shape) != shape:
                raise ValueError(f"sticker {name} has shape {list(t[name].shape)}, expected {list(shape)} for {k} dots")
        size = tuple(int(v) for v in d["image_size"])
        if len(size) != 2 or min(size) < 1:
            raise ValueError(f"sticker image_size must be [H, W], got {d['image_size']!r}")
        return cls((size[0], size[1]), **t)

    def check(self, bounds: Bounds, tol: float = 1e-5) -> None:
        """ValueError naming the first parameter outside ``bounds``."""
        for name in PARAM_NAMES:
            v = getattr(self, name)
            lo, hi = bounds.of(name)
            if not torch.isfinite(v).all() or float(v.min()) < lo - tol or float(v.max()) > hi + tol:
                raise ValueError(f"sticker {name} must lie in [{lo:g}, {hi:g}], got values in "
                                 f"[{float(v.min()):g}, {float(v.max()):g}]")

    def tensors(self) -> dict[str, Tensor]:
        return {k: getattr(self, k) for k in PARAM_NAMES}

    def apply(self, rgb: Tensor) -> Tensor:
        """The sticker over ``rgb`` (B, 3, H, W) or (3, H, W) in [0, 1]."""
        if tuple(rgb.shape[-2:]) != self.image_size:
            raise ValueError(f"the sticker was made for {self.image_size[0]}x{self.image_size[1]} images, "
                             f"got {rgb.shape[-2]}x{rgb.shape[-1]}; fit one for this camera")
        key = (rgb.device, rgb.dtype)
        if key not in self._masks:  # the masks are the same for every frame: compute them once (without a graph)
            t = {k: v.detach().to(rgb.device, rgb.dtype) for k, v in self.tensors().items()}
            self._masks[key] = (dot_masks(t["center"], t["alpha"], t["radius_px"], t["beta"], *self.image_size), t["color"])
        masks, color = self._masks[key]
        return blend_masks(rgb, masks, color)


def dot_masks(center: Tensor, alpha: Tensor, radius_px: Tensor, beta: Tensor, height: int, width: int, *,
              offset_px: Tensor | None = None) -> Tensor:
    """The alpha masks (K, H, W): alpha_k * exp(-(((||p - c_k||^2 + 1e-6) / r_k^2) ** beta_k)), with
    p the (row, col) pixel index and c_k = center_k * (H - 1, W - 1) (+ ``offset_px`` (K, 2))."""
    dev, dt = center.device, center.dtype
    scale = torch.tensor([height - 1, width - 1], device=dev, dtype=dt)
    c = center * scale
    if offset_px is not None:
        c = c + offset_px
    rows = torch.arange(height, device=dev, dtype=dt)
    cols = torch.arange(width, device=dev, dtype=dt)
    d2 = (rows[None, :, None] - c[:, 0, None, None]) ** 2 + (cols[None, None, :] - c[:, 1, None, None]) ** 2
    rho2 = (d2 + DIST_EPS) / radius_px[:, None, None] ** 2
    return alpha[:, None, None] * torch.exp(-(rho2 ** beta[:, None, None]))


def blend_masks(rgb: Tensor, masks: Tensor, color: Tensor) -> Tensor:
    """Sequential "over" blending in index order: x <- (1 - m_k) x + m_k g_k."""
    x = rgb
    for k in range(masks.shape[0]):
        m = masks[k]
        x = (1 - m) * x + m * color[k][:, None, None]
    return x


def blend(rgb: Tensor, center: Tensor, color: Tensor, alpha: Tensor, radius_px: Tensor, beta: Tensor) -> Tensor:
    """K dots with these physical parameters over ``rgb`` (..., 3, H, W) in [0, 1] (differentiable)."""
    h, w = rgb.shape[-2:]
    return blend_masks(rgb, dot_masks(center, alpha, radius_px, beta, h, w), color)


def gaussian_blur_masks(masks: Tensor, sigma: float) -> Tensor:
    """Masks (K, H, W) blurred with a Gaussian of ``sigma`` px (a 5-tap separable kernel,
    replicate padding); ``sigma`` below 1e-3 returns them unchanged."""
    if sigma < 1e-3:
        return masks
    t = torch.arange(-2, 3, dtype=masks.dtype, device=masks.device)
    k = torch.exp(-0.5 * (t / sigma) ** 2)
    k = k / k.sum()
    y = masks[:, None]
    y = F.conv2d(F.pad(y, (2, 2, 0, 0), mode="replicate"), k.view(1, 1, 1, 5))
    y = F.conv2d(F.pad(y, (0, 0, 2, 2), mode="replicate"), k.view(1, 1, 5, 1))
    return y[:, 0]


class DotParametrisation(nn.Module):
    """The unconstrained variables u of a sticker: each bounded parameter is
    ``lo + (hi - lo) * sigmoid(u)``; fixed ones (lo == hi) are buffers."""

    def __init__(self, sticker: Sticker, bounds: Bounds, clip: float = 1e-4):
        super().__init__()
        self.image_size = sticker.image_size
        self.bounds = bounds
        for name in PARAM_NAMES:
            lo, hi = bounds.of(name)
            v = getattr(sticker, name).detach().float()
            if hi > lo:
                frac = ((v - lo) / (hi - lo)).clamp(clip, 1 - clip)
                setattr(self, f"u_{name}", nn.Parameter(torch.logit(frac)))
            else:
                self.register_buffer(f"fixed_{name}", torch.full_like(v, lo))

    def free(self) -> list[str]:
        """The fitted parameter names."""
        return [n for n in PARAM_NAMES if hasattr(self, f"u_{n}")]

    def forward(self) -> dict[str, Tensor]:
        out = {}
        for name in PARAM_NAMES:
            lo, hi = self.bounds.of(name)
            u = getattr(self, f"u_{name}", None)
            out[name] = getattr(self, f"fixed_{name}") if u is None else lo + (hi - lo) * torch.sigmoid(u)
        return out

    def sticker(self) -> Sticker:
        return Sticker(self.image_size, **{k: v.detach().clone() for k, v in self().items()})
