"""Attack objectives on a waypoint policy's outputs (DESIGN §7, reference/attacks.md (b)).

Every objective is maximised by the attack and returns one value per sample, shape (B,). A loss
is ``prepare``d once per frame (it reads the expert's plan or the clean prediction) and then
evaluated on the outputs of perturbed images.

* ``expert_l1`` (default): mean |w - w*| to the expert's waypoints, the label the policy imitates.
* ``deviation``: mean |w - w_clean| from the detached clean prediction; its gradient at zero
  perturbation is exactly zero, so attacks refuse it without a random start.
* ``directional``: push the aim point (the mean of the first two waypoints, where the PID steers)
  ``left`` or ``right``, or the desired speed (|w0 - w1| / 0.5 s) up (``fast``) or down (``stop``).
* ``authors_ref``: the P-CSG authors' FGSM objective (``p_csg_fgsm_attack_001.py`` and their
  TransFuser+ and InterFuser agents): mean |w - w_ref| from the fixed trajectory [[-k, -2k]],
  k = 1..T, read — as the authors ran it — in the waypoint frame of the implementation the model
  reproduces (``policy.original_frame``): (2k, k) in the ego frame for P-CSG, TransFuser,
  LateFusion and InterFuser (x right, forward -y), (-k, 2k) for TransFuser+ (CARLA's vehicle
  frame). It needs no label; the paper grid's Table 4 FGSM uses it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robustdrive.models.contract import N_WAYPOINTS, ORIGINAL_FRAMES, WAYPOINT_DT_S

LOSSES = ("expert_l1", "deviation", "directional", "authors_ref")
TARGETS = ("left", "right", "fast", "stop")  # directional targets


@dataclass
class LossContext:
    """What a loss compares against in one frame."""

    reference: Tensor | None  # (B, T, 2) waypoints to move away from, or None (directional)


def authors_reference(frame: str, n: int) -> Tensor:
    """The authors' reference trajectory [[-k, -2k]], k = 1..n, of a model whose original works in
    ``frame`` (an ORIGINAL_FRAMES key), in the ego frame: (n, 2)."""
    if frame not in ORIGINAL_FRAMES:
        raise ValueError(f"unknown original waypoint frame {frame!r}; valid frames: {', '.join(ORIGINAL_FRAMES)}")
    k = torch.arange(1, n + 1, dtype=torch.float32)
    return torch.stack([-k, -2 * k], dim=-1) @ torch.tensor(ORIGINAL_FRAMES[frame]).T


def _waypoints(out: Mapping[str, Tensor]) -> Tensor:
    return out["waypoints"]


class WaypointLoss:
    """An attack objective: ``prepare`` per frame, then ``loss(out, ctx)`` -> (B,), maximised."""

    def __init__(self, name: str = "expert_l1", target: str = "left"):
        if name not in LOSSES:
            raise ValueError(f"unknown attack loss {name!r}; valid losses: {', '.join(LOSSES)}")
        if name == "directional" and target not in TARGETS:
            raise ValueError(f"unknown directional target {target!r}; valid targets: {', '.join(TARGETS)}")
        self.name = name
        self.target = target

    @property
    def needs_random_start(self) -> bool:
        """True for ``deviation``: its gradient at zero perturbation is exactly zero."""
        return self.name == "deviation"

    def prepare(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                clean_out: Mapping[str, Tensor] | None = None) -> LossContext:
        """The frame's reference: the expert plan, the clean prediction (computed here without a
        graph unless ``clean_out`` is given), the P-CSG reference or nothing."""
        b = feats["rgb"].shape[0]
        dev = feats["rgb"].device
        if self.name == "expert_l1":
            if privileged is None or privileged.get("expert_waypoints") is None:
                raise ValueError("the expert_l1 loss needs privileged['expert_waypoints'] (the expert's plan); "
                                 "use loss='deviation' or 'directional' where no expert is available")
            ref = torch.as_tensor(np.asarray(privileged["expert_waypoints"]), dtype=torch.float32, device=dev)
            return LossContext(ref.reshape(-1, ref.shape[-2], 2).expand(b, -1, -1) if ref.dim() == 2 else ref)
        if self.name == "deviation":
            if clean_out is None:
                with torch.no_grad():
                    clean_out = policy(feats, aux=False)
            return LossContext(_waypoints(clean_out).detach())
        if self.name == "authors_ref":
            return LossContext(authors_reference(policy.original_frame, N_WAYPOINTS).to(dev)[None].expand(b, -1, -1))
        return LossContext(None)

    def __call__(self, out: Mapping[str, Tensor], ctx: LossContext) -> Tensor:
        w = _waypoints(out)
        if ctx.reference is not None:
            ref = ctx.reference[:, : w.shape[1]]
            return (w[:, : ref.shape[1]] - ref).abs().mean(dim=(1, 2))
        if self.target in ("left", "right"):
            aim_y = 0.5 * (w[:, 0, 1] + w[:, 1, 1])
            return aim_y if self.target == "left" else -aim_y
        speed = (w[:, 0] - w[:, 1]).norm(dim=-1) / WAYPOINT_DT_S
        return speed if self.target == "fast" else -speed

    def __repr__(self) -> str:
        return f"WaypointLoss({self.name!r}" + (f", target={self.target!r})" if self.name == "directional" else ")")
