"""Procedural towns on highway-env's road network.

A town is a grid of nodes: corner nodes are curved bends, the others are junctions (signalised,
stop-controlled or uncontrolled) with three or four arms. Every pair of neighbouring nodes is joined
by a two-way road with one or two lanes each way. Lanes are highway-env ``StraightLane``,
``CircularLane`` (bends) and ``PolyLaneFixedWidth`` (junction turns) in a ``RoadNetwork``; each lane
also carries a dense polyline (:class:`Lane`) that the fast parts of the simulator use.

Around the roads: sidewalks, crosswalks on every junction arm, stop lines on controlled approaches,
building blocks (static geometry) and a top-down ground raster for the sensors.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np
from highway_env.road.lane import CircularLane, LineType, PolyLaneFixedWidth, StraightLane
from highway_env.road.road import RoadNetwork

from robustdrive.sim.geometry import wrap_angle

#: Unit vectors of the four arms in the world frame (x right, y down): east, south, west, north.
ARMS = ("E", "S", "W", "N")
ARM_VEC = {"E": np.array([1.0, 0.0]), "S": np.array([0.0, 1.0]), "W": np.array([-1.0, 0.0]), "N": np.array([0.0, -1.0])}
OPPOSITE = {"E": "W", "W": "E", "N": "S", "S": "N"}

#: Semantic classes shared by the ground raster and the sensors (DESIGN §3).
DRIVABLE, NON_DRIVABLE, OBJECT, OTHER = 0, 1, 2, 3

POLYLINE_STEP_M = 0.5
"""Spacing of the dense lane polylines [m]."""


def right_of(direction: np.ndarray) -> np.ndarray:
    """Unit vector to the right of a travel direction (right-hand traffic, y-down world)."""
    return np.array([-direction[1], direction[0]])


@dataclass(frozen=True)
class TownConfig:
    """Parameters of a procedural town; every distance in metres."""

    seed: int = 0
    nx: int = 4  # junction-grid columns
    ny: int = 4  # junction-grid rows
    spacing_min_m: float = 95.0  # node spacing, drawn per column/row
    spacing_max_m: float = 135.0
    lane_width_m: float = 3.5
    p_two_lanes: float = 0.35  # probability that an avenue has two lanes each way
    p_signal: float = 0.5  # share of junctions with traffic lights
    p_stop: float = 0.35  # share with stop signs; the rest is uncontrolled
    bend_radius_m: float = 24.0  # centre-line radius of the corner bends
    sidewalk_m: float = 4.0  # sidewalk width beyond the curb
    crosswalk_m: float = 3.0  # crosswalk width
    speed_limit_mps: float = 11.0


@dataclass
class Lane:
    """A directed lane with its dense polyline and its traffic-control attributes."""

    id: int
    hw_index: tuple[str, str, int]
    kind: str  # "road", "connector" (inside a junction) or "bend"
    points: np.ndarray  # (M, 2) world positions every POLYLINE_STEP_M
    headings: np.ndarray  # (M,)
    s: np.ndarray  # (M,) arc length
    width: float
    junction: int = -1  # junction id for connectors
    maneuver: str = "follow"  # connectors: "left", "right", "straight"
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    end_junction: int = -1  # road lanes: junction at the end (-1 for bends)
    end_arm: str = ""  # arm of end_junction this lane arrives on
    control: str = "none"  # at the end: "signal", "stop", "yield", "priority" or "none"
    light_id: int = -1
    stop_id: int = -1
    crosswalks: list[tuple[int, float]] = field(default_factory=list)  # (crosswalk id, s where the lane crosses it)
    curvature: np.ndarray | None = None  # (M,) signed curvature [1/m]

    @functools.cached_property
    def length(self) -> float:
        """Arc length of the lane, m (read in every per-vehicle loop, so computed once)."""
        return float(self.s[-1])

    def position(self, s: float) -> np.ndarray:
        """World position at arc length ``s`` (clamped to the lane)."""
        return np.array([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])])

    def project(self, xy: np.ndarray) -> tuple[float, float]:
        """(arc length, signed lateral offset, positive to the right) of a world point."""
        d = np.sum((self.points - xy) ** 2, axis=1)
        i = int(np.argmin(d))
        h = self.headings[i]
        delta = xy - self.points[i]
        along = delta[0] * np.cos(h) + delta[1] * np.sin(h)
        lateral = -delta[0] * np.sin(h) + delta[1] * np.cos(h)
        return float(np.clip(self.s[i] + along, 0.0, self.length)), float(lateral)


@dataclass
class Junction:
    """A grid node: a junction or a corner bend."""

    id: int
    grid: tuple[int, int]
    center: np.ndarray
    kind: str  # "signal", "stop", "uncontrolled" or "bend"
    arms: tuple[str, ...]
    half_size: np.ndarray  # (hx, hy): half extent of the junction box (curb to curb) [m]
    approach_dist: dict[str, float] = field(default_factory=dict)  # centre -> stop line, per arm [m]
    major_axis: str = "EW"  # stop junctions: the arms without stop signs
    in_lanes: dict[str, list[int]] = field(default_factory=dict)
    out_lanes: dict[str, list[int]] = field(default_factory=dict)
    connectors: list[int] = field(default_factory=list)
    conflicts: dict[int, set[int]] = field(default_factory=dict)
    light_offset_s: float = 0.0


@dataclass(frozen=True)
class Crosswalk:
    """A zebra crossing over one junction arm, from one sidewalk corner to the other."""

    id: int
    junction: int
    arm: str
    p0: np.ndarray
    p1: np.ndarray
    width: float


@dataclass(frozen=True)
class StaticProp:
    """Static collidable geometry, rendered as a box: buildings, poles, posts, trees, obstacles."""

    kind: str  # "building", "pole", "sign_post", "tree", "obstacle"
    xy: tuple[float, float]
    yaw: float
    length: float
    width: float
    height: float
    color: tuple[int, int, int]


@dataclass(frozen=True)
class WalkEdge:
    """A pedestrian path between two sidewalk corners: a sidewalk or, if ``crosswalk >= 0``, a crossing."""

    id: int
    a: int
    b: int
    points: np.ndarray  # (2, 2) end points
    crosswalk: int = -1

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.points[1] - self.points[0]))


class LaneIndex:
    """Spatial hash over every lane point, for nearest-lane queries in O(1) (highway-env's own
    ``get_closest_lane_index`` scans every lane of the network)."""

    CELL_M = 8.0

    def __init__(self, lanes: list[Lane]):
        self.points = np.concatenate([ln.points for ln in lanes])
        self.headings = np.concatenate([ln.headings for ln in lanes])
        self.lane_of = np.concatenate([np.full(len(ln.points), ln.id) for ln in lanes])
        self.s_of = np.concatenate([ln.s for ln in lanes])
        self.width_of = np.concatenate([np.full(len(ln.points), ln.width) for ln in lanes])
        cells = np.floor(self.points / self.CELL_M).astype(np.int64)
        self._cells: dict[tuple[int, int], np.ndarray] = {}
        order = np.lexsort((cells[:, 1], cells[:, 0]))
        keys, starts = np.unique(cells[order], axis=0, return_index=True)
        ends = np.append(starts[1:], len(order))
        for k, a, b in zip(keys, starts, ends):
            self._cells[(int(k[0]), int(k[1]))] = order[a:b]

    def candidates(self, xy: np.ndarray) -> np.ndarray:
        """Indices of lane points in the 3x3 cells around ``xy``."""
        cx, cy = int(np.floor(xy[0] / self.CELL_M)), int(np.floor(xy[1] / self.CELL_M))
        parts = [self._cells[c] for c in ((cx + i, cy + j) for i in (-1, 0, 1) for j in (-1, 0, 1)) if c in self._cells]
        return np.concatenate(parts) if parts else np.empty(0, dtype=np.int64)

    def nearest(self, xy: np.ndarray, heading: float | None = None, heading_weight_m: float = 2.0) -> tuple[int, float, float]:
        """(point index, distance [m], heading difference [rad]) of the nearest lane point; with a
        heading, the distance is penalised by ``heading_weight_m`` per radian of misalignment."""
        idx = self.candidates(xy)
        if len(idx) == 0:
            return -1, float("inf"), 0.0
        d = np.hypot(self.points[idx, 0] - xy[0], self.points[idx, 1] - xy[1])
        dh = np.zeros_like(d) if heading is None else np.abs(wrap_angle(self.headings[idx] - heading))
        k = int(np.argmin(d + heading_weight_m * dh))
        return int(idx[k]), float(d[k]), float(dh[k])


def _polyline(lane, step: float = POLYLINE_STEP_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense (points, headings, s) of a highway-env lane, resampled to uniform arc-length spacing
    so that positions can be interpolated by index."""
    fine = np.linspace(0.0, lane.length, max(8, int(np.ceil(lane.length / step * 4)) + 1))
    pts = np.array([lane.position(v, 0.0) for v in fine])
    seg = np.diff(pts, axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / step)) + 1))
    pts = np.stack([np.interp(s, arc, pts[:, 0]), np.interp(s, arc, pts[:, 1])], -1)
    heads = np.arctan2(np.gradient(pts[:, 1]), np.gradient(pts[:, 0]))
    return pts, heads, s


def _curvature(headings: np.ndarray, s: np.ndarray) -> np.ndarray:
    dh = np.gradient(np.unwrap(headings))
    ds = np.maximum(np.gradient(s), 1e-6)
    return dh / ds


def _bezier(p0, p1, p2, p3, n: int = 40) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


def _line_intersection(p: np.ndarray, u: np.ndarray, q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Intersection of the lines p + a u and q + b v (non-parallel)."""
    a = np.linalg.solve(np.column_stack([u, -v]), q - p)[0]
    return p + a * u


class Town:
    """A generated town: road network, lanes, junctions, crosswalks, buildings and ground raster."""

    def __init__(self, name: str, config: TownConfig):
        self.name = name
        self.config = config
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x70A1]))
        self.xs = np.concatenate([[0.0], np.cumsum(rng.uniform(config.spacing_min_m, config.spacing_max_m, config.nx - 1))])
        self.ys = np.concatenate([[0.0], np.cumsum(rng.uniform(config.spacing_min_m, config.spacing_max_m, config.ny - 1))])
        # Border avenues are single-lane; inner ones draw one or two lanes each way.
        self.col_lanes = [1 if i in (0, config.nx - 1) else 1 + int(rng.random() < config.p_two_lanes) for i in range(config.nx)]
        self.row_lanes = [1 if j in (0, config.ny - 1) else 1 + int(rng.random() < config.p_two_lanes) for j in range(config.ny)]
        self.network = RoadNetwork()
        self.lanes: list[Lane] = []
        self.junctions: list[Junction] = []
        self.crosswalks: list[Crosswalk] = []
        self._node_id: dict[tuple[int, int], int] = {}
        self._roads: list[tuple[np.ndarray, float]] = []  # (centre-line polyline, half-width) for the raster
        self._build_nodes(rng)
        self._build_roads()
        self._build_connectors()
        self._build_crosswalks()
        self.walk_nodes, self.walk_edges = self._build_sidewalk_graph()
        self.walk_adjacency: list[list[int]] = [[] for _ in self.walk_nodes]
        for e in self.walk_edges:
            self.walk_adjacency[e.a].append(e.id)
            self.walk_adjacency[e.b].append(e.id)
        for ln in self.lanes:
            ln.curvature = _curvature(ln.headings, ln.s)
        self.index = LaneIndex(self.lanes)
        self.buildings = self._build_buildings(rng)
        lo = np.array([self.xs[0], self.ys[0]]) - 60.0
        hi = np.array([self.xs[-1], self.ys[-1]]) + 60.0
        self.bounds = (lo, hi)
        self._ground = None

    # ------------------------------------------------------------------ construction
    def _half_widths(self, i: int, j: int) -> tuple[float, float]:
        """(half-width of the N-S road, half-width of the E-W road) through node (i, j)."""
        w = self.config.lane_width_m
        return self.col_lanes[i] * w, self.row_lanes[j] * w

    def _build_nodes(self, rng: np.random.Generator) -> None:
        cfg = self.config
        n = cfg.nx * cfg.ny - 4
        n_signal, n_stop = round(cfg.p_signal * n), round(cfg.p_stop * n)
        kinds = ["signal"] * n_signal + ["stop"] * n_stop + ["uncontrolled"] * (n - n_signal - n_stop)
        rng.shuffle(kinds)
        for j in range(cfg.ny):
            for i in range(cfg.nx):
                arms = tuple(a for a, ok in (("E", i < cfg.nx - 1), ("S", j < cfg.ny - 1), ("W", i > 0), ("N", j > 0)) if ok)
                corner = i in (0, cfg.nx - 1) and j in (0, cfg.ny - 1)
                kind = "bend" if corner else kinds.pop()
                hv, hh = self._half_widths(i, j)
                center = np.array([self.xs[i], self.ys[j]])
                junction = Junction(
                    id=len(self.junctions), grid=(i, j), center=center, kind=kind, arms=arms,
                    half_size=np.array([hv + 0.5, hh + 0.5]),
                    major_axis=("EW" if rng.random() < 0.5 else "NS") if len(arms) == 4 else ("EW" if {"E", "W"} <= set(arms) else "NS"),
                    light_offset_s=float(rng.uniform(0.0, 60.0)),
                )
                for a in arms:
                    if kind == "bend":
                        junction.approach_dist[a] = cfg.bend_radius_m
                    else:
                        across = hv if a in ("E", "W") else hh
                        junction.approach_dist[a] = across + 0.5 + cfg.crosswalk_m + 1.0
                    junction.in_lanes[a] = []
                    junction.out_lanes[a] = []
                self._node_id[(i, j)] = junction.id
                self.junctions.append(junction)

    def _add_lane(self, frm: str, to: str, hw_lane, kind: str, width: float, **attrs) -> Lane:
        """Add a lane to the network; its index is highway-env's (from, to, position in the road)."""
        k = len(self.network.graph.get(frm, {}).get(to, []))
        self.network.add_lane(frm, to, hw_lane)
        pts, heads, s = _polyline(hw_lane)
        lane = Lane(id=len(self.lanes), hw_index=(frm, to, k), kind=kind, points=pts, headings=heads, s=s, width=width, **attrs)
        self.lanes.append(lane)
        return lane

    def _build_roads(self) -> None:
        cfg = self.config
        w = cfg.lane_width_m
        for junction in self.junctions:
            i, j = junction.grid
            for arm in junction.arms:
                if arm not in ("E", "S"):
                    continue  # each undirected road once, from its west/north end
                ni, nj = (i + 1, j) if arm == "E" else (i, j + 1)
                other = self.junctions[self._node_id[(ni, nj)]]
                back = OPPOSITE[arm]
                u = ARM_VEC[arm]
                a = junction.center + u * junction.approach_dist[arm]
                b = other.center - u * other.approach_dist[back]
                n = self.row_lanes[j] if arm == "E" else self.col_lanes[i]
                self._roads.append((np.array([a, b]), n * w))
                for src, dst, src_arm, dst_arm in ((junction, other, arm, back), (other, junction, back, arm)):
                    t = ARM_VEC[src_arm]
                    start_c = src.center + t * src.approach_dist[src_arm]
                    end_c = dst.center + ARM_VEC[dst_arm] * dst.approach_dist[dst_arm]
                    for k in range(n):
                        off = right_of(t) * (k + 0.5) * w
                        line_types = (LineType.CONTINUOUS if k == 0 else LineType.STRIPED, LineType.CONTINUOUS if k == n - 1 else LineType.NONE)
                        hw = StraightLane(start_c + off, end_c + off, width=w, line_types=line_types, speed_limit=cfg.speed_limit_mps)
                        control = self._control_of(dst, dst_arm)
                        lane = self._add_lane(
                            f"{src.id}:{src_arm}:out", f"{dst.id}:{dst_arm}:in", hw, "road", w,
                            end_junction=dst.id if dst.kind != "bend" else -1, end_arm=dst_arm, control=control,
                        )
                        src.out_lanes[src_arm].append(lane.id)
                        dst.in_lanes[dst_arm].append(lane.id)

    @staticmethod
    def _control_of(junction: Junction, arm: str) -> str:
        if junction.kind == "signal":
            return "signal"
        if junction.kind == "stop":
            return "priority" if (arm in ("E", "W")) == (junction.major_axis == "EW") else "stop"
        if junction.kind == "uncontrolled":
            return "yield"
        return "none"

    def _build_connectors(self) -> None:
        cfg = self.config
        w = cfg.lane_width_m
        for junction in self.junctions:
            for a_in in junction.arms:
                t = -ARM_VEC[a_in]  # travel direction when arriving on arm a_in
                for a_out in junction.arms:
                    if a_out == a_in:
                        continue
                    u = ARM_VEC[a_out]
                    cross = t[0] * u[1] - t[1] * u[0]
                    maneuver = "straight" if abs(cross) < 1e-9 else ("right" if cross > 0 else "left")
                    ins, outs = junction.in_lanes[a_in], junction.out_lanes[a_out]
                    # Lane k feeds lane k; where the counts differ, the extra lanes pair with the
                    # nearest one, so every lane is reachable and every lane has a way out.
                    pairs = sorted({(k, min(k, len(outs) - 1)) for k in range(len(ins))} | {(min(j, len(ins) - 1), j) for j in range(len(outs))})
                    for k, k_out in pairs:
                        src, dst = self.lanes[ins[k]], self.lanes[outs[k_out]]
                        p, q = src.points[-1], dst.points[0]
                        if junction.kind == "bend":
                            center = junction.center + (ARM_VEC[a_in] + u) * cfg.bend_radius_m
                            radius = float(np.linalg.norm(p - center))
                            phase0 = float(np.arctan2(*(p - center)[::-1]))
                            phase1 = float(np.arctan2(*(q - center)[::-1]))
                            clockwise = maneuver == "right"
                            dphi = wrap_angle(phase1 - phase0)
                            hw = CircularLane(center, radius, phase0, phase0 + dphi, clockwise=clockwise, width=w, speed_limit=cfg.speed_limit_mps)
                            kind = "bend"
                        elif maneuver == "straight":
                            hw = StraightLane(p, q, width=w, line_types=(LineType.NONE, LineType.NONE), speed_limit=cfg.speed_limit_mps)
                            kind = "connector"
                        else:
                            x = _line_intersection(p, t, q, u)
                            c1, c2 = 0.552 * np.linalg.norm(x - p), 0.552 * np.linalg.norm(q - x)
                            pts = _bezier(p, p + t * c1, q - u * c2, q)
                            hw = PolyLaneFixedWidth([tuple(v) for v in pts], width=w, line_types=(LineType.NONE, LineType.NONE),
                                                    speed_limit=cfg.speed_limit_mps)
                            kind = "connector"
                        lane = self._add_lane(
                            f"{junction.id}:{a_in}:in", f"{junction.id}:{a_out}:out", hw, kind, w,
                            junction=junction.id if kind == "connector" else -1, maneuver=maneuver if kind == "connector" else "follow",
                        )
                        lane.predecessors.append(src.id)
                        lane.successors.append(dst.id)
                        src.successors.append(lane.id)
                        dst.predecessors.append(lane.id)
                        if kind == "connector":
                            junction.connectors.append(lane.id)
                        else:
                            self._roads.append((lane.points, 0.5 * w + 0.0))
            self._build_conflicts(junction)
        for junction in self.junctions:
            if junction.kind == "bend":
                # The bend's centre line, for the ground raster: the arc between the two arm ends.
                a_in, a_out = junction.arms
                center = junction.center + (ARM_VEC[a_in] + ARM_VEC[a_out]) * cfg.bend_radius_m
                p = junction.center + ARM_VEC[a_in] * cfg.bend_radius_m
                q = junction.center + ARM_VEC[a_out] * cfg.bend_radius_m
                phi0, phi1 = np.arctan2(*(p - center)[::-1]), np.arctan2(*(q - center)[::-1])
                phis = phi0 + np.linspace(0.0, 1.0, 40) * wrap_angle(phi1 - phi0)
                arc = center + cfg.bend_radius_m * np.stack([np.cos(phis), np.sin(phis)], -1)
                i, j = junction.grid
                n = self.row_lanes[j]
                self._roads.append((arc, n * w))

    def _build_conflicts(self, junction: Junction) -> None:
        """Connector pairs whose paths come closer than a car width plus margin, excluding pairs
        that leave the same entry lane (they are ordered by car following)."""
        cons = [self.lanes[c] for c in junction.connectors]
        junction.conflicts = {c.id: set() for c in cons}
        for a_i, a in enumerate(cons):
            for b in cons[a_i + 1 :]:
                if a.predecessors == b.predecessors:
                    continue
                d = np.hypot(a.points[:, None, 0] - b.points[None, :, 0], a.points[:, None, 1] - b.points[None, :, 1])
                if d.min() < 2.6:
                    junction.conflicts[a.id].add(b.id)
                    junction.conflicts[b.id].add(a.id)

    def _build_crosswalks(self) -> None:
        cfg = self.config
        for junction in self.junctions:
            if junction.kind == "bend":
                continue
            hx, hy = junction.half_size
            for arm in junction.arms:
                u = ARM_VEC[arm]
                across = hx if arm in ("E", "W") else hy
                along_half = (hy if arm in ("E", "W") else hx) + 2.0
                mid = junction.center + u * (across + 2.0)
                side = right_of(u)
                cw = Crosswalk(len(self.crosswalks), junction.id, arm, mid - side * along_half, mid + side * along_half, cfg.crosswalk_m)
                self.crosswalks.append(cw)
                for lid in junction.connectors:
                    lane = self.lanes[lid]
                    d = np.abs((lane.points - mid) @ u)
                    lat = np.abs((lane.points - mid) @ side)
                    hit = np.where((d < 0.5) & (lat < along_half))[0]
                    if len(hit):
                        lane.crosswalks.append((cw.id, float(lane.s[hit[0]])))
        for lane in self.lanes:
            lane.crosswalks.sort(key=lambda item: item[1])

    def _corner(self, junction: Junction, sx: int, sy: int) -> np.ndarray:
        """Sidewalk corner of a junction in quadrant (sx, sy), on the sidewalk's centre line."""
        return junction.center + np.array([sx * (junction.half_size[0] + 2.0), sy * (junction.half_size[1] + 2.0)])

    def _build_sidewalk_graph(self) -> tuple[np.ndarray, list[WalkEdge]]:
        """Pedestrian graph: junction corners joined by sidewalks and by crosswalks. Bends carry no
        pedestrians."""
        nodes: dict[tuple[int, int, int], int] = {}
        positions: list[np.ndarray] = []
        edges: list[WalkEdge] = []

        def node(junction: Junction, sx: int, sy: int) -> int:
            key = (junction.id, sx, sy)
            if key not in nodes:
                nodes[key] = len(positions)
                positions.append(self._corner(junction, sx, sy))
            return nodes[key]

        def edge(a: int, b: int, crosswalk: int = -1) -> None:
            edges.append(WalkEdge(len(edges), a, b, np.array([positions[a], positions[b]]), crosswalk))

        cw_of = {(cw.junction, cw.arm): cw.id for cw in self.crosswalks}
        quadrant = {"E": ((1, -1), (1, 1)), "W": ((-1, -1), (-1, 1)), "N": ((-1, -1), (1, -1)), "S": ((-1, 1), (1, 1))}
        for junction in self.junctions:
            if junction.kind == "bend":
                continue
            for arm in ARMS:
                (ax, ay), (bx, by) = quadrant[arm]
                a, b = node(junction, ax, ay), node(junction, bx, by)
                edge(a, b, cw_of[(junction.id, arm)] if arm in junction.arms else -1)
            i, j = junction.grid
            for arm, (ni, nj) in (("E", (i + 1, j)), ("S", (i, j + 1))):
                other_id = self._node_id.get((ni, nj))
                if arm not in junction.arms or other_id is None or self.junctions[other_id].kind == "bend":
                    continue
                other = self.junctions[other_id]
                sides = ((1, -1), (1, 1)) if arm == "E" else ((-1, 1), (1, 1))
                for sx, sy in sides:
                    if arm == "E":
                        edge(node(junction, 1, sy), node(other, -1, sy))
                    else:
                        edge(node(junction, sx, 1), node(other, sx, -1))
        return np.array(positions), edges

    def _build_buildings(self, rng: np.random.Generator) -> list[StaticProp]:
        """Boxes inside the blocks, kept clear of every lane and sidewalk."""
        cfg = self.config
        palette = [(150, 120, 100), (170, 160, 150), (120, 110, 130), (180, 150, 110), (110, 120, 120), (160, 100, 90)]
        out: list[StaticProp] = []
        clearance = 2 * cfg.lane_width_m + cfg.sidewalk_m + 2.0
        for i in range(-1, cfg.nx):
            for j in range(-1, cfg.ny):
                x0 = self.xs[i] if i >= 0 else self.xs[0] - 55.0
                x1 = self.xs[i + 1] if i + 1 < cfg.nx else self.xs[-1] + 55.0
                y0 = self.ys[j] if j >= 0 else self.ys[0] - 55.0
                y1 = self.ys[j + 1] if j + 1 < cfg.ny else self.ys[-1] + 55.0
                for _ in range(12):
                    length, width = rng.uniform(10, 28), rng.uniform(10, 22)
                    cx, cy = rng.uniform(x0 + 10, x1 - 10), rng.uniform(y0 + 10, y1 - 10)
                    corners = np.array([[cx + sx * length / 2, cy + sy * width / 2] for sx in (-1, 0, 1) for sy in (-1, 0, 1)])
                    if any(self.index.nearest(c)[1] < clearance for c in corners):
                        continue
                    if any(abs(cx - b.xy[0]) < (length + b.length) / 2 + 2 and abs(cy - b.xy[1]) < (width + b.width) / 2 + 2 for b in out):
                        continue
                    color = palette[int(rng.integers(len(palette)))]
                    out.append(StaticProp("building", (float(cx), float(cy)), 0.0, float(length), float(width), float(rng.uniform(6, 22)), color))
        return out

    # ------------------------------------------------------------------ queries
    def lane_by_hw_index(self, index: tuple[str, str, int]) -> Lane:
        for lane in self.lanes:
            if lane.hw_index == index:
                return lane
        raise KeyError(f"no lane {index} in town {self.name!r}")

    def stop_line(self, lane: Lane) -> tuple[np.ndarray, np.ndarray]:
        """End points of the stop line across a road lane's end (the lane's full width)."""
        end, h = lane.points[-1], lane.headings[-1]
        side = np.array([-np.sin(h), np.cos(h)]) * lane.width / 2
        return end - side, end + side

    @property
    def ground(self):
        """The top-down ground raster (built on first use; it is only needed by the sensors)."""
        if self._ground is None:
            from robustdrive.sim.sensors import GroundMap

            rgb, classes, origin, res = self.rasterize()
            self._ground = GroundMap(rgb=rgb, classes=classes, origin_xy=origin, resolution_m=res)
        return self._ground

    def rasterize(self, resolution_m: float = 0.25) -> tuple[np.ndarray, np.ndarray, tuple[float, float], float]:
        """Draw the ground: grass, sidewalks, asphalt, lane markings, stop lines and crosswalks."""
        cfg = self.config
        lo, hi = self.bounds
        size = np.ceil((hi - lo) / resolution_m).astype(int)
        rgb = np.empty((size[1], size[0], 3), np.uint8)
        rgb[:] = (86, 125, 70)
        classes = np.full((size[1], size[0]), NON_DRIVABLE, np.uint8)
        shift = 4
        scale = (1 << shift) / resolution_m

        def px(points: np.ndarray) -> np.ndarray:
            return np.round((np.asarray(points) - lo) * scale).astype(np.int32).reshape(-1, 1, 2)

        def thick(points, width_m, color, cls=None):
            t = max(1, int(round(width_m / resolution_m)))
            cv2.polylines(rgb, [px(points)], False, color, t, cv2.LINE_8, shift)
            if cls is not None:
                cv2.polylines(classes, [px(points)], False, int(cls), t, cv2.LINE_8, shift)

        def rect(center, half, color, cls=None):
            c = np.asarray(center)
            pts = np.array([c + [-half[0], -half[1]], c + [half[0], -half[1]], c + [half[0], half[1]], c + [-half[0], half[1]]])
            cv2.fillPoly(rgb, [px(pts)], color, cv2.LINE_8, shift)
            if cls is not None:
                cv2.fillPoly(classes, [px(pts)], int(cls), cv2.LINE_8, shift)

        sidewalk, asphalt = (165, 165, 160), (70, 70, 74)
        for points, half in self._roads:
            thick(points, 2 * (half + cfg.sidewalk_m), sidewalk)
        for junction in self.junctions:
            if junction.kind != "bend":
                rect(junction.center, junction.half_size + cfg.crosswalk_m + 1.0 + cfg.sidewalk_m, sidewalk)
        for points, half in self._roads:
            thick(points, 2 * half, asphalt, DRIVABLE)
        for junction in self.junctions:
            if junction.kind != "bend":
                hx, hy = junction.half_size
                rect(junction.center, (hx, hy + cfg.crosswalk_m + 1.0), asphalt, DRIVABLE)
                rect(junction.center, (hx + cfg.crosswalk_m + 1.0, hy), asphalt, DRIVABLE)
        # Markings: centre lines (yellow), lane dividers (white, dashed), stop lines, zebras.
        for lane in self.lanes:
            if lane.kind == "connector":
                continue
            h = lane.headings
            left = np.stack([np.sin(h), -np.cos(h)], -1)
            k = lane.hw_index[2]
            edge = lane.points + left * lane.width / 2
            if k == 0:
                thick(edge, 0.15, (220, 190, 40))
            else:
                for a in range(0, len(edge) - 6, 12):
                    thick(edge[a : a + 6], 0.15, (230, 230, 230))
            if lane.control in ("signal", "stop"):
                p0, p1 = self.stop_line(lane)
                thick(np.array([p0, p1]), 0.5, (240, 240, 240))
        for cw in self.crosswalks:
            direction = (cw.p1 - cw.p0) / np.linalg.norm(cw.p1 - cw.p0)
            n = int(np.linalg.norm(cw.p1 - cw.p0) // 1.0)
            normal = np.array([direction[1], -direction[0]])
            for m in range(1, n - 1, 2):
                c = cw.p0 + direction * (m + 0.5)
                thick(np.array([c - normal * cw.width / 2 * 0.9, c + normal * cw.width / 2 * 0.9]), 0.5, (235, 235, 235))
        for b in self.buildings:
            rect(b.xy, (b.length / 2, b.width / 2), (90, 85, 80), OTHER)
        return rgb, classes, (float(lo[0]), float(lo[1])), resolution_m


#: The named towns: eight training towns and the held-out evaluation town (Town05's role).
TOWNS: dict[str, TownConfig] = {
    **{f"train{k:02d}": TownConfig(seed=100 + k, nx=4 + k % 2, ny=4 + (k // 2) % 2) for k in range(8)},
    "eval": TownConfig(seed=5, nx=5, ny=5),
}


@functools.lru_cache(maxsize=4)
def make_town(name: str) -> Town:
    """Build (and cache) a named town; unknown names raise a ValueError listing the valid ones."""
    if name not in TOWNS:
        raise ValueError(f"unknown town {name!r}; valid towns: {', '.join(TOWNS)}")
    return Town(name, TOWNS[name])
