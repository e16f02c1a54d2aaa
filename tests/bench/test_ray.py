"""The Ray executor on a local cluster (``ray.init()``) drives the smoke suite with the results
of the serial executor (needs the ``ray`` extra: pip install robustdrive[ray])."""

from __future__ import annotations

import pytest

from robustdrive.bench.evaluate import evaluate

ray = pytest.importorskip("ray")


def test_ray_runs_the_smoke_suite_like_serial(tmp_path):
    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        on_ray = evaluate("expert", "smoke", executor="ray", out=tmp_path / "ray", progress=False)
    finally:
        ray.shutdown()
    serial = evaluate("expert", "smoke", executor="serial", out=tmp_path / "serial", progress=False)
    assert len(on_ray.results) == 2 and all(r.ok for r in on_ray.results)

    def by_id(results):
        return {r.episode_id: (r.scores, r.events, r.timings["frames"]) for r in results}

    assert by_id(on_ray.results) == by_id(serial.results)
    assert on_ray.table[["DS", "RC", "IS"]].equals(serial.table[["DS", "RC", "IS"]])
