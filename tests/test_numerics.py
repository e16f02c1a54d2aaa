"""Numeric profiles: their environments, the profile a process reports, and that a portable
profile makes a policy's outputs independent of the (emulated) machine while native outputs are not."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from robustdrive import numerics
from robustdrive.bench.evaluate import run_config

# one pcsg forward on the first frame of long_00, as a hash of every output, and the process's profile
FORWARD = r"""
import hashlib, json, torch
torch.set_num_threads(1)
from robustdrive.models import load_model
from robustdrive.numerics import active_profile
from robustdrive.sim.env import TownEnv
policy = load_model("pcsg").eval()
obs, _ = TownEnv(config={"suite": "long", "route": "long_00"}).reset(seed=1)
with torch.no_grad():
    out = policy(policy.preprocess(obs))
h = hashlib.sha256(b"".join(v.numpy().tobytes() for _, v in sorted(out.items()) if torch.is_tensor(v)))
print(json.dumps({"sha": h.hexdigest(), "profile": active_profile(), "capability": torch.backends.cpu.get_cpu_capability()}))
"""
# a machine without AVX2/FMA as every library's dispatch sees it (benchmarks/bench_portable.py's "avx")
AVX_MACHINE = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA", "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
               "ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "AVX", "MKL_ENABLE_INSTRUCTIONS": "AVX"}


def _clean_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k not in {numerics.MARKER, *numerics.profile_vars("baseline", {}), "MKL_ENABLE_INSTRUCTIONS"}}


def _forward(env: dict[str, str]) -> dict[str, str]:
    proc = subprocess.run([sys.executable, "-c", FORWARD], env=env, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_native_pins_nothing_and_portable_profiles_pin_every_library():
    assert numerics.profile_vars("native") == {}
    for name in numerics.PORTABLE:
        env = numerics.profile_vars(name, {})
        assert env[numerics.MARKER] == name
        assert {"ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_CBWR", "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES",
                "GLIBC_TUNABLES", "OMP_NUM_THREADS"} <= set(env)
    assert numerics.profile_vars("baseline", {})["ATEN_CPU_CAPABILITY"] == "default"
    assert "X86_V3" in numerics.profile_vars("baseline", {})["NPY_DISABLE_CPU_FEATURES"]
    assert "X86_V3" not in numerics.profile_vars("avx2", {})["NPY_DISABLE_CPU_FEATURES"]


def test_glibc_tunables_already_set_are_kept_and_extended():
    env = numerics.profile_vars("baseline", {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2:glibc.cpu.hwcaps=-AVX512F"})
    tunables = env["GLIBC_TUNABLES"].split(":")
    assert tunables[0] == "glibc.malloc.arena_max=2"
    assert tunables[1].startswith("glibc.cpu.hwcaps=-AVX512F,") and "-FMA" in tunables[1]


def test_an_unknown_profile_names_the_valid_ones():
    with pytest.raises(ValueError, match="native, avx2, baseline"):
        numerics.profile_vars("avx512")


def test_a_profile_set_after_torch_loaded_is_refused(monkeypatch):
    if torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("torch already runs at the baseline level here")
    for key, value in numerics.profile_vars("baseline").items():
        monkeypatch.setenv(key, value)
    with pytest.raises(RuntimeError, match="set after torch loaded"):
        numerics.active_profile()


def test_a_portable_process_reports_its_profile_and_the_run_header_names_it(monkeypatch):
    assert numerics.active_profile() == "native"
    native = run_config("pcsg", "smoke", ["smoke_00"], 0, "lb1")
    assert "numerics" not in native  # native headers (and so every older run's hash) are unchanged
    got = _forward(numerics.profile_env("baseline", _clean_env()))
    assert got["profile"] == "baseline" and got["capability"] == "DEFAULT"
    monkeypatch.setattr("robustdrive.bench.evaluate.active_profile", lambda: "baseline")
    assert run_config("pcsg", "smoke", ["smoke_00"], 0, "lb1") == {**native, "numerics": "baseline"}


def test_baseline_outputs_do_not_depend_on_the_machine_native_outputs_do():
    if torch.backends.cpu.get_cpu_capability() == "DEFAULT":
        pytest.skip("this machine already runs torch at the baseline level: no other level to compare")
    env = _clean_env()
    native_here, native_avx = _forward(env), _forward({**env, **AVX_MACHINE})
    portable_here = _forward(numerics.profile_env("baseline", env))
    portable_avx = _forward(numerics.profile_env("baseline", {**env, **AVX_MACHINE}))
    assert native_here["sha"] != native_avx["sha"]  # the dispatch level changes a forward pass
    assert portable_here["sha"] == portable_avx["sha"]
