"""The Dot attacks: ``dot`` (:class:`Dot`), the universal fitted sticker, and ``random_dots``
(:class:`RandomDots`), its control; their configs, and the sticker file a Dot saves and loads."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from robustdrive.attacks._registry import register_attack
from robustdrive.attacks.base import Attack, AttackResult, AttackState
from robustdrive.attacks.dot.files import FORMAT, read_sticker_json
from robustdrive.attacks.dot.fit import FIT_PRESETS, FitResult, fit_dots
from robustdrive.attacks.dot.frames import LABEL, FrameSet, as_frames
from robustdrive.attacks.dot.plots import plot_curve, plot_preview
from robustdrive.attacks.dot.sticker import PRESETS, Bounds, Sticker, dot_bounds
from robustdrive.config import atomic_write, strict_json


def _check_dots(n_dots: Any, preset: Any, optimize_beta: Any) -> None:
    """The parameters both dot attacks share: K in [1, 256], a known preset, a bool."""
    if isinstance(n_dots, bool) or not isinstance(n_dots, int) or not 1 <= n_dots <= 256:
        raise ValueError(f"n_dots must be an integer in [1, 256], got {n_dots!r}")
    if preset not in PRESETS:
        raise ValueError(f"unknown dot preset {preset!r}; valid presets: {', '.join(PRESETS)}")
    if not isinstance(optimize_beta, bool):
        raise ValueError(f"optimize_beta must be a bool, got {optimize_beta!r}")


@dataclass(frozen=True)
class DotConfig:
    """The parameters of a Dot sticker attack (pure: a ``path`` is read by :class:`Dot`, not here)."""

    n_dots: int = 9  # K, dots on the sticker (3x3 grid init)
    preset: str = "pcsg"  # bounds: pcsg (alpha in [0, 0.3], r in [2, 25 H/160] px) | li2019 (alpha 0.9, r 25 H/160 px fixed)
    optimize_beta: bool = False  # fit the falloff exponent in [0.5, 2] (else fixed at 2)
    fit: str = "robustdrive"  # the recipe the sticker was fitted with (a FIT_PRESETS key): part of the label, not of the maths
    # fitted physical parameters (Sticker.to_dict: image_size px, center [0,1], color [0,1], alpha, radius_px px, beta);
    # None = the initial grid
    sticker: dict | None = None
    path: str | None = None  # a saved sticker JSON (Dot.save); the Dot built from this config reads it when ``sticker`` is None

    def __post_init__(self) -> None:
        _check_dots(self.n_dots, self.preset, self.optimize_beta)
        if self.fit not in FIT_PRESETS:
            raise ValueError(f"unknown dot fit recipe {self.fit!r}; valid recipes: {', '.join(FIT_PRESETS)}")
        if self.sticker is not None:
            if not isinstance(self.sticker, Mapping):
                raise ValueError(f"dot sticker must be a dict of physical parameters (Sticker.to_dict), got {type(self.sticker).__name__}")
            s = Sticker.from_dict(self.sticker)
            if s.n_dots != self.n_dots:
                raise ValueError(f"the sticker has {s.n_dots} dots, but n_dots={self.n_dots}")
            s.check(dot_bounds(self.preset, s.image_size[0], self.optimize_beta))


@dataclass(frozen=True)
class RandomDotsConfig:
    """The parameters of the random-dots control."""

    n_dots: int = 9  # K, dots on the sticker
    preset: str = "pcsg"  # the bounds the parameters are drawn in (as dot)
    optimize_beta: bool = False  # draw beta uniform in [0.5, 2] too (else fixed at 2), as dot's flag

    def __post_init__(self) -> None:
        _check_dots(self.n_dots, self.preset, self.optimize_beta)


def _with_sticker_of(config: DotConfig, record: Mapping[str, Any]) -> DotConfig:
    """``config`` with the sticker of a saved ``record`` inline (its n_dots, preset, optimize_beta
    and fit recipe; a value of ``config`` that is not the default must agree with the record's)."""
    defaults = {f.name: f.default for f in dataclasses.fields(config)}
    values = {}
    for key in ("n_dots", "preset", "optimize_beta", "fit"):
        mine, theirs = getattr(config, key), record.get("fit_recipe" if key == "fit" else key, defaults[key])
        if mine != theirs and mine != defaults[key]:
            raise ValueError(f"dot {key}={mine!r} contradicts the sticker {config.path} ({key}={theirs!r})")
        values[key] = theirs
    return dataclasses.replace(config, **values, sticker=record["sticker"])


@register_attack
class Dot(Attack):
    """The universal translucent lens sticker (see the :mod:`robustdrive.attacks.dot` docstring)."""

    name = "dot"
    Config = DotConfig
    unlisted_defaults = {"fit": "robustdrive"}  # runs made before the recipe was recorded keep their identity

    def __init__(self, config: DotConfig):
        record = None
        if config.path is not None:
            try:
                record = read_sticker_json(config.path)
            except ValueError:
                if config.sticker is None:
                    raise
                # a worker given the inline sticker need not have the file
        if config.sticker is None and record is not None:
            config = _with_sticker_of(config, record)
        super().__init__(config)
        self.sticker: Sticker | None = Sticker.from_dict(config.sticker) if config.sticker is not None else None
        self.fit_result: FitResult | None = None
        self.data: dict[str, Any] | None = None  # description of the fitting frames
        self.record: dict[str, Any] | None = record  # the JSON this sticker was loaded from
        self.preview_frame: Tensor | None = None  # a held-out camera frame (3, H, W) for the preview

    @property
    def tag(self) -> str:
        c = self.config
        return f"dot,preset={c.preset}{',beta' if c.optimize_beta else ''}{'' if c.fit == 'robustdrive' else ',fit=' + c.fit}"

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
            checkpoint: str | Path | None = None, progress: bool = False) -> FitResult:
        """Fit one sticker for all ``frames``, ascending ``objective`` (:func:`~robustdrive.attacks.dot.fit.fit_objective`:
        ``expert_l1``, or ``training``, the model's whole training loss with every label) in batches
        of ``batch`` on unconstrained u, from the current sticker (the initial grid when none).

        ``optimizer`` ``adam`` (lr cosine-decayed to lr/10 over the fit) or ``sgd`` (plain gradient
        steps); ``lr_halve_every`` E halves the lr in epochs E, 2E, ... instead of the cosine; with
        ``accumulate`` the gradient is zeroed once an epoch, so each batch's step follows the gradient
        summed since the epoch began (the P-CSG authors' fit, :data:`~robustdrive.attacks.dot.fit.FIT_PRESETS`). Every step clips
        the gradient's norm to ``grad_clip`` first (in place, so an accumulated sum stays clipped). ``restarts`` R
        fits R stickers, the first from the current one, the others from random stickers within the
        bounds (seeds ``seed + r``), and keeps the best. ``held_out`` (default: a seeded
        ``held_out_fraction`` of ``frames``) is evaluated before and after every epoch, with the fit's
        objective; the best epoch of the best restart is kept. ``eot`` draws per batch a centre
        jitter of +-2 px per dot, an opacity scale U[0.8, 1], a mask blur sigma U[0, 1] px and a
        colour brightness 1 +- 10%. ``checkpoint`` (a file) keeps the fit's state after every
        epoch, so a killed fit started again resumes (:func:`~robustdrive.attacks.dot.fit.fit_dots`).
        The policy is frozen (eval mode, no weight gradients)."""
        frames = as_frames(frames)
        if held_out is None:
            frames, held_out = frames.split(held_out_fraction, seed)
        held_out = as_frames(held_out)
        h, w = frames.image_size
        sticker, self.fit_result = fit_dots(
            policy, frames, held_out, self.sticker_for_size(h, w), self.bounds(h), epochs=epochs, batch=batch, lr=lr,
            eot=eot, seed=seed, grad_clip=grad_clip, objective=objective, optimizer=optimizer,
            lr_halve_every=lr_halve_every, accumulate=accumulate, restarts=restarts, checkpoint=checkpoint,
            progress=progress)
        self._set_sticker(sticker)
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
            "optimize_beta": self.config.optimize_beta, "fit_recipe": self.config.fit, "image_size": [h, w],
            "bounds": self.bounds(h).to_dict(),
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
        atomic_write(path, lambda tmp: tmp.write_text(strict_json(rec, indent=1) + "\n"))
        self.record = rec
        self.config = dataclasses.replace(self.config, path=str(path))
        title = f"{self.tag} {(rec.get('model') or {}).get('name', '')}"
        plot_preview(self.sticker, path.with_suffix(".png"), frame if frame is not None else self.preview_frame, title)
        curve = (rec.get("fit") or {}).get("curve")
        if curve:
            plot_curve(curve, path.with_name(f"{path.stem}_loss.png"), title=title)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dot:
        """A sticker :meth:`save` wrote (its record in ``.record``)."""
        return cls(DotConfig(path=str(path)))

    def __repr__(self) -> str:
        c = self.config
        s = "None" if self.sticker is None else f"<{self.sticker.n_dots} dots, {self.sticker.image_size[0]}x{self.sticker.image_size[1]}>"
        fit = "" if c.fit == "robustdrive" else f", fit={c.fit!r}"
        return f"Dot(n_dots={c.n_dots}, preset={c.preset!r}, optimize_beta={c.optimize_beta}{fit}, sticker={s}, path={c.path!r})"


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
            state.memo[key] = Sticker.random(self.config.n_dots, self.bounds(height), (height, width), state.generator)
        return state.memo[key]

    def apply(self, rgb: Tensor, states: Sequence[AttackState]) -> Tensor:
        """Row ``i`` of ``rgb`` (B, 3, H, W) under the sticker of ``states[i]``."""
        h, w = rgb.shape[-2:]
        with torch.no_grad():
            return torch.cat([self.sample(h, w, st).apply(rgb[i : i + 1].detach()) for i, st in enumerate(states)])

    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        return AttackResult(self.apply(feats["rgb"], states))
