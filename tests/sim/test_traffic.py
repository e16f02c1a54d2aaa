"""NPC traffic: the vectorised leader search against the lane-by-lane definition it replaces."""

from __future__ import annotations

from bisect import bisect_right

import numpy as np
import pytest

from robustdrive.sim.env import TownEnv
from robustdrive.sim.traffic import EGO, LaneOccupant, Traffic


def reference_leaders(traffic: Traffic, horizon_m: float = 60.0) -> list[tuple[float, float]]:
    """(distance, speed) of each NPC's leader by the definition: per lane its occupants sorted by
    arc position (NPCs in index order, then the ego, on ties); on the NPC's own lane the first one
    beyond its position, on the lanes ahead the first one that is not itself, lane lengths added
    until the horizon is passed."""
    veh = traffic.vehicles
    buckets: dict[int, list[tuple[float, int, float, float]]] = {}
    for n in range(len(veh)):
        buckets.setdefault(int(veh.lane[n]), []).append((float(veh.s[n]), n, float(veh.length[n]) / 2, float(veh.v[n])))
    for lane, occ in traffic._ego_occupants:
        buckets.setdefault(lane, []).append((occ.s, occ.agent, occ.half_length, occ.speed))
    for occ in buckets.values():
        occ.sort(key=lambda o: o[0])
    out = []
    for n in range(len(veh)):
        s = float(veh.s[n])
        offset, found = -s, (np.inf, 0.0)
        for k, lane in enumerate(veh.path[n]):
            occ = buckets.get(lane, [])
            start = bisect_right([o[0] for o in occ], s) if k == 0 else 0
            ahead = [o for o in occ[start:] if o[1] != n]
            if ahead:
                found = (offset + ahead[0][0] - ahead[0][2], ahead[0][3])
                break
            offset += traffic.town.lanes[lane].length
            if offset > horizon_m:
                break
        out.append(found)
    return out


@pytest.mark.parametrize("suite", ["long", "dense"])
def test_leaders_match_the_lane_by_lane_definition_in_real_traffic(suite):
    env = TownEnv(config={"suite": suite, "render_sensors": False, "expert_labels": False, "labels": False})
    env.reset(seed=2)
    traffic = env.world.traffic
    with_leader = 0
    for step in range(40):
        env.step(np.array([0.0, 0.6, 0.0], np.float32))
        if step % 8:
            continue
        gap, speed = traffic.leaders()
        ref = reference_leaders(traffic)
        assert gap.tolist() == [g for g, _ in ref] and speed.tolist() == [v for _, v in ref]
        with_leader += int(np.isfinite(gap).sum())
    assert with_leader > 0


def test_leaders_skip_ties_take_the_next_lane_and_see_the_ego():
    env = TownEnv(config={"suite": "smoke", "render_sensors": False, "traffic": {"n_vehicles": 0, "n_walkers": 0}})
    env.reset(seed=0)
    traffic = env.world.traffic
    lanes = traffic.town.lanes
    first = next(ln for ln in lanes if ln.kind == "road" and len(ln.successors) == 1 and ln.length > 40)
    nxt = lanes[first.successors[0]]
    a = traffic.add_vehicle(first.id, 10.0, 1.0, path=[first.id, nxt.id])
    b = traffic.add_vehicle(first.id, 10.0, 2.0, path=[first.id, nxt.id])  # level with a
    c = traffic.add_vehicle(first.id, 20.0, 3.0, path=[first.id, nxt.id])
    d = traffic.add_vehicle(nxt.id, 5.0, 4.0, path=[nxt.id])
    traffic.set_ego([(nxt.id, LaneOccupant(12.0, EGO, 2.2, 5.0))])
    gap, speed = traffic.leaders()
    half = traffic.vehicles.length / 2
    assert gap[a] == gap[b] == (-10.0 + 20.0) - half[c] and speed[a] == speed[b] == 3.0  # the tie is not a leader
    assert gap[c] == -20.0 + first.length + 5.0 - half[d] and speed[c] == 4.0  # on the next lane
    assert gap[d] == (-5.0 + 12.0) - 2.2 and speed[d] == 5.0  # the ego
    assert gap.tolist() == [g for g, _ in reference_leaders(traffic)]
