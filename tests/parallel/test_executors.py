from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest
from bench import _dummy
from bench._dummy import EXIT_ROUTE, RAISE_ROUTE, make_specs

from robustdrive.bench import ResultStore, run_specs
from robustdrive.parallel import EXECUTORS, Each, ProcessExecutor, RayExecutor, SerialExecutor, WorkerInitError, executors, make_executor

SPECS = make_specs(["r0", "r1", "r2", "r3"], 2) + make_specs([RAISE_ROUTE, EXIT_ROUTE], 1)
SERIAL_SAFE = [s for s in SPECS if s.route_id != EXIT_ROUTE]


@pytest.fixture(scope="module")
def process_run(tmp_path_factory):
    """One process-pool run (2 workers) over normal, raising and dying episodes, through the store."""
    executor = ProcessExecutor(2, initializer=_dummy.set_marker, initargs=("init-ok",))
    run_dir = tmp_path_factory.mktemp("process-run")
    with ResultStore(run_dir, {"test": "process"}) as store:
        results = run_specs(SPECS, Each(_dummy.run_exiting), store, executor, progress=False)
    return results, run_dir


def _by_id(results):
    return {r.episode_id: r for r in results}


def test_process_run_completes_in_spec_order(process_run):
    results, run_dir = process_run
    assert [r.episode_id for r in results] == [s.episode_id for s in SPECS]
    with ResultStore(run_dir, {"test": "process"}) as store:
        assert _by_id(store.results()) == _by_id(results)


def test_serial_and_process_give_identical_results(process_run):
    process = _by_id(process_run[0])
    serial = _by_id(SerialExecutor().map_unordered(Each(_dummy.run_raising), [(s,) for s in SERIAL_SAFE]))
    assert serial.keys() == {s.episode_id for s in SERIAL_SAFE}
    for eid, result in serial.items():
        assert process[eid].status == result.status
        assert (process[eid].scores, process[eid].events, process[eid].record) == (
            result.scores,
            result.events,
            result.record,
        )
    assert len({r.scores["driving_score"] for r in serial.values() if r.ok}) == len(SERIAL_SAFE) - 1


def test_raising_episode_is_recorded_failed(process_run):
    results = process_run[0]
    failed = [r for r in results if not r.ok]
    assert {r.spec.route_id for r in failed} == {RAISE_ROUTE, EXIT_ROUTE}
    (raised,) = [r for r in failed if r.spec.route_id == RAISE_ROUTE]
    assert "Traceback (most recent call last)" in raised.error
    assert "RuntimeError: boom in r-raise" in raised.error
    assert raised.scores is None and raised.timings["wall_s"] >= 0


def test_dying_worker_is_recorded_failed_and_the_run_continues(process_run):
    results = process_run[0]
    (died,) = [r for r in results if r.spec.route_id == EXIT_ROUTE]
    assert died.status == "failed"
    assert f"exit code {_dummy.EXIT_CODE}" in died.error and died.episode_id in died.error
    assert all(r.ok for r in results if r.spec.route_id not in (RAISE_ROUTE, EXIT_ROUTE))


def test_workers_are_initialised_single_threaded(process_run):
    ok = [r for r in process_run[0] if r.ok]
    assert {r.attack_stats["marker"] for r in ok} == {"init-ok"}
    assert {r.attack_stats["torch_threads"] for r in ok} == {1}
    assert {r.attack_stats["omp_threads"] for r in ok} == {"1"}


def test_serial_catches_exceptions_and_bad_returns():
    (raised,) = SerialExecutor().map_unordered(Each(_dummy.run_raising), [(s,) for s in make_specs([RAISE_ROUTE], 1)])
    assert not raised.ok and "boom" in raised.error
    (bad,) = SerialExecutor().map_unordered(Each(_dummy.run_bad_return), [(s,) for s in make_specs(["r0"], 1)])
    assert not bad.ok and "returned int" in bad.error


def test_serial_runs_initializer_once():
    calls = []
    executor = SerialExecutor(initializer=calls.append, initargs=("x",))
    list(executor.map_unordered(Each(_dummy.run_ok), [(s,) for s in make_specs(["r0", "r1"], 1)]))
    list(executor.map_unordered(Each(_dummy.run_ok), [(s,) for s in make_specs(["r2"], 1)]))
    assert calls == ["x"]


def test_process_rejects_unpicklable_fn():
    with pytest.raises(TypeError, match="picklable module-level callable"):
        next(ProcessExecutor(1).map_unordered(Each(lambda spec: spec), [(s,) for s in make_specs(["r0"], 1)]))


def test_process_initializer_failure_stops_the_run():
    executor = ProcessExecutor(1, initializer=_dummy.failing_initializer)
    with pytest.raises(WorkerInitError, match="cannot load the model"):
        list(executor.map_unordered(Each(_dummy.run_ok), [(s,) for s in make_specs(["r0"], 1)]))


def test_empty_spec_list_starts_nothing():
    assert list(ProcessExecutor(2).map_unordered(Each(_dummy.run_ok), [(s,) for s in []])) == []


def test_make_executor():
    assert EXECUTORS == ("serial", "process", "ray")
    assert isinstance(make_executor("serial"), SerialExecutor)
    process = make_executor("Process", 3)
    assert isinstance(process, ProcessExecutor) and process.workers == 3
    assert make_executor("process").workers >= 1
    ray = make_executor("ray", 4, address="auto")
    assert isinstance(ray, RayExecutor) and (ray.address, ray.workers) == ("auto", 4)
    with pytest.raises(ValueError, match="serial, process, ray"):
        make_executor("threads")
    with pytest.raises(ValueError, match="address"):
        make_executor("process", 2, address="auto")


def test_ray_missing_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ImportError, match=r"pip install robustdrive\[ray\]"):
        next(RayExecutor().map_unordered(Each(_dummy.run_ok), [(s,) for s in make_specs(["r0"], 1)]))


def _fake_ray(crash_route: str):
    """A synchronous stand-in for the few Ray calls the executor makes."""
    ray = types.ModuleType("ray")
    state = {"init": None, "options": None, "max_in_flight": 0, "in_flight": 0}

    class Ref:
        def __init__(self, fn, args):
            self.fn, self.args = fn, args

    class Remote:
        def __init__(self, fn):
            self.fn = fn

        def options(self, **kw):
            state["options"] = kw
            return self

        def remote(self, *args):
            state["in_flight"] += 1
            state["max_in_flight"] = max(state["max_in_flight"], state["in_flight"])
            return Ref(self.fn, args)

    def get(ref):
        state["in_flight"] -= 1
        if ref.args[1][0].route_id == crash_route:
            raise RuntimeError("WorkerCrashedError: the worker died unexpectedly")
        return ref.fn(*ref.args)

    ray.is_initialized = lambda: state["init"] is not None
    ray.init = lambda address=None, ignore_reinit_error=False: state.update(init={"address": address})
    ray.cluster_resources = lambda: {"CPU": 3.0}
    ray.remote = Remote
    ray.wait = lambda refs, num_returns=1: (refs[:num_returns], refs[num_returns:])
    ray.get = get
    ray.cancel = lambda ref, force=False: None
    return ray, state


def test_ray_executor_with_a_stand_in(monkeypatch, request):
    import torch

    ray, state = _fake_ray(crash_route="r1")
    monkeypatch.setitem(sys.modules, "ray", ray)
    # the stand-in runs tasks in this process: undo the per-worker set-up afterwards
    monkeypatch.setattr(executors, "_RAY_INITIALIZED", set())
    monkeypatch.setattr(_dummy, "_marker", None)
    threads = torch.get_num_threads()
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    specs = make_specs(["r0", "r1", RAISE_ROUTE, "r2"], 2)
    executor = RayExecutor(address="auto", initializer=_dummy.set_marker, initargs=("ray-init",))
    results = _by_id(executor.map_unordered(Each(_dummy.run_raising), [(s,) for s in specs]))
    assert results.keys() == {s.episode_id for s in specs}
    assert state["init"] == {"address": "auto"}
    assert state["options"] == {"num_cpus": 1, "max_retries": 0}
    assert state["max_in_flight"] == 3
    for eid, result in results.items():
        route = result.spec.route_id
        assert result.ok == (route not in ("r1", RAISE_ROUTE)), eid
    assert "WorkerCrashedError" in results[make_specs(["r1"], 1)[0].episode_id].error
    assert {r.attack_stats["marker"] for r in results.values() if r.ok} == {"ray-init"}


def _live_workers(pid: int) -> list[int]:
    """The spawned multiprocessing workers (not its resource tracker; zombies aside) whose parent is ``pid``, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            state, ppid = stat.read_text().rsplit(")", 1)[1].split()[:2]
            worker = "spawn_main" in (stat.parent / "cmdline").read_text(errors="replace")
        except (OSError, ValueError):
            continue
        if int(ppid) == pid and state != "Z" and worker:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="a worker dies with its parent on Linux (prctl)")
def test_a_worker_dies_with_its_killed_parent(tmp_path):
    """SIGKILL of the process that owns the workers (an OOM kill, a scheduler's kill) ends a worker
    busy with a 60 s episode at once, instead of leaving an orphan driving it for a store nobody writes."""
    script = ("import sys; sys.path.insert(0, sys.argv[1])\n"
              "from bench._dummy import make_specs, run_flagged\n"
              "from robustdrive.parallel import Each, ProcessExecutor\n"
              "spec = make_specs(['r0'], 1, params={'sleep_s': 60.0, 'flag': sys.argv[2]})\n"
              "list(ProcessExecutor(1).map_unordered(Each(run_flagged), [tuple(spec)]))\n")
    flag = tmp_path / "episode-started"
    proc = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).resolve().parents[1]), str(flag)])
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while not flag.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        workers = _live_workers(proc.pid)
        assert flag.exists() and len(workers) == 1, "the worker is in its episode"
        proc.kill()
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while any(map(_alive, workers)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(_alive, workers)), "a worker outlived its killed parent"
    finally:
        proc.kill()
        for pid in filter(_alive, workers):
            os.kill(pid, signal.SIGKILL)
