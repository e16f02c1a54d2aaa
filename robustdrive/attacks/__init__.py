"""Camera attacks (DESIGN §7): one attack family a file, created by name.

``list_attacks()`` names them; ``create_attack("fgsm", eps=0.01)`` builds one. Gradient attacks
(``fgsm``, ``rfgsm``, ``pgd``) take their objective from :mod:`robustdrive.attacks.losses`; ``dot``
is the optimised translucent lens sticker and ``random_dots`` its control; ``noise`` is the
random-sign control; ``gaussian_noise``, ``blur``, ``brightness``, ``contrast`` and ``fog`` are
natural corruptions at a severity. :mod:`robustdrive.attacks.catalog` describes them all without
importing torch (the command line's ``--method`` flags), so the names below load on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {  # public name -> the module that defines it
    "attack_class": "_registry", "attack_params": "_registry", "create_attack": "_registry", "list_attacks": "_registry",
    "register_attack": "_registry", "Attack": "base", "AttackResult": "base", "AttackState": "base", "LOSSES": "losses",
    "WaypointLoss": "losses",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """The public names above, imported (with torch) when first used."""
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"robustdrive.attacks.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'robustdrive.attacks' has no attribute {name!r}")
