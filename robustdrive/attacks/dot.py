"""The Dot attack: an optimised translucent sticker on the camera lens (Li, Schmidt, Kolter 2019), as
the P-CSG authors used it (DESIGN §7, reference/attacks.md §1 and spec (a)), and its random control.

A sticker is K dots fixed in sensor coordinates, applied to the raw camera image ``feats["rgb"]``
(B, 3, H, W) in [0, 1], before the model's normalisation. Dot k has a centre c_k (row, col in
[0, 1], pixel = c * (H - 1, W - 1)), a colour g_k in [0, 1]^3, an opacity alpha_k, a radius r_k
(px) and a falloff beta_k; its alpha mask and the blend, in index order, are

    m_k(p) = alpha_k * exp(-(((||p - c_k||^2 + 1e-6) / r_k^2) ** beta_k))
    x <- (1 - m_k) * x + m_k * g_k

a convex combination, so the image stays in [0, 1] and zero opacity returns it unchanged.

* ``dot`` (:class:`Dot`): universal, one sticker for every frame. :meth:`Dot.fit` ascends the
  ``expert_l1`` objective (mean |w - w*| to the expert's waypoint label, attacks.losses) over logged
  frames of the training towns, with Adam on unconstrained u (each bounded parameter is
  ``lo + (hi - lo) * sigmoid(u)``), and keeps the epoch that is best on route-held-out frames.
  Presets: ``pcsg`` (default; the P-CSG authors' bounds: alpha <= 0.3, r <= 25 px at 160 rows,
  scaled by H / 160 -- 10 px on our 64-row camera -- r >= 2 px; centres, colours, alpha and r fitted)
  and ``li2019`` (alpha fixed 0.9, r fixed at the same r_max; centres and colours fitted). beta is 2
  unless ``optimize_beta`` (then fitted in [0.5, 2]).
* ``random_dots`` (:class:`RandomDots`): the control, K dots with parameters uniform within the same
  bounds, drawn once per episode from its random stream (:class:`~robustdrive.attacks.base.AttackState`).

Stickers for the zoo live in ``robustdrive/attacks/dots/<model>.json`` (with a preview PNG and the
loss curve beside it). :func:`robustdrive.pipelines.dots.sticker_for` returns the committed one or
fits and caches it (fitting reads collected data, so it sits in the pipelines layer); fit them all
(one CPU thread, about 1-3 min each) with::

    robustdrive dots fit --model pcsg pcsg_no_penalty pcsg_no_csg interfuser \\
        transfuser latefusion --data data/train --frames 3000 --epochs 5 --threads 1
    robustdrive dots show          # fitted vs initial vs random dots, held-out

A fitted sticker rebuilds from its spec alone: ``create_attack(**Dot.load(p).to_spec())``, or
``create_attack("dot", path=p)``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import Attack, AttackResult, AttackState, frozen
from robustdrive.attacks.losses import LossContext, WaypointLoss
from robustdrive.config import find_artifact, strict_json
from robustdrive.models.contract import FEATURE_KEYS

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
EOT_JITTER_PX = 2.0  # EOT: centre jitter, +- px
EOT_ALPHA_SCALE = (0.8, 1.0)  # EOT: opacity scale
EOT_BLUR_SIGMA_PX = (0.0, 1.0)  # EOT: Gaussian blur of the masks, px
EOT_BRIGHTNESS = 0.1  # EOT: colour scale 1 +- this
FORMAT = 1  # layout of the sticker JSON
DOTS_DIR = Path(__file__).resolve().parent / "dots"  # the committed stickers of the zoo models
LABEL = "waypoints"  # the label the policies imitate (actual future ego positions, training/collect.py)
OBJECTIVES = ("expert_l1", "training")  # what a fit ascends: waypoint L1 to the label, or the model's whole training loss
OPTIMIZERS = ("adam", "sgd")
FIT_PRESETS: dict[str, dict[str, Any]] = {
    # ours: Adam on the waypoint objective, cosine decay, a step per batch
    "robustdrive": {"objective": "expert_l1", "optimizer": "adam", "lr": 1e-2, "batch": 32, "lr_halve_every": None,
                    "accumulate": False, "grad_clip": 1.0},
    # the P-CSG authors' dot_train_pcsg.py: plain gradient steps on their model's full training loss, lr 0.008 halved
    # every 5 epochs, a step every batch with the gradient accumulated since the epoch began (zeroed once an epoch,
    # norm-clipped to 1 in place before each step), batch 8
    "authors": {"objective": "training", "optimizer": "sgd", "lr": 0.008, "batch": 8, "lr_halve_every": 5,
                "accumulate": True, "grad_clip": 1.0},
}
PARAM_NAMES = ("center", "color", "alpha", "radius_px", "beta")


# ---------------------------------------------------------------------- bounds and the sticker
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


# ---------------------------------------------------------------------- logged frames
@dataclass
class FrameSet:
    """Logged frames for fitting: the policy's features plus the waypoint label (and, for the
    ``training`` objective, every label the training loss reads), N leading (``rgb`` kept as uint8,
    ``lidar_bev`` and ``depth_front`` as float16, the semantics as uint8; :meth:`batch` converts)."""

    tensors: dict[str, Tensor]
    routes: list[str]  # route id of every frame
    description: dict[str, Any] = field(default_factory=dict)  # where the frames come from

    def __len__(self) -> int:
        return int(self.tensors["rgb"].shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.tensors["rgb"].shape[-2]), int(self.tensors["rgb"].shape[-1])

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, Tensor], routes: Sequence[str] | None = None,
                     description: Mapping[str, Any] | None = None) -> FrameSet:
        """Frames from a batch of features plus ``waypoints`` (B leading)."""
        missing = [k for k in (*FEATURE_KEYS, LABEL) if k not in tensors]
        if missing:
            raise ValueError(f"fitting frames need the policy features and the {LABEL!r} label; missing {missing}")
        t = {k: v.detach().cpu() for k, v in tensors.items() if isinstance(v, Tensor)}
        n = int(t["rgb"].shape[0])
        routes = list(routes) if routes is not None else ["frames"] * n
        if len(routes) != n:
            raise ValueError(f"{len(routes)} route ids for {n} frames")
        return cls(t, routes, dict(description or {"frames": n}))

    def subset(self, idx: Sequence[int] | np.ndarray) -> FrameSet:
        ix = torch.as_tensor(np.asarray(idx, np.int64))
        routes = [self.routes[int(i)] for i in ix]
        desc = {**self.description, "frames": len(ix), "routes": sorted(set(routes))}
        return FrameSet({k: v[ix] for k, v in self.tensors.items()}, routes, desc)

    def split(self, fraction: float = 0.2, seed: int = 0, held_out_routes: Collection[str] | None = None
              ) -> tuple[FrameSet, FrameSet]:
        """(fit, held-out): the frames of ``held_out_routes`` held out when given (route-disjoint;
        robustdrive.pipelines.dots passes the trainer's route split), else a seeded ``fraction`` of
        the frames."""
        n = len(self)
        if held_out_routes is not None:
            held_set = set(held_out_routes)
            mask = np.array([r in held_set for r in self.routes])
        else:
            perm = np.random.default_rng(seed).permutation(n)
            mask = np.zeros(n, bool)
            mask[perm[: max(1, round(fraction * n))]] = True
        if mask.all() or not mask.any():
            raise ValueError(f"cannot split {n} frames into fit and held-out parts "
                             + (f"(held-out routes {sorted(held_out_routes)})" if held_out_routes is not None else f"(fraction {fraction})"))
        return self.subset(np.flatnonzero(~mask)), self.subset(np.flatnonzero(mask))

    def batch(self, idx: Sequence[int] | Tensor | slice) -> dict[str, Tensor]:
        """Features and labels of some frames in the dtypes the policies and their losses read."""
        out = {k: v[idx] for k, v in self.tensors.items()}
        if out["rgb"].dtype == torch.uint8:
            out["rgb"] = out["rgb"].float().div_(255.0)
        for k, v in out.items():
            if k != "rgb" and v.dtype in (torch.float16, torch.uint8):
                out[k] = v.long() if k in ("seg_front", "seg_bev", "light_state") else v.float()
        return out

    def batches(self, size: int, generator: torch.Generator | None = None) -> Iterator[dict[str, Tensor]]:
        """Consecutive batches of ``size`` (shuffled with ``generator`` when given)."""
        n = len(self)
        order = torch.randperm(n, generator=generator) if generator is not None else torch.arange(n)
        for s in range(0, n, size):
            yield self.batch(order[s : s + size])


def _as_frames(frames: FrameSet | Mapping[str, Tensor]) -> FrameSet:
    return frames if isinstance(frames, FrameSet) else FrameSet.from_tensors(frames)


# ---------------------------------------------------------------------- configs
def _check_n_dots(n: Any) -> None:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 256:
        raise ValueError(f"n_dots must be an integer in [1, 256], got {n!r}")


@dataclass(frozen=True)
class DotConfig:
    n_dots: int = 9  # K, dots on the sticker (3x3 grid init)
    preset: str = "pcsg"  # bounds: pcsg (alpha in [0, 0.3], r in [2, 25 H/160] px) | li2019 (alpha 0.9, r 25 H/160 px fixed)
    optimize_beta: bool = False  # fit the falloff exponent in [0.5, 2] (else fixed at 2)
    # fitted physical parameters (Sticker.to_dict: image_size px, center [0,1], color [0,1], alpha, radius_px px, beta);
    # None = the initial grid
    sticker: dict | None = None
    path: str | None = None  # a saved sticker JSON (Dot.save) to read when ``sticker`` is None

    def __post_init__(self) -> None:
        if self.path is not None and self.sticker is None:
            rec = read_sticker_json(self.path)
            defaults = {f.name: f.default for f in dataclasses.fields(self)}
            for key in ("n_dots", "preset", "optimize_beta"):
                mine, theirs = getattr(self, key), rec[key]
                if mine != theirs and mine != defaults[key]:
                    raise ValueError(f"dot {key}={mine!r} contradicts the sticker {self.path} ({key}={theirs!r})")
                object.__setattr__(self, key, theirs)
            object.__setattr__(self, "sticker", rec["sticker"])
        _check_n_dots(self.n_dots)
        if self.preset not in PRESETS:
            raise ValueError(f"unknown dot preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        if not isinstance(self.optimize_beta, bool):
            raise ValueError(f"optimize_beta must be a bool, got {self.optimize_beta!r}")
        if self.sticker is not None:
            if not isinstance(self.sticker, Mapping):
                raise ValueError(f"dot sticker must be a dict of physical parameters (Sticker.to_dict), got {type(self.sticker).__name__}")
            s = Sticker.from_dict(self.sticker)
            if s.n_dots != self.n_dots:
                raise ValueError(f"the sticker has {s.n_dots} dots, but n_dots={self.n_dots}")
            s.check(dot_bounds(self.preset, s.image_size[0], self.optimize_beta))


@dataclass(frozen=True)
class RandomDotsConfig:
    n_dots: int = 9  # K, dots on the sticker
    preset: str = "pcsg"  # the bounds the parameters are drawn in (as dot)
    optimize_beta: bool = False  # draw beta uniform in [0.5, 2] too (else fixed at 2), as dot's flag

    def __post_init__(self) -> None:
        _check_n_dots(self.n_dots)
        if self.preset not in PRESETS:
            raise ValueError(f"unknown dot preset {self.preset!r}; valid presets: {', '.join(PRESETS)}")
        if not isinstance(self.optimize_beta, bool):
            raise ValueError(f"optimize_beta must be a bool, got {self.optimize_beta!r}")


def read_sticker_json(path: str | Path) -> dict[str, Any]:
    """The record :meth:`Dot.save` wrote; ValueError naming the file if it is not one."""
    path = Path(path)
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"dot sticker {path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"dot sticker {path} is not valid JSON ({exc})") from None
    if not isinstance(rec, dict) or rec.get("attack") != "dot" or not all(k in rec for k in ("n_dots", "preset", "optimize_beta", "sticker")):
        raise ValueError(f"{path} is not a dot sticker (Dot.save writes one)")
    return rec


# ---------------------------------------------------------------------- fitting
@dataclass
class FitResult:
    """What :meth:`Dot.fit` did: the loss curve and the held-out objective before and after."""

    curve: list[dict[str, Any]]  # per epoch (0 = initial): epoch, train (mean objective while fitting), held_out, lr, wall_s
    initial_held_out: float  # objective of the starting sticker on the held-out frames
    held_out: float  # objective of the returned (best) sticker on the held-out frames
    best_epoch: int
    wall_s: float
    fit_frames: int
    held_out_frames: int
    settings: dict[str, Any]  # epochs, batch, lr, eot, seed, grad_clip, threads, loss, label

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _device(policy: nn.Module) -> torch.device:
    p = next(iter(policy.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


def fit_objective(policy: nn.Module, feats: Mapping[str, Tensor], batch: Mapping[str, Tensor], objective: str) -> Tensor:
    """The mean objective a sticker fit ascends on one batch of (stickered) ``feats``:
    ``expert_l1`` (mean |w - w*| to the waypoint label, m) or ``training`` (the policy's own
    ``loss(out, batch)["total"]`` with every label of ``batch``, as the P-CSG authors fit theirs)."""
    if objective == "expert_l1":
        return WaypointLoss("expert_l1")(policy(feats, aux=False), LossContext(batch[LABEL])).mean()
    if objective == "training":
        return policy.loss(policy(feats, aux=True), {**batch, **feats})["total"]
    raise ValueError(f"unknown dot fit objective {objective!r}; valid objectives: {', '.join(OBJECTIVES)}")


@torch.no_grad()
def held_out_objective(policy: nn.Module, frames: FrameSet | Mapping[str, Tensor], attack: Any = None,
                       batch: int = 64, objective: str = "expert_l1") -> float:
    """Mean ``objective`` (:func:`fit_objective`; expert_l1 in m) of ``policy`` on ``frames`` under
    ``attack`` (a callable rgb -> rgb, e.g. ``Dot.apply``; None = clean), weighted by batch size."""
    frames = _as_frames(frames)
    total = 0.0
    dev = _device(policy)
    with frozen(policy):
        for b in frames.batches(batch):
            b = {k: v.to(dev) for k, v in b.items()}
            feats = {k: b[k] for k in FEATURE_KEYS}
            if attack is not None:
                feats["rgb"] = attack(feats["rgb"])
            total += float(fit_objective(policy, feats, b, objective)) * len(b[LABEL])
    return total / len(frames)


def _eot_sample(k: int, gen: torch.Generator) -> dict[str, Any]:
    def u(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=gen)

    return {"offset_px": (2 * u(k, 2) - 1) * EOT_JITTER_PX,
            "alpha_scale": EOT_ALPHA_SCALE[0] + (EOT_ALPHA_SCALE[1] - EOT_ALPHA_SCALE[0]) * float(u(1)),
            "sigma": EOT_BLUR_SIGMA_PX[0] + (EOT_BLUR_SIGMA_PX[1] - EOT_BLUR_SIGMA_PX[0]) * float(u(1)),
            "brightness": 1 + EOT_BRIGHTNESS * (2 * float(u(1)) - 1)}


def _apply_physical(rgb: Tensor, p: Mapping[str, Tensor], eot: Mapping[str, Any] | None = None) -> Tensor:
    h, w = rgb.shape[-2:]
    if eot is None:
        return blend(rgb, **p)
    masks = dot_masks(p["center"], p["alpha"] * eot["alpha_scale"], p["radius_px"], p["beta"], h, w,
                      offset_px=eot["offset_px"].to(rgb.device, rgb.dtype))
    masks = gaussian_blur_masks(masks, eot["sigma"])
    return blend_masks(rgb, masks, (p["color"] * eot["brightness"]).clamp(0.0, 1.0))


# ---------------------------------------------------------------------- the attacks
@register_attack
class Dot(Attack):
    """The universal translucent lens sticker (see the module docstring)."""

    name = "dot"
    Config = DotConfig

    def __init__(self, config: DotConfig):
        super().__init__(config)
        self.sticker: Sticker | None = Sticker.from_dict(config.sticker) if config.sticker is not None else None
        self.fit_result: FitResult | None = None
        self.data: dict[str, Any] | None = None  # description of the fitting frames
        self.record: dict[str, Any] | None = None  # the JSON this sticker was loaded from
        self.preview_frame: Tensor | None = None  # a held-out camera frame (3, H, W) for the preview
        if config.path is not None:
            try:
                self.record = read_sticker_json(config.path)
            except ValueError:
                self.record = None  # a worker given the inline sticker need not have the file

    @property
    def tag(self) -> str:
        return f"dot,preset={self.config.preset}{',beta' if self.config.optimize_beta else ''}"

    @property
    def params(self) -> dict[str, Any]:
        """The config without the file it was read from once the sticker is inline: the sticker's
        values are the attack, so a run's identity does not depend on where the checkout lies."""
        params = super().params
        if params["sticker"] is not None:
            del params["path"]
        return params

    def bounds(self, height: int) -> Bounds:
        return dot_bounds(self.config.preset, height, self.config.optimize_beta)

    def sticker_for_size(self, height: int, width: int) -> Sticker:
        """The sticker (the initial grid at this size when none is fitted or given)."""
        if self.sticker is None:
            return Sticker.initial(self.config.n_dots, self.bounds(height), (height, width))
        return self.sticker

    def apply(self, rgb: Tensor) -> Tensor:
        """The sticker over ``rgb`` (B, 3, H, W) in [0, 1]."""
        with torch.no_grad():
            return self.sticker_for_size(*rgb.shape[-2:]).apply(rgb.detach())

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        return AttackResult(self.apply(feats["rgb"]))

    def _set_sticker(self, sticker: Sticker) -> None:
        d = sticker.to_dict()
        self.sticker = Sticker.from_dict(d)  # exactly what the config (and so to_spec) rebuilds
        self.config = dataclasses.replace(self.config, sticker=d)

    def fit(self, policy: nn.Module, frames: FrameSet | Mapping[str, Tensor], *, held_out: FrameSet | Mapping[str, Tensor] | None = None,
            held_out_fraction: float = 0.2, epochs: int = 5, batch: int = 32, lr: float = 1e-2, eot: bool = False,
            seed: int = 0, grad_clip: float = 1.0, objective: str = "expert_l1", optimizer: str = "adam",
            lr_halve_every: int | None = None, accumulate: bool = False, restarts: int = 1,
            progress: bool = False) -> FitResult:
        """Fit one sticker for all ``frames``, ascending ``objective`` (:func:`fit_objective`:
        ``expert_l1``, or ``training``, the model's whole training loss with every label) in batches
        of ``batch`` on unconstrained u, from the current sticker (the initial grid when none).

        ``optimizer`` ``adam`` (lr cosine-decayed to lr/10 over the fit) or ``sgd`` (plain gradient
        steps); ``lr_halve_every`` E halves the lr in epochs E, 2E, ... instead of the cosine; with
        ``accumulate`` the gradient is zeroed once an epoch, so each batch's step follows the gradient
        summed since the epoch began (the P-CSG authors' fit, :data:`FIT_PRESETS`). Every step clips
        the gradient's norm to ``grad_clip`` first (in place, so an accumulated sum stays clipped). ``restarts`` R
        fits R stickers, the first from the current one, the others from random stickers within the
        bounds (seeds ``seed + r``), and keeps the best. ``held_out`` (default: a seeded
        ``held_out_fraction`` of ``frames``) is evaluated before and after every epoch, with the fit's
        objective; the best epoch of the best restart is kept. ``eot`` draws per batch a centre
        jitter of +-2 px per dot, an opacity scale U[0.8, 1], a mask blur sigma U[0, 1] px and a
        colour brightness 1 +- 10%. The policy is frozen (eval mode, no weight gradients)."""
        frames = _as_frames(frames)
        if held_out is None:
            frames, held_out = frames.split(held_out_fraction, seed)
        held_out = _as_frames(held_out)
        for name, value in (("epochs", epochs), ("restarts", restarts)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown dot fit objective {objective!r}; valid objectives: {', '.join(OBJECTIVES)}")
        if optimizer not in OPTIMIZERS:
            raise ValueError(f"unknown dot fit optimizer {optimizer!r}; valid optimizers: {', '.join(OPTIMIZERS)}")
        h, w = frames.image_size
        if held_out.image_size != (h, w):
            raise ValueError(f"fit frames are {h}x{w} but held-out frames {held_out.image_size}")
        bounds = self.bounds(h)
        start = self.sticker_for_size(h, w)
        if not DotParametrisation(start, bounds).free():
            raise ValueError(f"preset {self.config.preset!r} fixes every parameter; nothing to fit")
        t0 = time.perf_counter()
        eval_batch = max(batch, 64)
        initial = held_out_objective(policy, held_out, start.apply, batch=eval_batch, objective=objective)
        curve = [{"epoch": 0, "restart": 0, "train": None, "held_out": initial, "lr": lr, "wall_s": time.perf_counter() - t0}]
        best, best_epoch, best_restart, best_sticker = -math.inf, 0, 0, start
        n_batches = math.ceil(len(frames) / batch)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=restarts * epochs * n_batches, desc=f"dot fit {getattr(policy, 'name', '')}".strip(), unit="batch",
                       leave=False)
            bar.set_postfix(held_out=f"{initial:.3f}")
        dev = _device(policy)
        with frozen(policy):
            for restart in range(restarts):
                first = start
                if restart:
                    rnd = RandomDots(RandomDotsConfig(self.config.n_dots, self.config.preset, self.config.optimize_beta))
                    first = rnd.sample(h, w, rnd.new_state(seed + restart))
                    val0 = held_out_objective(policy, held_out, first.apply, batch=eval_batch, objective=objective)
                    curve.append({"epoch": 0, "restart": restart, "train": None, "held_out": val0, "lr": lr,
                                  "wall_s": time.perf_counter() - t0})
                param = DotParametrisation(first, bounds).to(dev)
                opt = (torch.optim.Adam(param.parameters(), lr=lr) if optimizer == "adam"
                       else torch.optim.SGD(param.parameters(), lr=lr))
                sched = None if lr_halve_every else torch.optim.lr_scheduler.CosineAnnealingLR(
                    opt, T_max=epochs * n_batches, eta_min=lr / 10)
                gen = torch.Generator().manual_seed(int(seed) + restart)
                for epoch in range(1, epochs + 1):
                    total, count = 0.0, 0
                    if lr_halve_every:
                        for group in opt.param_groups:
                            group["lr"] = lr * 0.5 ** (epoch // lr_halve_every)
                    if accumulate:
                        opt.zero_grad(set_to_none=True)
                    for b in frames.batches(batch, generator=gen):
                        b = {k: v.to(dev) for k, v in b.items()}
                        feats = {k: b[k] for k in FEATURE_KEYS}
                        p = param()
                        feats["rgb"] = _apply_physical(feats["rgb"], p, _eot_sample(first.n_dots, gen) if eot else None)
                        value = fit_objective(policy, feats, b, objective)
                        if not torch.isfinite(value):
                            raise FloatingPointError(f"dot fit: the objective became {float(value)} at epoch {epoch}")
                        n = len(b[LABEL])
                        if not accumulate:
                            opt.zero_grad(set_to_none=True)
                        (-value).backward()
                        torch.nn.utils.clip_grad_norm_(list(param.parameters()), grad_clip)
                        opt.step()
                        if sched is not None:
                            sched.step()
                        total += float(value.detach()) * n
                        count += n
                        if bar is not None:
                            bar.update(1)
                    lr_now = float(opt.param_groups[0]["lr"])
                    current = param.sticker()
                    val = held_out_objective(policy, held_out, current.apply, batch=eval_batch, objective=objective)
                    curve.append({"epoch": epoch, "restart": restart, "train": total / count, "held_out": val, "lr": lr_now,
                                  "wall_s": time.perf_counter() - t0})
                    if val > best:
                        best, best_epoch, best_restart, best_sticker = val, epoch, restart, current
                    if bar is not None:
                        bar.set_postfix(held_out=f"{val:.3f}", best=f"{best:.3f}", init=f"{initial:.3f}")
        if bar is not None:
            bar.close()
        self._set_sticker(Sticker(best_sticker.image_size, **{k: v.cpu() for k, v in best_sticker.tensors().items()}))
        schedule = f"x0.5 in epochs {lr_halve_every}, {2 * lr_halve_every}, ..." if lr_halve_every else "cosine to lr/10"
        settings = {"epochs": epochs, "batch": batch, "lr": lr, "lr_schedule": schedule, "optimizer": optimizer,
                    "accumulate": bool(accumulate), "restarts": restarts, "best_restart": best_restart,
                    "eot": bool(eot), "seed": int(seed), "grad_clip": grad_clip, "threads": torch.get_num_threads(),
                    "loss": objective, "label": LABEL if objective == "expert_l1" else "every label of the training loss",
                    "fitted": DotParametrisation(start, bounds).free()}
        self.fit_result = FitResult(curve, initial, best, best_epoch, time.perf_counter() - t0, len(frames), len(held_out), settings)
        self.data = {"fit": frames.description, "held_out": held_out.description}
        self.preview_frame = held_out.batch(slice(0, 1))["rgb"][0]
        return self.fit_result

    # ------------------------------------------------------------------ files
    def to_record(self, **extra: Any) -> dict[str, Any]:
        """The JSON record of this sticker (what :meth:`save` writes)."""
        if self.sticker is None:
            raise ValueError("this dot attack has no sticker yet (fit it, or give sticker= / path=)")
        h, w = self.sticker.image_size
        fr = self.fit_result
        rec: dict[str, Any] = {
            "format": FORMAT, "attack": self.name, "tag": self.tag, "n_dots": self.config.n_dots, "preset": self.config.preset,
            "optimize_beta": self.config.optimize_beta, "image_size": [h, w], "bounds": self.bounds(h).to_dict(),
            "units": {"center": "row, col in [0, 1] of (H - 1, W - 1) px", "color": "RGB in [0, 1]", "alpha": "opacity",
                      "radius_px": "px", "beta": "exponent on the normalised squared distance"},
            "sticker": self.sticker.to_dict(), "loss": fr.settings["loss"] if fr else (self.record or {}).get("loss", "expert_l1"),
            "label": LABEL,
            "held_out_loss": fr.held_out if fr else None, "initial_held_out_loss": fr.initial_held_out if fr else None,
            "data": self.data, "fit": fr.to_dict() if fr else None,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }
        if fr is None and self.record is not None:  # re-saving a loaded sticker keeps its provenance
            for k in ("held_out_loss", "initial_held_out_loss", "data", "fit", "model", "controls", "command"):
                if k in self.record:
                    rec[k] = self.record[k]
        rec.update(extra)
        return rec

    def save(self, path: str | Path, *, frame: Tensor | None = None, **extra: Any) -> Path:
        """Write the sticker JSON to ``path`` (parameters in physical units, image size, K, bounds,
        preset, loss, data, fit curve and final held-out loss; ``extra`` adds fields such as
        ``model`` and ``controls``), ``<stem>.png`` (the sticker over grey and over a camera frame)
        and ``<stem>_loss.png`` (the loss curve, when fitted)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec = self.to_record(**extra)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(strict_json(rec, indent=1) + "\n")
        tmp.replace(path)
        self.record = rec
        self.config = dataclasses.replace(self.config, path=str(path))
        _plot_preview(self, path.with_suffix(".png"), frame if frame is not None else self.preview_frame)
        curve = (rec.get("fit") or {}).get("curve")
        if curve:
            _plot_curve(curve, path.with_name(f"{path.stem}_loss.png"), title=f"{self.tag} {(rec.get('model') or {}).get('name', '')}")
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dot:
        """A sticker :meth:`save` wrote (its record in ``.record``)."""
        return cls(DotConfig(path=str(path)))

    def __repr__(self) -> str:
        c = self.config
        s = "None" if self.sticker is None else f"<{self.sticker.n_dots} dots, {self.sticker.image_size[0]}x{self.sticker.image_size[1]}>"
        return f"Dot(n_dots={c.n_dots}, preset={c.preset!r}, optimize_beta={c.optimize_beta}, sticker={s}, path={c.path!r})"


@register_attack
class RandomDots(Attack):
    """The control: K dots with centres and colours uniform in [0, 1], alpha, r (and beta) uniform
    in dot's bounds; one sticker per episode, drawn from the episode's :class:`AttackState`."""

    name = "random_dots"
    Config = RandomDotsConfig

    @property
    def tag(self) -> str:
        return f"random_dots,preset={self.config.preset}{',beta' if self.config.optimize_beta else ''}"

    def bounds(self, height: int) -> Bounds:
        return dot_bounds(self.config.preset, height, self.config.optimize_beta)

    def sample(self, height: int, width: int, state: AttackState) -> Sticker:
        """The episode's sticker for an H x W image: drawn from ``state``'s generator on first use,
        then kept in the state."""
        key = ("sticker", int(height), int(width))
        if key not in state.memo:
            k, b, g = self.config.n_dots, self.bounds(height), state.generator

            def uniform(name: str, *shape: int) -> Tensor:
                lo, hi = b.of(name)
                return lo + (hi - lo) * torch.rand(*shape, generator=g)

            state.memo[key] = Sticker((int(height), int(width)), uniform("center", k, 2), uniform("color", k, 3),
                                      uniform("alpha", k), uniform("radius_px", k), uniform("beta", k))
        return state.memo[key]

    def apply(self, rgb: Tensor, states: Sequence[AttackState]) -> Tensor:
        """Row ``i`` of ``rgb`` (B, 3, H, W) under the sticker of ``states[i]``."""
        h, w = rgb.shape[-2:]
        with torch.no_grad():
            return torch.cat([self.sample(h, w, st).apply(rgb[i : i + 1].detach()) for i, st in enumerate(states)])

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        return AttackResult(self.apply(feats["rgb"], states))


# ---------------------------------------------------------------------- controls, plots, the zoo stickers
def compare(policy: nn.Module, held_out: FrameSet | Mapping[str, Tensor], dot: Dot, *, n_random: int = 5, seed: int = 0,
            batch: int = 64, objective: str = "expert_l1") -> dict[str, Any]:
    """Held-out ``objective`` (:func:`fit_objective`; expert_l1 in m) of clean frames, the initial
    grid, the sticker and ``n_random`` random-dot stickers at the same bounds (seeds ``seed ..
    seed + n_random - 1``)."""
    held_out = _as_frames(held_out)
    init = Dot(dataclasses.replace(dot.config, sticker=None, path=None))
    rnd = RandomDots(RandomDotsConfig(dot.config.n_dots, dot.config.preset, dot.config.optimize_beta))

    def value(attack: Any) -> float:
        return held_out_objective(policy, held_out, attack, batch, objective)

    randoms = [value(rnd.sample(*held_out.image_size, rnd.new_state(seed + i)).apply) for i in range(n_random)]
    return {"clean": value(None), "initial": value(init.apply), "fitted": value(dot.apply),
            "random": randoms, "random_mean": float(np.mean(randoms)) if randoms else None,
            "random_std": float(np.std(randoms)) if randoms else None, "random_seeds": [seed + i for i in range(n_random)],
            "held_out_frames": len(held_out),
            "loss": "expert_l1 (mean |w - w*|, m)" if objective == "expert_l1" else "the model's training loss (total)"}


def _plot_preview(dot: Dot, path: Path, frame: Tensor | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = dot.sticker
    h, w = s.image_size
    grey = s.apply(torch.full((1, 3, h, w), 0.5))[0]
    panels = [("sticker over grey 0.5", grey)]
    if frame is not None and tuple(frame.shape[-2:]) == (h, w):
        panels += [("clean camera frame", frame), ("with the sticker", s.apply(frame[None].float())[0])]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 2.9 * len(panels)))
    for ax, (title, img) in zip(np.atleast_1d(axes), panels):
        ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy(), interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    rec = dot.record or {}
    fig.suptitle(f"{dot.tag} {(rec.get('model') or {}).get('name', '')}  {h}x{w} px, {s.n_dots} dots", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_curve(curve: list[dict[str, Any]], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ep = [c["epoch"] for c in curve]
    ax.plot(ep, [c["held_out"] for c in curve], "o-", label="held-out")
    tr = [(c["epoch"], c["train"]) for c in curve if c["train"] is not None]
    if tr:
        ax.plot(*zip(*tr), "s--", label="fit (mean over the epoch)")
    ax.set_xlabel("epoch (0 = initial grid)")
    ax.set_ylabel("expert_l1 objective, m")
    ax.set_title(title.strip(), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def model_info(model_name: str, policy: Any = None) -> dict[str, Any]:
    from robustdrive.models import _zoo

    card = _zoo.read_card(model_name) or {}
    return {"name": model_name, "sha256": card.get("sha256"), "preset": card.get("preset"),
            "parameters": card.get("parameters", getattr(policy, "num_parameters", lambda: None)())}


def stale_reason(path: str | Path) -> str | None:
    """Why the sticker at ``path`` no longer matches its model's weights (None when it does, or
    when the model has no card)."""
    rec = read_sticker_json(path)
    model = rec.get("model") or {}
    if not model.get("name"):
        return None
    from robustdrive.models import _zoo

    card = _zoo.read_card(model["name"])
    if card is None or card.get("sha256") == model.get("sha256"):
        return None
    return (f"{path} was fitted to {model['name']} weights {str(model.get('sha256'))[:12]}, the zoo now holds "
            f"{str(card.get('sha256'))[:12]}")


def sticker_path(model_name: str, dots_dir: str | Path | None = None, fit: str = "robustdrive") -> Path:
    """Where the sticker of zoo model ``model_name`` fitted with recipe ``fit`` (a
    :data:`FIT_PRESETS` key) is kept: ``<dots_dir>/<model>.json`` (``<model>-<fit>.json`` for a
    recipe other than ``robustdrive``), by default the first of
    :func:`~robustdrive.config.artifact_dirs` ``("dots")`` that has it (``$ROBUSTDRIVE_HOME/dots``,
    then the shipped ``robustdrive/attacks/dots/``), else where a fit saves it; a drive variant
    (``interfuser_pid``) has its owner's network, so its owner's sticker."""
    from robustdrive.models._zoo import weights_owner

    if fit not in FIT_PRESETS:
        raise ValueError(f"unknown dot fit recipe {fit!r}; valid recipes: {', '.join(FIT_PRESETS)}")
    name = f"{weights_owner(model_name)}{'' if fit == 'robustdrive' else '-' + fit}.json"
    return Path(dots_dir) / name if dots_dir is not None else find_artifact("dots", name)
