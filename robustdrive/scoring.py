"""CARLA leaderboard scoring: Driving Score, Route Completion and Infraction Penalty.

The arithmetic follows the CARLA leaderboard's ``statistics_manager.py`` to the bit, so that numbers
produced here can be compared with published leaderboard results:

* ``"lb1"`` (default): leaderboard 1.0. Geometric penalties, ``ROUTE_COMPLETED`` marks success, no
  rounding, infractions "per km" are a sum of per-route rates.
* ``"lb2"``: leaderboard 2.0. Adds min-speed / yield-to-emergency-vehicle / scenario-timeout
  infractions, success is ``RC >= 100``, scores rounded to 6 dp, a ``Perfect`` status, and
  infractions per km over the total distance driven.
* ``"lb21"``: leaderboard 2.1. As 2.0, but collision-type penalties combine harmonically,
  ``1 / (1 + sum of weights)``, instead of multiplying.

The simulator emits :class:`Event` s in the order its criteria report them; a :class:`RouteRecord`
bundles one route's events, and :func:`score_route` / :func:`score_global` turn them into scores.
:func:`to_leaderboard_json` writes the leaderboard's ``simulation_results.json`` layout so that
existing leaderboard tools can read robustdrive results.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

__all__ = [
    "LB1_INFRACTION_KEYS",
    "LB2_INFRACTION_KEYS",
    "MODES",
    "Event",
    "EventType",
    "GlobalScore",
    "RouteRecord",
    "RouteScore",
    "leaderboard_route_id",
    "read_leaderboard_records",
    "route_length",
    "score_global",
    "score_route",
    "to_leaderboard_json",
    "write_leaderboard_json",
]

MODES: tuple[str, ...] = ("lb1", "lb2", "lb21")


class EventType(str, Enum):
    """Traffic events reported by the route criteria (scenario_runner's ``TrafficEventType``)."""

    COLLISION_PEDESTRIAN = "collision_pedestrian"
    COLLISION_VEHICLE = "collision_vehicle"
    COLLISION_STATIC = "collision_static"
    TRAFFIC_LIGHT_INFRACTION = "traffic_light_infraction"
    STOP_INFRACTION = "stop_infraction"
    OUTSIDE_ROUTE_LANES_INFRACTION = "outside_route_lanes_infraction"
    ROUTE_DEVIATION = "route_deviation"
    VEHICLE_BLOCKED = "vehicle_blocked"
    ROUTE_COMPLETION = "route_completion"
    ROUTE_COMPLETED = "route_completed"
    MIN_SPEED_INFRACTION = "min_speed_infraction"
    YIELD_TO_EMERGENCY_VEHICLE = "yield_to_emergency_vehicle"
    SCENARIO_TIMEOUT = "scenario_timeout"


_ET = EventType

# Leaderboard infraction keys in the order of each version's RouteRecord, which is also the order
# they appear in simulation_results.json.
LB1_INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_pedestrian",
    "collisions_vehicle",
    "collisions_layout",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "route_dev",
    "route_timeout",
    "vehicle_blocked",
)
LB2_INFRACTION_KEYS: tuple[str, ...] = (
    "collisions_layout",
    "collisions_pedestrian",
    "collisions_vehicle",
    "red_light",
    "stop_infraction",
    "outside_route_lanes",
    "min_speed_infractions",
    "yield_emergency_vehicle_infractions",
    "scenario_timeouts",
    "route_dev",
    "vehicle_blocked",
    "route_timeout",
)

_INFRACTION_KEY: Mapping[EventType, str] = MappingProxyType({
    _ET.COLLISION_STATIC: "collisions_layout",
    _ET.COLLISION_PEDESTRIAN: "collisions_pedestrian",
    _ET.COLLISION_VEHICLE: "collisions_vehicle",
    _ET.TRAFFIC_LIGHT_INFRACTION: "red_light",
    _ET.STOP_INFRACTION: "stop_infraction",
    _ET.OUTSIDE_ROUTE_LANES_INFRACTION: "outside_route_lanes",
    _ET.MIN_SPEED_INFRACTION: "min_speed_infractions",
    _ET.YIELD_TO_EMERGENCY_VEHICLE: "yield_emergency_vehicle_infractions",
    _ET.SCENARIO_TIMEOUT: "scenario_timeouts",
    _ET.ROUTE_DEVIATION: "route_dev",
    _ET.VEHICLE_BLOCKED: "vehicle_blocked",
})

# Multiplicative penalty per event (leaderboard 1.0 and 2.0).
_FACTOR: Mapping[EventType, float] = MappingProxyType({
    _ET.COLLISION_PEDESTRIAN: 0.50,
    _ET.COLLISION_VEHICLE: 0.60,
    _ET.COLLISION_STATIC: 0.65,
    _ET.TRAFFIC_LIGHT_INFRACTION: 0.70,
    _ET.STOP_INFRACTION: 0.80,
    _ET.SCENARIO_TIMEOUT: 0.70,
    _ET.YIELD_TO_EMERGENCY_VEHICLE: 0.70,
})
# Leaderboard 2.0 min-speed penalty: 1 - (1 - 0.7) * (1 - p/100), the 'decreases' rule.
_MIN_SPEED_FACTOR = 0.7

# Additive weight per event in leaderboard 2.1's 1 / (1 + sum of weights).
_WEIGHT: Mapping[EventType, float] = MappingProxyType({
    _ET.COLLISION_PEDESTRIAN: 1.0,
    _ET.COLLISION_VEHICLE: 0.7,
    _ET.COLLISION_STATIC: 0.6,
    _ET.TRAFFIC_LIGHT_INFRACTION: 0.4,
    _ET.STOP_INFRACTION: 0.25,
    _ET.SCENARIO_TIMEOUT: 0.4,
    _ET.YIELD_TO_EMERGENCY_VEHICLE: 0.4,
})
# Leaderboard 2.1 min-speed weight: 0.4 * (1 - p/100).
_MIN_SPEED_WEIGHT = 0.4

_ROUND_SCORE = 6  # leaderboard 2.x ROUND_DIGITS_SCORE
_ROUND_META = 3  # leaderboard 2.x ROUND_DIGITS (lengths, durations, std devs, rates)

_SCORE_KEYS = ("score_route", "score_penalty", "score_composed")

# (label, section, key) in the order of the leaderboard's 'labels' / 'values' lists.
_LB1_LABELS: tuple[tuple[str, str, str], ...] = (
    ("Avg. driving score", "scores", "score_composed"),
    ("Avg. route completion", "scores", "score_route"),
    ("Avg. infraction penalty", "scores", "score_penalty"),
    ("Collisions with pedestrians", "infractions", "collisions_pedestrian"),
    ("Collisions with vehicles", "infractions", "collisions_vehicle"),
    ("Collisions with layout", "infractions", "collisions_layout"),
    ("Red lights infractions", "infractions", "red_light"),
    ("Stop sign infractions", "infractions", "stop_infraction"),
    ("Off-road infractions", "infractions", "outside_route_lanes"),
    ("Route deviations", "infractions", "route_dev"),
    ("Route timeouts", "infractions", "route_timeout"),
    ("Agent blocked", "infractions", "vehicle_blocked"),
)
_LB2_LABELS: tuple[tuple[str, str, str], ...] = _LB1_LABELS + (
    ("Yield emergency vehicles infractions", "infractions", "yield_emergency_vehicle_infractions"),
    ("Scenario timeouts", "infractions", "scenario_timeouts"),
    ("Min speed infractions", "infractions", "min_speed_infractions"),
)

# Leaderboard 2.x entry statuses and whether each is eligible for the ranking.
_LB2_ELIGIBLE: Mapping[str, bool] = MappingProxyType({
    "Started": False,
    "Finished": True,
    "Rejected": False,
    "Crashed": False,
    "Invalid": False,
})
_LB1_ELIGIBLE_STATUSES = ("Finished", "Finished with agent errors")


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"unknown scoring mode {mode!r}; valid modes: {', '.join(MODES)}")


def _percentage(ev: Event) -> float:
    """The ``percentage`` an outside-lanes or min-speed event must carry."""
    if not ev.data or "percentage" not in ev.data:
        raise ValueError(f"{ev.type.value} event needs data['percentage'], got data={ev.data!r}")
    return float(ev.data["percentage"])


def _seq_sum(values: Iterable[float]) -> float:
    """Left-to-right float sum, as the leaderboard's ``+=`` loops (``sum`` may compensate)."""
    total = 0.0
    for v in values:
        total += v
    return total


@dataclass(frozen=True)
class Event:
    """One traffic event, as a route criterion reports it.

    ``data`` carries the criterion's dictionary: ``{"route_completed": RC}`` for ROUTE_COMPLETION,
    ``{"percentage": p, "distance": m}`` for OUTSIDE_ROUTE_LANES_INFRACTION (p is the share of the
    distance travelled along the route), ``{"percentage": p}`` for MIN_SPEED_INFRACTION.
    """

    type: EventType
    message: str = ""
    data: dict[str, Any] | None = None
    frame: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "type", EventType(self.type))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form; ``type`` is the lowercase value."""
        return {
            "type": self.type.value,
            "message": self.message,
            "data": None if self.data is None else dict(self.data),
            "frame": self.frame,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Event:
        """Inverse of :meth:`to_dict`."""
        data = d.get("data")
        return cls(
            type=EventType(d["type"]),
            message=str(d.get("message", "")),
            data=None if data is None else dict(data),
            frame=int(d.get("frame", 0)),
        )


@dataclass(frozen=True)
class RouteRecord:
    """Everything the scorer needs about one finished (or stopped) route.

    ``events`` are in emission order, which matters: in leaderboard 1.0 a ROUTE_COMPLETION after
    ROUTE_COMPLETED is ignored, and the last ROUTE_DEVIATION / VEHICLE_BLOCKED names the failure.
    ``timed_out`` is the route-timeout flag (the leaderboard records it apart from the events).
    ``failure_message`` is an externally caused failure such as ``"Agent crashed"``; the criteria
    overwrite it, as in the leaderboard.
    """

    route_id: str
    index: int
    route_length_m: float
    events: tuple[Event, ...] = ()
    timed_out: bool = False
    duration_game_s: float = 0.0
    duration_system_s: float = 0.0
    failure_message: str = ""

    def __post_init__(self) -> None:
        events = tuple(self.events)
        for ev in events:
            if not isinstance(ev, Event):
                raise TypeError(f"RouteRecord.events must hold Event objects, got {type(ev).__name__}")
        object.__setattr__(self, "events", events)
        length = float(self.route_length_m)
        if not math.isfinite(length) or length < 0.0:
            raise ValueError(f"route_length_m must be a finite length >= 0, got {self.route_length_m!r}")
        object.__setattr__(self, "route_length_m", length)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form with the events as dictionaries."""
        return {
            "route_id": self.route_id,
            "index": self.index,
            "route_length_m": self.route_length_m,
            "events": [ev.to_dict() for ev in self.events],
            "timed_out": self.timed_out,
            "duration_game_s": self.duration_game_s,
            "duration_system_s": self.duration_system_s,
            "failure_message": self.failure_message,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RouteRecord:
        """Inverse of :meth:`to_dict`."""
        return cls(
            route_id=d["route_id"],
            index=int(d["index"]),
            route_length_m=float(d["route_length_m"]),
            events=tuple(Event.from_dict(e) for e in d.get("events", ())),
            timed_out=bool(d.get("timed_out", False)),
            duration_game_s=float(d.get("duration_game_s", 0.0)),
            duration_system_s=float(d.get("duration_system_s", 0.0)),
            failure_message=str(d.get("failure_message", "")),
        )


@dataclass(frozen=True)
class RouteScore:
    """Scores of one route: RC in [0, 100], IP in [0, 1], DS = max(RC * IP, 0).

    ``infractions`` maps each leaderboard key of the mode to the messages of its events.
    In lb2/lb21, lengths and durations are rounded to 3 dp, as the leaderboard stores them.
    ``outside_lanes_m`` is the distance of the first outside-route-lanes event (0 if none).
    """

    route_id: str
    index: int
    mode: str
    route_completion: float
    infraction_penalty: float
    driving_score: float
    status: str
    infractions: dict[str, list[str]]
    num_infractions: int
    target_reached: bool
    route_length_m: float
    duration_game_s: float
    duration_system_s: float
    outside_lanes_m: float

    @property
    def infraction_score(self) -> float:
        """The paper's IS, which is the leaderboard's infraction penalty."""
        return self.infraction_penalty


@dataclass(frozen=True)
class GlobalScore:
    """Aggregate over ``total_routes`` routes (routes x repetitions; missing ones count 0).

    ``infractions_per_km`` follows the mode's leaderboard exactly (see :func:`score_global`);
    ``infractions_per_km_driven`` is total events / total km driven for every mode, the
    convention most papers report.
    """

    mode: str
    driving_score: float
    route_completion: float
    infraction_penalty: float
    driving_score_std: float
    route_completion_std: float
    infraction_penalty_std: float
    infractions_per_km: dict[str, float]
    infractions_per_km_driven: dict[str, float]
    km_driven: float
    status: str
    total_length_m: float
    duration_game_s: float
    duration_system_s: float
    exceptions: list[tuple[str, int, str]]
    n_routes: int
    total_routes: int
    routes: tuple[RouteScore, ...] = field(repr=False, default=())

    @property
    def infraction_score(self) -> float:
        """The paper's IS, which is the leaderboard's infraction penalty."""
        return self.infraction_penalty


def route_length(points: Any) -> float:
    """Length in metres of a polyline given as an (N, 2) or (N, 3) array of points.

    This is the leaderboard's route length when ``points`` is the route densified at 1 m.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must have shape (N, 2) or (N, 3), got {pts.shape}")
    if len(pts) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def score_route(rec: RouteRecord, mode: str = "lb1") -> RouteScore:
    """Score one route, applying the events in emission order as the leaderboard does.

    Events a leaderboard version does not know are ignored by it: the 2.0 infractions in ``lb1``,
    ``ROUTE_COMPLETED`` in ``lb2``/``lb21`` (there, completion is ``RC >= 100`` of the last
    ROUTE_COMPLETION event). ROUTE_DEVIATION, VEHICLE_BLOCKED and the timeout end the route
    without a penalty; RC stays at what was reached.
    """
    _check_mode(mode)
    lb1 = mode == "lb1"
    lb21 = mode == "lb21"
    infractions: dict[str, list[str]] = {k: [] for k in (LB1_INFRACTION_KEYS if lb1 else LB2_INFRACTION_KEYS)}
    failure = rec.failure_message
    if rec.timed_out:
        infractions["route_timeout"].append("Route timeout.")
        failure = "Agent timed out"

    penalty = 1.0
    weights = 0.0
    completion = 0.0
    reached = False
    outside_m: float | None = None
    for ev in rec.events:
        data = ev.data or {}
        if ev.type is _ET.ROUTE_COMPLETED:
            if lb1:
                completion, reached = 100.0, True
            continue
        if ev.type is _ET.ROUTE_COMPLETION:
            if lb1:
                if not reached:
                    completion = float(data.get("route_completed", 0.0))
            else:
                completion = float(data.get("route_completed", 0.0))
                reached = completion >= 100
            continue
        key = _INFRACTION_KEY[ev.type]
        if key not in infractions:
            continue
        infractions[key].append(ev.message)
        if ev.type is _ET.ROUTE_DEVIATION:
            failure = "Agent deviated from the route"
        elif ev.type is _ET.VEHICLE_BLOCKED:
            failure = "Agent got blocked"
        elif ev.type is _ET.OUTSIDE_ROUTE_LANES_INFRACTION:
            penalty *= 1 - _percentage(ev) / 100
            if outside_m is None:
                outside_m = float(data.get("distance", 0.0))
        elif ev.type is _ET.MIN_SPEED_INFRACTION:
            if lb21:
                weights += _MIN_SPEED_WEIGHT * (1 - _percentage(ev) / 100)
            else:
                penalty *= 1 - (1 - _MIN_SPEED_FACTOR) * (1 - _percentage(ev) / 100)
        elif lb21:
            weights += _WEIGHT[ev.type]
        else:
            penalty *= _FACTOR[ev.type]

    if lb21:
        penalty = penalty / (1 + weights)
    composed = max(completion * penalty, 0.0)
    length, game, system = rec.route_length_m, rec.duration_game_s, rec.duration_system_s
    if not lb1:
        completion = round(completion, _ROUND_SCORE)
        penalty = round(penalty, _ROUND_SCORE)
        composed = round(composed, _ROUND_SCORE)
        length, game, system = (round(v, _ROUND_META) for v in (length, game, system))

    num_infractions = sum(len(msgs) for msgs in infractions.values())
    if reached:
        status = "Perfect" if not lb1 and num_infractions == 0 else "Completed"
    else:
        status = "Failed - " + failure if failure else "Failed"

    return RouteScore(
        route_id=rec.route_id,
        index=rec.index,
        mode=mode,
        route_completion=completion,
        infraction_penalty=penalty,
        driving_score=composed,
        status=status,
        infractions=infractions,
        num_infractions=num_infractions,
        target_reached=reached,
        route_length_m=length,
        duration_game_s=game,
        duration_system_s=system,
        outside_lanes_m=0.0 if outside_m is None else outside_m,
    )


def _km_driven(routes: Sequence[RouteScore]) -> float:
    """Kilometres driven (L * RC), floored at 1 m as leaderboard 2.0 does to avoid dividing by 0."""
    km = _seq_sum(r.route_length_m / 1000 * r.route_completion / 100 for r in routes)
    return max(km, 0.001)


def _per_km_lb1(routes: Sequence[RouteScore]) -> dict[str, float]:
    """Leaderboard 1.0 statistics_manager's rate: a *sum* of per-route rates, not an average.

    Routes where nothing was driven are skipped (the leaderboard skips RC == 0, assuming its own
    spawn problems caused those infractions), so this number grows with the number of routes.
    """
    rates = dict.fromkeys(LB1_INFRACTION_KEYS, 0.0)
    for r in routes:
        km = r.route_completion / 100 * r.route_length_m / 1000.0
        if km == 0:
            continue
        for key in LB1_INFRACTION_KEYS:
            rates[key] += len(r.infractions[key]) / km
    return rates


def _per_km_lb2(routes: Sequence[RouteScore], km: float) -> dict[str, float]:
    """Leaderboard 2.0: total events / total km driven, rounded to 3 dp.

    ``outside_route_lanes`` is instead the total km driven outside the route lanes.
    """
    rates: dict[str, float] = {}
    for key in LB2_INFRACTION_KEYS:
        if key == "outside_route_lanes":
            total = _seq_sum(r.outside_lanes_m / 1000 if r.infractions[key] else 0.0 for r in routes)
        else:
            total = _seq_sum(len(r.infractions[key]) for r in routes) / km
        rates[key] = round(total, _ROUND_META)
    return rates


def score_global(recs: Iterable[RouteRecord], total_routes: int | None = None, mode: str = "lb1") -> GlobalScore:
    """Aggregate route scores as the leaderboard's ``compute_global_statistics``.

    Means are sums divided by ``total_routes`` (default: the number of records), so missing routes
    count 0; global DS is the mean of per-route DS, not mean RC x mean IP. The std is the sample
    std (divided by N - 1) summed over the routes present, as the leaderboard computes it; with
    N == 1 it is NaN in lb1 (the leaderboard writes 'NaN') and 0 in lb2/lb21, which also round
    the means to 6 dp and the std to 3 dp.
    """
    _check_mode(mode)
    routes = tuple(score_route(r, mode) for r in recs)
    n = len(routes)
    total = n if total_routes is None else int(total_routes)
    if total < 1 or total < n:
        raise ValueError(f"total_routes must be >= 1 and >= the number of records ({n}), got {total_routes!r}")
    lb1 = mode == "lb1"

    def values(attr: str) -> list[float]:
        return [getattr(r, attr) for r in routes]

    attrs = ("driving_score", "route_completion", "infraction_penalty")
    if lb1:
        means = {a: _seq_sum(values(a)) / float(total) for a in attrs}
    else:
        means = {a: round(_seq_sum(v / total for v in values(a)), _ROUND_SCORE) for a in attrs}

    stds: dict[str, float] = {}
    for a in attrs:
        if total == 1:
            stds[a] = math.nan if lb1 else 0.0
            continue
        spread = _seq_sum(math.pow(v - means[a], 2) for v in values(a))
        std = math.sqrt(spread / float(total - 1))
        stds[a] = std if lb1 else round(std, _ROUND_META)

    if lb1:
        failed = [r for r in routes if r.status != "Completed"]
        status = "Failed" if failed else "Completed"
    else:
        failed = [r for r in routes if "Failed" in r.status]
        if failed:
            status = "Failed"
        elif all(r.status == "Perfect" for r in routes):
            status = "Perfect"
        else:
            status = "Completed"

    km = _km_driven(routes)
    keys = LB1_INFRACTION_KEYS if lb1 else LB2_INFRACTION_KEYS
    return GlobalScore(
        mode=mode,
        driving_score=means["driving_score"],
        route_completion=means["route_completion"],
        infraction_penalty=means["infraction_penalty"],
        driving_score_std=stds["driving_score"],
        route_completion_std=stds["route_completion"],
        infraction_penalty_std=stds["infraction_penalty"],
        infractions_per_km=_per_km_lb1(routes) if lb1 else _per_km_lb2(routes, km),
        infractions_per_km_driven={k: _seq_sum(len(r.infractions[k]) for r in routes) / km for k in keys},
        km_driven=km,
        status=status,
        total_length_m=_seq_sum(values("route_length_m")),
        duration_game_s=_seq_sum(values("duration_game_s")),
        duration_system_s=_seq_sum(values("duration_system_s")),
        exceptions=[(r.route_id, r.index, r.status) for r in failed],
        n_routes=n,
        total_routes=total,
        routes=routes,
    )


def _entry_status(g: GlobalScore, entry_status: str | None) -> tuple[str, bool]:
    """Entry status and eligibility, derived from the routes unless given."""
    if g.mode == "lb1":
        if entry_status is None:
            if g.n_routes != g.total_routes:
                return "Finished with missing data", False
            if any("Agent" in r.status for r in g.routes):
                return "Finished with agent errors", True
            return "Finished", True
        return entry_status, entry_status in _LB1_ELIGIBLE_STATUSES
    if entry_status is None:
        entry_status = "Finished"
        for r in g.routes:
            if "Simulation crashed" in r.status:
                entry_status = "Crashed"
            elif "Agent's sensors were invalid" in r.status:
                entry_status = "Rejected"
        if entry_status == "Finished" and g.n_routes != g.total_routes:
            entry_status = "Invalid"
    if entry_status not in _LB2_ELIGIBLE:
        raise ValueError(f"unknown entry status {entry_status!r}; valid: {', '.join(_LB2_ELIGIBLE)}")
    return entry_status, _LB2_ELIGIBLE[entry_status]


def _route_json(r: RouteScore) -> dict[str, Any]:
    scores = {
        "score_route": r.route_completion,
        "score_penalty": r.infraction_penalty,
        "score_composed": r.driving_score,
    }
    meta = {
        "route_length": r.route_length_m,
        "duration_game": r.duration_game_s,
        "duration_system": r.duration_system_s,
    }
    infractions = {k: list(v) for k, v in r.infractions.items()}
    if r.mode == "lb1":
        return {
            "route_id": r.route_id,
            "index": r.index,
            "status": r.status,
            "infractions": infractions,
            "scores": scores,
            "meta": meta,
        }
    return {
        "index": r.index,
        "route_id": r.route_id,
        "status": r.status,
        "num_infractions": r.num_infractions,
        "infractions": infractions,
        "scores": scores,
        "meta": meta,
    }


def leaderboard_route_id(index: int) -> str:
    """The leaderboard 1.0 id of the route at ``index`` of its route file: ``RouteScenario_<index>``,
    the same for every repetition (the parsers count repetitions themselves) and matching the
    ``<route id="<index>">`` of the suite's route XML (robustdrive.sim.routes.route_xml)."""
    return f"RouteScenario_{int(index)}"


def read_leaderboard_records(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The route records of a ``simulation_results.json``, each with ``robustdrive.route_id`` and
    ``robustdrive.repetition``: as written since the ids took the leaderboard's form, or parsed
    from the ``<route>_rep<k>`` ids of older files."""
    records = []
    for rec in json.loads(Path(path).read_text())["_checkpoint"]["records"]:
        ours = rec.get("robustdrive")
        if ours is None:
            route, _, rep = str(rec["route_id"]).rpartition("_rep")
            ours = {"route_id": route, "repetition": int(rep)}
        records.append({**rec, "robustdrive": ours})
    return records


def to_leaderboard_json(
    recs: Iterable[RouteRecord],
    total_routes: int | None = None,
    mode: str = "lb1",
    entry_status: str | None = None,
    sensors: Sequence[str] = (),
    extra: Sequence[Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """The leaderboard's ``simulation_results.json`` content for these routes; ``extra`` holds keys
    added to each route's record, in the order of ``recs`` (e.g. ``timestamp``, which carla_garage's
    parser reads).

    lb1 keeps leaderboard 1.0's layout: global ``scores``, std devs as the string ``'NaN'`` when
    N == 1, ``meta.exceptions`` only when some route failed, ``values`` as '{:.3f}' strings.
    lb2/lb21 use 2.0's: ``scores_mean``, ``num_infractions`` per record, always an ``exceptions``
    list, ``values`` as ``str()`` of the rounded numbers. ``entry_status`` defaults to what the
    leaderboard would derive from the routes (e.g. missing routes, agent errors).
    """
    g = score_global(recs, total_routes, mode)
    extra = [{}] * len(g.routes) if extra is None else list(extra)
    if len(extra) != len(g.routes):
        raise ValueError(f"extra has {len(extra)} entries for {len(g.routes)} route records; give one per record")
    status, eligible = _entry_status(g, entry_status)
    scores = {
        "score_route": g.route_completion,
        "score_penalty": g.infraction_penalty,
        "score_composed": g.driving_score,
    }
    std_values = {
        "score_route": g.route_completion_std,
        "score_penalty": g.infraction_penalty_std,
        "score_composed": g.driving_score_std,
    }
    meta: dict[str, Any] = {
        "total_length": g.total_length_m,
        "duration_game": g.duration_game_s,
        "duration_system": g.duration_system_s,
    }
    exceptions = [list(e) for e in g.exceptions]
    infractions = dict(g.infractions_per_km)
    sections = {"scores": scores, "infractions": infractions}

    if mode == "lb1":
        if exceptions:
            meta["exceptions"] = exceptions
        std = {k: "NaN" if g.total_routes == 1 else std_values[k] for k in _SCORE_KEYS}
        global_record = {
            "route_id": -1,
            "index": -1,
            "status": g.status,
            "infractions": infractions,
            "scores": scores,
            "meta": meta,
            "scores_std_dev": std,
        }
        labels = _LB1_LABELS
        values = [f"{sections[sec][key]:.3f}" for _, sec, key in labels]
    else:
        meta["exceptions"] = exceptions
        order = ("score_composed", "score_route", "score_penalty")
        global_record = {
            "index": -1,
            "route_id": -1,
            "status": g.status,
            "infractions": infractions,
            "scores_mean": {k: scores[k] for k in order},
            "scores_std_dev": {k: std_values[k] for k in order},
            "meta": meta,
        }
        labels = _LB2_LABELS
        values = [str(sections[sec][key]) for _, sec, key in labels]

    return {
        "_checkpoint": {
            "global_record": global_record,
            "progress": [g.n_routes, g.total_routes],
            "records": [{**_route_json(r), **x} for r, x in zip(g.routes, extra)],
        },
        "entry_status": status,
        "eligible": eligible,
        "sensors": list(sensors),
        "values": values,
        "labels": [label for label, _, _ in labels],
    }


def write_leaderboard_json(
    path: str | os.PathLike[str],
    recs: Iterable[RouteRecord],
    total_routes: int | None = None,
    mode: str = "lb1",
    entry_status: str | None = None,
    sensors: Sequence[str] = (),
    extra: Sequence[Mapping[str, Any]] | None = None,
) -> Path:
    """Write :func:`to_leaderboard_json` to ``path`` atomically (temp file + ``os.replace``).

    A reader never sees a half-written file, even if the run is killed while writing.
    """
    content = json.dumps(
        to_leaderboard_json(recs, total_routes, mode, entry_status, sensors, extra), indent=4, allow_nan=False
    )
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(content)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; the results file is as readable as the rest of the run
        os.replace(tmp, target)
    except BaseException:
        os.unlink(tmp)
        raise
    return target
