"""The simulator: towns, actors, traffic, routes, expert, sensors, criteria and the gymnasium env.

Importing this package registers ``robustdrive/Town-v0`` with gymnasium. It imports no torch.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "robustdrive/Town-v0"


def _register_envs() -> None:
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="robustdrive.sim.env:TownEnv")


_register_envs()
