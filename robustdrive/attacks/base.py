"""The attack interface (DESIGN §7): a camera attack perturbs ``feats["rgb"]`` of one frame.

Attacks are torchattacks-like objects: built from a frozen config (``create_attack(name, **params)``),
with a readable repr, a short ``tag`` that labels result rows (``fgsm@0.01``) and ``to_spec()`` that
rebuilds the same attack in a worker process. Per episode the harness calls ``reset(seed)``, then per
policy step ``perturb(policy, feats, privileged)``; the policy is in eval mode with its weights frozen
while an attack runs, and the controller is never part of the graph.
"""

from __future__ import annotations

import contextlib
import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from robustdrive.attacks.losses import WaypointLoss


class Attack(ABC):
    """A perturbation of the camera image in [0, 1] pixel space."""

    name: ClassVar[str] = ""
    Config: ClassVar[type]  # the frozen dataclass of the attack's parameters
    needs_gradient: ClassVar[bool] = False  # runs the policy's backward pass per frame

    def __init__(self, config: Any):
        self.config = config
        self.generator = torch.Generator().manual_seed(0)
        self.clean_out: dict[str, Tensor] | None = None  # the policy's outputs on the clean frame, when the attack computed them
        self.loss_before: float | None = None  # the attack objective on the clean frame (or its random start)
        self.loss_after: float | None = None  # the objective on the returned image, when the attack computed it
        self.objective: Any = None  # the WaypointLoss of a gradient attack
        self.ctx: Any = None  # its LossContext for the last frame

    @property
    def params(self) -> dict[str, Any]:
        """The config as JSON-able keyword arguments of ``create_attack``."""
        return dataclasses.asdict(self.config)

    @property
    @abstractmethod
    def tag(self) -> str:
        """A short label of the attack and its budget for tables, e.g. ``fgsm@0.01``."""

    def to_spec(self) -> dict[str, Any]:
        """``{"name", "params"}``: what ``create_attack(**)`` needs to rebuild this attack."""
        return {"name": self.name, "params": self.params}

    def reset(self, seed: int) -> None:
        """Start an episode: reseed the attack's own random stream (the simulator's is separate)."""
        self.generator = torch.Generator().manual_seed(int(seed) % (2**63))
        self.clean_out = self.ctx = None

    @abstractmethod
    def perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None = None) -> Tensor:
        """The attacked camera image (B, 3, H, W) in [0, 1] for the features of one frame."""

    def __call__(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None = None) -> Tensor:
        return self.perturb(policy, feats, privileged)

    def __repr__(self) -> str:
        args = ", ".join(f"{f.name}={getattr(self.config, f.name)!r}" for f in dataclasses.fields(self.config))
        return f"{type(self).__name__}({args})"


class GradientAttack(Attack):
    """An attack that ascends a :class:`~robustdrive.attacks.losses.WaypointLoss` (the config's
    ``loss`` and ``target``) through the policy's input gradient."""

    needs_gradient = True

    def __init__(self, config: Any):
        super().__init__(config)
        self.objective = WaypointLoss(config.loss, config.target)

    @property
    def tag_prefix(self) -> str:
        return self.name

    @property
    def tag(self) -> str:
        suffix = "" if self.config.loss == "expert_l1" else f"[{self.config.loss}]"
        return f"{self.tag_prefix}@{self.config.eps:g}{suffix}"


@contextlib.contextmanager
def frozen(policy: nn.Module) -> Iterator[nn.Module]:
    """The policy in eval mode with ``requires_grad`` off on every weight, restored afterwards:
    gradients flow to the input image only."""
    was_training = policy.training
    flags = [(p, p.requires_grad) for p in policy.parameters()]
    policy.eval()
    for p, _ in flags:
        p.requires_grad_(False)
    try:
        yield policy
    finally:
        for p, flag in flags:
            p.requires_grad_(flag)
        policy.train(was_training)


def detached(out: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Model outputs without their graph."""
    return {k: v.detach() for k, v in out.items() if isinstance(v, Tensor)}


def check_eps(eps: float, what: str = "eps") -> None:
    """An L-inf budget in [0, 1] pixel units."""
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 <= float(eps) <= 1.0:
        raise ValueError(f"{what} must be in [0, 1] (an L-inf budget in [0, 1] pixel units), got {eps!r}")


def input_gradient(policy: nn.Module, feats: Mapping[str, Tensor], rgb: Tensor, objective: Any, ctx: Any
                   ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """One forward and backward at image ``rgb``: the objective per sample (B,), its gradient with
    respect to the image, and the detached outputs. Gradients reach the image only."""
    x = rgb.detach().clone().requires_grad_(True)
    out = policy({**feats, "rgb": x}, aux=False)
    value = objective(out, ctx)
    (grad,) = torch.autograd.grad(value.sum(), x)
    return value.detach(), grad, detached(out)


def project_linf(x_adv: Tensor, x: Tensor, eps: float) -> Tensor:
    """``x_adv`` clipped to the L-inf ball of radius ``eps`` around ``x`` and to [0, 1]."""
    return torch.min(torch.max(x_adv, x - eps), x + eps).clamp(0.0, 1.0)
