"""Scenario triggers on real routes."""

from __future__ import annotations

import numpy as np

from robustdrive.sim.routes import load_suite
from robustdrive.sim.town import make_town
from robustdrive.sim.traffic import TrafficConfig
from robustdrive.sim.world import World


def test_scenario_at_the_very_end_of_a_route_sets_up():
    """train_07's obstacle sits at s = 520 m of a 520 m route: placement clamps to the last point."""
    route = load_suite("train").route("train_07")
    world = World(make_town(route.town), route, TrafficConfig(n_vehicles=0, n_walkers=0), seed=0)
    obstacle = [p for p in world.scripted_props if p.kind == "obstacle"]
    assert len(obstacle) == 1
    assert np.hypot(*(np.array(obstacle[0].xy) - world.path.points[-1])) < 4.0
