"""The figures saved beside a Dot sticker: its preview (over grey and over a camera frame) and its
fit's loss curve."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from robustdrive.attacks.dot.sticker import Sticker


def plot_preview(sticker: Sticker, path: Path, frame: Tensor | None, title: str) -> None:
    """``path``: the sticker over grey, and over ``frame`` (3, H, W) beside it clean when given."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = sticker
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
    fig.suptitle(f"{title}  {h}x{w} px, {s.n_dots} dots", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curve(curve: list[dict[str, Any]], path: Path, title: str = "") -> None:
    """``path``: a fit's held-out objective per epoch, and its mean while fitting."""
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
