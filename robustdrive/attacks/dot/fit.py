"""Fitting a Dot sticker: the objectives a fit ascends (waypoint L1 to the label, or the model's
whole training loss), the fitting loop over logged frames (universal: one sticker for every frame)
with its optimiser recipes, EOT draws and random restarts, and the held-out controls."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor, nn

from robustdrive.attacks.base import frozen
from robustdrive.attacks.dot.frames import LABEL, FrameSet, as_frames
from robustdrive.attacks.dot.sticker import Bounds, DotParametrisation, Sticker, blend, blend_masks, dot_masks, gaussian_blur_masks
from robustdrive.attacks.losses import LossContext, WaypointLoss
from robustdrive.config import atomic_write
from robustdrive.models.contract import FEATURE_KEYS

if TYPE_CHECKING:
    from robustdrive.attacks.dot.attack import Dot

EOT_JITTER_PX = 2.0  # EOT: centre jitter, +- px
EOT_ALPHA_SCALE = (0.8, 1.0)  # EOT: opacity scale
EOT_BLUR_SIGMA_PX = (0.0, 1.0)  # EOT: Gaussian blur of the masks, px
EOT_BRIGHTNESS = 0.1  # EOT: colour scale 1 +- this
OBJECTIVES = ("expert_l1", "training")  # what a fit ascends: waypoint L1 to the label, or the model's whole training loss
OPTIMIZERS = ("adam", "sgd")
FIT_STATE_FORMAT = 1  # of a fit's checkpoint (fit_dots' checkpoint=)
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


@dataclass
class FitResult:
    """What a fit (:func:`fit_dots`, :meth:`Dot.fit`) did: the loss curve and the held-out objective before and after."""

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
    frames = as_frames(frames)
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


def eot_sample(k: int, gen: torch.Generator) -> dict[str, Any]:
    def u(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=gen)

    return {"offset_px": (2 * u(k, 2) - 1) * EOT_JITTER_PX,
            "alpha_scale": EOT_ALPHA_SCALE[0] + (EOT_ALPHA_SCALE[1] - EOT_ALPHA_SCALE[0]) * float(u(1)),
            "sigma": EOT_BLUR_SIGMA_PX[0] + (EOT_BLUR_SIGMA_PX[1] - EOT_BLUR_SIGMA_PX[0]) * float(u(1)),
            "brightness": 1 + EOT_BRIGHTNESS * (2 * float(u(1)) - 1)}


def apply_physical(rgb: Tensor, p: Mapping[str, Tensor], eot: Mapping[str, Any] | None = None) -> Tensor:
    h, w = rgb.shape[-2:]
    if eot is None:
        return blend(rgb, **p)
    masks = dot_masks(p["center"], p["alpha"] * eot["alpha_scale"], p["radius_px"], p["beta"], h, w,
                      offset_px=eot["offset_px"].to(rgb.device, rgb.dtype))
    masks = gaussian_blur_masks(masks, eot["sigma"])
    return blend_masks(rgb, masks, (p["color"] * eot["brightness"]).clamp(0.0, 1.0))


def _digest(tensors: Mapping[str, Tensor]) -> str:
    """SHA-256 of named tensors (names, shapes, dtypes and bytes): what a fit's checkpoint is tied to."""
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().cpu().contiguous()
        h.update(f"{k}:{tuple(t.shape)}:{t.dtype};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy())  # the buffer itself, not a copy
    return h.hexdigest()


def _resume_state(checkpoint: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The state saved in ``checkpoint`` by the fit of ``identity`` (None when there is none);
    a checkpoint of another fit is refused rather than overwritten."""
    if not checkpoint.is_file():
        return None
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    old = state.get("identity", {}) if state.get("format") == FIT_STATE_FORMAT else {}
    if old != identity:
        keys = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k)) or ["format"]
        raise ValueError(f"{checkpoint} is the checkpoint of another sticker fit (differing: {', '.join(keys)}); "
                         "remove it, or fit into another directory")
    return state


def fit_dots(policy: nn.Module, frames: FrameSet, held_out: FrameSet, start: Sticker, bounds: Bounds, *, epochs: int = 5,
             batch: int = 32, lr: float = 1e-2, eot: bool = False, seed: int = 0, grad_clip: float = 1.0,
             objective: str = "expert_l1", optimizer: str = "adam", lr_halve_every: int | None = None,
             accumulate: bool = False, restarts: int = 1, checkpoint: str | Path | None = None,
             progress: bool = False) -> tuple[Sticker, FitResult]:
    """The sticker within ``bounds`` that ascends ``objective`` on ``frames`` from ``start``, and
    what the fit did (the arguments as :meth:`Dot.fit <robustdrive.attacks.dot.attack.Dot.fit>`
    documents them): the best epoch of the best restart on ``held_out``.

    With ``checkpoint`` (a file path) the fit's whole state (sticker, optimiser, schedule, shuffling
    generator, curve, best so far) is written there after every epoch, and a fit started again with
    the same arguments, policy weights and frames resumes after its last finished epoch, on the same
    path the uninterrupted fit takes; the caller removes the file once the sticker is saved."""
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
    fitted = DotParametrisation(start, bounds).free()
    checkpoint = Path(checkpoint) if checkpoint is not None else None
    saved = None
    if checkpoint is not None:
        identity = {"epochs": epochs, "batch": batch, "lr": lr, "eot": bool(eot), "seed": int(seed), "grad_clip": grad_clip,
                    "objective": objective, "optimizer": optimizer, "lr_halve_every": lr_halve_every,
                    "accumulate": bool(accumulate), "restarts": restarts, "start": start.to_dict(), "bounds": bounds.to_dict(),
                    "policy": _digest(policy.state_dict()), "frames": _digest(frames.tensors), "held_out": _digest(held_out.tensors)}
        saved = _resume_state(checkpoint, identity)
    t0 = time.perf_counter() - (saved["wall_s"] if saved else 0.0)
    eval_batch = max(batch, 64)
    if saved:
        initial, curve = float(saved["initial"]), list(saved["curve"])
        best, best_epoch, best_restart = float(saved["best"]), int(saved["best_epoch"]), int(saved["best_restart"])
        best_sticker = Sticker.from_dict(saved["best_sticker"])
    else:
        initial = held_out_objective(policy, held_out, start.apply, batch=eval_batch, objective=objective)
        curve = [{"epoch": 0, "restart": 0, "train": None, "held_out": initial, "lr": lr, "wall_s": time.perf_counter() - t0}]
        best, best_epoch, best_restart, best_sticker = -math.inf, 0, 0, start
    n_batches = math.ceil(len(frames) / batch)
    first_restart, first_epoch = (int(saved["restart"]), int(saved["epoch"]) + 1) if saved else (0, 1)
    if first_epoch > epochs:
        first_restart, first_epoch = first_restart + 1, 1
    bar = None
    if progress:
        from tqdm import tqdm

        done = (first_restart * epochs + first_epoch - 1) * n_batches
        bar = tqdm(total=restarts * epochs * n_batches, initial=done, desc=f"dot fit {getattr(policy, 'name', '')}".strip(),
                   unit="batch", leave=False)
        bar.set_postfix(held_out=f"{initial:.3f}")
        if saved:
            tqdm.write(f"resuming the fit in {checkpoint} after epoch {first_epoch - 1} of restart {first_restart + 1}")
    dev = _device(policy)
    with frozen(policy):
        for restart in range(first_restart, restarts):
            first = start
            if restart:  # a random sticker within the bounds, seeded as random_dots' episode stream of seed + restart
                gen0 = torch.Generator().manual_seed(int(seed + restart) % (2**63))
                first = Sticker.random(start.n_dots, bounds, (h, w), gen0)
                if first_epoch == 1:
                    val0 = held_out_objective(policy, held_out, first.apply, batch=eval_batch, objective=objective)
                    curve.append({"epoch": 0, "restart": restart, "train": None, "held_out": val0, "lr": lr,
                                  "wall_s": time.perf_counter() - t0})
            param = DotParametrisation(first, bounds).to(dev)
            opt = (torch.optim.Adam(param.parameters(), lr=lr) if optimizer == "adam"
                   else torch.optim.SGD(param.parameters(), lr=lr))
            sched = None if lr_halve_every else torch.optim.lr_scheduler.CosineAnnealingLR(
                opt, T_max=epochs * n_batches, eta_min=lr / 10)
            gen = torch.Generator().manual_seed(int(seed) + restart)
            if first_epoch > 1:  # resuming inside this restart
                param.load_state_dict(saved["param"])
                opt.load_state_dict(saved["optimizer"])
                if sched is not None:
                    sched.load_state_dict(saved["schedule"])
                gen.set_state(saved["generator"])
            for epoch in range(first_epoch, epochs + 1):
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
                    feats["rgb"] = apply_physical(feats["rgb"], p, eot_sample(first.n_dots, gen) if eot else None)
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
                if checkpoint is not None:
                    state = {"format": FIT_STATE_FORMAT, "identity": identity, "restart": restart, "epoch": epoch,
                             "param": param.state_dict(), "optimizer": opt.state_dict(),
                             "schedule": sched.state_dict() if sched is not None else None, "generator": gen.get_state(),
                             "curve": curve, "initial": initial, "best": best, "best_epoch": best_epoch,
                             "best_restart": best_restart, "best_sticker": best_sticker.to_dict(),
                             "wall_s": time.perf_counter() - t0}
                    atomic_write(checkpoint, functools.partial(torch.save, state))
            first_epoch = 1
    if bar is not None:
        bar.close()
    schedule = f"x0.5 in epochs {lr_halve_every}, {2 * lr_halve_every}, ..." if lr_halve_every else "cosine to lr/10"
    settings = {"epochs": epochs, "batch": batch, "lr": lr, "lr_schedule": schedule, "optimizer": optimizer,
                "accumulate": bool(accumulate), "restarts": restarts, "best_restart": best_restart,
                "eot": bool(eot), "seed": int(seed), "grad_clip": grad_clip, "threads": torch.get_num_threads(),
                "loss": objective, "label": LABEL if objective == "expert_l1" else "every label of the training loss",
                "fitted": fitted}
    if saved:
        settings["resumed"] = True
    result = FitResult(curve, initial, best, best_epoch, time.perf_counter() - t0, len(frames), len(held_out), settings)
    return Sticker(best_sticker.image_size, **{k: v.cpu() for k, v in best_sticker.tensors().items()}), result


def compare(policy: nn.Module, held_out: FrameSet | Mapping[str, Tensor], dot: Dot, *, n_random: int = 5, seed: int = 0,
            batch: int = 64, objective: str = "expert_l1") -> dict[str, Any]:
    """Held-out ``objective`` (:func:`fit_objective`; expert_l1 in m) of clean frames, the initial
    grid, the sticker and ``n_random`` random-dot stickers at the same bounds (seeds ``seed ..
    seed + n_random - 1``, as random_dots draws them for an episode of that seed)."""
    held_out = as_frames(held_out)
    size = held_out.image_size
    bounds = dot.bounds(size[0])
    init = Sticker.initial(dot.config.n_dots, bounds, size)

    def value(attack: Any) -> float:
        return held_out_objective(policy, held_out, attack, batch, objective)

    randoms = [value(Sticker.random(dot.config.n_dots, bounds, size, torch.Generator().manual_seed((seed + i) % (2**63))).apply)
               for i in range(n_random)]
    return {"clean": value(None), "initial": value(init.apply), "fitted": value(dot.apply),
            "random": randoms, "random_mean": float(np.mean(randoms)) if randoms else None,
            "random_std": float(np.std(randoms)) if randoms else None, "random_seeds": [seed + i for i in range(n_random)],
            "held_out_frames": len(held_out),
            "loss": "expert_l1 (mean |w - w*|, m)" if objective == "expert_l1" else "the model's training loss (total)"}
