"""Traffic lights, stop signs, static props and pedestrians.

Lights follow split phasing: at a signalised junction each arm in turn is green, then yellow, then
all-red, so the plan alone never lets conflicting streams enter together. Each junction has its own
offset, drawn with the town, so there are no green waves. Pedestrians walk the sidewalk graph of
the town and cross at crosswalks when the approaching traffic leaves them a gap.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import IntEnum
from functools import cached_property

import numpy as np

from robustdrive.sim.boxes import SHAPE_OCTAGON, Boxes
from robustdrive.sim.geometry import box_corners
from robustdrive.sim.town import ARM_VEC, OBJECT, OTHER, StaticProp, Town, right_of


class LightState(IntEnum):
    """State of the light governing a lane, as in ``info["privileged"]["light_state"]``."""

    NONE = 0
    RED = 1
    YELLOW = 2
    GREEN = 3


@dataclass(frozen=True)
class PhasePlan:
    """Split-phase timing of one signalised junction [s]."""

    green_s: float = 7.0
    yellow_s: float = 3.0  # CARLA's default amber time
    all_red_s: float = 1.0

    @property
    def slot_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s

    def _local(self, t: float, slot: int, n_slots: int, offset_s: float) -> float:
        return (t + offset_s) % (self.slot_s * n_slots) - slot * self.slot_s

    def state(self, t: float, slot: int, n_slots: int, offset_s: float) -> LightState:
        local = self._local(t, slot, n_slots, offset_s)
        if 0.0 <= local < self.green_s:
            return LightState.GREEN
        if self.green_s <= local < self.green_s + self.yellow_s:
            return LightState.YELLOW
        return LightState.RED

    def time_to_red(self, t: float, slot: int, n_slots: int, offset_s: float) -> float:
        """Seconds until the light turns red (0 while red)."""
        local = self._local(t, slot, n_slots, offset_s)
        return max(0.0, self.green_s + self.yellow_s - local) if 0.0 <= local < self.green_s + self.yellow_s else 0.0


@dataclass(frozen=True)
class TrafficLight:
    """The light of one junction arm; it governs every lane arriving on that arm."""

    id: int
    junction: int
    arm: str
    lanes: tuple[int, ...]
    slot: int
    n_slots: int
    offset_s: float
    heads: tuple[tuple[float, float, float], ...]  # (x, y, z) of the lamp heads: over the stop line, far side
    yaw: float  # heading the heads face (towards approaching traffic)


@dataclass(frozen=True)
class StopSign:
    """A stop sign with its trigger zone: the last ``zone_m`` metres of each lane of its arm."""

    id: int
    junction: int
    arm: str
    lanes: tuple[int, ...]
    position: tuple[float, float]
    yaw: float
    zone_m: float = 6.0


class Signals:
    """Every traffic light and stop sign of a town, with their static props."""

    def __init__(self, town: Town, plan: PhasePlan = PhasePlan()):
        self.town = town
        self.plan = plan
        self.lights: list[TrafficLight] = []
        self.stops: list[StopSign] = []
        self.light_of_lane: dict[int, int] = {}
        self.stop_of_lane: dict[int, int] = {}
        self._states_at: tuple[float, dict[int, LightState]] = (float("nan"), {})  # light states of one time
        for junction in town.junctions:
            if junction.kind == "signal":
                for slot, arm in enumerate(junction.arms):
                    self._add_light(junction, arm, slot)
            elif junction.kind == "stop":
                for arm in junction.arms:
                    lanes = junction.in_lanes[arm]
                    if town.lanes[lanes[0]].control == "stop":
                        self._add_stop(junction, arm)
        for lid, lane in enumerate(town.lanes):
            lane.light_id = self.light_of_lane.get(lid, -1)
            lane.stop_id = self.stop_of_lane.get(lid, -1)

    def _add_light(self, junction, arm: str, slot: int) -> None:
        lanes = tuple(junction.in_lanes[arm])
        outer = self.town.lanes[lanes[-1]]
        inner = self.town.lanes[lanes[0]]
        travel = -ARM_VEC[arm]
        near_xy = (outer.points[-1] + inner.points[-1]) / 2
        far_xy = junction.center - ARM_VEC[arm] * junction.approach_dist[arm] + right_of(travel) * (outer.width * len(lanes) + 1.5)
        heads = ((float(near_xy[0]), float(near_xy[1]), 5.2), (float(far_xy[0]), float(far_xy[1]), 3.6))
        light = TrafficLight(len(self.lights), junction.id, arm, lanes, slot, len(junction.arms), junction.light_offset_s, heads,
                             float(np.arctan2(-travel[1], -travel[0])))
        self.lights.append(light)
        for lid in lanes:
            self.light_of_lane[lid] = light.id

    def _add_stop(self, junction, arm: str) -> None:
        lanes = tuple(junction.in_lanes[arm])
        outer = self.town.lanes[lanes[-1]]
        travel = -ARM_VEC[arm]
        pos = outer.points[-1] + right_of(travel) * (outer.width / 2 + 1.2) - travel * 1.0
        sign = StopSign(len(self.stops), junction.id, arm, lanes, (float(pos[0]), float(pos[1])), float(np.arctan2(-travel[1], -travel[0])))
        self.stops.append(sign)
        for lid in lanes:
            self.stop_of_lane[lid] = sign.id

    @cached_property
    def head_boxes(self) -> tuple[Boxes, list[int]]:
        """The signal heads' geometry (housing, plate, housing, plate, ...; plates uncoloured) and
        the light of each plate: it never changes, so the per-frame render only recolours it."""
        xy, yaw, z0, plate_light = [], [], [], []
        for light in self.lights:
            facing = np.array([np.cos(light.yaw), np.sin(light.yaw)])
            for x, y, z in light.heads:
                xy += [(x, y), tuple(np.array([x, y]) + facing * 0.2)]
                yaw += [light.yaw, light.yaw]
                z0 += [z - 0.05, z]
                plate_light.append(light.id)
        housing = np.arange(len(xy)) % 2 == 0
        boxes = Boxes.build(np.array(xy).reshape(-1, 2), yaw, np.where(housing, 0.35, 0.05), np.where(housing, 1.1, 0.95),
                            np.where(housing, 1.3, 1.2), z0=z0, color=HOUSING_COLOR, cls=OTHER, emissive=~housing)
        return boxes, plate_light

    def light_state(self, light_id: int, t: float) -> LightState:
        """The state of light ``light_id`` at time ``t`` (NONE for -1); asked dozens of times a tick
        (every NPC approaching a signal, the ego, the criteria, the camera), so kept per time."""
        if light_id < 0:
            return LightState.NONE
        at, states = self._states_at
        if at != t:
            states = {}
            self._states_at = (t, states)
        state = states.get(light_id)
        if state is None:
            light = self.lights[light_id]
            state = states[light_id] = self.plan.state(t, light.slot, light.n_slots, light.offset_s)
        return state

    def time_to_red(self, light_id: int, t: float) -> float:
        light = self.lights[light_id]
        return self.plan.time_to_red(t, light.slot, light.n_slots, light.offset_s)

    def lane_light_state(self, lane_id: int, t: float) -> LightState:
        return self.light_state(self.light_of_lane.get(lane_id, -1), t)

    def in_stop_zone(self, stop_id: int, lane_id: int, s: float, lateral: float) -> bool:
        """Whether a lane position lies in a stop sign's trigger zone."""
        sign = self.stops[stop_id]
        lane = self.town.lanes[lane_id]
        return lane_id in sign.lanes and lane.length - sign.zone_m <= s <= lane.length + 0.5 and abs(lateral) <= lane.width / 2


def street_props(town: Town, signals: Signals, rng: np.random.Generator) -> list[StaticProp]:
    """Light poles, stop-sign posts and a row of trees along the outer edge of the sidewalks."""
    props: list[StaticProp] = []
    for light in signals.lights:
        for x, y, _ in light.heads:
            lane = town.lanes[light.lanes[-1]]
            h = lane.headings[-1]
            side = np.array([-np.sin(h), np.cos(h)])
            base = np.array([x, y])
            base = base + side * (np.dot(lane.points[-1] - base, side) + lane.width / 2 + 1.0) if light.heads.index((x, y, _)) == 0 else base
            props.append(StaticProp("pole", (float(base[0]), float(base[1])), 0.0, 0.35, 0.35, 5.6, (60, 60, 60)))
    for sign in signals.stops:
        props.append(StaticProp("sign_post", sign.position, sign.yaw, 0.15, 0.15, 2.0, (150, 150, 150)))
    for edge in town.walk_edges:
        if edge.crosswalk >= 0:
            continue
        a, b = edge.points
        length = edge.length
        if length < 20:
            continue
        direction = (b - a) / length
        outward = _outward(town, a, b)
        for d in np.arange(8.0, length - 8.0, float(rng.uniform(14, 22))):
            p = a + direction * d + outward * 1.6
            props.append(StaticProp("tree", (float(p[0]), float(p[1])), 0.0, 0.5, 0.5, 4.5, (70, 110, 50)))
    return props


def _outward(town: Town, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unit normal of a sidewalk segment pointing away from the road."""
    mid = (a + b) / 2
    direction = (b - a) / np.linalg.norm(b - a)
    normal = np.array([-direction[1], direction[0]])
    _, d_plus, _ = town.index.nearest(mid + normal * 2.0)
    _, d_minus, _ = town.index.nearest(mid - normal * 2.0)
    return normal if d_plus > d_minus else -normal


@dataclass
class Walkers:
    """Pedestrians as arrays; each walks one straight segment at a time.

    Graph walkers follow the town's sidewalk graph (``edge`` >= 0): at a segment end they take a
    random next edge, and before a crosswalk they wait for a gap. ``scripted`` walkers (scenario
    "pedestrian steps out", ``edge`` = -1) wait until triggered, walk their one segment and stop.
    """

    seg: np.ndarray  # (N, 2, 2) current segment, from -> to
    s: np.ndarray  # (N,) metres walked along it
    speed: np.ndarray  # (N,) walking speed when moving [m/s]
    edge: np.ndarray  # (N,) sidewalk-graph edge, -1 for scripted walkers
    node: np.ndarray  # (N,) graph node the segment leads to (-1 for scripted)
    moving: np.ndarray  # (N,) bool: False while waiting
    scripted: np.ndarray  # (N,) bool
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    heading: np.ndarray = field(default_factory=lambda: np.zeros(0))

    LENGTH = 0.5
    WIDTH = 0.5
    HEIGHT = 1.75

    def __post_init__(self) -> None:
        self.update_poses()

    @property
    def seg_length(self) -> np.ndarray:
        return np.hypot(*(self.seg[:, 1] - self.seg[:, 0]).T)

    def update_poses(self) -> None:
        """Positions and headings from (segment, s), for every walker at once."""
        d = self.seg[:, 1] - self.seg[:, 0]
        length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
        self.xy = self.seg[:, 0] + d * np.minimum(self.s / length, 1.0)[:, None]
        self.heading = np.arctan2(d[:, 1], d[:, 0])

    @property
    def velocity(self) -> np.ndarray:
        v = np.where(self.moving, self.speed, 0.0)
        return np.stack([np.cos(self.heading), np.sin(self.heading)], -1) * v[:, None]

    def on_crosswalk(self, town: Town) -> np.ndarray:
        """Crosswalk id each walker is crossing on (-1 if none); scripted walkers are handled as
        obstacles, not as crosswalk users."""
        cw = np.full(len(self.xy), -1)
        for n in np.where((self.edge >= 0) & self.moving)[0]:
            cw[n] = town.walk_edges[self.edge[n]].crosswalk
        return cw

    def corners(self) -> np.ndarray:
        return box_corners(self.xy, self.heading, np.full(len(self.xy), self.LENGTH), np.full(len(self.xy), self.WIDTH))

    def enter_edge(self, n: int, edge, from_node: int) -> None:
        """Start walking ``edge`` away from ``from_node``; crosswalks start with a wait."""
        forward = edge.a == from_node
        a, b = (edge.points[0], edge.points[1]) if forward else (edge.points[1], edge.points[0])
        self.seg[n] = (a, b)
        self.s[n] = 0.0
        self.edge[n] = edge.id
        self.node[n] = edge.b if forward else edge.a
        self.moving[n] = edge.crosswalk < 0


def spawn_walkers(town: Town, n: int, rng: np.random.Generator) -> Walkers:
    """Place ``n`` pedestrians on random sidewalk edges (not on crosswalks)."""
    sidewalks = [e for e in town.walk_edges if e.crosswalk < 0]
    lengths = np.array([e.length for e in sidewalks])
    pick = rng.choice(len(sidewalks), size=n, p=lengths / lengths.sum())
    forward = rng.random(n) < 0.5
    seg = np.array([sidewalks[k].points if f else sidewalks[k].points[::-1] for k, f in zip(pick, forward)]).reshape(n, 2, 2)
    return Walkers(
        seg=seg, s=rng.random(n) * lengths[pick], speed=rng.uniform(1.0, 1.6, n),
        edge=np.array([sidewalks[k].id for k in pick], dtype=np.int64).reshape(n),
        node=np.array([sidewalks[k].b if f else sidewalks[k].a for k, f in zip(pick, forward)], dtype=np.int64).reshape(n),
        moving=np.ones(n, bool), scripted=np.zeros(n, bool),
    )


def add_scripted_walker(w: Walkers, start: np.ndarray, end: np.ndarray, speed: float) -> int:
    """Append a walker that waits at ``start`` until triggered, then walks straight to ``end``."""
    w.seg = np.concatenate([w.seg, np.array([[start, end]], float)])
    w.s = np.append(w.s, 0.0)
    w.speed = np.append(w.speed, speed)
    w.edge = np.append(w.edge, -1)
    w.node = np.append(w.node, -1)
    w.moving = np.append(w.moving, False)
    w.scripted = np.append(w.scripted, True)
    w.update_poses()
    return len(w.s) - 1


def walker_render_boxes(w: Walkers) -> Boxes:
    """Box arrays of the pedestrians for the sensors."""
    return Boxes.build(w.xy, w.heading, w.LENGTH, w.WIDTH, w.HEIGHT, color=(200, 80, 60), cls=OBJECT)


HOUSING_COLOR = (35, 35, 35)
LIGHT_COLORS = {LightState.RED: (255, 30, 30), LightState.YELLOW: (255, 200, 0), LightState.GREEN: (40, 255, 70)}


def light_render_boxes(signals: Signals, t: float) -> Boxes:
    """Signal heads: a dark housing with a lit plate on the face towards the traffic it governs,
    in the light's current colour (emissive, so never shaded; from behind only the housing shows)."""
    heads, plate_light = signals.head_boxes
    color = heads.color.copy()
    states = [signals.light_state(light.id, t) for light in signals.lights]
    color[1::2] = np.array([LIGHT_COLORS[states[k]] for k in plate_light], np.uint8).reshape(-1, 3)
    return replace(heads, color=color)


def prop_render_boxes(props: list[StaticProp], stops: list[StopSign]) -> Boxes:
    """Poles, posts, trees (trunk and crown), obstacles and stop-sign plates."""
    parts = []
    for p in props:
        if p.kind == "tree":
            parts.append(Boxes.build([p.xy], p.yaw, 0.4, 0.4, 2.4, color=(90, 70, 50), cls=OTHER))
            parts.append(Boxes.build([p.xy], p.yaw, 2.6, 2.6, 2.4, z0=2.2, color=p.color, cls=OTHER))
        else:
            parts.append(Boxes.build([p.xy], p.yaw, p.length, p.width, p.height, color=p.color, cls=OBJECT if p.kind == "obstacle" else OTHER))
    for sign in stops:
        parts.append(Boxes.build([sign.position], sign.yaw, 0.08, 1.1, 1.1, z0=1.4, color=(225, 25, 25), cls=OTHER, shape=SHAPE_OCTAGON, emissive=True))
    return Boxes.concat(*parts)
