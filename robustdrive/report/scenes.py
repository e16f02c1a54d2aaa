"""What a report draws but cannot read from run directories: the towns its routes run through and
frames of the simulator. The report declares what it needs (:class:`Scenes`); the pipelines layer
provides it (:class:`robustdrive.pipelines.scenes.SimScenes`), so the report itself never builds a
town, loads a model or drives an episode."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

DEFAULT_ATTACKS = ({"name": "fgsm", "params": {"eps": 0.01}}, {"name": "dot", "params": {"preset": "pcsg"}})
"""The attacks of the example-frame figure when the runs hold none of their kind."""


class ExampleFramesUnavailable(RuntimeError):
    """The example frames cannot be made (no attacks module, no such model, ...)."""


@dataclass(frozen=True)
class RouteLine:
    """A route's polyline in the world frame with the arc position of each point."""

    points: np.ndarray  # (N, 2) m
    accum: np.ndarray  # (N,) arc position of each point from the start, m

    @property
    def length(self) -> float:
        return float(self.accum[-1])

    def point_at(self, s: float) -> np.ndarray:
        """The first route point at or beyond arc position ``s`` (clamped to the route)."""
        return self.points[int(np.clip(np.searchsorted(self.accum, s), 0, len(self.accum) - 1))]


@dataclass(frozen=True)
class TownMap:
    """A town's ground raster and the polylines of some of its routes (what a route map draws)."""

    rgb: np.ndarray  # (H, W, 3) uint8 top-down ground
    origin_xy: tuple[float, float]  # world position of the raster's first pixel corner, m
    resolution_m: float  # metres per raster pixel
    routes: dict[str, RouteLine]  # route id -> its line (routes of this town only)


class Scenes(Protocol):
    """The towns and frames a report shows."""

    def town_map(self, suite: str, route_ids: Sequence[str]) -> TownMap:
        """The town of the first of ``route_ids`` (routes of ``suite``) with those of its routes."""

    def example_frames(self, model: str, route: str, attacks: Sequence[Any], *, suite: str,
                       notes: list[str], weights_sha256: str | None = None) -> bytes:
        """PNG of ``model`` on one frame of ``route``, clean and under each attack; raises
        :class:`ExampleFramesUnavailable` when nothing can be shown (notes say why a column is
        empty), or when ``weights_sha256`` (the weights the runs drove) is not the checkpoint found."""
