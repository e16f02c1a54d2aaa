from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from robustdrive.bench import EpisodeResult, ResultStore, RunConfigMismatch, run_specs
from robustdrive.parallel import Each, SerialExecutor

from . import _dummy
from ._dummy import RAISE_ROUTE, make_specs

REPO = Path(__file__).resolve().parents[2]
KILL_SCRIPT = Path(__file__).with_name("_kill_run.py")
HEADER = {"model": "dummy", "reps": 2}


class _Counting:
    """Wraps an episode function and records which episodes it ran (serial executor only)."""

    def __init__(self, fn):
        self.fn, self.ran = fn, []

    def __call__(self, spec):
        self.ran.append(spec.episode_id)
        return self.fn(spec)


def test_resume_skips_done_episodes(tmp_path):
    specs = make_specs(["r0", "r1", "r2"], 2)
    with ResultStore(tmp_path, HEADER) as store:
        first = run_specs(specs[:4], Each(_dummy.run_ok), store, SerialExecutor(), progress=False)
    counting = _Counting(_dummy.run_ok)
    with ResultStore(tmp_path, HEADER) as store:
        results = run_specs(specs, Each(counting), store, SerialExecutor(), progress=False)
    assert counting.ran == [s.episode_id for s in specs[4:]]
    assert results[:4] == first
    assert [r.episode_id for r in results] == [s.episode_id for s in specs]
    counting.ran.clear()
    with ResultStore(tmp_path, HEADER) as store:
        assert run_specs(specs, Each(counting), store, SerialExecutor(), progress=False) == results
    assert counting.ran == []


def test_failed_episodes_are_retried_on_resume(tmp_path):
    specs = make_specs(["r0", RAISE_ROUTE], 1)
    with ResultStore(tmp_path, HEADER) as store:
        first = run_specs(specs, Each(_dummy.run_raising), store, SerialExecutor(), progress=False)
    assert [r.status for r in first] == ["ok", "failed"]
    counting = _Counting(_dummy.run_ok)
    with ResultStore(tmp_path, HEADER) as store:
        second = run_specs(specs, Each(counting), store, SerialExecutor(), progress=False)
        assert store.done_ids() == {s.episode_id for s in specs}
    assert counting.ran == [specs[1].episode_id]
    assert [r.status for r in second] == ["ok", "ok"]


def test_resume_with_a_different_spec_is_refused(tmp_path):
    specs = make_specs(["r0"], 1)
    with ResultStore(tmp_path, HEADER) as store:
        run_specs(specs, Each(_dummy.run_ok), store, SerialExecutor(), progress=False)
    with ResultStore(tmp_path, HEADER) as store:
        with pytest.raises(RunConfigMismatch, match="different spec|--out"):
            run_specs(make_specs(["r0"], 1, seed=5), Each(_dummy.run_ok), store, SerialExecutor(), progress=False)


def test_duplicate_episode_ids_are_refused(tmp_path):
    specs = make_specs(["r0"], 1)
    with ResultStore(tmp_path, HEADER) as store:
        with pytest.raises(ValueError, match="duplicate episode id"):
            run_specs(specs + specs, Each(_dummy.run_ok), store, SerialExecutor(), progress=False)


def test_unserialisable_result_is_stored_as_failed(tmp_path):
    def unserialisable(spec):
        return EpisodeResult(spec, "ok", None, {"x": object()}, timings={"wall_s": 1.0})

    with ResultStore(tmp_path, HEADER) as store:
        (result,) = run_specs(make_specs(["r0"], 1), Each(unserialisable), store, SerialExecutor(), progress=False)
    assert not result.ok and "could not be stored as JSON" in result.error
    assert result.timings == {"wall_s": 1.0}
    with ResultStore(tmp_path, HEADER) as store:
        assert store.results() == [result]


def _episode_lines(run_dir: Path) -> list[dict]:
    lines = (run_dir / "episodes.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines[1:]]


def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    sleep_s = "0.05"
    uninterrupted = subprocess.Popen([sys.executable, str(KILL_SCRIPT), str(clean), sleep_s], env=env)
    victim = subprocess.Popen([sys.executable, str(KILL_SCRIPT), str(killed), sleep_s], env=env)
    path = killed / "episodes.jsonl"
    deadline = time.monotonic() + 30
    while not (path.exists() and path.read_bytes().count(b"\n") >= 6):
        assert victim.poll() is None, "the run finished before it could be killed"
        assert time.monotonic() < deadline, "the run wrote no episodes"
        time.sleep(0.01)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    n_before = path.read_bytes().count(b"\n") - 1
    assert 5 <= n_before < 30

    subprocess.run([sys.executable, str(KILL_SCRIPT), str(killed), sleep_s], env=env, check=True)
    assert uninterrupted.wait() == 0

    resumed, reference = _episode_lines(killed), _episode_lines(clean)
    ids = [r["episode_id"] for r in resumed]
    assert len(ids) == len(set(ids)) == 30
    assert set(ids) == {r["episode_id"] for r in reference}
    scores = {r["episode_id"]: r["scores"] for r in reference}
    assert all(r["status"] == "ok" and r["scores"] == scores[r["episode_id"]] for r in resumed)
