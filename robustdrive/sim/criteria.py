"""Infraction detectors that emit CARLA leaderboard events (scenario_runner's atomic criteria).

Thresholds are leaderboard 1.0's (``reference/sim_metrics.md`` §1.6 and spec (b)); the 2.0 values
are used with ``mode="lb2"``. Every criterion runs each physics tick on simulation time. The final
event list is grouped in the order the leaderboard's route scenario lists its criteria
(completion, outside lanes, collisions, red lights, stops, deviation, blocked), which is the order
the leaderboard's scorer multiplies penalties in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.utils import are_polygons_intersecting

from robustdrive.scoring import Event, EventType
from robustdrive.sim.actors import LightState
from robustdrive.sim.geometry import box_corners

_ORDER = ("completion", "outside", "collision", "red_light", "stop", "deviation", "blocked")


@dataclass(frozen=True)
class CriteriaConfig:
    """Criterion thresholds (leaderboard 1.0 defaults)."""

    mode: str = "lb1"
    collision_id_memory_s: float = 5.0  # MAX_ID_TIME
    collision_min_area_m: float = 3.0  # MIN_AREA_OF_COLLISION (lb2: single point, 5 m)
    collision_max_area_m: float = 5.0  # MAX_AREA_OF_COLLISION
    red_light_distance_m: float = 15.0  # DISTANCE_LIGHT
    stop_line_half_width: float = 0.4  # x lane width (lb2: 0.6)
    stop_proximity_m: float = 50.0  # PROXIMITY_THRESHOLD
    stop_speed_mps: float = 0.1  # SPEED_THRESHOLD
    stop_lookahead_m: float = 20.0  # 20 lane waypoints, 1 m apart
    outside_allowed_m: float = 1.3  # ALLOWED_OUT_DISTANCE (lb2: 0.5)
    wrong_lane_angle_deg: float = 120.0  # MAX_ALLOWED_VEHICLE_ANGLE
    deviation_m: float = 30.0  # InRouteTest offroad_max
    off_route_m: float = 15.0  # InRouteTest offroad_min: farther than this counts as off-route driving
    off_route_fraction: float = 0.3  # InRouteTest max_route_percentage of the route length
    blocked_speed_mps: float = 0.1
    blocked_time_s: float = 180.0
    timeout_s_per_m: float = 0.8  # route timeout = int(0.8 s/m * length + 5 s)
    timeout_base_s: float = 5.0
    completion_distance_m: float = 10.0  # RouteCompletionTest: ego this close to the last point
    completion_percent: float = 99.0

    @classmethod
    def for_mode(cls, mode: str) -> CriteriaConfig:
        if mode not in ("lb1", "lb2", "lb21"):
            raise ValueError(f"unknown scoring mode {mode!r}; valid modes: lb1, lb2, lb21")
        if mode == "lb1":
            return cls()
        return cls(mode=mode, collision_min_area_m=5.0, stop_line_half_width=0.6, outside_allowed_m=0.5)


def _fmt(xy: np.ndarray) -> str:
    return f"(x={xy[0]:.1f}, y={xy[1]:.1f}, z=0.0)"


def _segments_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    return orient(p1, p2, q1) != orient(p1, p2, q2) and orient(q1, q2, p1) != orient(q1, q2, p2)


@dataclass
class _StopState:
    target: int = -1
    affected: bool = False
    completed: bool = False


@dataclass
class Criteria:
    """All criteria of one route; call :meth:`tick` after every world tick."""

    world: object
    cfg: CriteriaConfig = field(default_factory=CriteriaConfig)

    def __post_init__(self) -> None:
        self.events: dict[str, list[Event]] = {k: [] for k in _ORDER}
        self.route_length = self.world.path.length
        self.timeout_s = int(self.cfg.timeout_s_per_m * self.route_length + self.cfg.timeout_base_s)
        self.completed = False
        self.terminated = False
        self.timed_out = False
        self.failure = ""
        self._blocked_s = 0.0
        self._last_ids: dict[int, float] = {}
        self._collision_points: list[np.ndarray] = []
        self._last_red_light = -1
        self._stop = _StopState()
        self._wrong_m = 0.0
        self._last_index = 0
        self._last_position = self.world.ego.position.copy()
        self._off_route_m = 0.0
        self._final: list[Event] | None = None
        self.stats = {"red_light_stops": 0, "stop_sign_stops": 0}  # how often the ego halted for each
        self._halted = False
        self.new_events: list[Event] = []

    # ------------------------------------------------------------------ per tick
    def tick(self) -> list[Event]:
        """Run every criterion once; returns the events emitted this tick."""
        self.new_events = []
        w = self.world
        self._route_completion()
        self._outside_route_lanes()
        self._collisions()
        self._red_light()
        self._stop_sign()
        self._in_route()
        self._blocked()
        self._count_halts()
        if not self.terminated and w.time >= self.timeout_s:
            self.timed_out = True
            self.terminated = True
            self.failure = "Agent timed out"
        return self.new_events

    def _emit(self, group: str, event: Event) -> None:
        self.events[group].append(event)
        self.new_events.append(event)

    def stop_sign_pending(self) -> bool:
        """The ego is inside a stop sign's zone and has not stopped yet (privileged ``stop_sign``)."""
        return self._stop.target >= 0 and self._stop.affected and not self._stop.completed

    def route_completion_percent(self) -> float:
        return 100.0 * self.world.progress_m / max(self.route_length, 1e-6)

    def _route_completion(self) -> None:
        w = self.world
        rc = self.route_completion_percent()
        if rc > self.cfg.completion_percent and np.hypot(*(w.ego.position - w.path.points[-1])) < self.cfg.completion_distance_m:
            self.completed = True
            self.terminated = True

    def _outside_route_lanes(self) -> None:
        w = self.world
        advanced = w.path.accum[w.route_index] - w.path.accum[self._last_index]
        self._last_index = w.route_index
        if advanced <= 0:
            return
        index = w.town.index
        i, dist, _ = index.nearest(w.ego.position)
        outside = i < 0 or dist > index.width_of[i] / 2 + self.cfg.outside_allowed_m
        wrong = False
        if not outside and w.town.lanes[int(index.lane_of[i])].kind != "connector":
            dh = abs((index.headings[i] - w.ego.heading + np.pi) % (2 * np.pi) - np.pi)
            wrong = np.degrees(dh) > self.cfg.wrong_lane_angle_deg
        if outside or wrong:
            self._wrong_m += float(advanced)

    def _collisions(self) -> None:
        w = self.world
        ego = w.ego
        ego_poly = ego.corners()
        ego_poly_closed = np.vstack([ego_poly, ego_poly[:1]])
        t = w.time
        self._collision_points = [p for p in self._collision_points if np.hypot(*(ego.position - p)) <= self.cfg.collision_max_area_m]
        reach = ego.LENGTH / 2 + 1.0
        candidates: list[tuple[str, int, np.ndarray, str]] = []
        veh = w.traffic.vehicles
        if len(veh):
            near = np.where(np.hypot(*(veh.xy - ego.position).T) < reach + veh.length / 2)[0]
            corners = box_corners(veh.xy[near], veh.heading[near], veh.length[near], veh.width[near]) if len(near) else []
            for n, c in zip(near, corners):
                candidates.append(("vehicle", int(n) + 1, c, "vehicle.npc"))
        walkers = w.walkers
        near = np.where(np.hypot(*(walkers.xy - ego.position).T) < reach + 0.5)[0]
        for n, c in zip(near, walkers.corners()[near] if len(near) else []):
            candidates.append(("pedestrian", 50000 + int(n), c, "walker.pedestrian"))
        st = w.static_obstacles()
        if len(st["xy"]):
            near = np.where(np.hypot(*(st["xy"] - ego.position).T) < reach + np.hypot(st["length"], st["width"]) / 2)[0]
            for n in near:
                c = box_corners(st["xy"][n], st["yaw"][n], st["length"][n], st["width"][n])[0]
                candidates.append(("static", int(st["id"][n]), c, f"static.{st['kind'][n]}"))
        for kind, oid, corners, type_id in candidates:
            hit, _, mtv = are_polygons_intersecting(ego_poly_closed, np.vstack([corners, corners[:1]]), np.zeros(2), np.zeros(2))
            if not hit:
                continue
            if kind != "pedestrian" and mtv is not None and np.linalg.norm(mtv) > 0:
                # Pushed out of the other body, keeping only the velocity component along its
                # surface (the car slides along it; nothing latches).
                ego.position = ego.position + mtv
                normal = mtv / np.linalg.norm(mtv)
                course = ego.heading + float(np.arctan(0.5 * np.tan(ego.action["steering"])))
                into = float(np.dot(normal, [np.cos(course), np.sin(course)]))
                if into < 0:
                    ego.speed *= float(np.sqrt(max(0.0, 1.0 - into * into)))
            if oid != 0 and oid in self._last_ids and t - self._last_ids[oid] < self.cfg.collision_id_memory_s:
                self._last_ids[oid] = t
                continue
            if any(np.hypot(*(ego.position - p)) < self.cfg.collision_min_area_m for p in self._collision_points):
                continue
            if self.cfg.mode != "lb1" and ego.speed < 0.1:
                continue
            if oid != 0:
                self._last_ids[oid] = t
            self._collision_points.append(ego.position.copy())
            etype = {"vehicle": EventType.COLLISION_VEHICLE, "pedestrian": EventType.COLLISION_PEDESTRIAN, "static": EventType.COLLISION_STATIC}[kind]
            msg = f"Agent collided against object with type={type_id} and id={oid} at {_fmt(ego.position)}"
            self._emit("collision", Event(etype, msg, {"x": float(ego.position[0]), "y": float(ego.position[1]), "other_id": oid}, w.frame))

    def _red_light(self) -> None:
        w = self.world
        ego = w.ego
        h = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        half = ego.LENGTH / 2
        tail_near = ego.position - h * 0.8 * half
        tail_far = ego.position - h * (half + 1.0)
        i, _, _ = w.town.index.nearest(tail_far, ego.heading)
        if i < 0:
            return
        lane = w.town.lanes[int(w.town.index.lane_of[i])]
        if lane.light_id < 0 or lane.light_id == self._last_red_light:
            return
        if w.signals.light_state(lane.light_id, w.time) != LightState.RED:
            return
        if np.dot(h, [np.cos(lane.headings[-1]), np.sin(lane.headings[-1])]) <= 0:
            return
        end = lane.points[-1]
        if np.hypot(*(ego.position - end)) > self.cfg.red_light_distance_m:
            return
        side = np.array([-np.sin(lane.headings[-1]), np.cos(lane.headings[-1])]) * self.cfg.stop_line_half_width * lane.width
        if _segments_intersect(tail_near, tail_far, end - side, end + side):
            self._last_red_light = lane.light_id
            msg = f"Agent ran a red light {lane.light_id} at {_fmt(end)}"
            info = {"x": float(end[0]), "y": float(end[1]), "light_id": lane.light_id}
            self._emit("red_light", Event(EventType.TRAFFIC_LIGHT_INFRACTION, msg, info, w.frame))

    def _stop_sign(self) -> None:
        w = self.world
        ego = w.ego
        st = self._stop
        lane = w.town.lanes[w.ego_lane]
        s, lat = lane.project(ego.position)
        heading_ok = np.cos(ego.heading - lane.headings[min(int(s / 0.5), len(lane.headings) - 1)]) > 0
        target = -1
        if lane.stop_id >= 0 and heading_ok:
            sign = w.signals.stops[lane.stop_id]
            near = np.hypot(*(ego.position - np.array(sign.position))) < self.cfg.stop_proximity_m
            if near and s + self.cfg.stop_lookahead_m >= lane.length - sign.zone_m:
                target = lane.stop_id
        if st.target >= 0 and target != st.target:
            if st.affected and not st.completed:
                sign = w.signals.stops[st.target]
                msg = f"Agent ran a stop with id={st.target} at {_fmt(np.array(sign.position))}"
                self._emit("stop", Event(EventType.STOP_INFRACTION, msg, {"x": sign.position[0], "y": sign.position[1], "stop_id": st.target}, w.frame))
            self._stop = st = _StopState()
        if target >= 0:
            st.target = target
            if ego.speed < self.cfg.stop_speed_mps:
                st.completed = True
            if w.signals.in_stop_zone(target, lane.id, s, lat):
                st.affected = True

    def _in_route(self) -> None:
        w = self.world
        i = w.route_index
        d = np.hypot(*(w.path.points[i : i + 6] - w.ego.position).T).min()
        moved = float(np.hypot(*(w.ego.position - self._last_position)))
        self._last_position = w.ego.position.copy()
        if d > self.cfg.off_route_m:
            self._off_route_m += moved
        far = self._off_route_m > self.cfg.off_route_fraction * self.route_length
        if (d > self.cfg.deviation_m or far) and not self.terminated:
            self.terminated = True
            self.failure = "Agent deviated from the route"
            msg = f"Agent deviated from the route at {_fmt(w.ego.position)}"
            info = {"x": float(w.ego.position[0]), "y": float(w.ego.position[1])}
            self._emit("deviation", Event(EventType.ROUTE_DEVIATION, msg, info, w.frame))

    def _count_halts(self) -> None:
        """Count standstills before a red light or in a stop sign's zone (not an infraction: it
        shows that the lights and signs mattered on the route)."""
        w = self.world
        halted = w.ego.speed < self.cfg.stop_speed_mps
        if halted and not self._halted:
            state, distance, _ = w.light_for_ego()
            if state == LightState.RED and distance < 12.0:
                self.stats["red_light_stops"] += 1
            elif self._stop.target >= 0:
                self.stats["stop_sign_stops"] += 1
        self._halted = halted

    def _blocked(self) -> None:
        w = self.world
        self._blocked_s = self._blocked_s + w.dt if w.ego.speed < self.cfg.blocked_speed_mps else 0.0
        if self._blocked_s > self.cfg.blocked_time_s and not self.terminated:
            self.terminated = True
            self.failure = "Agent got blocked"
            msg = f"Agent got blocked at {_fmt(w.ego.position)}"
            info = {"x": float(w.ego.position[0]), "y": float(w.ego.position[1])}
            self._emit("blocked", Event(EventType.VEHICLE_BLOCKED, msg, info, w.frame))

    # ------------------------------------------------------------------ end of route
    def finalize(self) -> list[Event]:
        """Close the route: flush a pending stop, emit outside-lanes and completion, and return all
        events in the leaderboard's criteria order. Idempotent: later calls return the same list."""
        if self._final is not None:
            return self._final
        w = self.world
        if self._stop.target >= 0 and self._stop.affected and not self._stop.completed:
            sign = w.signals.stops[self._stop.target]
            msg = f"Agent ran a stop with id={self._stop.target} at {_fmt(np.array(sign.position))}"
            info = {"x": sign.position[0], "y": sign.position[1], "stop_id": self._stop.target}
            self.events["stop"].append(Event(EventType.STOP_INFRACTION, msg, info, w.frame))
        travelled = w.progress_m
        if self._wrong_m > 0 and travelled > 0:
            pct = 100.0 * self._wrong_m / travelled
            msg = f"Agent went outside its route lanes for about {self._wrong_m:.3f} meters ({pct:.2f}% of the completed route)"
            self.events["outside"].append(Event(EventType.OUTSIDE_ROUTE_LANES_INFRACTION, msg, {"distance": self._wrong_m, "percentage": pct}, w.frame))
        rc = 100.0 if self.completed else self.route_completion_percent()
        self.events["completion"] = [Event(EventType.ROUTE_COMPLETION, "", {"route_completed": round(rc, 2) if self.cfg.mode != "lb1" else rc}, w.frame)]
        if self.completed:
            self.events["completion"].append(Event(EventType.ROUTE_COMPLETED, "", {}, w.frame))
        self._final = [e for k in _ORDER for e in self.events[k]]
        return self._final
