"""The privileged expert behind the :class:`~robustdrive.models.driver.Driver` protocol: the
calibration row of every table.

It reads the world state, not the sensors, so it is not attackable and needs no rendering: its
``plan`` is empty and its controller drives with the env's own :class:`~robustdrive.sim.expert.Expert`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from robustdrive.models._registry import register_model
from robustdrive.models.controllers import Controller


class ExpertController(Controller):
    """The env's expert on the env's plan of this tick; the policy outputs are not read."""

    def __init__(self, env: Any):
        self.env = env

    def step(self, out: Mapping[str, np.ndarray], speed: float, lidar_bev: np.ndarray | None = None) -> np.ndarray:
        return self.env.expert.control(self.env.expert_plan)


class ExpertPolicy:
    """Drives with the env's own expert."""

    name = "expert"
    attackable = False
    sensors = None  # renders nothing

    def start(self, env: Any) -> Controller:
        return ExpertController(env)

    def preprocess(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        return {}

    def plan(self, feats: Mapping[str, Any]) -> dict[str, Any]:
        return {}


@register_model
def expert() -> ExpertPolicy:
    return ExpertPolicy()
