"""The privileged expert (robustdrive.sim.expert): its waypoint labels, stopping for red lights and
pedestrians, and recovering from injected steering noise. Runs on smoke_00 without traffic
(a signalised right turn at s ~ 68 m, a stop-sign right turn at s ~ 158 m)."""

from __future__ import annotations

import numpy as np
import pytest

from robustdrive.scoring import EventType
from robustdrive.sim.actors import LightState, add_scripted_walker
from robustdrive.sim.criteria import Criteria, CriteriaConfig
from robustdrive.sim.expert import Expert, ExpertConfig
from robustdrive.sim.geometry import ego_to_world
from robustdrive.sim.routes import load_suite
from robustdrive.sim.town import make_town
from robustdrive.sim.traffic import TrafficConfig
from robustdrive.sim.world import World

ET = EventType


def make_world(route: int = 0, seed: int = 0) -> tuple[World, Criteria]:
    r = load_suite("smoke").route(route)
    world = World(make_town(r.town), r, TrafficConfig(n_vehicles=0, n_walkers=0), seed)
    return world, Criteria(world, CriteriaConfig())


def run(world: World, crit: Criteria, expert: Expert, until_s: float, trace=None):
    """Let the expert drive until ``until_s`` of sim time (or the route ends); returns new events."""
    events = []
    plan = None
    while not crit.terminated and world.time < until_s - 1e-9:
        plan = expert.plan()
        world.tick(expert.control(plan))
        events += crit.tick()
        if trace is not None:
            trace.append((world.time, float(world.ego.speed), plan.reason, lateral_left(world)))
    return events, plan


def lateral_left(world: World) -> tuple[float, bool]:
    """(signed distance of the ego from the route, positive left; whether a junction is within 15 m)."""
    p = world.path
    k = int(np.argmin(np.hypot(*(p.points - world.ego.position).T)))
    d, f = world.ego.position - p.points[k], p.forward[k]
    return float(d[0] * f[1] - d[1] * f[0]), bool(p.is_junction[max(0, k - 15): k + 15].any())


def distance_to_route(world: World, xy: np.ndarray) -> np.ndarray:
    p = world.path.points
    return np.min(np.hypot(xy[:, None, 0] - p[None, :, 0], xy[:, None, 1] - p[None, :, 1]), axis=1)


# ---------------------------------------------------------------------- labels
def test_waypoints_when_cruising():
    world, crit = make_world()
    expert = Expert(world)
    plan = expert.plan()
    while not (plan.reason == "cruise" and world.ego.speed > 5.8) and world.time < 30.0:
        world.tick(expert.control(plan))
        crit.tick()
        plan = expert.plan()
    assert plan.reason == "cruise"
    assert world.ego.speed == pytest.approx(ExpertConfig().target_speed_mps, abs=0.3)
    wp = plan.waypoints
    assert wp.shape == (4, 2) and wp.dtype == np.float32
    assert np.all(wp[:, 0] > 0) and np.all(np.diff(wp[:, 0]) > 0)  # forward, increasing
    assert np.all(np.abs(wp[:, 1]) < 0.5)  # straight ahead on a straight road
    # 0.5 s spacing at ~6 m/s; the desired speed of Eq. (8) is the cruise speed.
    assert np.allclose(np.diff(wp[:, 0]), 0.5 * world.ego.speed, rtol=0.1)
    assert np.hypot(*(wp[1] - wp[0])) / 0.5 == pytest.approx(world.ego.speed, rel=0.1)
    # The labels lie on the route.
    assert np.all(distance_to_route(world, ego_to_world(wp, world.ego.position, world.ego.heading)) < 0.6)


def test_waypoints_at_standstill_ahead_of_a_start():
    world, _ = make_world()
    plan = Expert(world).plan()
    wp = plan.waypoints
    assert wp.shape == (4, 2) and wp.dtype == np.float32
    assert np.all(np.diff(wp[:, 0]) >= 0) and wp[0, 0] < 1.0  # accelerating from rest


# ---------------------------------------------------------------------- red light
@pytest.fixture(scope="module")
def red_light_run():
    """All lights red for 30 s, then back to their real plan."""
    world, crit = make_world()
    world.signals.light_state = lambda light_id, t: LightState.RED if light_id >= 0 else LightState.NONE
    expert = Expert(world)
    trace = []
    events, plan = run(world, crit, expert, 30.0, trace)
    lane = world.town.lanes[world.path.lane_ids[0]]
    s, _ = lane.project(world.ego.position)
    front_to_line = lane.length - s - world.ego.LENGTH / 2
    state = {"speed": float(world.ego.speed), "reason": plan.reason, "front_to_line": front_to_line, "lane": world.ego_lane,
                 "light": world.light_for_ego(), "events": list(events), "trace": trace}
    del world.signals.light_state  # the real phase plan again
    state["after"], _ = run(world, crit, expert, 200.0)
    state["completed"] = crit.completed
    state["final"] = crit.finalize()
    return state


def test_expert_stops_before_a_red_light(red_light_run):
    r = red_light_run
    assert r["speed"] < 0.05
    assert r["reason"] == "light"
    assert r["lane"] == 20  # still on the approach lane
    assert 0.0 < r["front_to_line"] < 5.0  # close to, but not over, the stop line
    assert r["light"][0] == LightState.RED
    assert r["events"] == []
    stopped_for = [t for t, v, _, _ in r["trace"] if v < 0.05]
    assert stopped_for and stopped_for[-1] - stopped_for[0] > 10.0  # waited, did not creep on


def test_expert_goes_on_green_and_finishes_cleanly(red_light_run):
    r = red_light_run
    assert r["completed"]
    assert ET.TRAFFIC_LIGHT_INFRACTION not in [e.type for e in r["final"]]
    assert [e.type for e in r["final"]] == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED]


# ---------------------------------------------------------------------- pedestrian
def test_expert_stops_for_a_pedestrian_on_its_path():
    world, crit = make_world()
    p, h = world.path.pose_at(45.0)
    left = np.array([np.sin(h), -np.cos(h)])
    k = add_scripted_walker(world.walkers, p.copy(), p + left * 12.0, 1.5)  # not triggered: stands on the route
    expert = Expert(world)
    trace = []
    events, plan = run(world, crit, expert, 20.0, trace)
    gap = np.hypot(*(world.walkers.xy[k] - world.ego.position)) - world.ego.LENGTH / 2
    assert world.ego.speed < 0.05
    assert plan.reason == "pedestrian"
    assert 0.5 < gap < 8.0
    assert events == []
    assert max(v for _, v, _, _ in trace) > 4.0  # it had been driving towards it
    # The pedestrian walks off the road to the left: the expert drives on and completes the route cleanly.
    world.walkers.moving[k] = True
    events, _ = run(world, crit, expert, 200.0)
    assert crit.completed
    assert [e.type for e in crit.finalize()] == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED]


# ---------------------------------------------------------------------- noise and recovery
@pytest.fixture(scope="module")
def noise_runs():
    out = {}
    for noise in (0.0, 0.3):
        world, crit = make_world()
        expert = Expert(world, ExpertConfig(steer_noise=noise), np.random.default_rng(0))
        trace = []
        run(world, crit, expert, 200.0, trace)
        lat = np.array([lateral for *_, (lateral, near_junction) in trace if not near_junction])
        out[noise] = {"world": world, "crit": crit, "final": crit.finalize(), "max_lat": float(np.abs(lat).max())}
    return out


def test_steering_noise_makes_the_expert_deviate(noise_runs):
    clean, noisy = noise_runs[0.0]["max_lat"], noise_runs[0.3]["max_lat"]
    assert clean < 0.3  # the clean expert tracks straight roads closely
    assert noisy > clean + 0.15 and noisy > 0.35


def test_noisy_expert_recovers_and_completes_without_infractions(noise_runs):
    r = noise_runs[0.3]
    assert r["crit"].completed
    assert [e.type for e in r["final"]] == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED]


def test_noise_is_off_by_default_and_deterministic_in_the_rng():
    world, _ = make_world()
    assert Expert(world)._noise() == 0.0
    values = []
    for _ in range(2):
        world, crit = make_world()
        expert = Expert(world, ExpertConfig(steer_noise=0.3), np.random.default_rng(5))
        controls = []
        while world.time < 20.0:
            c = expert.control()
            controls.append(c)
            world.tick(c)
            crit.tick()
        values.append(np.array(controls))
    assert np.array_equal(values[0], values[1])
