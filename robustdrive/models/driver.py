"""The :class:`Driver` protocol: what the closed-loop rollout drives, learned policy or expert alike.

A driver turns a batch of observations into outputs (``preprocess`` then ``plan``), and each
episode's :class:`~robustdrive.models.controllers.Controller` (from ``start(env)``) turns its row of
outputs into a control. The expert implements it too: its ``plan`` is empty and its controller
reads the simulator's own plan, which is why it is not ``attackable``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from robustdrive.models.controllers import Controller
from robustdrive.sim.sensors import SensorConfig


@runtime_checkable
class Driver(Protocol):
    """A driving agent the rollout can batch over episodes."""

    name: str
    attackable: bool  # it reads the camera, so a camera attack can perturb its input
    sensors: SensorConfig | None  # what the env must render for it; None: nothing (privileged)

    def start(self, env: Any) -> Controller:
        """Begin an episode in ``env``: check its sensors, and return a fresh controller."""

    def preprocess(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """A batch of observations (a leading B on every key) -> the features ``plan`` reads."""

    def plan(self, feats: Mapping[str, Any]) -> dict[str, Any]:
        """Features -> outputs with a batch dim, without a graph."""
