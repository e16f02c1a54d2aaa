"""Supervised training of a driving policy on a collected data set (``robustdrive train``).

The policy comes from the registry (``create_model``) and implements the DrivingPolicy interface:
``forward(feats)`` reads the six feature keys of a batch, ``loss(out, batch)`` returns its terms
with their sum ``"total"``. AdamW, one validation pass per epoch on held-out routes, and a
checkpoint ``<out>/<name>.ckpt.pt`` after every epoch (weights, optimizer, epoch, RNG state,
history): rerunning the same command continues after the last finished epoch, and gives the same
weights as an uninterrupted run. The result is ``<out>/<name>.safetensors`` and the model card
``<out>/<name>.json``, written by ``robustdrive.models.zoo.save_checkpoint`` so ``load_model``
reads them (architecture from ``describe()``, plus data, command, timings and validation metrics;
``closed_loop`` is left null for the evaluation to fill).

Inertia (causal confusion): a policy that reads its own speed learns "standing -> keep standing"
from the many standstill frames, and then never pulls away at a green light. Two options of the
training recipe break that shortcut: ``speed_dropout`` (the probability that a training sample's
speed input is replaced by 0 m/s, so "speed 0" no longer implies "stand still" and the scene has to
tell; the validation pass and driving see the true speed) and ``pullaway_repeat`` (the pull-away
frames, :func:`~robustdrive.training.dataset.is_pullaway`, are visited that many times per epoch,
as keyframe oversampling). Their defaults come from the model's config (fields of the same name,
recorded in the card), a TrainConfig value overrides them; the card's ``training.recipe`` holds the
values used.

Validation metrics: the loss terms; waypoint ADE/FDE (m); on the pull-away frames (when the split
has any) their ADE ``pullaway_ade_m`` and ``pullaway_go``, the share of them where the predicted
last waypoint is more than 1 m ahead, and on the frames that stand and stay ``standstill_go``, the
same share (false starts); and, for the outputs a model has,
traffic-light accuracy (``out["light"]``: (B, 4) logits over none/red/yellow/green, or (B, 2) over
not-red/red-or-yellow), stop-sign accuracy (``out["stop_sign"]``: a (B,) logit or (B, 2) logits)
and segmentation mIoU (``out["seg_front"]``, ``out["seg_bev"]``: (B, 4, h, w) logits; labels are
subsampled to (h, w)).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from robustdrive.config import atomic_write
from robustdrive.models.contract import FEATURE_KEYS
from robustdrive.models.zoo import checkpoint_paths, file_sha256, require_own_checkpoint, save_checkpoint
from robustdrive.training.dataset import PULLAWAY_MAX_SPEED, PULLAWAY_MIN_AHEAD_M, DrivingDataset, ShardGroupedSampler, is_pullaway
from robustdrive.training.shards import MANIFEST

CHECKPOINT_FORMAT = 1
N_SEG_CLASSES = 4  # classes of seg_front / seg_bev labels
RESUME_KEYS = ("model", "batch", "lr", "weight_decay", "seed", "val_fraction", "split_seed", "augment")
RECIPE_DEFAULTS = {"speed_dropout": 0.0, "pullaway_repeat": 1}  # training recipe options and their neutral values


class TrainConfigMismatch(ValueError):
    """A checkpoint of another training config is in the way."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    model: str  # registry name (robustdrive.models.create_model)
    data: str  # collected data directory (robustdrive collect)
    extra_data: tuple[str, ...] = ()  # more data directories aggregated with ``data`` (e.g. DAgger rounds), same sensors
    epochs: int = 10  # total epochs (a rerun with more continues)
    batch: int = 32  # samples per optimizer step
    lr: float = 1e-3  # AdamW learning rate
    weight_decay: float = 0.01  # AdamW decoupled weight decay
    seed: int = 0  # weights, shuffling and augmentation
    out: str = "models"  # directory of the checkpoint, weights and card
    val_fraction: float = 0.2  # share of the data set's routes held out for validation
    split_seed: int = 0  # which routes are held out (fixed across training seeds)
    augment: bool = False  # photometric camera augmentation
    threads: int = 0  # torch CPU threads; 0: half the usable CPUs, at most 4
    speed_dropout: float | None = None  # P(speed input -> 0 m/s) per training sample; None: the model config's (else 0)
    pullaway_repeat: int | None = None  # visits of each pull-away frame per epoch; None: the model config's (else 1)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        if self.weight_decay < 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
        if self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads!r}")
        _check_recipe(self.speed_dropout, self.pullaway_repeat)
        require_own_checkpoint(self.model, "train")
        if isinstance(self.extra_data, (str, Path)):
            raise TypeError(f"extra_data must be a sequence of directories, got {self.extra_data!r}")
        object.__setattr__(self, "extra_data", tuple(str(d) for d in self.extra_data))


def _check_recipe(speed_dropout: Any, pullaway_repeat: Any) -> None:
    if speed_dropout is not None and not (isinstance(speed_dropout, (int, float)) and 0.0 <= speed_dropout <= 1.0):
        raise ValueError(f"speed_dropout must be in [0, 1], got {speed_dropout!r}")
    if pullaway_repeat is not None and (isinstance(pullaway_repeat, bool) or not isinstance(pullaway_repeat, int) or pullaway_repeat < 1):
        raise ValueError(f"pullaway_repeat must be a positive integer, got {pullaway_repeat!r}")


def training_recipe(cfg: TrainConfig, model: nn.Module) -> dict[str, Any]:
    """The recipe options of a run: the TrainConfig's value, else the model config's field of the
    same name, else the neutral default (no speed dropout, no oversampling)."""
    model_cfg = getattr(model, "config", None)
    recipe = {}
    for key, neutral in RECIPE_DEFAULTS.items():
        value = getattr(cfg, key)
        recipe[key] = value if value is not None else getattr(model_cfg, key, neutral)
    _check_recipe(recipe["speed_dropout"], recipe["pullaway_repeat"])
    return {"speed_dropout": float(recipe["speed_dropout"]), "pullaway_repeat": int(recipe["pullaway_repeat"])}


def drop_speed(speed: Tensor, p: float) -> Tensor:
    """``speed`` with each entry replaced by 0 with probability ``p`` (torch's global generator, so a
    seeded run is reproducible and resumes identically)."""
    if p <= 0:
        return speed
    return torch.where(torch.rand(speed.shape) < p, torch.zeros_like(speed), speed)


@dataclass
class TrainResult:
    """What a training run produced."""

    card: dict[str, Any]
    weights: Path
    card_path: Path
    checkpoint: Path
    start_epoch: int  # finished epochs found in the checkpoint (0: a fresh run)

    @property
    def history(self) -> list[dict[str, Any]]:
        return self.card["history"]

    @property
    def samples_per_s(self) -> float:
        return float(self.card["training"]["samples_per_s"])


# ---------------------------------------------------------------------- metrics
class _Metrics:
    """Running sums of the validation metrics."""

    def __init__(self, light_target: Callable[[Mapping[str, Tensor]], Tensor] | None = None) -> None:
        self.light_target = light_target  # the label the policy's 2-way light head is trained on
        self.n = 0
        self.sums: dict[str, float] = {}
        self.counts: dict[str, float] = {}
        self.iou: dict[str, Tensor] = {}

    def add(self, key: str, value: float, count: float) -> None:
        self.sums[key] = self.sums.get(key, 0.0) + value
        self.counts[key] = self.counts.get(key, 0.0) + count

    def update(self, out: Mapping[str, Tensor], batch: Mapping[str, Tensor], losses: Mapping[str, Tensor]) -> None:
        b = int(batch["waypoints"].shape[0])
        self.n += b
        for k, v in losses.items():
            self.add("loss" if k == "total" else f"loss_{k}", float(v.detach()) * b, b)
        err = torch.linalg.vector_norm(out["waypoints"].detach().float() - batch["waypoints"], dim=-1)
        self.add("ade_m", float(err.mean(dim=1).sum()), b)
        self.add("fde_m", float(err[:, -1].sum()), b)
        pull = is_pullaway(batch["speed"], batch["waypoints"])
        stay = (batch["speed"] < PULLAWAY_MAX_SPEED) & ~pull
        go = out["waypoints"].detach()[:, -1, 0] > PULLAWAY_MIN_AHEAD_M
        if pull.any():
            self.add("pullaway_ade_m", float(err.mean(dim=1)[pull].sum()), float(pull.sum()))
            self.add("pullaway_go", float(go[pull].sum()), float(pull.sum()))
        if stay.any():
            self.add("standstill_go", float(go[stay].sum()), float(stay.sum()))
        light = out.get("light")
        if isinstance(light, Tensor) and light.dim() == 2 and light.shape[1] in (2, 4):
            if light.shape[1] == 4:
                target = batch["light_state"]
            elif self.light_target is not None:
                target = self.light_target(batch)
            else:
                target = ((batch["light_state"] == 1) | (batch["light_state"] == 2)).long()
            self.add("light_accuracy", float((light.argmax(1) == target).sum()), b)
        stop = out.get("stop_sign")
        if isinstance(stop, Tensor) and stop.shape[0] == b and stop.dim() in (1, 2):
            pred = stop.argmax(1) if stop.dim() == 2 and stop.shape[1] == 2 else (stop.reshape(b) > 0).long()
            self.add("stop_sign_accuracy", float((pred == batch["stop_sign"].long()).sum()), b)
        for key in ("seg_front", "seg_bev"):
            logits = out.get(key)
            if isinstance(logits, Tensor) and logits.dim() == 4 and logits.shape[1] == N_SEG_CLASSES:
                labels = batch[key]
                if tuple(labels.shape[-2:]) != tuple(logits.shape[-2:]):
                    labels = F.interpolate(labels[:, None].float(), size=tuple(logits.shape[-2:]), mode="nearest")[:, 0].long()
                pred = logits.argmax(1)
                c = torch.arange(N_SEG_CLASSES)[:, None]
                inter = ((pred.reshape(1, -1) == c) & (labels.reshape(1, -1) == c)).sum(1)
                union = ((pred.reshape(1, -1) == c) | (labels.reshape(1, -1) == c)).sum(1)
                acc = self.iou.get(key, torch.zeros(2, N_SEG_CLASSES, dtype=torch.float64))
                self.iou[key] = acc + torch.stack([inter, union]).double()

    def result(self) -> dict[str, float]:
        res = {k: self.sums[k] / self.counts[k] for k in self.sums if self.counts[k]}
        for key, (inter, union) in self.iou.items():
            seen = union > 0
            if seen.any():
                res[f"{key}_miou"] = float((inter[seen] / union[seen]).mean())
        return {"samples": self.n, **dict(sorted(res.items()))}


def evaluate_policy(model: nn.Module, loader: DataLoader) -> dict[str, float]:
    """Validation metrics of ``model`` over ``loader`` (eval mode, no gradients), with the family's
    own ``validation_counts(out, batch) -> {key: (sum, count)}`` when it has one, and its light
    accuracy scored against its own ``light_target(batch)`` when its light head learns another
    label than "red or yellow"."""
    was_training = model.training
    model.eval()
    m = _Metrics(getattr(model, "light_target", None))
    family_counts = getattr(model, "validation_counts", None)
    with torch.no_grad():
        for batch in loader:
            out = model({k: batch[k] for k in FEATURE_KEYS})
            m.update(out, batch, model.loss(out, batch))
            for key, (value, count) in (family_counts(out, batch) if family_counts else {}).items():
                m.add(key, value, count)
    model.train(was_training)
    return m.result()


# ---------------------------------------------------------------------- files
def _check_sensors(model: nn.Module, sensors: dict[str, Any], data: Path) -> None:
    """Refuse data rendered with other sensors than the policy reads."""
    if not hasattr(model, "check_sensors"):
        return
    from robustdrive.sim.sensors import SensorConfig

    try:
        model.check_sensors(SensorConfig.from_dict(sensors))
    except ValueError as exc:
        raise ValueError(f"{data} was collected with other sensors than the model reads ({exc}); collect with the model's "
                         "sensors (robustdrive collect --sensors JSON)") from None


def _data_card(ds: DrivingDataset) -> dict[str, Any]:
    """The card's account of the training data: the first directory (its manifest checksum), the
    data set's hash, the frames of every directory together, and the aggregated directories."""
    dirs = [{"dir": str(r), "manifest_sha256": file_sha256(r / MANIFEST), "data_hash": m["data_hash"], "frames": int(m["frames"]),
             "driver": m["identity"].get("driver")} for r, m in zip(ds.roots, ds.manifests)]
    card = {**{k: dirs[0][k] for k in ("dir", "manifest_sha256")}, "data_hash": ds.data_hash, "frames": sum(d["frames"] for d in dirs)}
    if len(dirs) > 1:
        card["extra"] = dirs[1:]
    return card


# ---------------------------------------------------------------------- training
def _threads(cfg: TrainConfig) -> int:
    """Half the usable CPUs, at most 4: on a shared 2-core machine two intra-op threads were 15x
    slower than one (each parallel region waits for a descheduled thread)."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cfg.threads or max(1, min(4, usable // 2))


def _loader(ds: DrivingDataset, batch: int, sampler: ShardGroupedSampler | None) -> DataLoader:
    return DataLoader(ds, batch_size=batch, sampler=sampler, shuffle=False, num_workers=0)


def _identity(cfg: TrainConfig, data_hash: str, recipe: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint must match to be continued; recipe options only when not neutral, so
    checkpoints written before they existed still resume."""
    changed = {k: v for k, v in recipe.items() if v != RECIPE_DEFAULTS[k]}
    return {**{k: getattr(cfg, k) for k in RESUME_KEYS}, **changed, "data_hash": data_hash}


def train(cfg: TrainConfig, *, progress: bool = True, command: str | None = None,
          model_fn: Callable[[str], nn.Module] | None = None) -> TrainResult:
    """Train ``cfg.model`` on ``cfg.data`` (see the module docstring); ``model_fn`` builds the model
    from its name (default ``robustdrive.models.create_model``).

    Raises DataDirError for a missing or corrupt data directory, TrainConfigMismatch for a checkpoint
    of another config, ValueError for an unknown model or sensors that do not match the data.
    """
    data = Path(cfg.data)
    roots = [data, *map(Path, cfg.extra_data)]
    train_ds = DrivingDataset(roots, "train", val_fraction=cfg.val_fraction, split_seed=cfg.split_seed, augment=cfg.augment)
    val_ds = DrivingDataset(roots, "val", val_fraction=cfg.val_fraction, split_seed=cfg.split_seed) if cfg.val_fraction > 0 else None
    if model_fn is None:
        from robustdrive.models import create_model

        model_fn = create_model
    return train_datasets(cfg, train_ds, val_ds, model_fn=model_fn, progress=progress, command=command)


def train_datasets(cfg: TrainConfig, train_ds: DrivingDataset, val_ds: DrivingDataset | None, *,
                   model_fn: Callable[[str], nn.Module], progress: bool = True, command: str | None = None) -> TrainResult:
    """:func:`train` on data sets the caller built: a family whose labels are not in the collected
    frames brings a :class:`DrivingDataset` subclass that adds them (``wor``'s action values,
    robustdrive.training.rails). ``cfg.data`` names the first directory, as in the card."""
    threads_before = torch.get_num_threads()
    torch.set_num_threads(_threads(cfg))
    try:
        return _train(cfg, train_ds, val_ds, model_fn, progress, command)
    finally:
        torch.set_num_threads(threads_before)


def _finished_outputs(name: str, out: Path, trained: int, epochs: int) -> tuple[dict[str, Any], Path, Path] | None:
    """(card, weights, card path) of a run that has trained ``epochs`` epochs and written both files intact."""
    weights, card_path = checkpoint_paths(name, out)
    if trained < epochs or not (weights.exists() and card_path.exists()):
        return None
    card = json.loads(card_path.read_text())
    intact = card.get("sha256") == file_sha256(weights) and card.get("training", {}).get("epochs") == trained
    return (card, weights, card_path) if intact else None


def _train(cfg: TrainConfig, train_ds: DrivingDataset, val_ds: DrivingDataset | None, model_fn: Callable[[str], nn.Module],
           progress: bool, command: str | None) -> TrainResult:
    torch.manual_seed(cfg.seed)
    model = model_fn(cfg.model)
    if not isinstance(model, nn.Module) or not callable(getattr(model, "loss", None)) or not any(True for _ in model.parameters()):
        raise ValueError(f"model {cfg.model!r} is not trainable (a learned DrivingPolicy has parameters and a loss)")
    _check_sensors(model, train_ds.sensors, train_ds.root)
    name = str(model.name)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / f"{name}.ckpt.pt"
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    recipe = training_recipe(cfg, model)
    identity = _identity(cfg, train_ds.data_hash, recipe)
    history: list[dict[str, Any]] = []
    train_time = 0.0
    start = 0
    if ckpt_path.exists():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if ck.get("format") != CHECKPOINT_FORMAT or ck.get("identity") != identity:
            old = ck.get("identity", {})
            keys = sorted(k for k in set(old) | set(identity) if old.get(k) != identity.get(k)) or ["format"]
            raise TrainConfigMismatch(f"{ckpt_path} is a checkpoint of another training config (differing: {', '.join(keys)}); "
                                      "choose another --out or remove it")
        model.load_state_dict(ck["model"])
        optimizer.load_state_dict(ck["optimizer"])
        torch.set_rng_state(ck["rng"])
        start, history, train_time = int(ck["epoch"]), list(ck["history"]), float(ck["train_time_s"])
        done = _finished_outputs(name, out, start, cfg.epochs)
        if done is not None:  # nothing left to train: the files stay as they are (a DAgger round's driver checksum keeps)
            return TrainResult(*done, ckpt_path, start)
    group = None if train_ds.in_memory else train_ds.cache_shards
    repeats = None
    if recipe["pullaway_repeat"] > 1:
        repeats = np.where(train_ds.pullaway_mask(), recipe["pullaway_repeat"], 1)
    sampler = ShardGroupedSampler(train_ds, seed=cfg.seed, group=group, repeats=repeats)
    train_loader = _loader(train_ds, cfg.batch, sampler)
    val_loader = _loader(val_ds, cfg.batch, None) if val_ds is not None else None
    for epoch in range(start, cfg.epochs):
        sampler.set_epoch(epoch)
        model.train()
        sums: dict[str, float] = {}
        t0 = time.perf_counter()
        with tqdm(train_loader, disable=not progress, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch", leave=False) as bar:
            for batch in bar:
                feats = {k: batch[k] for k in FEATURE_KEYS}
                feats["speed"] = drop_speed(feats["speed"], recipe["speed_dropout"])
                losses = model.loss(model(feats), batch)
                optimizer.zero_grad(set_to_none=True)
                losses["total"].backward()
                optimizer.step()
                b = int(batch["waypoints"].shape[0])
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) * b
                bar.set_postfix(loss=f"{float(losses['total'].detach()):.3f}")
        epoch_s = time.perf_counter() - t0
        train_time += epoch_s
        seen = len(sampler)
        record = {"epoch": epoch + 1, "train": {("loss" if k == "total" else f"loss_{k}"): v / seen for k, v in sorted(sums.items())},
                  "train_s": round(epoch_s, 3), "samples_per_s": round(seen / epoch_s, 2)}
        if seen != len(train_ds):
            record["samples"] = seen
        if val_loader is not None:
            record["val"] = evaluate_policy(model, val_loader)
        history.append(record)
        if progress:
            val = record.get("val", {})
            tqdm.write(f"epoch {epoch + 1}: train loss {record['train']['loss']:.4f}"
                       + (f", val loss {val['loss']:.4f}, ADE {val['ade_m']:.3f} m, FDE {val['fde_m']:.3f} m" if val else "")
                       + f", {record['samples_per_s']:.0f} samples/s")
        state = {"format": CHECKPOINT_FORMAT, "identity": identity, "epoch": epoch + 1, "model": model.state_dict(),
                 "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "history": history, "train_time_s": train_time}
        atomic_write(ckpt_path, functools.partial(torch.save, state))
    samples = sum(h.get("samples", len(train_ds)) for h in history)
    extra = {
        "model": cfg.model,
        "training": {"config": dataclasses.asdict(cfg), "recipe": recipe, "epochs": len(history), "time_s": round(train_time, 3),
                     "samples_per_s": round(samples / train_time, 2) if train_time > 0 else 0.0,
                     "threads": torch.get_num_threads(), "torch": torch.__version__, "optimizer": "AdamW"},
        "data": {**_data_card(train_ds), "train_frames": len(train_ds), "val_frames": len(val_ds) if val_ds else 0,
                 "train_routes": train_ds.train_routes, "val_routes": train_ds.val_routes},
        "command": command or f"robustdrive.training.train({cfg!r})",
        "validation": history[-1].get("val") if history else None,
        "history": history,
        "closed_loop": None,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    weights_path, card_path = save_checkpoint(model, out, card=extra)
    card = json.loads(card_path.read_text())
    return TrainResult(card, weights_path, card_path, ckpt_path, start)
