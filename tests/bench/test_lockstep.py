"""Lockstep groups: an episode's record depends on its spec and its (width, slot) only — not on its
companions, the executor, or a resume — a crash fails one episode of a group, a dying worker fails
only its group's unfinished episodes, and FGSM at eps 0 reproduces the clean lockstep episode."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
import torch

from robustdrive.attacks import create_attack
from robustdrive.bench import ResultStore, pack_groups, run_specs
from robustdrive.bench.evaluate import default_lockstep, evaluate
from robustdrive.config import to_jsonable
from robustdrive.parallel import Each, ProcessExecutor
from robustdrive.sim.env import TownEnv

from . import _dummy
from ._dummy import EXIT_ROUTE, make_specs

MODEL = "latefusion"  # the cheapest shipped policy


def drive(**kw):
    return {r.spec.route_id: r for r in evaluate(MODEL, "smoke", progress=False, **{"lockstep": 2, **kw}).results}


def same_drive(a, b) -> None:
    assert a.ok and b.ok
    assert a.spec == b.spec
    assert (a.scores, a.events, a.timings["frames"]) == (b.scores, b.events, b.timings["frames"])
    assert {k: v for k, v in a.record.items() if k != "meta"} | {"duration_system_s": 0} == \
        {k: v for k, v in b.record.items() if k != "meta"} | {"duration_system_s": 0}


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """Both smoke routes in one lockstep group (width 2), serial."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("whole")
    return out, drive(executor="serial", out=out)


def test_the_default_width_is_half_the_runs_routes_at_most_five():
    assert [default_lockstep([f"r{i}" for i in range(n)]) for n in (1, 2, 3, 4, 10, 20)] == [1, 1, 1, 2, 5, 5]


def test_a_run_is_driven_in_one_group_of_its_routes(whole):
    out, res = whole
    header = json.loads((out / "episodes.jsonl").read_text().splitlines()[0])["config"]
    assert header["lockstep"] == 2 and header["threads"] == 1
    assert {rid: (r.timings["lockstep_width"], r.timings["lockstep_slot"]) for rid, r in res.items()} == {"smoke_00": (2, 0), "smoke_01": (2, 1)}


def test_an_episode_alone_in_its_slot_under_the_process_executor_is_the_same_drive(whole, tmp_path):
    # two workers: the one group is split in two halves, each driven alone in its slot of a width-2 batch
    _, res = whole
    alone = drive(executor="process", workers=2, out=tmp_path)
    for rid in res:
        same_drive(alone[rid], res[rid])


def test_a_resumed_run_redrives_only_the_missing_episode_and_gets_the_same_record(whole, tmp_path):
    out, res = whole
    lines = (out / "episodes.jsonl").read_text().splitlines()
    kept = [ln for ln in lines if '/smoke_00/rep0"' not in ln]  # the header and smoke_01
    assert len(kept) == len(lines) - 1
    (tmp_path / "episodes.jsonl").write_text("\n".join(kept) + "\n")
    again = drive(executor="serial", out=tmp_path)
    same_drive(again["smoke_00"], res["smoke_00"])
    assert again["smoke_01"].host == res["smoke_01"].host  # read back, not re-driven
    assert again["smoke_01"].timings == res["smoke_01"].timings


def test_a_sigkilled_lockstep_run_resumes_with_the_same_records(whole, tmp_path):
    """Kill -9 the CLI while the group drives its second episode; the rerun drives only that one,
    alone in its slot, and every record is the uninterrupted run's."""
    _, res = whole
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "robustdrive.cli", "eval", "--model", MODEL, "--suite", "smoke", "--executor", "serial",
           "--lockstep", "2", "--quiet", "--out", str(out)]
    victim = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path, deadline = out / "episodes.jsonl", time.monotonic() + 300
    while not (path.exists() and path.read_bytes().count(b"\n") >= 2):  # the header and the first episode
        assert victim.poll() is None, "the run finished before it could be killed"
        assert time.monotonic() < deadline, "the run wrote no episode"
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    assert path.read_bytes().count(b"\n") == 2
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    lines = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    assert sorted(r["spec"]["route_id"] for r in lines) == ["smoke_00", "smoke_01"]
    for r in lines:
        ref = res[r["spec"]["route_id"]]
        assert r["status"] == "ok" and r["scores"] == to_jsonable(ref.scores) and r["events"] == to_jsonable(ref.events)
        assert r["timings"]["frames"] == ref.timings["frames"]


def test_fgsm_at_eps_zero_reproduces_the_clean_lockstep_episodes(whole, tmp_path):
    _, res = whole
    zero = drive(attack=create_attack("fgsm", eps=0.0), executor="serial", out=tmp_path)
    for rid in res:
        assert zero[rid].scores == res[rid].scores and zero[rid].events == res[rid].events
        assert zero[rid].timings["frames"] == res[rid].timings["frames"]
        assert zero[rid].attack_stats["linf_max"] == 0.0


def test_a_crashing_episode_fails_alone_and_its_companion_drives_on(whole, tmp_path, monkeypatch):
    _, res = whole
    step = TownEnv.step

    def crashing(self, action):
        if self.route.id == "smoke_01" and self.world.frame >= 200:
            raise RuntimeError("sensor failure on smoke_01")
        return step(self, action)

    monkeypatch.setattr(TownEnv, "step", crashing)
    ev = evaluate(MODEL, "smoke", executor="serial", lockstep=2, out=tmp_path, progress=False)
    by = {r.spec.route_id: r for r in ev.results}
    assert not by["smoke_01"].ok and "sensor failure on smoke_01" in by["smoke_01"].error
    assert by["smoke_01"].timings["frames"] == 100  # 200 physics ticks at 2 a frame
    same_drive(by["smoke_00"], res["smoke_00"])


def test_a_dying_worker_fails_only_its_groups_unfinished_episodes(tmp_path):
    first, dying, after = make_specs(["a", EXIT_ROUTE, "c"], 1)
    other = make_specs(["d", "e"], 1)
    results = {r.spec.route_id: r for r in ProcessExecutor(2).map_unordered(_dummy.run_group_exiting, [(first, dying, after), tuple(other)])}
    assert results["a"].ok and results["d"].ok and results["e"].ok
    for rid in (EXIT_ROUTE, "c"):
        assert not results[rid].ok and "died (exit code 7)" in results[rid].error
    # a rerun drives exactly the failed ones
    with ResultStore(tmp_path, {"test": "dying"}) as store:
        for r in results.values():
            store.append(r)
        again = run_specs([first, dying, after, *other], Each(_dummy.run_ok), store, ProcessExecutor(1), progress=False)
    assert all(r.ok for r in again)
    assert {r.spec.route_id: r.attack_stats["pid"] for r in again}["a"] == results["a"].attack_stats["pid"]



def _with_slots(specs, width):
    return [s.__class__(**{**s.__dict__, "params": {"lockstep": {"width": width, "slot": i % width}}}) for i, s in enumerate(specs)]


def test_pack_groups_keeps_every_worker_busy_with_full_batches():
    specs = _with_slots(make_specs([f"r{i}" for i in range(10)], 3), 5)  # 30 episodes, 6 per slot
    one = pack_groups(specs)
    assert len(one) == 1 and one[0] == tuple(sorted(specs, key=lambda s: s.params["lockstep"]["slot"]))
    a, b = pack_groups(specs, workers=2)
    assert len(a) == len(b) == 15 and set(a) | set(b) == set(specs)
    for g in (a, b):  # every slot has 3 episodes in each group, in spec order
        per_slot = {}
        for s in g:
            per_slot.setdefault(s.params["lockstep"]["slot"], []).append(specs.index(s))
        assert sorted(per_slot) == [0, 1, 2, 3, 4] and all(len(v) == 3 and v == sorted(v) for v in per_slot.values())
    # one episode per slot and two workers: the group is split by slots, each half keeping its slots
    split = pack_groups(specs[:4], workers=2)
    assert [[s.params["lockstep"]["slot"] for s in g] for g in split] == [[0, 1], [2, 3]]
    # an odd count: the longer runs alternate between the groups
    a, b = pack_groups(specs[:15], workers=2)
    assert {len(a), len(b)} == {7, 8}
    with pytest.raises(ValueError, match="outside its lockstep width"):
        pack_groups([specs[0].__class__(**{**specs[0].__dict__, "params": {"lockstep": {"width": 2, "slot": 2}}})])


def test_a_refilled_slot_drives_the_same_episode_as_a_fresh_one(whole, tmp_path):
    """Width 1: the two smoke routes share slot 0 and are driven one after the other in one rollout."""
    _, res = whole
    queued = drive(executor="serial", lockstep=1, out=tmp_path / "queued")
    for rid in res:
        assert queued[rid].timings["lockstep_width"] == 1
        alone = drive(executor="serial", lockstep=1, routes=[rid], out=tmp_path / rid)[rid]
        assert (queued[rid].scores, queued[rid].events, queued[rid].timings["frames"]) == \
            (alone.scores, alone.events, alone.timings["frames"])


def test_a_group_reports_its_frames_as_it_drives(whole):
    from robustdrive.bench import run_group
    from robustdrive.parallel import Progress

    _, res = whole
    spec = res["smoke_01"].spec
    items = list(run_group([spec]))
    (result,) = [r for r in items if not isinstance(r, Progress)]
    frames = result.timings["frames"]
    reports = [r.frames for r in items if isinstance(r, Progress)]
    assert reports and set(reports) == {50} and sum(reports) == frames // 50 * 50
    same_drive(result, res["smoke_01"])
