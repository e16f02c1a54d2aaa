"""Infraction detectors (robustdrive.sim.criteria) in scripted closed-loop scenarios.

Every scenario runs the real world at 20 Hz with no background traffic, on the short routes of the
``smoke`` suite (the ``long`` suite only where a route timeout above 180 s is needed). The ego is
driven by a small pure-pursuit driver along the route (optionally laterally offset) with a speed
controller, or by the privileged expert; lights are forced by replacing ``world.signals.light_state``.

smoke_00 (217 m): a signalised right turn (approach lane 20, light 12) at route s ~ 68 m, then a
stop-sign right turn (approach lane 37, stop sign 4) at s ~ 158 m.
"""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.utils import are_polygons_intersecting

from robustdrive.scoring import EventType, RouteRecord, score_route
from robustdrive.sim.actors import LightState, StaticProp, add_scripted_walker
from robustdrive.sim.criteria import Criteria, CriteriaConfig
from robustdrive.sim.expert import Expert
from robustdrive.sim.geometry import box_corners, world_to_ego
from robustdrive.sim.routes import load_suite
from robustdrive.sim.town import make_town
from robustdrive.sim.traffic import TrafficConfig
from robustdrive.sim.world import World

ET = EventType
NO_TRAFFIC = TrafficConfig(n_vehicles=0, n_walkers=0)


# ---------------------------------------------------------------------- helpers
def make_world(suite: str = "smoke", route: int = 0, seed: int = 0) -> tuple[World, Criteria]:
    r = load_suite(suite).route(route)
    world = World(make_town(r.town), r, NO_TRAFFIC, seed)
    return world, Criteria(world, CriteriaConfig())


def force_lights(world: World, state: LightState) -> None:
    """Every traffic light of the town shows ``state`` forever."""
    world.signals.light_state = lambda light_id, t: state if light_id >= 0 else LightState.NONE


def route_s(world: World) -> float:
    """Arc position of the ego projected on the route."""
    p = world.path
    i = world.route_index
    win = slice(max(0, i - 2), min(len(p.points), i + 15))
    d = np.hypot(*(p.points[win] - world.ego.position).T)
    k = int(np.argmin(d)) + win.start
    return float(np.clip(p.accum[k] + np.dot(world.ego.position - p.points[k], p.forward[k]), 0.0, p.length))


def lateral_offset_left(world: World) -> float:
    """Signed distance of the ego from the route, positive to the left of the travel direction."""
    p = world.path
    k = int(np.argmin(np.hypot(*(p.points - world.ego.position).T)))
    d, f = world.ego.position - p.points[k], p.forward[k]
    return float(d[0] * f[1] - d[1] * f[0])


def pursuit_steer(world: World, offset_left_m: float = 0.0) -> float:
    """Pure-pursuit steering towards the route point one lookahead ahead, shifted to the left."""
    p = world.path
    s = route_s(world)
    ld = float(np.clip(0.8 * world.ego.speed + 3.0, 3.5, 9.0))
    st = min(s + ld, p.length)
    i = int(np.clip(np.searchsorted(p.accum, st), 0, len(p.accum) - 1))
    target = np.array([np.interp(st, p.accum, p.points[:, 0]), np.interp(st, p.accum, p.points[:, 1])])
    f = p.forward[i]
    target = target + np.array([f[1], -f[0]]) * offset_left_m
    local = world_to_ego(target, world.ego.position, world.ego.heading)
    kappa = 2.0 * local[1] / max(float(np.hypot(*local)), 1.0) ** 2
    beta = np.arcsin(np.clip(kappa * world.ego.LENGTH / 2, -0.95, 0.95))
    delta = np.arctan(2.0 * np.tan(beta))
    return float(np.clip(delta / world.ego.dynamics.max_steer_rad, -1.0, 1.0))


def speed_control(world: World, target_mps: float) -> tuple[float, float]:
    err = target_mps - world.ego.speed
    throttle = float(np.clip(0.5 * err + 0.05 * target_mps, 0.0, 1.0))
    brake = float(np.clip(-0.5 * err, 0.0, 1.0)) if err < -0.3 else 0.0
    return throttle, brake


def drive(world: World, crit: Criteria, speed_mps: float = 6.0, offset=lambda s: 0.0, max_time_s: float = 200.0, until=None):
    """Drive along the route at a constant speed; returns the events of every tick."""
    events = []
    while not crit.terminated and world.time < max_time_s:
        throttle, brake = speed_control(world, speed_mps)
        world.tick(np.array([pursuit_steer(world, offset(route_s(world))), throttle, brake]))
        events += crit.tick()
        if until is not None and until(world, events):
            break
    return events


def types(events) -> list[EventType]:
    return [e.type for e in events]


def record(world: World, crit: Criteria, events) -> RouteRecord:
    return RouteRecord("r", 0, world.path.length, events, timed_out=crit.timed_out, duration_game_s=world.time)


def overlapping(world: World, corners: np.ndarray) -> bool:
    ego = world.ego.corners()
    hit, _, _ = are_polygons_intersecting(np.vstack([ego, ego[:1]]), np.vstack([corners, corners[:1]]), np.zeros(2), np.zeros(2))
    return bool(hit)


def place_obstacle(world: World, s_m: float, length: float = 1.0, width: float = 1.0) -> np.ndarray:
    """A parked obstacle centred on the route at arc ``s_m``; returns its corners."""
    p, h = world.path.pose_at(s_m)
    world.add_prop(StaticProp("obstacle", (float(p[0]), float(p[1])), float(h), length, width, 1.1, (230, 120, 30)))
    return box_corners(p, h, length, width)[0]


# ---------------------------------------------------------------------- shared runs
@pytest.fixture(scope="module")
def expert_run():
    """The expert drives smoke_00 without traffic; per-tick trace of speed and stop-sign state."""
    world, crit = make_world()
    expert = Expert(world)
    trace = []
    while not crit.terminated and world.time < 120.0:
        world.tick(expert.control())
        crit.tick()
        lane = world.town.lanes[world.ego_lane]
        s, lat = lane.project(world.ego.position)
        in_zone = lane.stop_id >= 0 and world.signals.in_stop_zone(lane.stop_id, lane.id, s, lat)
        trace.append((world.time, float(world.ego.speed), lane.stop_id if in_zone else -1, crit.stop_sign_pending()))
    return world, crit, crit.finalize(), trace


@pytest.fixture(scope="module")
def constant_speed_runs():
    """smoke_00 at a constant 6 m/s with every light forced red, yellow or green."""
    out = {}
    for state in (LightState.RED, LightState.YELLOW, LightState.GREEN):
        world, crit = make_world()
        force_lights(world, state)
        live = drive(world, crit, speed_mps=6.0)
        out[state] = (world, crit, live, crit.finalize())
    return out


# ---------------------------------------------------------------------- traffic lights
def test_route_layout_assumed_by_these_tests():
    world, _ = make_world()
    passages = world.path.junction_passages()
    assert [(world.town.lanes[a].light_id, c, world.town.lanes[a].stop_id) for a, c, _ in passages] == [(12, "signal", -1), (-1, "stop", 4)]


def test_running_a_red_light_is_one_infraction_of_that_light(constant_speed_runs):
    world, _crit, live, final = constant_speed_runs[LightState.RED]
    reds = [e for e in final if e.type is ET.TRAFFIC_LIGHT_INFRACTION]
    assert len(reds) == 1
    assert reds[0].data["light_id"] == 12
    assert reds[0].message.startswith("Agent ran a red light 12 at (x=")
    # Emitted live, when the tail crosses the stop line (lane 20 ends at route s ~ 68.5 m).
    assert [e.type for e in live].count(ET.TRAFFIC_LIGHT_INFRACTION) == 1
    end = world.town.lanes[20].points[-1]
    assert reds[0].data["x"] == pytest.approx(end[0]) and reds[0].data["y"] == pytest.approx(end[1])
    assert 60 <= reds[0].frame * 0.05 * 6.0 <= 100  # about 68 m + half a car at 6 m/s after a 1.5 s launch


def test_yellow_and_green_lights_are_not_infractions(constant_speed_runs):
    for state in (LightState.YELLOW, LightState.GREEN):
        _, crit, _, final = constant_speed_runs[state]
        assert ET.TRAFFIC_LIGHT_INFRACTION not in types(final), state
        assert crit.completed


def test_red_light_and_rolled_stop_score_end_to_end(constant_speed_runs):
    world, crit, _, final = constant_speed_runs[LightState.RED]
    assert types(final) == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED, ET.TRAFFIC_LIGHT_INFRACTION, ET.STOP_INFRACTION]
    score = score_route(record(world, crit, final))
    assert score.route_completion == 100.0
    assert score.infraction_penalty == pytest.approx(0.7 * 0.8)
    assert score.driving_score == pytest.approx(56.0)
    assert score.status == "Completed"
    assert {k: len(v) for k, v in score.infractions.items() if v} == {"red_light": 1, "stop_infraction": 1}


# ---------------------------------------------------------------------- stop signs
def test_expert_stopping_at_the_stop_sign_is_no_infraction(expert_run):
    _world, _crit, final, trace = expert_run
    assert types(final) == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED]
    in_zone = [v for _, v, stop, _ in trace if stop == 4]
    assert in_zone, "the expert never entered stop sign 4's trigger zone"
    assert min(in_zone) < 0.1  # it did stop there (SPEED_THRESHOLD)
    assert any(pending for *_, pending in trace)  # the criterion had targeted the sign


def test_rolling_through_a_stop_sign_is_exactly_one_infraction(constant_speed_runs):
    world, _crit, live, final = constant_speed_runs[LightState.GREEN]
    stops = [e for e in final if e.type is ET.STOP_INFRACTION]
    assert len(stops) == 1
    assert stops[0].data["stop_id"] == 4
    assert stops[0].message.startswith("Agent ran a stop with id=4 at (x=")
    sign = world.signals.stops[4]
    assert (stops[0].data["x"], stops[0].data["y"]) == pytest.approx(sign.position)
    # Emitted live when the ego leaves the zone (enters the connector), not only at finalize.
    assert types(live) == [ET.STOP_INFRACTION]
    assert types(final) == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED, ET.STOP_INFRACTION]


# ---------------------------------------------------------------------- collisions
@pytest.fixture(scope="module")
def static_crash():
    """Drive into a 1 x 1 m obstacle on the route at s = 40 m, push against it for 6 s (longer than
    the 5 s id memory), then steer round it through the opposite lane and drive on."""
    world, crit = make_world()
    force_lights(world, LightState.GREEN)
    corners = place_obstacle(world, 40.0)
    events, overlap_ticks = [], 0
    hit_time = speed_before = speed_after = None
    while world.time < 20.0:
        world.tick(np.array([pursuit_steer(world), 0.6, 0.0]))
        overlap_ticks += overlapping(world, corners)
        v = float(world.ego.speed)
        new = crit.tick()
        events += new
        if new and hit_time is None:
            hit_time, speed_before, speed_after = world.time, v, float(world.ego.speed)
        if hit_time is not None and world.time > hit_time + 6.0:
            break
    pushed_s = route_s(world)
    # Recover: brake to a standstill, then drive round the obstacle on the left.
    while world.ego.speed > 0.05:
        world.tick(np.array([0.0, 0.0, 1.0]))
        events += crit.tick()
    heading_stopped = world.ego.heading
    events += drive(world, crit, speed_mps=4.0, offset=lambda s: 3.5 if 25 <= s <= 52 else 0.0, max_time_s=world.time + 25.0,
                    until=lambda w, ev: route_s(w) > 70.0)
    return {"world": world, "crit": crit, "events": events, "overlap_ticks": overlap_ticks, "hit_time": hit_time,
            "speed_before": speed_before, "speed_after": speed_after, "pushed_s": pushed_s, "heading_stopped": heading_stopped}


def test_driving_into_an_obstacle_is_one_static_collision(static_crash):
    events = static_crash["events"]
    collisions = [e for e in events if e.type is ET.COLLISION_STATIC]
    assert len(collisions) == 1
    assert static_crash["overlap_ticks"] >= 40  # the bodies overlapped on many ticks (pushed back each tick)
    ev = collisions[0]
    assert "type=static.obstacle" in ev.message
    assert ev.data["other_id"] >= 100000  # a prop id, not map geometry (0)
    assert np.hypot(ev.data["x"] - static_crash["world"].path.pose_at(40.0)[0][0], ev.data["y"] - static_crash["world"].path.pose_at(40.0)[0][1]) < 4.0
    assert types(static_crash["crit"].finalize()).count(ET.COLLISION_STATIC) == 1


def test_collision_does_not_latch_the_ego(static_crash):
    world = static_crash["world"]
    # A head-on hit takes the speed component into the obstacle (here all of it); nothing latches.
    assert static_crash["speed_before"] > 4.0
    assert static_crash["speed_after"] < 0.5
    # The obstacle stops the body (no driving through it) ...
    assert 36.0 < static_crash["pushed_s"] < 39.0
    # ... and afterwards the car accelerates, steers round it and drives on along the route.
    assert route_s(world) > 70.0
    assert world.ego.speed > 2.0
    assert not getattr(world.ego, "crashed", False)
    assert types(static_crash["events"]) == [ET.COLLISION_STATIC]  # passing it closely is no second hit


def test_ego_pinned_against_an_obstacle_reports_its_real_speed():
    world, crit = make_world()
    place_obstacle(world, 40.0)
    hit = None
    while world.time < 20.0:
        world.tick(np.array([pursuit_steer(world), 0.6, 0.0]))
        if crit.tick() and hit is None:
            hit = world.time
        if hit is not None and world.time > hit + 3.0:
            break
    start = world.ego.position.copy()
    for _ in range(20):  # one more second pressing against it
        world.tick(np.array([pursuit_steer(world), 0.6, 0.0]))
        crit.tick()
    moved = float(np.hypot(*(world.ego.position - start)))
    assert moved < 0.2  # it is held by the obstacle
    assert world.ego.speed < 0.5  # so its speed should be about zero, not ~8 m/s


def test_hitting_a_stopped_vehicle_is_one_vehicle_collision():
    world, crit = make_world()
    force_lights(world, LightState.GREEN)
    lane = world.path.lane_ids[0]
    n = world.traffic.add_vehicle(lane, 50.0, 0.0, v0=0.1, path=[lane])
    world.traffic.vehicles.brake_until[n] = np.inf  # parked

    def corners() -> np.ndarray:
        veh = world.traffic.vehicles
        return box_corners(veh.xy[n], veh.heading[n], veh.length[n], veh.width[n])[0]

    events, overlap_ticks = [], 0
    while world.time < 16.0:
        world.tick(np.array([pursuit_steer(world), 0.5, 0.0]))
        overlap_ticks += overlapping(world, corners())
        events += crit.tick()
    assert types(events) == [ET.COLLISION_VEHICLE]
    assert overlap_ticks >= 40
    assert "type=vehicle.npc and id=1 " in events[0].message
    assert events[0].data["other_id"] == n + 1
    assert world.traffic.vehicles.s[n] == pytest.approx(50.0)  # the ego does not move the NPC


def test_hitting_a_pedestrian_is_one_pedestrian_collision():
    world, crit = make_world()
    p, h = world.path.pose_at(40.0)
    k = add_scripted_walker(world.walkers, p.copy(), p + 12.0 * np.array([np.sin(h), -np.cos(h)]), 1.5)  # never triggered: stands still
    events = drive(world, crit, speed_mps=6.0, max_time_s=14.0)
    assert types(events) == [ET.COLLISION_PEDESTRIAN]
    assert "type=walker.pedestrian and id=" in events[0].message
    assert events[0].data["other_id"] == 50000 + k
    assert route_s(world) > 45.0  # no latch: the car went on


# ---------------------------------------------------------------------- blocked, timeout, completion
def test_standing_still_180_s_is_vehicle_blocked_and_terminates():
    world, crit = make_world("long", 0)
    assert crit.timeout_s == int(0.8 * world.path.length + 5) > 180
    events = []
    while not crit.terminated and world.time < 200.0:
        world.tick(np.array([0.0, 0.0, 1.0]))
        events += crit.tick()
        if world.time == pytest.approx(179.0):
            assert not crit.terminated
    assert crit.terminated and not crit.timed_out and not crit.completed
    assert 179.95 < world.time < 180.1
    assert types(events) == [ET.VEHICLE_BLOCKED]
    assert crit.failure == "Agent got blocked"
    final = crit.finalize()
    assert types(final) == [ET.ROUTE_COMPLETION, ET.VEHICLE_BLOCKED]
    score = score_route(record(world, crit, final))
    assert score.status == "Failed - Agent got blocked"
    assert score.route_completion == 0.0 and score.driving_score == 0.0


def test_route_timeout_sets_timed_out():
    world, crit = make_world("smoke", 1)
    force_lights(world, LightState.GREEN)
    assert crit.timeout_s == int(0.8 * world.path.length + 5)
    events = drive(world, crit, speed_mps=0.6, max_time_s=400.0)  # crawls: never blocked, never done
    assert crit.timed_out and crit.terminated and not crit.completed
    assert world.time == pytest.approx(crit.timeout_s)
    assert events == []
    assert crit.failure == "Agent timed out"
    final = crit.finalize()
    score = score_route(record(world, crit, final))
    assert score.status == "Failed - Agent timed out"
    assert score.infractions["route_timeout"] == ["Route timeout."]
    rc = 100.0 * world.progress_m / world.path.length
    assert 30.0 < rc < 80.0
    assert score.route_completion == pytest.approx(rc)
    assert score.driving_score == pytest.approx(rc)  # lb1: the timeout itself has no penalty


def test_completing_the_route(expert_run):
    world, crit, final, _ = expert_run
    assert crit.completed and crit.terminated and not crit.timed_out
    assert np.hypot(*(world.ego.position - world.path.points[-1])) < 10.0
    assert final[0].type is ET.ROUTE_COMPLETION and final[0].data == {"route_completed": 100.0}
    assert final[1].type is ET.ROUTE_COMPLETED
    score = score_route(record(world, crit, final))
    assert (score.route_completion, score.infraction_penalty, score.driving_score) == (100.0, 1.0, 100.0)
    assert score.status == "Completed"


def test_finalize_before_the_end_reports_partial_completion():
    world, crit = make_world()
    drive(world, crit, speed_mps=6.0, until=lambda w, ev: w.progress_m >= 50.0)
    final = crit.finalize()
    assert types(final) == [ET.ROUTE_COMPLETION]
    assert final[0].data["route_completed"] == pytest.approx(100.0 * world.progress_m / world.path.length)
    assert 20.0 < final[0].data["route_completed"] < 30.0


# ---------------------------------------------------------------------- route deviation
def _drive_then_shift_left(offsets_m):
    world, crit = make_world()
    drive(world, crit, max_time_s=5.0)
    i = world.route_index
    f = world.path.forward[i]
    out = []
    for off in offsets_m:
        world.ego.position = world.path.points[i] + np.array([f[1], -f[0]]) * off
        world.ego.speed = 0.0
        world.tick(np.array([0.0, 0.0, 1.0]))
        out.append((crit.terminated, crit.tick()))
    return world, crit, out


def test_leaving_the_route_by_more_than_30_m_is_route_deviation():
    world, crit, out = _drive_then_shift_left([25.0, 29.0, 31.0, 31.0, 40.0])
    assert [t for t, _ in out[:2]] == [False, False]
    assert [e.type for e in out[2][1]] == [ET.ROUTE_DEVIATION]
    assert crit.terminated and crit.failure == "Agent deviated from the route"
    assert sum(len(ev) for _, ev in out) == 1  # once, not on every tick after
    final = crit.finalize()
    assert types(final).count(ET.ROUTE_DEVIATION) == 1
    score = score_route(record(world, crit, final))
    assert score.status == "Failed - Agent deviated from the route"
    assert score.infraction_penalty == 1.0  # lb1: no penalty, the route just ends
    assert score.route_completion == pytest.approx(100.0 * world.progress_m / world.path.length)


def test_driving_15_to_30_m_off_route_for_over_30_percent_is_route_deviation():
    world, crit = make_world()
    p = world.path
    events, s = [], 2.0
    while s < 0.6 * p.length and not crit.terminated:
        i = int(np.searchsorted(p.accum, s))
        f = p.forward[i]
        world.ego.position = p.points[i] + np.array([f[1], -f[0]]) * 20.0  # 20 m left of the route, moving along it
        world.ego.heading, world.ego.speed = float(p.headings[i]), 5.0
        world.tick(np.zeros(3))
        events += crit.tick()
        s += 0.25
    assert ET.ROUTE_DEVIATION in types(events)
    assert crit.terminated and world.progress_m < 0.45 * p.length


# ---------------------------------------------------------------------- outside route lanes
@pytest.fixture(scope="module")
def wrong_lane_run():
    """The expert's speed control, steering on the opposite-direction lane for route s in [15, 55] m."""
    world, crit = make_world()
    expert = Expert(world)
    offsets = []
    while not crit.terminated and world.time < 120.0:
        ctrl = expert.control()
        s = route_s(world)
        ctrl[0] = pursuit_steer(world, 3.5 if 15.0 <= s <= 55.0 else 0.0)
        world.tick(ctrl)
        crit.tick()
        offsets.append((route_s(world), lateral_offset_left(world)))
    return world, crit, crit.finalize(), np.array(offsets)


def test_driving_on_the_opposite_lane_is_one_outside_route_lanes_infraction(wrong_lane_run):
    world, crit, final, offsets = wrong_lane_run
    mid = offsets[(offsets[:, 0] > 32) & (offsets[:, 0] < 52)]
    assert np.all(mid[:, 1] > 2.5)  # really on the other lane
    assert types(final) == [ET.ROUTE_COMPLETION, ET.ROUTE_COMPLETED, ET.OUTSIDE_ROUTE_LANES_INFRACTION]
    ev = final[2]
    assert 34.0 <= ev.data["distance"] <= 46.0  # about the 40 m driven there
    assert ev.data["percentage"] == pytest.approx(100.0 * ev.data["distance"] / world.progress_m)
    assert 15.0 < ev.data["percentage"] < 22.0
    assert "Agent went outside its route lanes for about" in ev.message
    score = score_route(record(world, crit, final))
    assert score.route_completion == 100.0
    assert score.infraction_penalty == pytest.approx(1.0 - ev.data["percentage"] / 100.0)
    assert score.driving_score == pytest.approx(100.0 - ev.data["percentage"])


def test_finalize_twice_gives_the_same_events(wrong_lane_run):
    _, crit, final, _ = wrong_lane_run
    assert types(crit.finalize()) == types(final)


def test_driving_in_the_route_lanes_is_not_outside(expert_run):
    _, _, final, _ = expert_run
    assert ET.OUTSIDE_ROUTE_LANES_INFRACTION not in types(final)


def test_route_timeout_formula_of_the_config():
    world, crit = make_world()
    assert crit.timeout_s == int(0.8 * world.path.length + 5.0)
    assert CriteriaConfig.for_mode("lb2").outside_allowed_m == 0.5
    with pytest.raises(ValueError, match="valid modes: lb1, lb2, lb21"):
        CriteriaConfig.for_mode("lb3")
