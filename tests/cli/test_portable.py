"""``--portable``: the command re-executes itself under the numeric profile, its workers inherit it,
and the run header and every episode name it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from robustdrive import numerics


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != numerics.MARKER}


@pytest.mark.parametrize("flag, profile, executor", [(["--portable"], "baseline", "process"), (["--portable", "avx2"], "avx2", "serial")])
def test_portable_runs_record_their_profile(tmp_path, flag, profile, executor):
    if profile == "avx2" and torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("this CPU has no AVX2")
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "robustdrive.cli", "eval", "--model", "expert", "--suite", "smoke", "--routes", "smoke_00",
            "--executor", executor, "--workers", "1", "--out", str(out), "--quiet", *flag]
    proc = subprocess.run(argv, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    header, episode = (json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines())
    assert header["config"]["numerics"] == profile
    assert episode["host"]["numerics"] == profile  # the worker that drove it ran under the profile too
    assert episode["host"]["cpu_capability"] == ("DEFAULT" if profile == "baseline" else "AVX2")


def test_an_unknown_level_names_the_valid_ones(tmp_path):
    argv = [sys.executable, "-m", "robustdrive.cli", "eval", "--model", "expert", "--portable", "avx512"]
    proc = subprocess.run(argv, cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "avx2" in proc.stderr and "baseline" in proc.stderr
