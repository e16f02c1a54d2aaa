"""The privileged expert behind the policy interface: the calibration row of every table.

It reads the world state, not the sensors, so it is not attackable and needs no rendering.
"""

from __future__ import annotations

import numpy as np

from robustdrive.models._registry import register_model


class ExpertPolicy:
    """Drives with the env's own :class:`~robustdrive.sim.expert.Expert`."""

    name = "expert"
    privileged = True
    needs_sensors = False

    def reset(self, env) -> None:
        self.env = env

    def act(self, obs: dict, info: dict) -> np.ndarray:
        return self.env.expert.control(self.env.expert_plan)


@register_model
def expert() -> ExpertPolicy:
    return ExpertPolicy()
