"""Running a grid: a rerun resumes instead of recomputing, more repetitions extend the run, models
without a checkpoint are skipped with a note."""

from __future__ import annotations

import pandas as pd

from robustdrive.bench.grids import LAMBDA_ROWS, grid_status
from robustdrive.pipelines.grids import run_grid


def test_a_grid_rerun_resumes_and_missing_models_are_skipped(tmp_path, monkeypatch):
    from robustdrive.config import ZOO_ENV
    from robustdrive.models.zoo import checkpoint_paths

    zoo = tmp_path / "zoo"  # a zoo holding pcsg alone, so the lambda row has no checkpoint
    zoo.mkdir()
    for path in checkpoint_paths("pcsg"):
        (zoo / path.name).symlink_to(path.resolve())
    monkeypatch.setenv(ZOO_ENV, str(zoo))
    missing = LAMBDA_ROWS[0]
    kw = dict(reps=1, suite="smoke", max_routes=1, models=["pcsg", missing], executor="serial",
              train_missing=False, progress=False, log=lambda _m: None)
    narrow = {k: kw[k] for k in ("suite", "max_routes", "models")}
    before = grid_status("ablation", tmp_path, reps=1, **narrow)[0]
    assert (before.done, before.planned) == (0, 1) and not before.run_dir.exists(), "nothing run yet"
    first = run_grid("ablation", tmp_path, **kw)
    assert [c.model for c, _ in first.skipped] == [missing]
    status = grid_status("ablation", tmp_path, reps=2, **narrow)
    assert [(st.cell.model, st.done, st.planned) for st in status] == [("pcsg", 1, 2), (missing, 0, 2)]
    assert status[0].run_dir == first.run_dirs[0], "the status names the directory the run used"
    assert status[1].run_dir is None and "no checkpoint" in status[1].note
    assert len(first.runs) == 1 and first.runs[0].results[0].ok
    episodes = first.run_dirs[0] / "episodes.jsonl"
    before = episodes.read_text()
    again = run_grid("ablation", tmp_path, **kw)
    assert episodes.read_text() == before, "a rerun must not drive the finished episodes again"
    assert again.run_dirs == first.run_dirs
    assert again.runs[0].results[0].to_dict() == first.runs[0].results[0].to_dict()
    more = run_grid("ablation", tmp_path, **{**kw, "reps": 2})
    assert more.run_dirs == first.run_dirs, "more repetitions extend the run instead of starting a new one"
    assert episodes.read_text().startswith(before)
    assert [r.spec.repetition for r in more.runs[0].results] == [0, 1]
    assert grid_status("ablation", tmp_path, reps=2, **narrow)[0].done == 2
    assert more.runs[0].results[0].to_dict() == first.runs[0].results[0].to_dict()
    fewer = run_grid("ablation", tmp_path, **kw)
    assert len(fewer.runs[0].results) == 1, "the returned results are the repetitions asked for"
    summary = pd.read_csv(first.run_dirs[0] / "summary.csv")
    assert summary.reps.tolist() == [2] and summary.episodes.tolist() == [2], "the run's files keep every repetition stored"
