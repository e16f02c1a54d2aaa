"""``make_env``: the one-call way to get the driving environment (DESIGN §11)."""

from __future__ import annotations

import gymnasium

from robustdrive.sim import ENV_ID
from robustdrive.sim.sensors import SensorConfig


def make_env(suite: str = "smoke", route: str | int = 0, seed: int = 0, sensors: SensorConfig | dict | None = None,
             render_mode: str | None = None, **config) -> gymnasium.Env:
    """``gymnasium.make("robustdrive/Town-v0")`` on one route of a suite; ``sensors`` is what the
    policy needs rendered (``policy.sensors``), ``config`` any other env config key."""
    cfg = {"suite": suite, "route": route, "seed": seed, **config}
    if sensors is not None:
        cfg["sensors"] = sensors.to_dict() if isinstance(sensors, SensorConfig) else dict(sensors)
    return gymnasium.make(ENV_ID, config=cfg, render_mode=render_mode)
