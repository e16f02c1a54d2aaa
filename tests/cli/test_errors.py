"""The CLI's user-facing errors and interrupts: an unusable output path is one line on stderr with
exit 2, found before anything drives or writes, on every command that writes; Ctrl-C (SIGINT to the
process group, as a terminal sends it) mid-run exits 130 with one line, workers included, and the
rerun resumes with the episodes already written."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from cli_runner import cli

ROOT = Path(__file__).resolve().parents[2]
COMMITTED_RUN = next((ROOT / "reports" / "paper_t4" / "runs").glob("pcsg-clean-long-*"))

# each command that writes, with its output path (a run directory, or a file in ``out`` for render and zoo)
COMMANDS: dict[str, Callable[[str], list[str]]] = {
    "eval": lambda out: ["eval", "--model", "expert", "--suite", "smoke", "--out", out, "--quiet"],
    "attack": lambda out: ["attack", "--method", "noise", "--model", "latefusion", "--out", out, "--quiet"],
    "bench": lambda out: ["bench", "--grid", "curve", "--suite", "smoke", "--max-routes", "1", "--reps", "1", "--out", out, "--quiet"],
    "report": lambda out: ["report", str(COMMITTED_RUN), "--out", out, "--no-frames"],
    "collect": lambda out: ["collect", "--suite", "smoke", "--frames", "10", "--out", out, "--quiet"],
    "merge": lambda out: ["merge", str(COMMITTED_RUN), "--out", out],
    "train": lambda out: ["train", "--model", "latefusion", "--data", "data/none", "--out", out, "--quiet"],
    "render": lambda out: ["render", "--model", "expert", "--suite", "smoke", "--route", "0", "--out", f"{out}/episode.mp4"],
    "zoo": lambda out: ["zoo", "--markdown", f"{out}/zoo.md"],
}


def refuses_files(directory: Path) -> bool:
    try:
        tempfile.TemporaryFile(dir=directory).close()
    except OSError:
        return True
    return False


@pytest.fixture(params=["a file", "under a file", "a read-only directory", "a directory refusing files"])
def bad_out(request, tmp_path):
    """(path, what the error line says) for each kind of unusable output path."""
    taken = tmp_path / "taken"
    taken.write_text("not a directory\n")
    if request.param == "a file":
        yield taken, "is not a directory"
    elif request.param == "under a file":
        yield taken / "sub", "is not a directory"
    elif request.param == "a read-only directory":
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        if not refuses_files(ro):
            ro.chmod(0o755)
            pytest.skip("this user writes into read-only directories (root)")
        yield ro, "cannot write into"
        ro.chmod(0o755)
    else:
        sysfs = Path("/sys")
        if not sysfs.is_dir() or not refuses_files(sysfs):
            pytest.skip("no /sys that refuses files here")
        yield sysfs / "robustdrive-out", "cannot write into /sys"


def tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("command", COMMANDS)
def test_an_unusable_output_path_is_one_line_exit_2_and_nothing_written(capsys, tmp_path, monkeypatch, bad_out, command):
    path, says = bad_out
    (tmp_path / "cwd").mkdir()
    monkeypatch.chdir(tmp_path / "cwd")  # a default runs/ (the attack's clean baseline) would appear here
    before = tree(tmp_path)
    code, out, err = cli(capsys, *COMMANDS[command](str(path)))
    assert code == 2 and out == ""
    (line,) = err.splitlines()
    assert line.startswith("robustdrive: error: ") and says in line
    assert tree(tmp_path) == before, "nothing is driven or written"


@pytest.mark.parametrize("argv", [
    lambda out: ["zoo", "--markdown", f"{out}/zoo.md"],
    lambda out: ["leaderboard", str(COMMITTED_RUN.parent), "--out", f"{out}/leaderboard.md"],
], ids=["zoo --markdown", "leaderboard --out"])
def test_a_file_output_goes_into_directories_not_there_yet(capsys, tmp_path, argv):
    out = tmp_path / "not" / "there"
    code, _out, err = cli(capsys, *argv(str(out)))
    assert code == 0, err
    (written,) = out.iterdir()
    assert written.name == Path(argv(str(out))[-1]).name and "|" in written.read_text(), "a Markdown table"


def test_render_refuses_a_directory_or_a_wrong_extension_before_driving(capsys, tmp_path):
    (tmp_path / "video.mp4").mkdir()
    for out, says in ((tmp_path / "video.mp4", "is a directory; name a file"), (tmp_path / "video.avi", "--out must end in .mp4 or .gif")):
        code, stdout, err = cli(capsys, "render", "--model", "expert", "--suite", "smoke", "--route", "0", "--out", str(out))
        assert code == 2 and stdout == ""
        (line,) = err.splitlines()
        assert says in line
    assert tree(tmp_path) == ["video.mp4"]


@pytest.mark.parametrize("argv, line", [
    (["eval", "--model", "expert", "--suite", "smoke", "--reps", "0"], "argument --reps: expected an integer >= 1, got 0 (see: robustdrive eval --help)"),
    (["render", "--model", "expert", "--suite", "smoke", "--route", "0", "--max-seconds", "-1", "--out", "x.mp4"],
     "argument --max-seconds: expected a number > 0, got -1 (see: robustdrive render --help)"),
    (["calibrate", "--frames", "0"], "argument --frames: expected an integer >= 1, got 0 (see: robustdrive calibrate --help)"),
    (["evaluate"], "argument command: invalid choice: 'evaluate'"),
])
def test_a_bad_flag_is_one_line_naming_the_help(capsys, argv, line):
    code, out, err = cli(capsys, *argv)
    assert code == 2 and out == ""
    (got,) = err.splitlines()
    assert got.startswith(f"robustdrive: error: {line}")


def episode_ids(path: Path) -> list[str]:
    return [d["episode_id"] for d in map(json.loads, path.read_text().splitlines()) if d["kind"] == "episode"]


def test_ctrl_c_mid_run_exits_130_with_one_line_and_the_rerun_resumes(tmp_path):
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "robustdrive.cli", "eval", "--model", "expert", "--suite", "smoke", "--reps", "3",
            "--executor", "process", "--workers", "2", "--out", str(out), "--quiet"]
    episodes = out / "episodes.jsonl"
    # SIGINT at its default in the CLI, however the test runner was started (a background job of a
    # shell without job control inherits SIGINT ignored, and Python then installs no handler for it)
    proc = subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        while proc.poll() is None and not (episodes.exists() and episode_ids(episodes)):
            time.sleep(0.1)  # until the first episode is written: the workers are driving
        os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the CLI and its worker processes
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert stdout == "" and stderr.splitlines() == ["robustdrive: interrupted; rerun the same command to resume"]
    kept, done = episodes.read_bytes(), episode_ids(episodes)
    assert 1 <= len(done) < 6

    rerun = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=900)
    assert rerun.returncode == 0, rerun.stderr
    assert episodes.read_bytes().startswith(kept), "the episodes written before Ctrl-C are kept as they were"
    ids = episode_ids(episodes)
    assert ids[: len(done)] == done and sorted(ids) == sorted(f"expert/clean/smoke/smoke_0{k}/rep{r}" for k in (0, 1) for r in range(3))
