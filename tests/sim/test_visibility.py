"""Traffic-light colours and stop signs are visible in the default camera where braking starts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from robustdrive.sim.actors import LightState
from robustdrive.sim.env import _sensor_suite
from robustdrive.sim.routes import load_suite
from robustdrive.sim.sensors import SensorConfig
from robustdrive.sim.town import make_town
from robustdrive.sim.traffic import TrafficConfig
from robustdrive.sim.world import World

COLOURS = {LightState.RED: lambda p: (p[..., 0] > 200) & (p[..., 1] < 80) & (p[..., 2] < 80),
           LightState.GREEN: lambda p: (p[..., 1] > 200) & (p[..., 0] < 100) & (p[..., 2] < 130)}


@pytest.fixture(scope="module")
def world():
    route = load_suite("long").route(0)
    return World(make_town(route.town), route, TrafficConfig(n_vehicles=0, n_walkers=0), seed=0)


def _place_before(world, lane_id: int, distance_m: float) -> None:
    """Put the ego on ``lane_id``, ``distance_m`` before its end, aligned with the lane."""
    lane = world.town.lanes[lane_id]
    s = lane.length - distance_m
    world.ego.position = lane.position(s)
    world.ego.heading = float(np.interp(s, lane.s, np.unwrap(lane.headings)))


def _camera(world) -> np.ndarray:
    suite = _sensor_suite(world.town.name, json.dumps(SensorConfig().to_dict(), sort_keys=True))
    return suite.render_camera(world.ego.position, world.ego.heading, world.dynamic_render_boxes())[0]


@pytest.mark.parametrize("state", [LightState.RED, LightState.GREEN])
@pytest.mark.parametrize("distance_m", [25.0, 12.0])
def test_light_colour_visible_where_braking_starts(world, state, distance_m):
    road = next(a for a, control, _ in world.path.junction_passages() if control == "signal")
    light = world.town.lanes[road].light_id
    other = LightState.GREEN if state == LightState.RED else LightState.RED  # so only this light shows `state`
    world.signals.light_state = lambda light_id, t: state if light_id == light else other if light_id >= 0 else LightState.NONE
    try:
        _place_before(world, road, distance_m)
        rgb = _camera(world)
    finally:
        del world.signals.light_state
    assert COLOURS[state](rgb.astype(int)).sum() >= 3, f"{state.name} lamp not visible at {distance_m} m"


def test_stop_sign_visible_before_its_stop_line(world):
    road = next(a for a, control, _ in world.path.junction_passages() if control == "stop")
    for distance_m in (20.0, 10.0):
        _place_before(world, road, distance_m)
        rgb = _camera(world).astype(int)
        red = (rgb[..., 0] > 180) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)
        assert red.sum() >= 3, f"stop sign not visible {distance_m} m before the line"
