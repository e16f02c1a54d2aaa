"""Decision thresholds chosen on the held-out routes: InterFuser's density-map decode threshold.

The safety controller turns the density map into objects: a cell is one when its occupancy
``p > peak_p``, or ``p > local_p`` at a 3x3 local maximum (InterFuser's 0.9 / 0.4). Those values
were set for the original's training; a map trained with another loss or on other data has its
own calibration, and the controller brakes for every false object on its path and drives into
every missed one. :func:`calibrate_density_threshold` sweeps the pair on the validation routes of
the model's own card (the routes its training never saw), reports precision, recall and F1 of the
decoded object cells at each pair, and picks the F1 maximum; ``write=True`` puts it in the card
(the weights are untouched; the card's build hash, and with it every run directory, changes).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

PEAKS = (0.9, 0.95, 0.98, 0.99)  # peak_p values swept
LOCALS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # local_p values swept (those <= peak_p)
THRESHOLDS = tuple((peak, local) for peak in PEAKS for local in LOCALS if local <= peak)


@dataclass(frozen=True)
class OperatingPoint:
    """Detection quality of the decoded object cells at one ``(peak_p, local_p)``."""

    peak_p: float
    local_p: float
    precision: float
    recall: float
    f1: float
    objects_per_frame: float  # decoded object cells per frame (the labels' rate is ``true_per_frame``)
    true_per_frame: float


def density_operating_points(model: Any, loader: DataLoader,
                             thresholds: tuple[tuple[float, float], ...] = THRESHOLDS) -> list[OperatingPoint]:
    """One :class:`OperatingPoint` per ``(peak_p, local_p)`` over the frames of ``loader``."""
    from robustdrive.models.contract import FEATURE_KEYS

    hit, found, true = np.zeros(len(thresholds)), np.zeros(len(thresholds)), 0.0
    frames = 0
    model.eval()
    with torch.no_grad():
        for batch in loader:
            density = model({k: batch[k] for k in FEATURE_KEYS}, aux=False)["density"]
            frames += density.shape[0]
            target = model.labelled_cells(batch)
            for i, (peak, local) in enumerate(thresholds):
                f = model.object_cells(density, peak_p=peak, local_p=local)
                hit[i] += (f & target).sum()
                found[i] += f.sum()
            true += target.sum()
    points = []
    for i, (peak, local) in enumerate(thresholds):
        precision = hit[i] / found[i] if found[i] else 0.0
        recall = hit[i] / true if true else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        points.append(OperatingPoint(peak, local, float(precision), float(recall), float(f1), float(found[i] / max(frames, 1)),
                                     true / max(frames, 1)))
    return points


def calibrate_density_threshold(name: str, frames: int = 2000, write: bool = False,
                                thresholds: tuple[tuple[float, float], ...] = THRESHOLDS,
                                zoo_dir: str | Path | None = None) -> tuple[list[OperatingPoint], OperatingPoint]:
    """Sweep ``(peak_p, local_p)`` of zoo model ``name`` (in ``zoo_dir``, default the zoo: a DAgger
    round's checkpoint directory, for one) on up to ``frames`` evenly spaced frames of its card's
    validation routes; returns every point and the F1-best one, which ``write`` stores in the card
    (``config.controller``, a ``calibration`` record, and the now stale ``closed_loop`` dropped).
    ValueError for a model without a density map or without validation routes."""
    from robustdrive.models import load_model
    from robustdrive.models.zoo import checkpoint_paths, read_card, write_card
    from robustdrive.training.dataset import DrivingDataset

    model = load_model(name, zoo_dir)
    if not hasattr(model, "object_cells"):
        raise ValueError(f"model {name!r} has no object density map to calibrate (only the interfuser family has one)")
    if not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be a positive integer, got {frames!r}")
    card = read_card(name, zoo_dir)
    held_out = card["data"].get("val_routes")
    if not held_out:
        raise ValueError(f"model {name!r} was trained without validation routes; there is nothing held out to calibrate on")
    cfg = card["training"]["config"]
    val = DrivingDataset([cfg["data"], *cfg.get("extra_data", [])], "val", val_routes=held_out)
    index = np.linspace(0, len(val) - 1, min(frames, len(val))).round().astype(int)
    loader = DataLoader(Subset(val, index.tolist()), batch_size=32, shuffle=False)
    points = density_operating_points(model, loader, thresholds)
    best = max(points, key=lambda p: p.f1)
    if write:
        card["config"]["controller"].update(peak_p=best.peak_p, local_p=best.local_p)
        card["calibration"] = {"peak_p": best.peak_p, "local_p": best.local_p, "frames": len(index), "val_routes": val.val_routes,
                               "points": [asdict(p) for p in points]}
        card["closed_loop"] = None
        write_card(checkpoint_paths(name, zoo_dir)[1], card)
    return points, best
