"""The attack interface (DESIGN §7): a camera attack perturbs ``feats["rgb"]`` of a batch of frames.

Attacks are torchattacks-like objects: built from a frozen config (``create_attack(name, **params)``),
with a readable repr, a short ``tag`` that labels result rows (``fgsm@0.01``) and ``to_spec()`` that
rebuilds the same attack in a worker process. Calling an attack is a template: it freezes the policy
(eval mode, no weight gradients), runs the attack's ``_perturb`` and restores the policy, and returns
an :class:`AttackResult` (the image, the clean prediction when it was computed, the objective before
and after per sample). Nothing is left as state on the attack: the random stream of an episode is an
:class:`AttackState` the caller keeps, one per batch row, so W episodes attacked in one batch draw
exactly what each would draw alone. The attack's forward passes of a randomised policy (``pcsg_sampled``)
draw the policy's randomness from the state's ``noise`` stream; a gradient attack's ``eot=N`` averages
its gradient over N such draws (expectation over transformation, Athalye et al. 2018).

Examples::

    >>> atk = create_attack("fgsm", eps=0.01)
    >>> res = atk(policy, feats, info["privileged"])          # AttackResult
    >>> res.adv.shape, res.objective_before                     # (B, 3, H, W) in [0, 1], (B,)
    >>> adv = atk.perturb(policy, feats, info["privileged"])    # the image alone
    >>> states = [atk.new_state(seed) for seed in seeds]        # one random stream per episode
    >>> res = atk(policy, batch_feats, batch_privileged, states)
"""

from __future__ import annotations

import contextlib
import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from robustdrive.attacks.losses import LossContext, WaypointLoss
from robustdrive.models.driver import drawing_from, is_randomised, noise_generator


@dataclass
class AttackState:
    """One episode's random stream of an attack, and what the attack drew from it once per episode
    (``memo``: e.g. random_dots' sticker). Seeded from the episode spec, never from global state.
    ``noise`` is the stream the attack's forward passes of a randomised policy draw the policy's
    randomness from (apart from ``generator``: a random start is the same whether the policy is
    randomised or not)."""

    generator: torch.Generator
    memo: dict[str, Any] = field(default_factory=dict)
    noise: torch.Generator | None = None

    @classmethod
    def seeded(cls, seed: int) -> AttackState:
        return cls(torch.Generator().manual_seed(int(seed) % (2**63)), noise=noise_generator(seed))


@dataclass
class AttackResult:
    """What one call of an attack produced for a batch of frames."""

    adv: Tensor  # (B, 3, H, W) attacked camera in [0, 1]
    clean_out: dict[str, Tensor] | None = None  # the policy's outputs on the clean frames, when the attack computed them
    objective_before: Tensor | None = None  # (B,) the objective at the clean image (or the random start)
    objective_after: Tensor | None = None  # (B,) the objective at ``adv``, when the attack computed it
    objective: WaypointLoss | None = None  # the objective a gradient attack ascended
    ctx: LossContext | None = None  # its reference for these frames


def rand_rows(kind: str, shape: Sequence[int], states: Sequence[AttackState], device: torch.device | str = "cpu") -> Tensor:
    """A (B, ...) draw of ``torch.rand``/``randn``/``randint(0, 2)`` (``kind``) where row ``i`` comes
    from ``states[i]``: a row's values do not depend on the rows beside it."""
    if len(states) != shape[0]:
        raise ValueError(f"{len(states)} attack states for a batch of {shape[0]}")
    draw = {"rand": lambda g: torch.rand(tuple(shape[1:]), generator=g),
            "randn": lambda g: torch.randn(tuple(shape[1:]), generator=g),
            "sign": lambda g: torch.randint(0, 2, tuple(shape[1:]), generator=g).float() * 2 - 1}[kind]
    return torch.stack([draw(s.generator) for s in states]).to(device)


class Attack(ABC):
    """A perturbation of the camera image in [0, 1] pixel space."""

    name: ClassVar[str] = ""
    Config: ClassVar[type]  # the frozen dataclass of the attack's parameters
    needs_gradient: ClassVar[bool] = False  # runs the policy's backward pass per frame
    reads_labels: ClassVar[bool] = False  # reads the label images (``depth_front``, ...) of the privileged info
    unlisted_defaults: ClassVar[dict[str, Any]] = {}  # parameters left out of params and repr at these values (added later:
    # the runs made before them keep their spec, hash and records)

    def __init__(self, config: Any):
        self.config = config

    @property
    def params(self) -> dict[str, Any]:
        """The config as JSON-able keyword arguments of ``create_attack`` (without the unlisted defaults)."""
        return {k: v for k, v in dataclasses.asdict(self.config).items()
                if k not in self.unlisted_defaults or v != self.unlisted_defaults[k]}

    @property
    @abstractmethod
    def tag(self) -> str:
        """A short, shell-safe label of the attack for tables and run directories:
        ``name[@budget][,key=value|,flag]...``, e.g. ``fgsm@0.01``, ``pgd10@0.01,loss=deviation``,
        ``dot,preset=pcsg`` (runs made before the labels were shell-safe wrote options in brackets, ``dot[pcsg]``;
        they keep that name, robustdrive.bench.evaluate.legacy_label)."""

    def to_spec(self) -> dict[str, Any]:
        """``{"name", "params"}``: what ``create_attack(**)`` needs to rebuild this attack."""
        return {"name": self.name, "params": self.params}

    def new_state(self, seed: int) -> AttackState:
        """The random stream of one episode (the simulator's is separate)."""
        return AttackState.seeded(seed)

    def __call__(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None = None,
                 states: Sequence[AttackState] | None = None) -> AttackResult:
        """Attack a batch of frames: ``feats`` as the policy's ``preprocess`` returns them,
        ``privileged`` the frames' ground truth (``expert_waypoints`` (B, 4, 2) for the informed
        objective), ``states`` one random stream per row (default: each row seeded 0)."""
        b = feats["rgb"].shape[0]
        states = [self.new_state(0) for _ in range(b)] if states is None else list(states)
        if len(states) != b:
            raise ValueError(f"{len(states)} attack states for a batch of {b} frames")
        with frozen(policy), drawing_from(policy, [s.noise for s in states]):
            result = self._perturb(policy, feats, privileged, states)
        result.adv = result.adv.detach()
        return result

    @abstractmethod
    def _perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None,
                 states: Sequence[AttackState]) -> AttackResult:
        """The attack proper, called with the policy frozen."""

    def perturb(self, policy: nn.Module, feats: Mapping[str, Tensor], privileged: Mapping[str, Any] | None = None,
                states: Sequence[AttackState] | None = None) -> Tensor:
        """The attacked camera image (B, 3, H, W) in [0, 1] alone."""
        return self(policy, feats, privileged, states).adv

    def __repr__(self) -> str:
        args = ", ".join(f"{f.name}={getattr(self.config, f.name)!r}" for f in dataclasses.fields(self.config)
                         if f.name not in self.unlisted_defaults or getattr(self.config, f.name) != self.unlisted_defaults[f.name])
        return f"{type(self).__name__}({args})"


class ObjectiveAttack(Attack):
    """An attack that ascends a :class:`~robustdrive.attacks.losses.WaypointLoss` (the config's
    ``loss`` and ``target``), its values averaged over the config's ``eot`` draws of a randomised
    policy's randomness."""

    unlisted_defaults = {"eot": 1}  # one pass: the plain attack, as before EOT existed

    def __init__(self, config: Any):
        super().__init__(config)
        self.objective = WaypointLoss(config.loss, config.target)  # stateless: built from the config

    @property
    def tag_prefix(self) -> str:
        return self.name

    @property
    def tag(self) -> str:
        suffix = "" if self.config.loss == "expert_l1" else f",loss={self.config.loss}"
        suffix += f",eot={self.config.eot}" if self.config.eot > 1 else ""
        return f"{self.tag_prefix}@{self.config.eps:g}{suffix}"


class GradientAttack(ObjectiveAttack):
    """An objective attack that ascends through the policy's input gradient (:func:`input_gradient`)."""

    needs_gradient = True


@contextlib.contextmanager
def frozen(policy: nn.Module | None) -> Iterator[nn.Module | None]:
    """The policy in eval mode with ``requires_grad`` off on every weight, restored afterwards:
    gradients flow to the input image only. Only what differs is changed (a driving policy that is
    already frozen costs a scan of its weights, not a module walk). ``None`` (an attack that reads no
    model: a sticker, noise) passes through."""
    if policy is None:
        yield None
        return
    was_training = policy.training
    thawed = [p for p in policy.parameters() if p.requires_grad]
    if was_training:
        policy.eval()
    for p in thawed:
        p.requires_grad_(False)
    try:
        yield policy
    finally:
        for p in thawed:
            p.requires_grad_(True)
        if was_training:
            policy.train(True)


def detached(out: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Model outputs without their graph."""
    return {k: v.detach() for k, v in out.items() if isinstance(v, Tensor)}


def check_eps(eps: float, what: str = "eps") -> None:
    """An L-inf budget in [0, 1] pixel units."""
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 <= float(eps) <= 1.0:
        raise ValueError(f"{what} must be in [0, 1] (an L-inf budget in [0, 1] pixel units), got {eps!r}")


def check_eot(eot: int) -> None:
    """EOT draws: a positive integer."""
    if isinstance(eot, bool) or not isinstance(eot, int) or eot < 1:
        raise ValueError(f"eot must be a positive integer (draws of the model's randomness per gradient), got {eot!r}")


def eot_draws(policy: nn.Module, eot: int) -> int:
    """The forward passes an EOT estimate of ``eot`` draws takes: ``eot`` for a randomised policy,
    1 for a deterministic one, whose ``eot`` passes would all equal the one: its value and gradient
    are then the exact mean (a float mean of N copies may differ in the last bit, never in sign)."""
    return eot if is_randomised(policy) else 1


def input_gradient(policy: nn.Module, feats: Mapping[str, Tensor], rgb: Tensor, objective: Any, ctx: Any, eot: int = 1
                   ) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """Forward and backward at image ``rgb``: the objective per sample (B,), its gradient with
    respect to the image, and the detached outputs (of the first pass). Gradients reach the image
    only. With ``eot`` > 1 on a randomised policy, the value and gradient are the means over ``eot``
    passes, each with fresh draws of the policy's randomness (:func:`eot_draws`)."""
    x = rgb.detach().clone().requires_grad_(True)
    values, grads, first = [], [], None
    for _ in range(eot_draws(policy, eot)):
        out = policy({**feats, "rgb": x}, aux=False)
        value = objective(out, ctx)
        (grad,) = torch.autograd.grad(value.sum(), x)
        values.append(value.detach())
        grads.append(grad)
        if first is None:
            first = detached(out)
    if len(grads) == 1:
        return values[0], grads[0], first
    return torch.stack(values).mean(dim=0), torch.stack(grads).mean(dim=0), first


def objective_value(policy: nn.Module, feats: Mapping[str, Tensor], rgb: Tensor, objective: Any, ctx: Any, eot: int = 1) -> Tensor:
    """The objective per sample (B,) at image ``rgb`` without a graph: the mean over ``eot`` draws of
    a randomised policy's randomness (:func:`eot_draws`), as :func:`input_gradient` estimates it."""
    with torch.no_grad():
        values = [objective(policy({**feats, "rgb": rgb}, aux=False), ctx) for _ in range(eot_draws(policy, eot))]
    return values[0] if len(values) == 1 else torch.stack(values).mean(dim=0)


def project_linf(x_adv: Tensor, x: Tensor, eps: float) -> Tensor:
    """``x_adv`` clipped to the L-inf ball of radius ``eps`` around ``x`` and to [0, 1]."""
    return torch.min(torch.max(x_adv, x - eps), x + eps).clamp(0.0, 1.0)
