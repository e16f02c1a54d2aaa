"""Hand-derived checks of the CARLA leaderboard arithmetic in robustdrive.scoring.

Every expected number below is worked out from the leaderboard rules (reference/sim_metrics.md §1),
not from the implementation.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from robustdrive.scoring import (
    Event,
    EventType,
    GlobalScore,
    RouteRecord,
    RouteScore,
    leaderboard_route_id,
    read_leaderboard_records,
    route_length,
    score_global,
    score_route,
    to_leaderboard_json,
    write_leaderboard_json,
)

ET = EventType


def rc(value: float) -> Event:
    return Event(ET.ROUTE_COMPLETION, data={"route_completed": value})


def completed(*events: Event) -> tuple[Event, ...]:
    """A route that reached its target (1.0 style: ROUTE_COMPLETION 100 then ROUTE_COMPLETED)."""
    return (rc(100.0), *events, Event(ET.ROUTE_COMPLETED, "Route completed"))


def record(events, length=1000.0, route_id="RouteScenario_0", index=0, **kw) -> RouteRecord:
    return RouteRecord(route_id, index, length, tuple(events), **kw)


VEH = Event(ET.COLLISION_VEHICLE, "Agent collided against object with type=vehicle.tesla.model3 and id=42")
RED = Event(ET.TRAFFIC_LIGHT_INFRACTION, "Agent ran a red light 7 at (x=1.0, y=2.0, z=0.0)")
STOP = Event(ET.STOP_INFRACTION, "Agent ran a stop with id=3 at (x=0.0, y=0.0, z=0.0)")
PED = Event(ET.COLLISION_PEDESTRIAN, "Agent collided against object with type=walker.pedestrian and id=5")
BLOCKED = Event(ET.VEHICLE_BLOCKED, "Agent got blocked at (x=1.0, y=1.0, z=0.0)")
DEVIATED = Event(ET.ROUTE_DEVIATION, "Agent deviated from the route at (x=1.0, y=1.0, z=0.0)")


def outside(pct: float, dist: float) -> Event:
    msg = f"Agent went outside its route lanes for about {dist} meters ({pct}% of the completed route)"
    return Event(ET.OUTSIDE_ROUTE_LANES_INFRACTION, msg, {"percentage": pct, "distance": dist})


# --- per route, leaderboard 1.0 --------------------------------------------------------------


def test_clean_completed_route():
    s = score_route(record(completed()))
    assert isinstance(s, RouteScore)
    assert (s.route_completion, s.infraction_penalty, s.driving_score) == (100.0, 1.0, 100.0)
    assert s.status == "Completed"
    assert s.target_reached
    assert s.num_infractions == 0
    assert set(s.infractions) == {
        "collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light", "stop_infraction",
        "outside_route_lanes", "route_dev", "route_timeout", "vehicle_blocked",
    }
    assert all(msgs == [] for msgs in s.infractions.values())


def test_vehicle_collision_and_red_light_multiply():
    s = score_route(record(completed(VEH, RED)))
    assert s.infraction_penalty == 0.6 * 0.7 == 0.42
    assert s.infraction_score == 0.42
    assert s.driving_score == 42.0
    assert s.status == "Completed"
    assert s.infractions["collisions_vehicle"] == [VEH.message]
    assert s.infractions["red_light"] == [RED.message]
    assert s.num_infractions == 2


def test_each_fixed_penalty():
    static = Event(ET.COLLISION_STATIC, "hit a pole")
    for ev, factor, key in [
        (PED, 0.50, "collisions_pedestrian"),
        (VEH, 0.60, "collisions_vehicle"),
        (static, 0.65, "collisions_layout"),
        (RED, 0.70, "red_light"),
        (STOP, 0.80, "stop_infraction"),
    ]:
        s = score_route(record(completed(ev)))
        assert s.infraction_penalty == factor
        assert s.infractions[key] == [ev.message]


def test_outside_lanes_percentage():
    s = score_route(record(completed(outside(12.0, 40.0))))
    assert s.infraction_penalty == 1 - 12.0 / 100 == 0.88
    assert s.driving_score == 88.0
    assert s.outside_lanes_m == 40.0
    assert len(s.infractions["outside_route_lanes"]) == 1
    both = score_route(record(completed(outside(12.0, 40.0), STOP)))
    assert both.infraction_penalty == pytest.approx(0.88 * 0.8, abs=1e-15)


def test_outside_lanes_needs_percentage():
    with pytest.raises(ValueError, match="percentage"):
        score_route(record(completed(Event(ET.OUTSIDE_ROUTE_LANES_INFRACTION, "x"))))


def test_never_finished_blocked_route():
    s = score_route(record([rc(37.5), BLOCKED]))
    assert s.route_completion == 37.5
    assert s.infraction_penalty == 1.0
    assert s.driving_score == 37.5
    assert s.status == "Failed - Agent got blocked"
    assert not s.target_reached
    assert s.infractions["vehicle_blocked"] == [BLOCKED.message]


def test_no_completion_event_means_zero_and_plain_failed():
    s = score_route(record([VEH]))
    assert (s.route_completion, s.driving_score, s.status) == (0.0, 0.0, "Failed")
    empty = score_route(record([Event(ET.ROUTE_COMPLETION)]))
    assert empty.route_completion == 0.0


def test_timed_out_route():
    s = score_route(record([rc(60.0), RED], timed_out=True))
    assert s.route_completion == 60.0
    assert s.infraction_penalty == 0.7
    assert s.driving_score == pytest.approx(42.0, abs=1e-12)
    assert s.status == "Failed - Agent timed out"
    assert s.infractions["route_timeout"] == ["Route timeout."]
    assert s.num_infractions == 2


def test_later_deviation_overwrites_timeout_failure():
    s = score_route(record([rc(20.0), DEVIATED], timed_out=True))
    assert s.status == "Failed - Agent deviated from the route"
    assert s.infractions["route_dev"] == [DEVIATED.message]


def test_external_failure_message():
    s = score_route(record([rc(10.0)], failure_message="Agent crashed"))
    assert s.status == "Failed - Agent crashed"


def test_route_completed_then_later_completion_does_not_lower_rc():
    s = score_route(record([rc(99.5), Event(ET.ROUTE_COMPLETED), rc(50.0)]))
    assert s.route_completion == 100.0
    assert s.status == "Completed"
    later = score_route(record([rc(30.0), rc(55.0)]))
    assert later.route_completion == 55.0


def test_lb1_ignores_lb2_only_events():
    lb2_events = [
        Event(ET.MIN_SPEED_INFRACTION, "Average speed is 50% of the surrounding traffic's one", {"percentage": 50.0}),
        Event(ET.YIELD_TO_EMERGENCY_VEHICLE, "Agent failed to yield to an emergency vehicle"),
        Event(ET.SCENARIO_TIMEOUT, "Agent timed out a scenario"),
    ]
    s = score_route(record(completed(*lb2_events)))
    assert (s.infraction_penalty, s.num_infractions, s.status) == (1.0, 0, "Completed")


def test_unknown_mode_raises_naming_valid_modes():
    rec = record(completed())
    for call in (
        lambda: score_route(rec, mode="lb3"),
        lambda: score_global([rec], mode="LB1"),
        lambda: to_leaderboard_json([rec], mode="carla"),
    ):
        with pytest.raises(ValueError, match="lb1, lb2, lb21"):
            call()


# --- per route, leaderboard 2.0 / 2.1 ---------------------------------------------------------


def test_lb2_perfect_and_completed():
    perfect = score_route(record([rc(100.0)]), mode="lb2")
    assert (perfect.route_completion, perfect.driving_score, perfect.status) == (100.0, 100.0, "Perfect")
    with_light = score_route(record([rc(100.0), RED]), mode="lb2")
    assert (with_light.status, with_light.driving_score) == ("Completed", 70.0)
    assert with_light.num_infractions == 1
    assert set(with_light.infractions) >= {
        "min_speed_infractions", "yield_emergency_vehicle_infractions", "scenario_timeouts",
    }


def test_lb2_rounds_to_six_digits():
    s = score_route(record([rc(100 / 3), STOP], length=1234.56789, duration_game_s=12.34567), mode="lb2")
    assert s.route_completion == 33.333333
    assert s.infraction_penalty == 0.8
    assert s.driving_score == 26.666667  # round(33.333...·0.8, 6), from the unrounded RC
    assert s.status == "Failed"
    assert s.route_length_m == 1234.568
    assert s.duration_game_s == 12.346
    lb1 = score_route(record([rc(100 / 3), STOP]))
    assert lb1.driving_score == 100 / 3 * 0.8


def test_lb2_has_no_route_completed_event():
    s = score_route(record([rc(99.5), Event(ET.ROUTE_COMPLETED), rc(97.0)]), mode="lb2")
    assert s.route_completion == 97.0
    assert s.status == "Failed"


def test_lb2_new_penalties():
    ev_yield = Event(ET.YIELD_TO_EMERGENCY_VEHICLE, "Agent failed to yield to an emergency vehicle")
    ev_timeout = Event(ET.SCENARIO_TIMEOUT, "Agent timed out a scenario")
    ev_speed = Event(ET.MIN_SPEED_INFRACTION, "Average speed is 50.0% of the surrounding traffic's one",
                     {"percentage": 50.0})
    assert score_route(record([rc(100.0), ev_yield]), mode="lb2").infraction_penalty == 0.7
    assert score_route(record([rc(100.0), ev_timeout]), mode="lb2").infraction_penalty == 0.7
    s = score_route(record([rc(100.0), ev_speed]), mode="lb2")
    assert s.infraction_penalty == 0.85  # 1 - 0.3·(1 - 50/100)
    assert s.infractions["min_speed_infractions"] == [ev_speed.message]
    assert s.status == "Completed"


def test_lb21_harmonic_combination():
    s = score_route(record([rc(100.0), VEH, RED]), mode="lb21")
    assert s.infraction_penalty == round(1 / (1 + 0.7 + 0.4), 6) == 0.47619
    assert s.driving_score == 47.619048
    assert score_route(record([rc(100.0), VEH, RED]), mode="lb2").infraction_penalty == 0.42
    single = {PED: 0.5, STOP: 0.8}
    for ev, ip in single.items():
        assert score_route(record([rc(100.0), ev]), mode="lb21").infraction_penalty == ip
    mixed = score_route(record([rc(100.0), outside(10.0, 5.0), PED]), mode="lb21")
    assert mixed.infraction_penalty == 0.45  # 0.9 / (1 + 1.0)
    speed = Event(ET.MIN_SPEED_INFRACTION, "slow", {"percentage": 50.0})
    assert score_route(record([rc(100.0), speed]), mode="lb21").infraction_penalty == round(1 / 1.2, 6)


# --- global aggregation ----------------------------------------------------------------------


def two_routes() -> list[RouteRecord]:
    return [
        record(completed(), route_id="RouteScenario_0", index=0, duration_game_s=10.0, duration_system_s=1.0),
        record(completed(VEH, RED), route_id="RouteScenario_1", index=1, duration_game_s=20.0,
               duration_system_s=2.0),
    ]


def test_global_means_and_sample_std():
    g = score_global(two_routes())
    assert isinstance(g, GlobalScore)
    assert g.driving_score == 71.0
    assert g.route_completion == 100.0
    assert g.infraction_penalty == 0.71
    assert g.driving_score_std == pytest.approx(29 * math.sqrt(2), rel=1e-15)
    assert g.route_completion_std == 0.0
    assert g.infraction_penalty_std == pytest.approx(0.29 * math.sqrt(2), rel=1e-12)
    assert g.status == "Completed"
    assert g.exceptions == []
    assert (g.n_routes, g.total_routes) == (2, 2)
    assert (g.total_length_m, g.duration_game_s, g.duration_system_s) == (2000.0, 30.0, 3.0)


def test_global_mean_over_more_total_routes():
    g = score_global(two_routes(), total_routes=4)
    assert g.driving_score == (100 + 42) / 4 == 35.5
    assert g.route_completion == 50.0
    assert g.infraction_penalty == (1 + 0.42) / 4
    # The leaderboard sums squared deviations over the routes it has, divided by N - 1.
    assert g.driving_score_std == pytest.approx(math.sqrt((64.5**2 + 6.5**2) / 3), rel=1e-15)
    assert (g.n_routes, g.total_routes) == (2, 4)


def test_global_rejects_bad_total():
    with pytest.raises(ValueError):
        score_global(two_routes(), total_routes=1)
    with pytest.raises(ValueError):
        score_global([])


def test_single_route_std_nan_in_lb1_zero_in_lb2():
    g1 = score_global([record(completed())])
    assert math.isnan(g1.driving_score_std) and math.isnan(g1.infraction_penalty_std)
    g2 = score_global([record([rc(100.0)])], mode="lb2")
    assert (g2.driving_score_std, g2.route_completion_std, g2.infraction_penalty_std) == (0.0, 0.0, 0.0)


def test_global_failed_status_and_exceptions():
    recs = [record(completed()), record([rc(37.5), BLOCKED], route_id="RouteScenario_1", index=1)]
    g = score_global(recs)
    assert g.status == "Failed"
    assert g.exceptions == [("RouteScenario_1", 1, "Failed - Agent got blocked")]


def per_km_routes() -> list[RouteRecord]:
    return [
        record([rc(50.0), VEH, VEH, BLOCKED], length=2000.0, route_id="RouteScenario_0", index=0),  # 1 km driven
        record(completed(VEH, outside(5.0, 50.0)), length=1000.0, route_id="RouteScenario_1", index=1),  # 1 km
        record([VEH], length=1000.0, route_id="RouteScenario_2", index=2),  # RC 0: not driven
    ]


def test_lb1_per_km_is_a_sum_of_per_route_rates():
    g = score_global(per_km_routes())
    assert g.infractions_per_km["collisions_vehicle"] == 2 / 1 + 1 / 1 == 3.0  # RC == 0 route skipped
    assert g.infractions_per_km["vehicle_blocked"] == 1.0
    assert g.infractions_per_km["outside_route_lanes"] == 1.0  # events per km, like the others
    assert g.infractions_per_km["red_light"] == 0.0
    assert g.km_driven == 2.0
    assert g.infractions_per_km_driven["collisions_vehicle"] == 4 / 2
    assert g.infractions_per_km_driven["outside_route_lanes"] == 1 / 2


def test_lb2_per_km_is_total_over_total():
    recs = [
        record([rc(50.0), VEH, VEH, BLOCKED], length=2000.0, route_id="RouteScenario_0", index=0),
        record([rc(100.0), VEH, outside(5.0, 50.0)], length=1000.0, route_id="RouteScenario_1", index=1),
        record([VEH], length=1000.0, route_id="RouteScenario_2", index=2),
    ]
    g = score_global(recs, mode="lb2")
    assert g.infractions_per_km["collisions_vehicle"] == 4 / 2 == 2.0  # RC == 0 route counted
    assert g.infractions_per_km["vehicle_blocked"] == 0.5
    assert g.infractions_per_km["outside_route_lanes"] == 0.05  # km driven outside, not per km
    assert g.infractions_per_km["route_timeout"] == 0.0
    assert g.infractions_per_km_driven["collisions_vehicle"] == 2.0
    nothing_driven = score_global([record([VEH])], mode="lb2")
    assert nothing_driven.infractions_per_km["collisions_vehicle"] == 1 / 0.001


def test_lb2_global_rounding_and_status():
    recs = [
        record([rc(100.0)], route_id="RouteScenario_0_rep0", index=0),
        record([rc(200 / 3), RED], route_id="RouteScenario_1_rep0", index=1),
    ]
    g = score_global(recs, total_routes=3, mode="lb2")
    # route 2: RC 66.666667, IP 0.7, DS round(46.666..., 6) = 46.666667
    assert g.driving_score == round((100 + 46.666667) / 3, 6) == 48.888889
    assert g.route_completion == round((100 + 66.666667) / 3, 6) == 55.555556
    assert g.infraction_penalty == round(1.7 / 3, 6) == 0.566667
    assert g.driving_score_std == round(math.sqrt(((100 - 48.888889) ** 2 + (46.666667 - 48.888889) ** 2) / 2), 3)
    assert g.driving_score_std == 36.175
    assert g.status == "Failed"
    assert g.exceptions == [("RouteScenario_1_rep0", 1, "Failed")]

    perfect = [record([rc(100.0)], index=0), record([rc(100.0)], index=1)]
    assert score_global(perfect, mode="lb2").status == "Perfect"
    mixed = [record([rc(100.0)], index=0), record([rc(100.0), STOP], index=1)]
    g_mixed = score_global(mixed, mode="lb2")
    assert g_mixed.status == "Completed"
    assert g_mixed.exceptions == []


# --- JSON export -----------------------------------------------------------------------------


def test_lb1_json_layout():
    data = to_leaderboard_json(two_routes())
    assert list(data) == ["_checkpoint", "entry_status", "eligible", "sensors", "values", "labels"]
    cp = data["_checkpoint"]
    assert cp["progress"] == [2, 2]
    gr = cp["global_record"]
    assert set(gr) == {"route_id", "index", "status", "infractions", "scores", "meta", "scores_std_dev"}
    assert (gr["route_id"], gr["index"], gr["status"]) == (-1, -1, "Completed")
    assert gr["scores"] == {"score_route": 100.0, "score_penalty": 0.71, "score_composed": 71.0}
    assert gr["scores_std_dev"]["score_composed"] == pytest.approx(29 * math.sqrt(2), rel=1e-15)
    assert gr["meta"] == {"total_length": 2000.0, "duration_game": 30.0, "duration_system": 3.0}
    assert len(gr["infractions"]) == 9
    assert gr["infractions"]["collisions_vehicle"] == 1.0
    rec = cp["records"][1]
    assert set(rec) == {"index", "route_id", "status", "infractions", "scores", "meta"}
    assert rec["scores"] == {"score_route": 100.0, "score_penalty": 0.42, "score_composed": 42.0}
    assert rec["meta"] == {"route_length": 1000.0, "duration_game": 20.0, "duration_system": 2.0}
    assert rec["infractions"]["red_light"] == [RED.message]
    assert (data["entry_status"], data["eligible"]) == ("Finished", True)
    assert len(data["labels"]) == len(data["values"]) == 12
    assert data["labels"][:3] == ["Avg. driving score", "Avg. route completion", "Avg. infraction penalty"]
    assert data["values"][:5] == ["71.000", "100.000", "0.710", "0.000", "1.000"]
    json.dumps(data, allow_nan=False)


def test_lb1_json_nan_std_for_single_route():
    gr = to_leaderboard_json([record(completed())])["_checkpoint"]["global_record"]
    assert gr["scores_std_dev"] == {"score_route": "NaN", "score_penalty": "NaN", "score_composed": "NaN"}


def test_lb1_json_entry_status_and_exceptions():
    recs = [record(completed()), record([rc(37.5), BLOCKED], route_id="RouteScenario_1", index=1)]
    data = to_leaderboard_json(recs)
    assert data["_checkpoint"]["global_record"]["meta"]["exceptions"] == [
        ["RouteScenario_1", 1, "Failed - Agent got blocked"]
    ]
    assert (data["entry_status"], data["eligible"]) == ("Finished with agent errors", True)
    missing = to_leaderboard_json(recs, total_routes=3)
    assert (missing["entry_status"], missing["eligible"]) == ("Finished with missing data", False)
    assert missing["_checkpoint"]["progress"] == [2, 3]
    forced = to_leaderboard_json(recs, entry_status="Crashed", sensors=["sensor.camera.rgb"])
    assert (forced["entry_status"], forced["eligible"], forced["sensors"]) == ("Crashed", False, ["sensor.camera.rgb"])
    assert "exceptions" not in to_leaderboard_json([record(completed())])["_checkpoint"]["global_record"]["meta"]


def test_lb2_json_layout():
    data = to_leaderboard_json([record([rc(100.0), RED], route_id="RouteScenario_0_rep0")], mode="lb2")
    gr = data["_checkpoint"]["global_record"]
    assert set(gr) == {"index", "route_id", "status", "infractions", "scores_mean", "scores_std_dev", "meta"}
    assert gr["scores_mean"] == {"score_composed": 70.0, "score_route": 100.0, "score_penalty": 0.7}
    assert gr["scores_std_dev"] == {"score_composed": 0.0, "score_route": 0.0, "score_penalty": 0.0}
    assert gr["meta"]["exceptions"] == []
    assert gr["status"] == "Completed"
    assert len(gr["infractions"]) == 12
    rec = data["_checkpoint"]["records"][0]
    assert rec["num_infractions"] == 1
    assert rec["status"] == "Completed"
    assert len(data["labels"]) == len(data["values"]) == 15
    assert data["labels"][-3:] == ["Yield emergency vehicles infractions", "Scenario timeouts", "Min speed infractions"]
    assert data["values"][:4] == ["70.0", "100.0", "0.7", "0.0"]
    assert data["values"][6] == "1.0"  # red lights per km: 1 / 1 km
    assert (data["entry_status"], data["eligible"]) == ("Finished", True)
    with pytest.raises(ValueError, match="entry status"):
        to_leaderboard_json([record([rc(100.0)])], mode="lb2", entry_status="Done")


def test_write_leaderboard_json_atomic(tmp_path):
    target = tmp_path / "run" / "simulation_results.json"
    out = write_leaderboard_json(target, two_routes(), total_routes=3)
    assert out == target
    assert json.loads(target.read_text()) == to_leaderboard_json(two_routes(), total_routes=3)
    assert [p.name for p in target.parent.iterdir()] == ["simulation_results.json"]
    write_leaderboard_json(target, [record(completed())])
    assert json.loads(target.read_text())["_checkpoint"]["progress"] == [1, 1]


# --- data model ------------------------------------------------------------------------------


def test_event_round_trip():
    ev = outside(12.0, 40.0)
    d = ev.to_dict()
    assert d["type"] == "outside_route_lanes_infraction"
    assert Event.from_dict(json.loads(json.dumps(d))) == ev
    bare = Event(ET.VEHICLE_BLOCKED, frame=7)
    assert Event.from_dict(bare.to_dict()) == bare
    assert Event("collision_vehicle").type is ET.COLLISION_VEHICLE
    assert all(t.value == t.value.lower() for t in EventType)


def test_route_record_round_trip():
    rec = record([rc(37.5), VEH, outside(3.0, 12.0), BLOCKED], length=812.5, timed_out=True,
                 duration_game_s=91.2, duration_system_s=24.6, failure_message="Agent crashed")
    back = RouteRecord.from_dict(json.loads(json.dumps(rec.to_dict())))
    assert back == rec
    assert score_route(back) == score_route(rec)


def test_route_record_validation():
    with pytest.raises(ValueError):
        record([], length=-1.0)
    with pytest.raises(TypeError):
        RouteRecord("r", 0, 10.0, [{"type": "route_completed"}])
    assert record([rc(1.0)]).events == (rc(1.0),)


def test_route_length():
    assert route_length([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]]) == 11.0
    assert route_length([[0.0, 0.0, 0.0], [2.0, 3.0, 6.0]]) == 7.0
    assert route_length([[1.0, 1.0]]) == 0.0
    with pytest.raises(ValueError):
        route_length([1.0, 2.0, 3.0])


def test_the_results_file_is_as_readable_as_any_file_the_user_writes(tmp_path):
    import os
    import stat

    path = write_leaderboard_json(tmp_path / "simulation_results.json", [RouteRecord("r0", 0, 100.0, [])])
    (tmp_path / "plain.txt").write_text("x")
    assert stat.S_IMODE(os.stat(path).st_mode) == stat.S_IMODE(os.stat(tmp_path / "plain.txt").st_mode)


# ---------------------------------------------------------------------- the results file, read back
def test_extra_keys_join_each_record_and_must_be_one_per_record(tmp_path):
    path = write_leaderboard_json(tmp_path / "r.json", two_routes(), extra=[{"timestamp": "a"}, {"timestamp": "b"}])
    assert [r["timestamp"] for r in json.loads(path.read_text())["_checkpoint"]["records"]] == ["a", "b"]
    with pytest.raises(ValueError, match="extra has 1 entries for 2 route records"):
        to_leaderboard_json(two_routes(), extra=[{}])


def test_our_reader_reads_the_leaderboard_ids_and_the_older_rep_suffixed_ones(tmp_path):
    new = [replace(r, route_id=leaderboard_route_id(r.index)) for r in two_routes()]
    ours = [{"robustdrive": {"route_id": f"long_0{k}", "repetition": 1}} for k in range(2)]
    write_leaderboard_json(tmp_path / "new.json", new, extra=ours)
    write_leaderboard_json(tmp_path / "old.json", [replace(r, route_id=f"long_0{k}_rep1") for k, r in enumerate(two_routes())])
    for name in ("new.json", "old.json"):
        recs = read_leaderboard_records(tmp_path / name)
        assert [(r["robustdrive"]["route_id"], r["robustdrive"]["repetition"]) for r in recs] == [("long_00", 1), ("long_01", 1)]
    assert [r["route_id"] for r in read_leaderboard_records(tmp_path / "new.json")] == ["RouteScenario_0", "RouteScenario_1"]


def test_a_committed_results_file_of_the_older_layout_still_reads():
    old = Path(__file__).resolve().parents[1] / "reports" / "paper_t4" / "runs" / "pcsg-clean-long-1088a3bc" / "simulation_results.json"
    recs = read_leaderboard_records(old)
    assert len(recs) == 10 and recs[3]["route_id"] == "long_03_rep0"
    assert recs[3]["robustdrive"] == {"route_id": "long_03", "repetition": 0}
