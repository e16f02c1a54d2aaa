"""robustdrive merge: shards of one run join into the records of the unsharded run."""

from __future__ import annotations

import pytest

from robustdrive.bench.evaluate import evaluate
from robustdrive.bench.merge import merge_runs


def comparable(results):
    return {r.episode_id: (r.scores, r.events) for r in results}


def test_shards_merge_into_the_unsharded_run(tmp_path):
    kw = dict(reps=2, executor="serial", progress=False)
    whole = evaluate("expert", "smoke", out=tmp_path / "whole", **kw)
    parts = [evaluate("expert", "smoke", out=tmp_path / f"s{k}", shard=(k, 2), **kw) for k in range(2)]
    assert sorted(len(p.results) for p in parts) == [2, 2]
    merged = merge_runs([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged")
    assert comparable(merged.results) == comparable(whole.results)
    assert merged.table[["DS", "RC", "IS", "DS_std"]].equals(whole.table[["DS", "RC", "IS", "DS_std"]])
    assert (tmp_path / "merged" / "simulation_results.json").exists()


def test_runs_of_different_configs_are_refused(tmp_path):
    evaluate("expert", "smoke", routes=["smoke_00"], executor="serial", out=tmp_path / "a", progress=False)
    evaluate("expert", "smoke", routes=["smoke_00"], seed=1, executor="serial", out=tmp_path / "b", progress=False)
    with pytest.raises(ValueError, match="different configs"):
        merge_runs([tmp_path / "a", tmp_path / "b"], tmp_path / "m")
    with pytest.raises(ValueError, match="not a run directory"):
        merge_runs([tmp_path / "a", tmp_path / "nothing"], tmp_path / "m")
