"""The simulated world of one episode: town, signals, traffic, pedestrians, scenarios and the ego.

The ego is a highway-env kinematic-bicycle :class:`~highway_env.vehicle.kinematics.Vehicle` driven
by ``[steer, throttle, brake]``. Unlike highway-env, a collision does not latch it to a stop: the
criteria record the event and the car keeps driving, as in CARLA.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from robustdrive.sim.actors import LightState, Signals, light_render_boxes, prop_render_boxes, spawn_walkers, street_props, walker_render_boxes
from robustdrive.sim.boxes import Boxes
from robustdrive.sim.geometry import box_corners, wrap_angle
from robustdrive.sim.routes import Route, RoutePath
from robustdrive.sim.scenarios import make_scenario
from robustdrive.sim.town import StaticProp, Town
from robustdrive.sim.traffic import EGO, Approach, JunctionManager, LaneOccupant, Traffic, TrafficConfig


@dataclass(frozen=True)
class EgoDynamics:
    """Ego vehicle size and actuation limits."""

    length_m: float = 4.6
    width_m: float = 2.0
    max_steer_rad: float = 1.0  # front-wheel angle at steer = 1 (about CARLA's 70 degrees)
    accel_max_mps2: float = 4.0  # at throttle = 1 from standstill
    brake_max_mps2: float = 8.0  # at brake = 1
    drag_per_s: float = 0.05  # speed-proportional resistance
    top_speed_mps: float = 20.0


class EgoVehicle(Vehicle):
    """highway-env's kinematic bicycle without the crash latch and without the global lane scan."""

    MIN_SPEED = 0.0

    def __init__(self, position: np.ndarray, heading: float, speed: float, dynamics: EgoDynamics):
        self.LENGTH = dynamics.length_m
        self.WIDTH = dynamics.width_m
        super().__init__(None, position, heading, speed)
        self.dynamics = dynamics

    def apply_control(self, control: np.ndarray) -> None:
        """Map ``[steer (+ left), throttle, brake]`` to highway-env's steering angle and acceleration."""
        steer, throttle, brake = (float(np.clip(control[0], -1, 1)), float(np.clip(control[1], 0, 1)), float(np.clip(control[2], 0, 1)))
        d = self.dynamics
        accel = d.accel_max_mps2 * throttle * max(0.0, 1.0 - self.speed / d.top_speed_mps) - d.brake_max_mps2 * brake - d.drag_per_s * self.speed
        # A positive heading change turns right in the world frame (y down), so left steer is negative.
        self.action = {"steering": -steer * d.max_steer_rad, "acceleration": accel}

    def clip_actions(self) -> None:
        self.action["steering"] = float(self.action["steering"])
        self.action["acceleration"] = max(float(self.action["acceleration"]), -self.speed / 0.05)

    def on_state_update(self) -> None:
        """Lane bookkeeping happens in :class:`World` with a local search, not highway-env's scan."""

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)
        self.heading = float(wrap_angle(self.heading))

    def corners(self) -> np.ndarray:
        return box_corners(self.position, self.heading, self.LENGTH, self.WIDTH)[0]


def static_render_boxes(town: Town) -> Boxes:
    """Everything that never moves: buildings, street furniture and stop signs (the same for every
    episode in a town, so sensors grid it once)."""
    signals = Signals(town)
    return prop_render_boxes(town.buildings + town_props(town, signals), signals.stops)


def town_props(town: Town, signals: Signals) -> list[StaticProp]:
    """The street furniture of a town (drawn from the town's own seed, so identical in every episode)."""
    return street_props(town, signals, np.random.default_rng(town.config.seed))


class World:
    """Everything that moves in an episode, stepped at the physics rate."""

    def __init__(self, town: Town, route: Route, traffic: TrafficConfig, seed: int, dt: float = 0.05, dynamics: EgoDynamics = EgoDynamics()):
        self.town = town
        self.route = route
        self.dt = dt
        self.time = 0.0
        self.frame = 0
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
        self.path = RoutePath(town, route)
        self.signals = Signals(town)
        self.junctions = JunctionManager(town, self.signals)
        self.props: list[StaticProp] = town_props(town, self.signals)
        self.scripted_props: list[StaticProp] = []
        start, heading = self.path.points[0], float(self.path.headings[0])
        self.ego = EgoVehicle(start.copy(), heading, 0.0, dynamics)
        self.traffic = Traffic(town, self.signals, self.junctions, traffic, self.rng)
        self.walkers = spawn_walkers(town, traffic.n_walkers, self.rng)
        ahead = self.path.points[min(25, len(self.path.points) - 1)]
        self.traffic.spawn(traffic.n_vehicles, keep_clear=[(start, 15.0), (ahead, 15.0)])
        self.scenarios = [make_scenario(sc) for sc in route.scenarios]
        for sc in self.scenarios:
            sc.setup(self)
        self.route_index = 0
        self.ego_lane = self.path.lane_ids[0]
        self.ego_reserved = -1
        self.ego_stopped_at = -1
        self._static = None

    # ------------------------------------------------------------------ helpers
    @property
    def ego_xy(self) -> np.ndarray:
        return self.ego.position

    def add_prop(self, prop: StaticProp) -> None:
        self.scripted_props.append(prop)
        self._static = None

    def static_obstacles(self) -> dict[str, np.ndarray]:
        """Collidable static geometry as arrays: buildings (id 0, CARLA's map geometry) and props."""
        if self._static is None:
            props = self.town.buildings + self.props + self.scripted_props
            self._static = {
                "xy": np.array([p.xy for p in props]).reshape(-1, 2),
                "yaw": np.array([p.yaw for p in props]),
                "length": np.array([p.length for p in props]),
                "width": np.array([p.width for p in props]),
                "id": np.array([0 if p.kind == "building" else 100000 + k for k, p in enumerate(props)]),
                "kind": [p.kind for p in props],
            }
        return self._static

    def dynamic_render_boxes(self) -> Boxes:
        """What moves or changes: vehicles, pedestrians, lamp colours, scenario props."""
        return Boxes.concat(self.traffic.render_boxes(), walker_render_boxes(self.walkers), light_render_boxes(self.signals, self.time),
                            prop_render_boxes(self.scripted_props, []))

    def occupied_crosswalks(self) -> set[int]:
        cw = self.walkers.on_crosswalk(self.town)
        return {int(c) for c in cw if c >= 0}

    @property
    def progress_m(self) -> float:
        """Metres of the route passed so far."""
        return float(self.path.accum[self.route_index])

    def _advance_route_index(self, window: int = 3) -> None:
        """The leaderboard's RouteCompletionTest rule: route point i is passed once the ego is
        beyond the plane through it, searched ``window`` points ahead of the last one passed."""
        p, fwd = self.path.points, self.path.forward
        for i in range(self.route_index, min(self.route_index + window, len(p))):
            if np.dot(self.ego.position - p[i], fwd[i]) > 0:
                self.route_index = i

    def light_for_ego(self) -> tuple[LightState, float, int]:
        """(state, ego-frame distance to its stop line, light id) of the light governing the ego's
        current lane, as the privileged ``light_state``/``stop_line_x``."""
        lane = self.town.lanes[self.ego_lane]
        if lane.light_id < 0:
            return LightState.NONE, float("inf"), -1
        s, _ = lane.project(self.ego.position)
        return self.signals.light_state(lane.light_id, self.time), float(lane.length - s), lane.light_id

    def update_ego_lane(self) -> None:
        """Track the ego's lane locally: prefer the route's lanes near the current progress."""
        idx = self.path.index_at(self.progress_m)
        window = slice(max(0, idx - 3), idx + 12)
        d = np.hypot(*(self.path.points[window] - self.ego.position).T)
        k = int(np.argmin(d))
        if d[k] < 2.5:
            self.ego_lane = int(self.path.lane_of[window][k])
            return
        i, dist, _ = self.town.index.nearest(self.ego.position, self.ego.heading)
        if i >= 0:
            self.ego_lane = int(self.town.index.lane_of[i])

    def ego_occupants(self) -> list[tuple[int, LaneOccupant]]:
        """Every lane the ego body overlaps, with its arc position there."""
        index = self.town.index
        cand = index.candidates(self.ego.position)
        if not len(cand):
            return []
        d = np.hypot(*(index.points[cand] - self.ego.position).T)
        dh = np.abs(wrap_angle(index.headings[cand] - self.ego.heading))
        ok = (d < index.width_of[cand] / 2 + 0.9) & (dh < 1.2)
        best: dict[int, tuple[float, float]] = {}
        for c, dd in zip(cand[ok], d[ok]):
            lane = int(index.lane_of[c])
            if lane not in best or dd < best[lane][0]:
                best[lane] = (dd, float(index.s_of[c]))
        return [(lane, LaneOccupant(s, EGO, self.ego.LENGTH / 2, float(self.ego.speed))) for lane, (_, s) in best.items()]

    def _register_ego(self) -> None:
        jm = self.junctions
        lane = self.town.lanes[self.ego_lane]
        for occ_lane, _ in self._ego_occ:
            if self.town.lanes[occ_lane].kind == "connector":
                jm.occupy(EGO, occ_lane)
        if lane.kind == "connector":
            return
        if self.ego_reserved >= 0:
            jm.release(EGO)
            self.ego_reserved = -1
        ids = self.path.lane_ids
        if lane.id in ids and ids.index(lane.id) + 1 < len(ids) and lane.end_junction >= 0:
            nxt = ids[ids.index(lane.id) + 1]
            s, _ = lane.project(self.ego.position)
            d = lane.length - s - self.ego.LENGTH / 2
            v = float(self.ego.speed)
            jm.approach(Approach(EGO, nxt, float(d), v, lane.control))
            if lane.control == "stop" and d < 4.0 and v < 0.1:
                self.ego_stopped_at = lane.id
            red = lane.control == "signal" and self.signals.lane_light_state(lane.id, self.time) == LightState.RED
            unstopped = lane.control == "stop" and self.ego_stopped_at != lane.id
            if d < v * v / 6.0 + 4.0 and v > 1.0 and not red and not unstopped:
                jm.reserve(EGO, nxt)
                self.ego_reserved = nxt

    # ------------------------------------------------------------------ stepping
    def tick(self, control: np.ndarray) -> None:
        """Advance the world by one physics step with the ego's control."""
        self._ego_occ = self.ego_occupants()
        jm = self.junctions
        jm.reset_tick()
        self.traffic.register_approaches(self.time)
        self._register_ego()
        self.traffic.set_ego(self._ego_occ)
        occupied = self.occupied_crosswalks()
        self.traffic.step_vehicles(self.dt, self.time, self.walkers, occupied, self.ego.position)
        veh = self.traffic.vehicles
        movers_xy = np.vstack([veh.xy.reshape(-1, 2), self.ego.position[None]])
        movers_v = np.append(veh.v, self.ego.speed)
        self.traffic.step_walkers(self.walkers, self.dt, movers_xy, movers_v)
        for sc in self.scenarios:
            sc.update(self, self.progress_m)
        self.ego.apply_control(control)
        self.ego.step(self.dt)
        self._advance_route_index()
        self.update_ego_lane()
        self.time += self.dt
        self.frame += 1
