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

Objectives on an action distribution, for policies that act from action values (``wor``: its
outputs ``action_logits`` (B, A) over its discrete actions and the expected ``control`` (B, 3);
its ``waypoints`` are its ego model rolled out under that control, so the objectives above apply
to it too):

* ``action_kl``: KL(p_clean || p) of the action distribution from the detached clean one; like
  ``deviation`` its gradient at zero perturbation is zero (random start required).
* ``action_expert`` (informed): -log p(a*), a* the action of the policy's set whose ego-model
  rollout is nearest the expert's waypoints (``policy.nearest_action``): mass is pushed off what
  the expert does.
* ``action_ref`` (label-free, a fixed reference as the authors' objective): L1 of the expected
  control (steer, throttle, P(brake)) from the fixed control :data:`ACTION_REFERENCE` (coast
  straight ahead), which pushes the car to steer, accelerate or brake hard.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from robustdrive.models.contract import N_WAYPOINTS, ORIGINAL_FRAMES, WAYPOINT_DT_S

ACTION_LOSSES = ("action_kl", "action_expert", "action_ref")  # objectives on an action distribution (wor)
LOSSES = ("expert_l1", "deviation", "directional", "authors_ref", *ACTION_LOSSES)
TARGETS = ("left", "right", "fast", "stop")  # directional targets
ACTION_REFERENCE = (0.0, 0.0, 0.0)  # action_ref's fixed control: steer, throttle, P(brake)


@dataclass
class LossContext:
    """What a loss compares against in one frame."""

    reference: Tensor | None  # (B, T, 2) waypoints to move away from, or None (directional)
    probs: Tensor | None = None  # (B, A) the clean action distribution (action_kl)
    action: Tensor | None = None  # (B,) the expert's action index (action_expert)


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
        """True for ``deviation`` and ``action_kl``: their gradient at zero perturbation is exactly zero."""
        return self.name in ("deviation", "action_kl")

    def prepare(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                clean_out: Mapping[str, Tensor] | None = None) -> LossContext:
        """The frame's reference: the expert plan, the clean prediction (computed here without a
        graph unless ``clean_out`` is given), the P-CSG reference or nothing."""
        b = feats["rgb"].shape[0]
        dev = feats["rgb"].device
        if self.name in ACTION_LOSSES:
            return self._prepare_action(policy, feats, privileged, clean_out)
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

    def _prepare_action(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                        clean_out: Mapping[str, Tensor] | None) -> LossContext:
        if not callable(getattr(policy, "nearest_action", None)):
            raise ValueError(f"the {self.name} loss reads an action distribution, which model {getattr(policy, 'name', policy)!r} "
                             f"does not output; it is for action-value policies (wor); valid losses here: "
                             f"{', '.join(n for n in LOSSES if n not in ACTION_LOSSES)}")
        if self.name == "action_kl":
            if clean_out is None:
                with torch.no_grad():
                    clean_out = policy(feats, aux=False)
            return LossContext(None, probs=clean_out["action_logits"].detach().softmax(-1))
        if self.name == "action_expert":
            if privileged is None or privileged.get("expert_waypoints") is None:
                raise ValueError("the action_expert loss needs privileged['expert_waypoints'] (the expert's plan); "
                                 "use loss='action_kl' or 'action_ref' where no expert is available")
            ref = torch.as_tensor(np.asarray(privileged["expert_waypoints"]), dtype=torch.float32, device=feats["rgb"].device)
            ref = ref.reshape(-1, ref.shape[-2], 2).expand(feats["rgb"].shape[0], -1, -1) if ref.dim() == 2 else ref
            return LossContext(None, action=policy.nearest_action(ref, feats["speed"]))
        return LossContext(None)

    def __call__(self, out: Mapping[str, Tensor], ctx: LossContext) -> Tensor:
        if self.name == "action_kl":
            log_p = out["action_logits"].log_softmax(-1)
            return (ctx.probs * (ctx.probs.clamp_min(1e-12).log() - log_p)).sum(-1)
        if self.name == "action_expert":
            return -out["action_logits"].log_softmax(-1).gather(1, ctx.action[:, None])[:, 0]
        if self.name == "action_ref":
            return (out["control"] - out["control"].new_tensor(ACTION_REFERENCE)).abs().mean(-1)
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
