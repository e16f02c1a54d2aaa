"""robustdrive.pipelines.dagger: round 0 on the expert's data, then rounds the model drives itself,
each retraining on everything so far; every step resumes."""

from __future__ import annotations

import json

import pytest

from robustdrive.models import load_model
from robustdrive.models.zoo import file_sha256
from robustdrive.pipelines.dagger import DaggerConfig, DaggerResult, publish, run_dagger


def test_each_round_is_driven_by_the_previous_round_and_the_card_says_so(train_data, tmp_path):
    cfg = DaggerConfig(model="latefusion", data=str(train_data), out=str(tmp_path / "dagger"), rounds=(12, 12),
                       shard_frames=12, epochs=1, batch=8)
    res = run_dagger(cfg, executor="serial", progress=False, log=lambda _: None)
    r0, r1, r2 = res.checkpoints
    assert [p.parent.name for p in res.checkpoints] == ["r0", "r1", "r2"] and [p.name for p in res.rounds] == ["round1", "round2"]
    for k, (data_dir, driver) in enumerate(zip(res.rounds, (r0, r1)), start=1):
        identity = json.loads((data_dir / "manifest.json").read_text())["identity"]
        assert identity["driver"] == str(driver) and identity["driver_sha256"] == file_sha256(driver), f"round {k}"
        assert identity["seed"] == k and identity["suite"] == "train"
    card = json.loads(r2.with_suffix(".json").read_text())
    assert [(e["dir"], e["driver"]) for e in card["data"]["extra"]] == [(str(res.rounds[0]), str(r0)), (str(res.rounds[1]), str(r1))]
    assert card["data"]["dir"] == str(train_data)
    assert not json.loads(r0.with_suffix(".json").read_text())["data"].get("extra"), "round 0 is the expert's data only"

    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*") if p.is_file()}
    again = run_dagger(cfg, executor="serial", progress=False, log=lambda _: None)
    assert again.checkpoints == res.checkpoints
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps, "a finished schedule resumes to nothing"

    zoo = tmp_path / "zoo"
    written = publish(res, zoo)
    assert sorted(p.relative_to(zoo).as_posix() for p in written) == [
        "dagger/latefusion/r0.json", "dagger/latefusion/r1.json", "dagger/latefusion/round1.manifest.json",
        "dagger/latefusion/round2.manifest.json", "models/latefusion.json", "models/latefusion.safetensors"]
    assert sorted(p for p in zoo.rglob("*") if p.is_file()) == sorted(written), "no temporary file left behind"
    published = json.loads((zoo / "models" / "latefusion.json").read_text())
    for k in (1, 2):
        driver = json.loads((zoo / "dagger" / "latefusion" / f"r{k - 1}.json").read_text())
        manifest = zoo / "dagger" / "latefusion" / f"round{k}.manifest.json"
        assert json.loads(manifest.read_text())["identity"]["driver_sha256"] == driver["sha256"]
        assert published["data"]["extra"][k - 1]["manifest_sha256"] == file_sha256(manifest)
    assert load_model("latefusion", zoo_dir=zoo / "models").name == "latefusion", "the published checkpoint matches its card"

    unfinished = DaggerResult(res.checkpoints, [res.rounds[0], tmp_path / "no_round2"])
    with pytest.raises(FileNotFoundError, match="the schedule is not finished .*no_round2/manifest.json missing"):
        publish(unfinished, tmp_path / "zoo2")
    assert not (tmp_path / "zoo2").exists(), "nothing is published from an unfinished schedule"


def test_a_schedule_without_rounds_is_refused(train_data, tmp_path):
    with pytest.raises(ValueError, match="rounds must be positive frame counts"):
        DaggerConfig(model="latefusion", data=str(train_data), out=str(tmp_path), rounds=())
