"""NPC vehicles, junction right-of-way, pedestrian motion and pre-crash scenario triggers.

NPC vehicles follow lanes of the town's highway-env network with the IDM car-following law and
highway-env's ``IDMVehicle`` constants, but as arrays moved along the dense lane polylines: that is
what makes a 60-vehicle town tick several times faster than highway-env's own intersection env,
whose every vehicle scans every lane of the network each tick. Right of way at junctions comes from
one :class:`JunctionManager` shared by NPCs and the expert: connectors that cross are never occupied
together, lights and stop signs gate the entry, and a vehicle that cannot or will not stop in time
(a priority-road car, a red-light runner) is yielded to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from robustdrive.sim.actors import LightState, Signals, Walkers
from robustdrive.sim.boxes import Boxes
from robustdrive.sim.geometry import box_corners
from robustdrive.sim.town import OBJECT, Town

EGO = -1
"""Agent id of the ego vehicle in the junction manager and the lane buckets."""


@dataclass(frozen=True)
class TrafficConfig:
    """Background traffic of an episode."""

    n_vehicles: int = 60  # NPC vehicles in the town
    n_walkers: int = 40  # pedestrians on the sidewalks
    speed_min_mps: float = 5.5  # NPC desired speed range
    speed_max_mps: float = 8.0
    min_gap_m: float = 2.5  # IDM jam distance (urban; highway-env uses 5 m + length)
    time_gap_s: float = IDMVehicle.TIME_WANTED  # IDM desired time headway
    acc_max_mps2: float = IDMVehicle.COMFORT_ACC_MAX  # IDM maximum acceleration
    brake_comf_mps2: float = -IDMVehicle.COMFORT_ACC_MIN  # IDM comfortable deceleration
    delta: float = IDMVehicle.DELTA  # IDM velocity exponent
    brake_max_mps2: float = 8.0  # physical braking limit
    respawn_after_s: float = 60.0  # an NPC stuck this long, far from the ego, is moved elsewhere
    crossing_gap_s: float = 4.0  # pedestrians step onto a crosswalk only with this gap


def idm_acceleration(v, v0, gap, dv, cfg: TrafficConfig):
    """IDM acceleration (vectorised): free-road term and interaction term with the closest obstacle."""
    v = np.asarray(v, float)
    s_star = cfg.min_gap_m + np.maximum(v * cfg.time_gap_s + v * dv / (2 * np.sqrt(cfg.acc_max_mps2 * cfg.brake_comf_mps2)), 0.0)
    free = 1.0 - np.power(np.clip(v / np.maximum(v0, 0.1), 0.0, None), cfg.delta)
    inter = (s_star / np.maximum(gap, 0.05)) ** 2
    return np.clip(cfg.acc_max_mps2 * (free - inter), -cfg.brake_max_mps2, cfg.acc_max_mps2)


@dataclass(slots=True)
class Approach:
    """A vehicle heading for a junction connector: its distance to the stop line and speed."""

    agent: int
    connector: int
    distance_m: float
    speed_mps: float
    control: str


class JunctionManager:
    """Right of way at junctions, for NPCs and the ego alike."""

    def __init__(self, town: Town, signals: Signals):
        self.town = town
        self.signals = signals
        self.occupied: dict[int, set[int]] = {}
        self.reserved: dict[int, int] = {}  # agent -> connector it committed to
        self.approaches: dict[int, list[Approach]] = {}

    def reset_tick(self) -> None:
        self.occupied = {}
        self.approaches = {}

    def occupy(self, agent: int, connector: int) -> None:
        self.occupied.setdefault(connector, set()).add(agent)

    def approach(self, a: Approach) -> None:
        self.approaches.setdefault(self.town.lanes[a.connector].junction, []).append(a)

    def release(self, agent: int) -> None:
        self.reserved.pop(agent, None)

    def reserve(self, agent: int, connector: int) -> None:
        self.reserved[agent] = connector

    def conflict_free(self, agent: int, connector: int) -> bool:
        """No other agent on, committed to, or unstoppably heading for a crossing connector."""
        lane = self.town.lanes[connector]
        junction = self.town.junctions[lane.junction]
        conflicts = junction.conflicts.get(connector, set())
        for k in conflicts:
            on = self.occupied.get(k)
            if on and (len(on) > 1 or agent not in on):  # someone other than the agent
                return False
        for other, k in self.reserved.items():
            if other != agent and k in conflicts:
                return False
        mine = lane.predecessors[0]
        my_control = self.town.lanes[mine].control
        for a in self.approaches.get(lane.junction, []):
            if a.agent == agent or a.connector not in conflicts or a.agent in self.reserved:
                continue
            v, d = a.speed_mps, max(a.distance_m, 0.1)
            if v > 3.0 and d / v < 3.0 and v * v / (2 * d) > 2.0:
                return False  # it will not stop before the line
            if my_control in ("stop", "yield") and a.control in ("priority", "none") and d < 35.0 and v > 1.0:
                return False  # minor approach yields to the priority road
        return True

    def may_enter(self, agent: int, road_lane: int, connector: int, distance_m: float, speed_mps: float, t: float, stopped: bool) -> bool:
        """Whether an agent at ``distance_m`` before the stop line of ``road_lane`` may enter."""
        lane = self.town.lanes[road_lane]
        if lane.control == "signal":
            state = self.signals.lane_light_state(road_lane, t)
            if state == LightState.RED:
                return False
            if state == LightState.YELLOW and distance_m > speed_mps**2 / (2 * 3.5) + 0.5:
                return False
        if lane.control == "stop" and not stopped:
            return False
        return self.conflict_free(agent, connector)


@dataclass(slots=True)
class LaneOccupant:
    """Something on a lane that followers must keep a gap to."""

    s: float
    agent: int
    half_length: float
    speed: float


@dataclass
class Vehicles:
    """NPC vehicles as arrays; ``path[n]`` lists the lanes ahead of vehicle n (current first)."""

    lane: np.ndarray
    s: np.ndarray
    v: np.ndarray
    v0: np.ndarray
    length: np.ndarray
    width: np.ndarray
    color: np.ndarray
    path: list[list[int]]
    stuck_s: np.ndarray
    stopped_at: np.ndarray  # lane id where the vehicle completed its stop (-1 none)
    runner: np.ndarray  # scripted red-light runners ignore lights and right of way
    brake_until: np.ndarray  # scripted hard-brake end time (s of sim time), -inf if none
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    heading: np.ndarray = field(default_factory=lambda: np.zeros(0))

    HEIGHT = 1.5

    def __len__(self) -> int:
        return len(self.lane)


class Traffic:
    """Background vehicles and pedestrians of one episode."""

    def __init__(self, town: Town, signals: Signals, junctions: JunctionManager, cfg: TrafficConfig, rng: np.random.Generator):
        self.town = town
        self.signals = signals
        self.junctions = junctions
        self.cfg = cfg
        self.rng = rng
        lanes = town.lanes
        self._lane_ds = np.array([ln.s[1] - ln.s[0] for ln in lanes])
        self._lane_start = np.concatenate([[0], np.cumsum([len(ln.points) for ln in lanes])[:-1]])
        self._lane_n = np.array([len(ln.points) for ln in lanes])
        self._lane_len = np.array([ln.length for ln in lanes])
        self._lane_len_list = self._lane_len.tolist()  # the same doubles, for the per-vehicle loops
        self._pts = np.concatenate([ln.points for ln in lanes])
        self._heads = np.concatenate([ln.headings for ln in lanes])
        self._road_lanes = np.array([ln.id for ln in lanes if ln.kind == "road"])
        self.vehicles = Vehicles(
            lane=np.zeros(0, np.int64), s=np.zeros(0), v=np.zeros(0), v0=np.zeros(0), length=np.zeros(0), width=np.zeros(0),
            color=np.zeros((0, 3), np.uint8), path=[], stuck_s=np.zeros(0), stopped_at=np.zeros(0, np.int64),
            runner=np.zeros(0, bool), brake_until=np.zeros(0),
        )
        self.walkers: Walkers | None = None
        self._ego_occupants: list[tuple[int, LaneOccupant]] = []

    # ------------------------------------------------------------------ spawning
    def spawn(self, n: int, keep_clear: list[tuple[np.ndarray, float]]) -> None:
        """Place ``n`` vehicles on random road lanes, away from each other and from ``keep_clear``
        discs (centre, radius)."""
        lengths = self._lane_len[self._road_lanes]
        placed: list[np.ndarray] = list(self.vehicles.xy)
        tries = 0
        while n > 0 and tries < 50 * n:
            tries += 1
            lane = int(self.rng.choice(self._road_lanes, p=lengths / lengths.sum()))
            s = float(self.rng.uniform(3.0, max(3.5, self._lane_len[lane] - 12.0)))
            xy = self._position(lane, s)[0][0]
            if any(np.hypot(*(xy - p)) < 12.0 for p in placed) or any(np.hypot(*(xy - c)) < r for c, r in keep_clear):
                continue
            self.add_vehicle(lane, s, speed=float(self.rng.uniform(0.0, 4.0)))
            placed.append(xy)
            n -= 1

    def add_vehicle(self, lane: int, s: float, speed: float, v0: float | None = None, path: list[int] | None = None, runner: bool = False) -> int:
        """Append one NPC; returns its index."""
        veh = self.vehicles
        veh.lane = np.append(veh.lane, lane)
        veh.s = np.append(veh.s, s)
        veh.v = np.append(veh.v, speed)
        veh.v0 = np.append(veh.v0, v0 if v0 is not None else self.rng.uniform(self.cfg.speed_min_mps, self.cfg.speed_max_mps))
        veh.length = np.append(veh.length, self.rng.uniform(4.2, 4.9))
        veh.width = np.append(veh.width, self.rng.uniform(1.8, 2.0))
        color = self.rng.integers(40, 230, 3).astype(np.uint8)
        veh.color = np.vstack([veh.color, color[None]])
        veh.path.append(list(path) if path else [lane])
        veh.stuck_s = np.append(veh.stuck_s, 0.0)
        veh.stopped_at = np.append(veh.stopped_at, -1)
        veh.runner = np.append(veh.runner, runner)
        veh.brake_until = np.append(veh.brake_until, -np.inf)
        self._extend_path(len(veh) - 1)
        self._update_poses()
        return len(veh) - 1

    def _extend_path(self, n: int, horizon: int = 4) -> None:
        path = self.vehicles.path[n]
        while len(path) < horizon:
            successors = self.town.lanes[path[-1]].successors
            if len(successors) == 1:
                path.append(successors[0])
                continue
            maneuvers = [self.town.lanes[c].maneuver for c in successors]
            weights = np.array([2.0 if m == "straight" else 1.0 for m in maneuvers])
            path.append(int(successors[self.rng.choice(len(successors), p=weights / weights.sum())]))

    # ------------------------------------------------------------------ geometry
    def _position(self, lane, s):
        """World position and heading at (lane, s); vectorised over arrays."""
        lane = np.atleast_1d(lane).astype(np.int64)
        s = np.atleast_1d(s)
        f = np.clip(s, 0.0, self._lane_len[lane]) / self._lane_ds[lane]
        i0 = np.minimum(np.floor(f).astype(np.int64), self._lane_n[lane] - 2)
        frac = (f - i0)[:, None]
        g = self._lane_start[lane] + i0
        xy = self._pts[g] * (1 - frac) + self._pts[g + 1] * frac
        return xy, self._heads[g + np.round(frac[:, 0]).astype(np.int64)]

    def _update_poses(self) -> None:
        if len(self.vehicles):
            self.vehicles.xy, self.vehicles.heading = self._position(self.vehicles.lane, self.vehicles.s)

    def vehicle_corners(self) -> np.ndarray:
        veh = self.vehicles
        return box_corners(veh.xy, veh.heading, veh.length, veh.width)

    # ------------------------------------------------------------------ per tick
    def set_ego(self, occupants: list[tuple[int, LaneOccupant]]) -> None:
        """Lanes the ego occupies this tick, as (lane, occupant) pairs: followers keep a gap to it."""
        self._ego_occupants = occupants

    def leaders(self, horizon_m: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
        """Per NPC, (distance, speed) of the nearest occupant ahead along its lane sequence, centre
        to centre (``inf, 0`` if none within ``horizon_m``): on its own lane the first one beyond its
        arc position, on the next lanes the first one that is not itself. Occupants are the NPCs and
        the lanes the ego occupies (:meth:`set_ego`); equal positions rank NPCs by index, then the ego.

        Vectorised on the own lane (most NPCs find their leader there); the lanes ahead are walked
        for the rest, adding lane lengths in the same order, so every distance is the same double.
        """
        veh = self.vehicles
        n = len(veh)
        ego = self._ego_occupants
        lane = np.concatenate([veh.lane, np.array([ln for ln, _ in ego], np.int64)])
        s = np.concatenate([veh.s, np.array([o.s for _, o in ego], float)])
        agent = np.concatenate([np.arange(n), np.full(len(ego), EGO)])
        half = np.concatenate([veh.length / 2, np.array([o.half_length for _, o in ego], float)])
        speed = np.concatenate([veh.v, np.array([o.speed for _, o in ego], float)])
        order = np.lexsort((s, lane))  # stable: ties keep NPCs in index order, then the ego
        lane, s, agent, half, speed = lane[order], s[order], agent[order], half[order], speed[order]
        m = len(order)
        new_run = np.ones(m, bool)
        new_run[1:] = (lane[1:] != lane[:-1]) | (s[1:] != s[:-1])
        run_start = np.flatnonzero(new_run)
        after_run = np.append(run_start[1:], m)[np.cumsum(new_run) - 1]  # first position beyond each tie run
        pos = np.empty(m, np.int64)
        pos[order] = np.arange(m)
        q = after_run[pos[:n]]
        has = q < m
        has[has] = lane[q[has]] == veh.lane[has]
        gap = np.full(n, np.inf)
        lead_v = np.zeros(n)
        qh = q[has]
        gap[has] = (-veh.s[has] + s[qh]) - half[qh]
        lead_v[has] = speed[qh]
        lane_first = dict(zip(lane[run_start].tolist()[::-1], run_start.tolist()[::-1]))  # lane -> its first position
        lane_l, agent_l, s_l, half_l, speed_l = lane.tolist(), agent.tolist(), s.tolist(), half.tolist(), speed.tolist()
        lane_len = self._lane_len_list
        for k in np.flatnonzero(~has).tolist():
            path = veh.path[k]
            offset = -float(veh.s[k]) + lane_len[path[0]]
            for ln in path[1:]:
                if offset > horizon_m:
                    break
                i = lane_first.get(ln, m)
                while i < m and lane_l[i] == ln and agent_l[i] == k:
                    i += 1
                if i < m and lane_l[i] == ln:
                    gap[k], lead_v[k] = offset + s_l[i] - half_l[i], speed_l[i]
                    break
                offset += lane_len[ln]
        return gap, lead_v

    def crosswalk_stop(self, path: list[int], s: float, occupied_cw: set[int], horizon_m: float = 30.0) -> float:
        """Distance to the first occupied crosswalk along a lane sequence (the front stops 2.5 m
        before its centre line)."""
        if not occupied_cw:
            return np.inf
        offset = -s
        for k, lane in enumerate(path):
            for cw, s_cw in self.town.lanes[lane].crosswalks:
                if (k > 0 or s_cw > s) and cw in occupied_cw:
                    return offset + s_cw - 2.5
            offset += self._lane_len_list[lane]
            if offset > horizon_m:
                break
        return np.inf

    def register_approaches(self, t: float) -> None:
        """Tell the junction manager where every NPC is relative to the junctions ahead."""
        veh = self.vehicles
        jm = self.junctions
        lanes = self.town.lanes
        for n, (lane_id, s, v, runner) in enumerate(zip(veh.lane.tolist(), veh.s.tolist(), veh.v.tolist(), veh.runner.tolist())):
            lane = lanes[lane_id]
            if lane.kind == "connector":
                jm.occupy(n, lane.id)
            elif lane.end_junction >= 0 and len(veh.path[n]) > 1:
                d = lane.length - s
                if d < 50.0:
                    jm.approach(Approach(n, veh.path[n][1], d, v, "none" if runner else lane.control))

    def step_vehicles(self, dt: float, t: float, walkers: Walkers, occupied_cw: set[int], ego_xy: np.ndarray) -> None:
        """Advance every NPC by one tick."""
        veh = self.vehicles
        if not len(veh):
            return
        cfg = self.cfg
        jm = self.junctions
        gap, lead_v = self.leaders()
        half = veh.length / 2
        gap -= half
        lanes = self.town.lanes
        stopped_at = veh.stopped_at.tolist()
        # python floats for the per-vehicle loop: the same doubles, without numpy's scalar overhead
        for n, (g, lv, s, h, v, runner) in enumerate(zip(gap.tolist(), lead_v.tolist(), veh.s.tolist(), half.tolist(),
                                                          veh.v.tolist(), veh.runner.tolist())):
            path = veh.path[n]
            if occupied_cw:
                d_cw = self.crosswalk_stop(path, s, occupied_cw) - h
                if d_cw < g:
                    g, lv = d_cw, 0.0
            lane = lanes[path[0]]
            if lane.end_junction >= 0 and not runner and len(path) > 1:
                d_line = lane.length - s - h
                if lane.control == "stop" and stopped_at[n] != lane.id and d_line < 3.0 and v < 0.1:
                    stopped_at[n] = lane.id
                if n not in jm.reserved and d_line < 40.0:
                    ok = jm.may_enter(n, lane.id, path[1], d_line, v, t, stopped_at[n] == lane.id)
                    if ok and d_line < v ** 2 / (2 * 3.0) + 4.0:
                        jm.reserve(n, path[1])
                    elif not ok and d_line + cfg.min_gap_m - 0.5 < g:
                        g, lv = d_line + cfg.min_gap_m - 0.5, 0.0  # IDM settles min_gap before it: 0.5 m before the line
            gap[n], lead_v[n] = g, lv
        veh.stopped_at = np.array(stopped_at, dtype=np.int64)
        # Pedestrians in a corridor straight ahead, for every (vehicle, walker) pair at once.
        if len(walkers.xy):
            dx = walkers.xy[None, :, 0] - veh.xy[:, None, 0]
            dy = walkers.xy[None, :, 1] - veh.xy[:, None, 1]
            c, sn = np.cos(veh.heading)[:, None], np.sin(veh.heading)[:, None]
            ahead = dx * c + dy * sn
            lateral = dx * sn - dy * c
            hit = (ahead > 0) & (ahead < 20.0) & (np.abs(lateral) < veh.width[:, None] / 2 + 0.6)
            g_ped = np.where(hit, ahead, np.inf).min(axis=1) - half - 0.8
            closer = g_ped < gap
            gap = np.where(closer, g_ped, gap)
            lead_v = np.where(closer, 0.0, lead_v)
        acc = idm_acceleration(veh.v, veh.v0, gap, veh.v - lead_v, cfg)
        braking = veh.brake_until > t
        acc = np.where(braking, -6.0, acc)
        veh.v = np.maximum(veh.v + acc * dt, 0.0)
        veh.s = veh.s + veh.v * dt
        for n in np.flatnonzero(veh.s > self._lane_len[veh.lane]).tolist():
            while veh.s[n] > self._lane_len[veh.lane[n]]:
                veh.s[n] -= self._lane_len[veh.lane[n]]
                left = self.town.lanes[veh.path[n].pop(0)]
                if left.kind == "connector":
                    jm.release(n)
                self._extend_path(n)
                veh.lane[n] = veh.path[n][0]
        veh.stuck_s = np.where(veh.v < 0.1, veh.stuck_s + dt, 0.0)
        self._update_poses()
        self._respawn_stuck(ego_xy)

    def _respawn_stuck(self, ego_xy: np.ndarray) -> None:
        veh = self.vehicles
        for n in np.where(veh.stuck_s > self.cfg.respawn_after_s)[0]:
            if np.hypot(*(veh.xy[n] - ego_xy)) > 60.0 and not veh.runner[n]:
                self.relocate(int(n), ego_xy)

    def relocate(self, n: int, ego_xy: np.ndarray) -> None:
        """Move NPC ``n`` to a free road position more than 60 m from the ego."""
        veh = self.vehicles
        for _ in range(100):
            lane = int(self.rng.choice(self._road_lanes))
            s = float(self.rng.uniform(3.0, max(3.5, self._lane_len[lane] - 12.0)))
            xy = self._position(lane, s)[0][0]
            others = np.delete(veh.xy, n, axis=0)
            if np.hypot(*(xy - ego_xy)) > 60.0 and (not len(others) or np.min(np.hypot(*(others - xy).T)) > 12.0):
                self.junctions.release(n)
                veh.lane[n], veh.s[n], veh.v[n], veh.path[n] = lane, s, 0.0, [lane]
                veh.stopped_at[n], veh.stuck_s[n], veh.runner[n], veh.brake_until[n] = -1, 0.0, False, -np.inf
                self._extend_path(n)
                break
        self._update_poses()

    def clear_lane(self, lane: int, s_from: float, ego_xy: np.ndarray) -> None:
        """Relocate every NPC on ``lane`` beyond ``s_from`` (scenarios need the space)."""
        for n in np.where((self.vehicles.lane == lane) & (self.vehicles.s >= s_from))[0]:
            self.relocate(int(n), ego_xy)

    # ------------------------------------------------------------------ pedestrians
    def step_walkers(self, walkers: Walkers, dt: float, movers_xy: np.ndarray, movers_v: np.ndarray) -> None:
        """Advance pedestrians: walk segments, wait at kerbs for a gap, take a random next edge."""
        town = self.town
        waiting = np.flatnonzero(~walkers.moving & ~walkers.scripted)
        if len(waiting):
            walkers.moving[waiting[self._crossing_clear([town.walk_edges[e] for e in walkers.edge[waiting]], movers_xy, movers_v)]] = True
        walkers.s = walkers.s + np.where(walkers.moving, walkers.speed * dt, 0.0)
        done = walkers.moving & (walkers.s >= walkers.seg_length)
        for n in np.where(done)[0]:
            if walkers.scripted[n]:
                walkers.moving[n] = False
                continue
            node = int(walkers.node[n])
            options = [e for e in town.walk_adjacency[node] if e != walkers.edge[n]] or [int(walkers.edge[n])]
            walkers.enter_edge(int(n), town.walk_edges[options[int(self.rng.integers(len(options)))]], node)
        walkers.update_poses()

    def _crossing_clear(self, edges, movers_xy: np.ndarray, movers_v: np.ndarray) -> np.ndarray:
        """Per walk edge, whether it may be entered: no vehicle reaches its middle within the gap
        time, none is within 4 m, and none is pulling away at the kerb."""
        if not len(movers_xy):
            return np.ones(len(edges), bool)
        mid = np.array([e.points.mean(axis=0) for e in edges]).reshape(-1, 2)
        d = np.hypot(movers_xy[None, :, 0] - mid[:, 0, None], movers_xy[None, :, 1] - mid[:, 1, None])
        time_to = np.where(movers_v > 0.5, (d - 6.0) / np.maximum(movers_v, 0.5), np.inf)
        starting = (d < 9.0) & (movers_v > 0.05)  # a car pulling away at the kerb
        return ((time_to > self.cfg.crossing_gap_s) | (d > 40.0)).all(axis=1) & (d > 4.0).all(axis=1) & ~starting.any(axis=1)

    def render_boxes(self) -> Boxes:
        veh = self.vehicles
        return Boxes.build(veh.xy, veh.heading, veh.length, veh.width, Vehicles.HEIGHT, color=veh.color, cls=OBJECT)
