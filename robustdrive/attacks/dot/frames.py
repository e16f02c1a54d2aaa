"""Logged frames a Dot sticker is fitted and measured on: the policy's features and the labels its
objective reads, kept compact (uint8 camera, float16 LiDAR), with the route of every frame for
route-disjoint held-out splits. Reading them from a collected data set is the pipelines layer's
(:func:`robustdrive.pipelines.dots.load_frames`)."""

from __future__ import annotations

from collections.abc import Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from robustdrive.models.contract import FEATURE_KEYS

LABEL = "waypoints"  # the label the policies imitate (actual future ego positions, training/collect.py)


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


def as_frames(frames: FrameSet | Mapping[str, Tensor]) -> FrameSet:
    """``frames`` as a :class:`FrameSet` (a batch of features and labels is wrapped)."""
    return frames if isinstance(frames, FrameSet) else FrameSet.from_tensors(frames)
