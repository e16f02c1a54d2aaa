"""The attacks by name, without torch: each attack's one-line help and its parameters (type,
default, help, command-line flag), for ``robustdrive --help`` and the ``--method`` flags, which are
generated from this table. ``tests/attacks/test_registry.py`` checks it against the registered
classes (names, parameters in their config's order, defaults, the loss and preset choices), so the
table cannot drift from the attacks it describes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

LOSS_CHOICES = ("expert_l1", "deviation", "directional", "authors_ref", "action_kl", "action_expert", "action_ref")  # losses.LOSSES
TARGET_CHOICES = ("left", "right", "fast", "stop")  # the directional loss's targets (losses.TARGETS)
PRESET_CHOICES = ("pcsg", "li2019")  # Dot bounds presets (robustdrive.attacks.dot.PRESETS)
FIT_CHOICES = ("robustdrive", "authors")  # Dot sticker fit recipes (robustdrive.attacks.dot.FIT_PRESETS)
ENSEMBLE_CHOICES = ("standard", "cheap")  # auto's presets (robustdrive.attacks.auto.PRESETS)
DAMAGE_CHOICES = ("expert_l1", "authors_ref")  # auto's damage objectives (robustdrive.attacks.auto.DAMAGES)


@dataclass(frozen=True)
class Param:
    """One keyword parameter of ``create_attack(name, ...)`` as the command line offers it."""

    type: type  # int, float, str or bool
    default: Any  # the attack config's default
    help: str  # what it is (the default is added from ``shown_default`` or ``default``)
    shown_default: str | None = None  # the default in words where ``default`` is a sentinel (alpha None = eps/4)
    flag: str | None = ""  # the command-line flag: "" = --<name with dashes> (--no-<name> for a bool that defaults on),
    # None = not on the command line (a value only a program passes, e.g. an inline sticker)

    @property
    def default_text(self) -> str:
        return self.shown_default if self.shown_default is not None else str(self.default)


@dataclass(frozen=True)
class AttackInfo:
    """An attack's name, one-line help and parameters (in its config's field order)."""

    name: str
    help: str
    params: dict[str, Param]


_EPS = Param(float, 0.01, "L-inf budget in [0, 1] pixel units")
_LOSS = Param(str, "expert_l1", f"objective: {', '.join(LOSS_CHOICES)}")
_TARGET = Param(str, "left", f"directional loss target: {', '.join(TARGET_CHOICES)}")
_EOT = Param(int, 1, "gradient averaged over N draws of a randomised model's randomness, e.g. pcsg_sampled's latent (EOT)")
_SEVERITY = Param(int, 3, "corruption severity 1 (mild) .. 5 (severe)")
_N_DOTS = Param(int, 9, "dots on the sticker")
_PRESET = Param(str, "pcsg", f"sticker bounds preset: {', '.join(PRESET_CHOICES)}")
_BETA = Param(bool, False, "fit (or draw) the dots' falloff exponent in [0.5, 2] instead of fixing it at 2")
_CORRUPTION = {"severity": _SEVERITY}

ATTACKS: tuple[AttackInfo, ...] = (
    AttackInfo("fgsm", "one signed-gradient step of size eps, every frame",
               {"eps": _EPS, "loss": _LOSS, "target": _TARGET, "eot": _EOT}),
    AttackInfo("pgd", "projected gradient ascent in the eps ball, every frame",
               {"eps": _EPS, "steps": Param(int, 10, "gradient steps per restart"),
                "alpha": Param(float, None, "step size in [0, 1] pixel units", shown_default="eps/4"),
                "random_start": Param(bool, True, "start uniformly in the eps ball (the deviation loss needs it)"),
                "restarts": Param(int, 1, "random restarts; the best iterate is kept"),
                "loss": _LOSS, "target": _TARGET, "eot": _EOT}),
    AttackInfo("apgd", "step-size-free PGD with momentum (Croce & Hein 2020) from the clean image, every frame",
               {"eps": _EPS, "steps": Param(int, 10, "gradient steps per restart"),
                "loss": _LOSS, "target": _TARGET, "eot": _EOT,
                "rho": Param(float, 0.75, "share of improving steps below which APGD halves its step"),
                "momentum": Param(float, 0.75, "APGD's weight of the new step against the last move")}),
    AttackInfo("square", "score-based black box (Square, Andriushchenko et al. 2020): random squares of +-eps kept where the objective rose",
               {"eps": _EPS, "queries": Param(int, 100, "objective evaluations per frame"),
                "p_init": Param(float, 0.05, "Square's initial share of the image per query"),
                "loss": _LOSS, "target": _TARGET, "eot": _EOT}),
    AttackInfo("auto", "per-frame worst case (by the damage objective) over APGD on several objectives and Square",
               {"eps": _EPS, "ensemble": Param(str, "standard", f"auto's preset ensemble: {', '.join(ENSEMBLE_CHOICES)}"),
                "damage": Param(str, "expert_l1", f"what auto judges candidates by: {', '.join(DAMAGE_CHOICES)}"),
                "eot": _EOT}),
    AttackInfo("rfgsm", "a random-sign step, then a signed-gradient step, projected onto the eps ball",
               {"eps": _EPS, "alpha": Param(float, None, "random-step size in [0, eps]", shown_default="eps/2"),
                "loss": _LOSS, "target": _TARGET, "eot": _EOT}),
    AttackInfo("noise", "random-sign noise of size eps (the control of the gradient attacks)", {"eps": _EPS}),
    AttackInfo("dot", "the model's fitted translucent lens sticker (Li et al. 2019, the P-CSG authors' bounds)",
               {"n_dots": _N_DOTS, "preset": _PRESET, "optimize_beta": _BETA,
                "fit": Param(str, "robustdrive", f"the recipe the sticker was fitted with: {', '.join(FIT_CHOICES)} "
                             "(the P-CSG authors'); picks <model>-<fit>.json where --sticker is not given"),
                "sticker": Param(dict, None, "the fitted physical parameters inline", flag=None),
                "path": Param(str, None, "a sticker JSON", shown_default="the committed sticker of --model, fitted if absent",
                              flag="--sticker")}),
    AttackInfo("random_dots", "random dots within the Dot bounds, drawn per episode (the sticker's control)",
               {"n_dots": _N_DOTS, "preset": _PRESET, "optimize_beta": _BETA}),
    AttackInfo("gaussian_noise", "corruption: additive Gaussian noise per pixel", _CORRUPTION),
    AttackInfo("blur", "corruption: Gaussian blur", _CORRUPTION),
    AttackInfo("brightness", "corruption: a brightness shift on every channel", _CORRUPTION),
    AttackInfo("contrast", "corruption: contrast scaled about the mean", _CORRUPTION),
    AttackInfo("fog", "corruption: fog by Koschmieder's law with the camera's depth", _CORRUPTION),
)
BY_NAME = {a.name: a for a in ATTACKS}


def attack_names() -> list[str]:
    """Every attack's name, sorted (as :func:`robustdrive.attacks.list_attacks`, without importing torch)."""
    return sorted(BY_NAME)


def attack_info(name: str) -> AttackInfo:
    """The entry of attack ``name``; a ValueError naming the valid ones otherwise."""
    if name not in BY_NAME:
        raise ValueError(f"unknown attack {name!r}; valid attacks: {', '.join(attack_names())}")
    return BY_NAME[name]


def flag_of(name: str, param: Param) -> str | None:
    """The command-line flag of parameter ``name`` (None: not on the command line)."""
    if param.flag is None or param.flag:
        return param.flag
    dashed = name.replace("_", "-")
    return f"--no-{dashed}" if param.type is bool and param.default is True else f"--{dashed}"


def flags() -> dict[str, list[tuple[str, Param]]]:
    """Each parameter name on the command line -> the (attack, its Param) pairs that take it, in
    table order (one flag serves every attack with a parameter of that name)."""
    out: dict[str, list[tuple[str, Param]]] = {}
    for a in ATTACKS:
        for name, p in a.params.items():
            if flag_of(name, p) is not None:
                out.setdefault(name, []).append((a.name, p))
    return out
