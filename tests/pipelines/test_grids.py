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


def test_a_missing_row_is_trained_as_the_zoo_was_on_rounds_it_drove_itself(train_data, tmp_path, monkeypatch):
    """bench's training of a model without a checkpoint (a lambda row) is its own DAgger schedule,
    published into the home, not the pcsg card's data (whose rounds pcsg drove); here a tiny one."""
    import json

    from robustdrive.config import HOME_ENV
    from robustdrive.models import load_model
    from robustdrive.pipelines.grids import train_like_zoo

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(HOME_ENV, str(tmp_path / "home"))
    weights = train_like_zoo("pcsg_lambda2_0.03", train_data, executor="serial", progress=False, log=lambda _: None,
                             rounds=(12,), shard_frames=12, epochs=1, batch=8)
    assert weights == tmp_path / "home" / "models" / "pcsg_lambda2_0.03.safetensors"
    card = json.loads(weights.with_suffix(".json").read_text())
    (extra,) = card["data"]["extra"]
    assert extra["driver"] == "runs/dagger/pcsg_lambda2_0.03/r0/pcsg_lambda2_0.03.safetensors", "round 1 driven by its own round 0"
    assert card["config"]["lambda_speed"] == 0.03 and card["data"]["dir"] == str(train_data)
    assert (tmp_path / "home" / "dagger" / "pcsg_lambda2_0.03" / "round1.manifest.json").is_file()
    assert load_model("pcsg_lambda2_0.03").name == "pcsg_lambda2_0.03"
