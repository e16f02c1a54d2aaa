"""``robustdrive collect``: outputs, resume, and exit 2 on bad input."""

from __future__ import annotations

import json
import shutil

import pytest

from robustdrive.cli import main


def cli(capsys, *args: str) -> tuple[int, str, str]:
    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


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
