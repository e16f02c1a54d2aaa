"""The committed route suites (robustdrive/sim/suites/*.json) meet the benchmark's requirements, and
route/suite lookup fails with messages that list the valid choices."""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from robustdrive.sim.routes import SCENARIO_TYPES, RoutePath, list_suites, load_suite, route_xml, suite_statistics
from robustdrive.sim.town import TOWNS, make_town

TRAINING = {f"train{k:02d}" for k in range(8)}


def passages(path: RoutePath) -> tuple[int, int, int]:
    """(signalised approaches, stop-sign approaches, turns) of a route."""
    ps = path.junction_passages()
    town = path.town
    return (sum(c == "signal" for _, c, _ in ps), sum(c == "stop" for _, c, _ in ps),
            sum(town.lanes[k].maneuver in ("left", "right") for _, _, k in ps))


@pytest.fixture(scope="module")
def eval_paths() -> dict[str, list[RoutePath]]:
    town = make_town("eval")
    return {name: [RoutePath(town, r) for r in load_suite(name).routes] for name in ("smoke", "long", "dense")}


def test_the_four_suites():
    assert list_suites() == ["dense", "long", "smoke", "train"]
    for name in list_suites():
        suite = load_suite(name)
        assert suite.name == name and suite.description
        ids = [r.id for r in suite.routes]
        assert len(set(ids)) == len(ids)
        assert all(rid.startswith(f"{name}_") for rid in ids)


def test_long_suite(eval_paths):
    suite = load_suite("long")
    assert len(suite.routes) == 10
    assert {r.town for r in suite.routes} == {"eval"}
    assert suite.traffic["n_vehicles"] >= 60 and suite.traffic["n_walkers"] >= 40
    for route, path in zip(suite.routes, eval_paths["long"]):
        assert 900.0 <= path.length <= 1200.0, route.id
        n_signal, n_stop, n_turn = passages(path)
        assert n_signal >= 4, route.id
        assert n_stop >= 2, route.id
        assert n_turn >= 2, route.id


def test_dense_suite_doubles_traffic_and_has_scenarios(eval_paths):
    dense, long = load_suite("dense"), load_suite("long")
    assert dense.traffic["n_vehicles"] == 2 * long.traffic["n_vehicles"]
    assert dense.traffic["n_walkers"] == 2 * long.traffic["n_walkers"]
    assert {r.town for r in dense.routes} == {"eval"}
    assert len(dense.routes) >= 2
    for route, path in zip(dense.routes, eval_paths["dense"]):
        assert len(route.scenarios) >= 2, route.id
        assert 900.0 <= path.length <= 1200.0, route.id


def test_smoke_suite(eval_paths):
    suite = load_suite("smoke")
    assert len(suite.routes) == 2
    for path in eval_paths["smoke"]:
        assert 150.0 <= path.length <= 300.0
        assert passages(path)[0] >= 1  # a light to test against


def test_train_suite_uses_only_training_towns():
    suite = load_suite("train")
    towns = {r.town for r in suite.routes}
    assert towns <= TRAINING and "eval" not in towns
    assert towns == TRAINING  # data from all eight
    assert len(suite.routes) >= 8


def test_every_route_is_a_connected_lane_sequence(eval_paths):
    town = make_town("eval")
    for paths in eval_paths.values():
        for path in paths:
            ids = path.lane_ids
            assert all(b in town.lanes[a].successors for a, b in itertools.pairwise(ids)), path.route.id
            assert town.lanes[ids[-1]].kind == "road"
            # Resampled about every metre (snapped to the 0.25 m lane samples), without gaps.
            step = np.hypot(*np.diff(path.points, axis=0).T)
            assert np.all(step < 1.3) and np.all(step > 0.7)
            assert path.accum[-1] == pytest.approx(path.length)
            assert len(path.points) == len(path.lane_of) == len(path.headings) == len(path.accum)


def test_train_routes_exist_in_their_town():
    suite = load_suite("train")
    route = next(r for r in suite.routes if r.town == "train00")
    path = RoutePath(make_town("train00"), route)
    assert 400.0 < path.length < 900.0


def test_scenarios_are_valid_and_on_the_route(eval_paths):
    for name in ("long", "dense"):
        for route, path in zip(load_suite(name).routes, eval_paths[name]):
            s = [sc.s_m for sc in route.scenarios]
            assert s == sorted(s)
            for sc in route.scenarios:
                assert sc.type in SCENARIO_TYPES
                assert 0.0 < sc.s_m < path.length


def test_route_lookup_by_id_index_and_digit_string():
    suite = load_suite("long")
    assert suite.route("long_03") is suite.routes[3]
    assert suite.route(3) is suite.routes[3]
    assert suite.route("3") is suite.routes[3]


@pytest.mark.parametrize("bad", ["long_99", 10, -1, "nope"])
def test_unknown_route_lists_the_valid_ones(bad):
    with pytest.raises(ValueError) as exc:
        load_suite("long").route(bad)
    msg = str(exc.value)
    assert f"unknown route {bad!r} in suite 'long'" in msg
    assert "valid routes: " + ", ".join(f"long_{k:02d}" for k in range(10)) in msg


def test_unknown_suite_lists_the_valid_ones():
    with pytest.raises(ValueError) as exc:
        load_suite("Town05_long")
    assert "unknown suite 'Town05_long'; valid suites: dense, long, smoke, train" in str(exc.value)


def test_suite_towns_are_named_towns():
    for name in list_suites():
        assert {r.town for r in load_suite(name).routes} <= set(TOWNS)


@pytest.mark.parametrize("name", ["smoke", "long"])
def test_the_route_xml_parses_back_to_the_suite_routes(name):
    """CARLA's route-file layout: one <route id=index town> per route, its 1 m path as waypoints."""
    suite = load_suite(name)
    root = ET.fromstring(route_xml(suite))
    assert root.tag == "routes"
    routes = root.findall("route")
    assert [(r.get("id"), r.get("town"), r.get("name")) for r in routes] == [(str(k), s.town, s.id) for k, s in enumerate(suite.routes)]
    for node, route in zip(routes, suite.routes):
        path = RoutePath(make_town(route.town), route)
        got = np.array([[float(w.get(k)) for k in ("x", "y", "yaw")] for w in node.findall("waypoint")])
        assert got.shape == (len(path.points), 3)
        np.testing.assert_allclose(got[:, :2], path.points, atol=5e-4)
        np.testing.assert_allclose(got[:, 2], np.degrees(path.headings), atol=5e-4)
        assert {w.get("z") for w in node.findall("waypoint")} == {"0.0"}


@pytest.mark.parametrize("name", list_suites())
def test_each_suite_file_stores_the_statistics_its_routes_give(name):
    """`robustdrive suites` prints the stored statistics (computing them builds every town); a change to
    town generation that moves them fails here: `python -m robustdrive.sim.routes --statistics` rewrites them."""
    suite = load_suite(name)
    assert suite.statistics is not None and suite_statistics(suite) is suite.statistics
    assert suite_statistics(suite, recompute=True) == suite.statistics
