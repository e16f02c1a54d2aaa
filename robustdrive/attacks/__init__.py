"""Camera attacks (DESIGN §7): one attack family a file, created by name.

``list_attacks()`` names them; ``create_attack("fgsm", eps=0.01)`` builds one. Gradient attacks
(``fgsm``, ``rfgsm``, ``pgd``) take their objective from :mod:`robustdrive.attacks.losses`; ``dot``
is the optimised translucent lens sticker and ``random_dots`` its control; ``noise`` is the
random-sign control; ``gaussian_noise``, ``blur``, ``brightness``, ``contrast`` and ``fog`` are
natural corruptions at a severity.
"""

from __future__ import annotations

from robustdrive.attacks._registry import attack_class, attack_params, create_attack, list_attacks, register_attack
from robustdrive.attacks.base import Attack, AttackResult, AttackState
from robustdrive.attacks.losses import LOSSES, WaypointLoss

__all__ = ["LOSSES", "Attack", "AttackResult", "AttackState", "WaypointLoss", "attack_class", "attack_params", "create_attack",
           "list_attacks", "register_attack"]
