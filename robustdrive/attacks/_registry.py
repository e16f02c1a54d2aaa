"""The attack registry: ``list_attacks()``, ``create_attack(name, **params)``, one attack family a file."""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping
from typing import Any

from robustdrive.attacks.base import Attack
from robustdrive.config import from_dict

_ATTACKS: dict[str, type[Attack]] = {}
_MODULES = ("fgsm", "pgd", "apgd", "rfgsm", "square", "auto", "noise", "corruptions", "dot")  # robustdrive.attacks.<module> register on import


def register_attack(cls: type[Attack]) -> type[Attack]:
    """Class decorator: make ``cls`` available as ``create_attack(cls.name)``."""
    if cls.name in _ATTACKS:
        raise ValueError(f"attack {cls.name!r} is registered twice")
    _ATTACKS[cls.name] = cls
    return cls


def _load_all() -> None:
    for module in _MODULES:
        importlib.import_module(f"robustdrive.attacks.{module}")


def list_attacks() -> list[str]:
    """Names of every registered attack, sorted."""
    _load_all()
    return sorted(_ATTACKS)


def attack_class(name: str) -> type[Attack]:
    """The class registered as ``name``; a ValueError naming the valid ones otherwise."""
    _load_all()
    if name not in _ATTACKS:
        raise ValueError(f"unknown attack {name!r}; valid attacks: {', '.join(sorted(_ATTACKS))}")
    return _ATTACKS[name]


def attack_params(name: str) -> list[str]:
    """The keyword parameters ``create_attack(name, ...)`` accepts."""
    return [f.name for f in dataclasses.fields(attack_class(name).Config)]


def create_attack(name: str, params: Mapping[str, Any] | None = None, **kwargs: Any) -> Attack:
    """Build an attack by name: ``create_attack("fgsm", eps=0.01)``; ``params`` (as in
    ``Attack.to_spec()``) and keyword arguments are merged. Unknown names or parameters and
    out-of-range values raise a ValueError that names the valid choices."""
    cls = attack_class(name)
    return cls(from_dict(cls.Config, {**dict(params or {}), **kwargs}, what=f"attack {name!r}"))
