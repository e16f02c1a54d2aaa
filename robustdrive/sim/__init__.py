"""The simulator: towns, actors, traffic, routes, expert, sensors, criteria and the gymnasium env.

Importing this package (or ``robustdrive``) registers ``robustdrive/Town-v0`` with gymnasium; a
script that has not imported it asks for ``"robustdrive:robustdrive/Town-v0"``, which gymnasium
imports first (gymnasium 1.x loads no plugin entry points). The spec has no ``max_episode_steps``:
the env truncates itself at the route timeout (robustdrive.sim.env). It imports no torch.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "robustdrive/Town-v0"


def _register_envs() -> None:
    """Register the env once (a re-import in the same process keeps the first registration)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="robustdrive.sim.env:TownEnv")


_register_envs()
