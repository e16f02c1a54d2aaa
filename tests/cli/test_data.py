"""``robustdrive collect`` and ``robustdrive train``: outputs, resume, and exit 2 on bad input."""

from __future__ import annotations

import json
import shutil

import pytest
from cli_runner import cli
from training._tiny import TinyPolicy

from robustdrive.models import _registry


def collect_args(out) -> list[str]:
    return ["collect", "--suite", "smoke", "--frames", "40", "--shard-frames", "20", "--every", "5", "--out", str(out),
            "--executor", "serial", "--quiet"]


def test_collect_into_a_finished_directory_resumes(capsys, smoke_data, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(smoke_data, root)
    code, out, err = cli(capsys, *collect_args(root))
    assert code == 0, err
    assert "40 frames from 2 shards of 2 routes" in out and "this run: 0 new frames" in out and "per 10k frames" in out


def test_collect_writes_the_exact_command(capsys, tmp_path):
    args = collect_args(tmp_path / "d")
    args[args.index("--frames") + 1] = "2"
    code, _out, err = cli(capsys, *args)
    assert code == 0, err
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert manifest["frames"] == 2
    assert manifest["command"] == (f"robustdrive collect --suite smoke --frames 2 --out {tmp_path / 'd'} --seed 0 --noise 0.2 "
                                   f"--every 5 --shard-frames 20 --executor serial")


@pytest.mark.parametrize("args, message", [
    (["--suite", "nope"], "unknown suite 'nope'; valid suites: dense, long, smoke, train"),
    (["--noise", "1.5"], "noise must be in [0, 1]"),
    (["--every", "0"], "argument --every: expected an integer >= 1, got 0"),
    (["--sensors", "[1]"], "--sensors must be a JSON object"),
    (["--sensors", '{"camera_px": 3}'], "unknown SensorConfig fields ['camera_px']"),
    (["--executor", "threads"], "unknown executor 'threads'"),
])
def test_collect_bad_input_is_exit_2(capsys, tmp_path, args, message):
    code, out, err = cli(capsys, "collect", "--suite", "smoke", "--frames", "4", "--out", str(tmp_path / "d"), "--quiet", *args)
    assert code == 2 and out == "" and message in err and "Traceback" not in err


def test_train_writes_weights_and_card(capsys, smoke_data, tmp_path, monkeypatch):
    monkeypatch.setitem(_registry._MODELS, "tiny_test", TinyPolicy)
    code, out, err = cli(capsys, "train", "--model", "tiny_test", "--data", str(smoke_data), "--epochs", "2", "--batch", "8",
                         "--out", str(tmp_path), "--quiet")
    assert code == 0, err
    assert "trained tiny_test for 2 epochs on 20 frames" in out and "validation on 20 frames: loss" in out and "ADE" in out
    card = json.loads((tmp_path / "tiny_test.json").read_text())
    assert card["command"] == (f"robustdrive train --model tiny_test --data {smoke_data} --epochs 2 --batch 8 --lr 0.001 "
                               f"--out {tmp_path} --seed 0 --val-fraction 0.2 --threads 0")
    assert (tmp_path / "tiny_test.safetensors").exists() and (tmp_path / "tiny_test.ckpt.pt").exists()
    code, out, _ = cli(capsys, "train", "--model", "tiny_test", "--data", str(smoke_data), "--epochs", "3", "--batch", "8",
                       "--out", str(tmp_path), "--quiet")
    assert code == 0 and "for 3 epochs, resumed after epoch 2" in out


@pytest.mark.parametrize("data, message", [
    ("nope", "does not exist; create it with `robustdrive collect"),
    ("empty", "has no manifest.json"),
])
def test_train_bad_data_is_exit_2(capsys, tmp_path, monkeypatch, data, message):
    monkeypatch.setitem(_registry._MODELS, "tiny_test", TinyPolicy)
    (tmp_path / "empty").mkdir()
    code, out, err = cli(capsys, "train", "--model", "tiny_test", "--data", str(tmp_path / data), "--out", str(tmp_path / "m"), "--quiet")
    lines = [ln for ln in err.splitlines() if ln.startswith("robustdrive: error:")]
    assert code == 2 and out == "" and len(lines) == 1 and message in lines[0] and "Traceback" not in err
    assert not (tmp_path / "m").exists()


def test_train_unknown_or_untrainable_model_is_exit_2(capsys, smoke_data, tmp_path):
    code, _, err = cli(capsys, "train", "--model", "nope", "--data", str(smoke_data), "--out", str(tmp_path), "--quiet")
    assert code == 2 and "unknown model 'nope'; valid models:" in err
    code, _, err = cli(capsys, "train", "--model", "expert", "--data", str(smoke_data), "--out", str(tmp_path), "--quiet")
    assert code == 2 and "model 'expert' is not trainable" in err


def test_train_aggregates_several_data_directories(capsys, smoke_data, tmp_path, monkeypatch):
    monkeypatch.setitem(_registry._MODELS, "tiny_test", TinyPolicy)
    extra = tmp_path / "again"
    shutil.copytree(smoke_data, extra)
    code, out, err = cli(capsys, "train", "--model", "tiny_test", "--data", str(smoke_data), str(extra), "--epochs", "1",
                         "--batch", "8", "--out", str(tmp_path / "m"), "--quiet")
    assert code == 0, err
    assert "trained tiny_test for 1 epochs on 40 frames" in out
    card = json.loads((tmp_path / "m" / "tiny_test.json").read_text())
    assert f"--data {smoke_data} {extra} --epochs 1" in card["command"] and card["data"]["extra"][0]["dir"] == str(extra)
    code, out, err = cli(capsys, "train", "--model", "tiny_test", "--data", str(smoke_data), str(tmp_path / "nope"),
                         "--out", str(tmp_path / "m2"), "--quiet")
    assert code == 2 and "does not exist" in err and "Traceback" not in err


@pytest.mark.parametrize("args, message", [
    (["--model", "resnet"], "unknown model 'resnet'; valid models: expert, interfuser"),
    (["--model", "m.safetensors"], "unknown model 'm.safetensors'; valid models: expert, interfuser"),  # a checkpoint is no recipe
    (["--model", "pcsg", "--rounds", "9600,0"], "argument --rounds: expected comma-separated integers >= 1, got '9600,0'"),
    (["--model", "interfuser_pid"], "cannot train interfuser_pid: it drives the interfuser checkpoint"),
    (["--model", "pcsg", "--data", "no/such/data"], "data directory no/such/data does not exist"),
])
def test_dagger_bad_input_is_exit_2_with_one_line(capsys, tmp_path, args, message):
    code, _out, err = cli(capsys, "dagger", *args, "--out", str(tmp_path / "d"), "--quiet")
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "d" / "round1").exists()


def test_dagger_publish_into_a_file_is_refused_before_any_round(capsys, tmp_path):
    (tmp_path / "zoo").write_text("")
    code, _out, err = cli(capsys, "dagger", "--model", "pcsg", "--out", str(tmp_path / "d"), "--publish", str(tmp_path / "zoo"), "--quiet")
    assert code == 2 and f"--publish {tmp_path / 'zoo'}: {tmp_path / 'zoo'} is not a directory" in err and err.count("\n") == 1, err
    assert not (tmp_path / "d").exists()
