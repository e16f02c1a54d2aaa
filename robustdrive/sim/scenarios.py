"""Pre-crash scenario triggers placed on routes (the leaderboard's scenario types, simplified).

Each scenario is created from its :class:`~robustdrive.sim.routes.ScenarioSpec` when the episode
starts, and ``update`` is called every tick with the ego's progress along the route.

* ``pedestrian_crossing`` (leaderboard Scenario 3): a pedestrian waits on the kerb mid-block and
  steps into the road when the ego is ``trigger_m`` away.
* ``red_light_runner`` (Scenarios 7-9): a vehicle on a crossing arm ignores its red light and
  enters the junction about when the ego arrives on green.
* ``lead_brake`` (Scenario 2): a vehicle cuts in ahead of the ego and later brakes hard to a stop.
* ``obstacle``: a barrier stands on the kerb side, partly blocking the ego's lane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robustdrive.sim.actors import StaticProp, add_scripted_walker
from robustdrive.sim.routes import RoutePath, ScenarioSpec
from robustdrive.sim.town import right_of


@dataclass
class Scenario:
    """Base: a spec, whether it fired, and the objects it owns."""

    spec: ScenarioSpec
    triggered: bool = False
    objects: list = field(default_factory=list)

    def setup(self, world) -> None:
        """Place what must exist from the start."""

    def update(self, world, progress_m: float) -> None:
        """Fire when the ego reaches the trigger."""


def _kerb_offsets(path: RoutePath, i: int) -> tuple[float, float]:
    """Lateral distances from the route point ``i`` to the right and the far-left kerb [m]."""
    town = path.town
    lane = town.lanes[path.lane_of[i]]
    frm, to, k = lane.hw_index
    n_same = sum(1 for ln in town.lanes if ln.hw_index[:2] == (frm, to))
    n_opp = sum(1 for ln in town.lanes
                if ln.kind == "road" and ln.hw_index[0].split(":")[0] == to.split(":")[0] and ln.hw_index[1].split(":")[0] == frm.split(":")[0])
    w = lane.width
    return (n_same - k - 0.5) * w, (k + 0.5) * w + max(n_opp, 1) * w


class PedestrianCrossing(Scenario):
    def setup(self, world) -> None:
        path = world.path
        i = path.index_at(self.spec.s_m)
        p, h = path.points[i], path.headings[i]
        right = right_of(np.array([np.cos(h), np.sin(h)]))
        to_right, to_left = _kerb_offsets(path, i)
        start = p + right * (to_right + 1.2)
        end = p - right * (to_left + 2.0)
        self.walker = add_scripted_walker(world.walkers, start, end, float(self.spec.params.get("speed_mps", 2.0)))

    def update(self, world, progress_m: float) -> None:
        if not self.triggered and progress_m >= self.spec.s_m - float(self.spec.params.get("trigger_m", 22.0)):
            self.triggered = True
            world.walkers.moving[self.walker] = True


class RedLightRunner(Scenario):
    def setup(self, world) -> None:
        path = world.path
        i = path.index_at(self.spec.s_m - 1.0)
        road = int(path.lane_of[i])
        lane_ids = path.lane_ids
        k = lane_ids.index(road) if road in lane_ids else -1
        self.connector = lane_ids[k + 1] if 0 <= k < len(lane_ids) - 1 else -1
        self.vehicle = -1

    def update(self, world, progress_m: float) -> None:
        if self.triggered or self.connector < 0:
            return
        trigger = float(self.spec.params.get("trigger_m", 30.0))
        if progress_m < self.spec.s_m - trigger:
            return
        self.triggered = True
        town = world.town
        junction = town.junctions[town.lanes[self.connector].junction]
        conflicts = sorted(junction.conflicts.get(self.connector, ()))
        straight = [c for c in conflicts if town.lanes[c].maneuver == "straight"] or conflicts
        if not straight:
            return
        runner_connector = straight[int(world.rng.integers(len(straight)))]
        approach = town.lanes[runner_connector].predecessors[0]
        speed = float(self.spec.params.get("speed_mps", 10.0))
        lane_len = town.lanes[approach].length
        s = max(2.0, lane_len - speed * trigger / 6.0)
        world.traffic.clear_lane(approach, s - 5.0, world.ego_xy)
        world.traffic.clear_lane(runner_connector, 0.0, world.ego_xy)
        self.vehicle = world.traffic.add_vehicle(approach, s, speed, v0=speed, path=[approach, runner_connector], runner=True)


class LeadBrake(Scenario):
    def update(self, world, progress_m: float) -> None:
        p = self.spec.params
        if not self.triggered and progress_m >= self.spec.s_m:
            self.triggered = True
            path = world.path
            target = progress_m + float(p.get("lead_gap_m", 22.0))
            i = path.index_at(target)
            lane = int(path.lane_of[i])
            world.traffic.clear_lane(lane, 0.0, world.ego_xy)
            rest = path.lane_ids[path.lane_ids.index(lane):]
            self.vehicle = world.traffic.add_vehicle(lane, float(path.lane_s[i]), max(world.ego.speed, 4.0), v0=6.5, path=rest[:4])
            self.brake_from = world.time + float(p.get("brake_after_s", 4.0))
        if self.triggered and getattr(self, "vehicle", -1) >= 0 and world.time >= self.brake_from:
            veh = world.traffic.vehicles
            if veh.brake_until[self.vehicle] == -np.inf:
                veh.brake_until[self.vehicle] = world.time + veh.v[self.vehicle] / 6.0 + float(p.get("stop_s", 3.0))


class Obstacle(Scenario):
    def setup(self, world) -> None:
        path = world.path
        i = path.index_at(self.spec.s_m)
        p, h = path.points[i], path.headings[i]
        lane = world.town.lanes[path.lane_of[i]]
        right = right_of(np.array([np.cos(h), np.sin(h)]))
        width = 1.0
        intrusion = float(self.spec.params.get("intrusion_m", 0.7))
        center = p + right * (lane.width / 2 - intrusion + width / 2)
        prop = StaticProp("obstacle", (float(center[0]), float(center[1])), float(h), float(self.spec.params.get("length_m", 2.0)), width, 1.1, (230, 120, 30))
        world.add_prop(prop)


SCENARIOS = {"pedestrian_crossing": PedestrianCrossing, "red_light_runner": RedLightRunner, "lead_brake": LeadBrake, "obstacle": Obstacle}


def make_scenario(spec: ScenarioSpec) -> Scenario:
    if spec.type not in SCENARIOS:
        raise ValueError(f"unknown scenario type {spec.type!r}; valid types: {', '.join(SCENARIOS)}")
    return SCENARIOS[spec.type](spec)
