"""Procedural towns (robustdrive.sim.town): the named towns build, their lane graph is continuous and
consistent with highway-env's network, junction kinds, crosswalks and conflict sets."""

from __future__ import annotations

import numpy as np
import pytest

from robustdrive.sim.geometry import wrap_angle
from robustdrive.sim.town import ARM_VEC, TOWNS, Town, make_town

TRAINING = [f"train{k:02d}" for k in range(8)]
CHECKED = ["train00", "train01", "eval"]


@pytest.fixture(scope="module", params=CHECKED)
def town(request) -> Town:
    return make_town(request.param)


@pytest.fixture(scope="module")
def eval_town() -> Town:
    return make_town("eval")


def test_named_towns():
    assert list(TOWNS) == TRAINING + ["eval"]
    seeds = [cfg.seed for cfg in TOWNS.values()]
    assert len(set(seeds)) == len(seeds)


def test_make_town_is_cached_and_rejects_unknown_names():
    assert make_town("eval") is make_town("eval")
    with pytest.raises(ValueError) as exc:
        make_town("Town05")
    msg = str(exc.value)
    assert "'Town05'" in msg and "valid towns: " + ", ".join(TOWNS) in msg


@pytest.mark.parametrize("name", [n for n in TOWNS if n not in CHECKED])
def test_every_other_town_builds(name):
    # Built directly (not through the small make_town cache) so the cache keeps the towns other tests use.
    t = Town(name, TOWNS[name])
    cfg = TOWNS[name]
    assert len(t.junctions) == cfg.nx * cfg.ny
    assert {j.kind for j in t.junctions} >= {"signal", "stop", "bend"}
    assert all(ln.points.shape[1] == 2 and len(ln.points) >= 2 for ln in t.lanes)
    assert t.buildings and t.crosswalks


def test_town_is_deterministic_in_its_seed(eval_town):
    again = Town("eval", TOWNS["eval"])
    assert len(again.lanes) == len(eval_town.lanes)
    assert all(np.array_equal(a.points, b.points) for a, b in zip(again.lanes, eval_town.lanes))
    assert [j.kind for j in again.junctions] == [j.kind for j in eval_town.junctions]
    assert again.buildings == eval_town.buildings


def test_grid_and_junction_kinds(town):
    cfg = town.config
    assert len(town.junctions) == cfg.nx * cfg.ny
    kinds = [j.kind for j in town.junctions]
    assert set(kinds) == {"signal", "stop", "uncontrolled", "bend"}
    assert kinds.count("bend") == 4
    for j in town.junctions:
        i, k = j.grid
        corner = i in (0, cfg.nx - 1) and k in (0, cfg.ny - 1)
        assert (j.kind == "bend") == corner
        border = i in (0, cfg.nx - 1) or k in (0, cfg.ny - 1)
        assert len(j.arms) == (2 if corner else 3 if border else 4)


def test_lanes_are_continuous(town):
    for lane in town.lanes:
        assert lane.successors, f"lane {lane.id} is a dead end"
        for s in lane.successors:
            nxt = town.lanes[s]
            assert lane.id in nxt.predecessors
            assert np.hypot(*(nxt.points[0] - lane.points[-1])) < 1e-6, (lane.id, s)
            assert abs(wrap_angle(nxt.headings[0] - lane.headings[-1])) < np.radians(5.0), (lane.id, s)
        for p in lane.predecessors:
            assert lane.id in town.lanes[p].successors
        step = np.hypot(*np.diff(lane.points, axis=0).T)
        assert np.all(step < 0.6) and lane.s[-1] == pytest.approx(lane.length)


def test_every_lane_is_reachable(eval_town):
    unreachable = [ln.hw_index for ln in eval_town.lanes if not ln.predecessors]
    assert unreachable == []


def test_lanes_match_the_highway_env_network(town):
    for lane in town.lanes:
        hw = town.network.get_lane(lane.hw_index)
        assert hw.length == pytest.approx(lane.length, abs=0.01)
        assert np.allclose(hw.position(0.0, 0.0), lane.points[0], atol=1e-6)
        assert town.lane_by_hw_index(lane.hw_index) is lane
    kinds = {ln.kind for ln in town.lanes}
    assert kinds == {"road", "connector", "bend"}
    # Two-way roads: every road lane has a lane running the other way between the same two nodes.
    pairs = {(ln.hw_index[0].split(":")[0], ln.hw_index[1].split(":")[0]) for ln in town.lanes if ln.kind == "road"}
    assert all((b, a) in pairs for a, b in pairs)


def test_lane_index_nearest(eval_town):
    lane = next(ln for ln in eval_town.lanes if ln.kind == "road")
    mid = lane.points[len(lane.points) // 2]
    i, d, dh = eval_town.index.nearest(mid, float(lane.headings[len(lane.points) // 2]))
    assert eval_town.index.lane_of[i] == lane.id and d < 1e-9 and dh < 1e-6
    _s, lat = lane.project(mid + np.array([-np.sin(lane.headings[0]), np.cos(lane.headings[0])]) * 1.0)
    assert lat == pytest.approx(1.0, abs=1e-6)  # positive to the right
    assert eval_town.index.nearest(np.array([1e6, 1e6])) == (-1, float("inf"), 0.0)


def test_controls_of_road_lanes(town):
    for j in town.junctions:
        for arm in j.arms:
            controls = {town.lanes[lid].control for lid in j.in_lanes[arm]}
            expected = {"bend": {"none"}, "signal": {"signal"}, "uncontrolled": {"yield"}}.get(j.kind)
            if expected:
                assert controls == expected
            else:  # stop junction: the major axis has priority, the minor arms stop
                major = (arm in ("E", "W")) == (j.major_axis == "EW")
                assert controls == ({"priority"} if major else {"stop"})


def test_evaluation_town_differs_from_the_training_towns(eval_town):
    for name in TRAINING:
        cfg = TOWNS[name]
        assert cfg.seed != TOWNS["eval"].seed
        assert cfg != TOWNS["eval"]
    for name in ("train00", "train01"):
        t = make_town(name)
        assert not (np.array_equal(t.xs, eval_town.xs) and np.array_equal(t.ys, eval_town.ys))
        assert len(t.lanes) != len(eval_town.lanes) or not all(np.array_equal(a.points, b.points) for a, b in zip(t.lanes, eval_town.lanes))


def test_crosswalks_at_every_junction_arm(town):
    by_arm = {(cw.junction, cw.arm): cw for cw in town.crosswalks}
    arms = [(j.id, a) for j in town.junctions if j.kind != "bend" for a in j.arms]
    assert sorted(by_arm) == sorted(arms)
    assert len(town.crosswalks) == len(arms)
    cfg = town.config
    for (jid, arm), cw in by_arm.items():
        j = town.junctions[jid]
        u = ARM_VEC[arm]
        mid = (cw.p0 + cw.p1) / 2
        along = float(np.dot(mid - j.center, u))
        across = j.half_size[0] if arm in ("E", "W") else j.half_size[1]
        # Just outside the junction box, before the stop line of the arm.
        assert across <= along - cw.width / 2 + 1e-9
        assert along + cw.width / 2 < j.approach_dist[arm]
        assert cw.width == cfg.crosswalk_m
        # Spans the whole road: perpendicular to the arm, longer than the road is wide.
        assert abs(np.dot(cw.p1 - cw.p0, u)) < 1e-9
        width = 2 * (j.half_size[1] if arm in ("E", "W") else j.half_size[0])
        assert np.linalg.norm(cw.p1 - cw.p0) > width
        # Vehicles leaving on that arm cross it.
        assert any(c == cw.id for lid in j.connectors for c, _ in town.lanes[lid].crosswalks)
    crossings = [e for e in town.walk_edges if e.crosswalk >= 0]
    assert sorted(e.crosswalk for e in crossings) == sorted(cw.id for cw in town.crosswalks)


def test_conflict_sets_are_symmetric_and_sensible(town):
    for j in town.junctions:
        assert set(j.conflicts) == set(j.connectors)
        for a, others in j.conflicts.items():
            assert a not in others
            for b in others:
                assert a in j.conflicts[b], (j.id, a, b)
                assert b in j.connectors
                assert town.lanes[a].predecessors != town.lanes[b].predecessors
    # A 4-arm junction: crossing straights conflict, opposite straights do not.
    j = next(j for j in town.junctions if len(j.arms) == 4)

    def straight(a_in: str) -> int:
        return next(c for c in j.connectors if town.lanes[c].maneuver == "straight" and town.lanes[c].hw_index[0] == f"{j.id}:{a_in}:in")

    assert straight("E") in j.conflicts[straight("N")]
    assert straight("S") in j.conflicts[straight("W")]
    assert straight("S") not in j.conflicts[straight("N")]
    assert straight("W") not in j.conflicts[straight("E")]
    left_from_n = [c for c in j.connectors if town.lanes[c].maneuver == "left" and town.lanes[c].hw_index[0] == f"{j.id}:N:in"]
    assert left_from_n and all(straight("S") in j.conflicts[c] for c in left_from_n)


def test_connector_maneuvers(town):
    for j in town.junctions:
        for c in j.connectors:
            lane = town.lanes[c]
            turn = wrap_angle(lane.headings[-1] - lane.headings[0])  # world frame is y-down: + is a right turn
            expected = {"straight": 0.0, "right": np.pi / 2, "left": -np.pi / 2}[lane.maneuver]
            assert turn == pytest.approx(expected, abs=np.radians(6.0)), (c, lane.maneuver)
