"""The report's scenes from the simulator: towns with their route polylines for the route maps,
and the example frames (:mod:`robustdrive.pipelines.frames`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from robustdrive.report.scenes import RouteLine, TownMap


class SimScenes:
    """:class:`~robustdrive.report.scenes.Scenes` drawn with the simulator and the model zoo."""

    def town_map(self, suite: str, route_ids: Sequence[str]) -> TownMap:
        from robustdrive.sim.routes import RoutePath, load_suite
        from robustdrive.sim.town import make_town

        routes = [load_suite(suite).route(rid) for rid in route_ids]
        town = make_town(routes[0].town)
        lines = {}
        for r in routes:
            if r.town == town.name:
                path = RoutePath(town, r)
                lines[r.id] = RouteLine(path.points, path.accum)
        g = town.ground
        return TownMap(g.rgb, tuple(g.origin_xy), g.resolution_m, lines)

    def example_frames(self, model: str, route: str, attacks: Sequence[Any], *, suite: str,
                       notes: list[str], weights_sha256: str | None = None) -> bytes:
        from robustdrive.pipelines.frames import example_frames

        return example_frames(model, route, attacks, suite=suite, notes=notes, weights_sha256=weights_sha256)
