"""Do the numeric profiles make an episode the same on every CPU, and what do they cost?

Drives the same episode (default: pcsg under FGSM eps 0.01 on smoke_00, serial, one torch thread)
in fresh processes on emulated machines, natively and under each portable profile, and compares
the records (scores, events, frame count, attack statistics: everything but timings and host).
A machine is emulated by lowering what each library's CPU dispatch may use, with the variables
the libraries read (glibc hwcaps, numpy's disabled features, ATen's capability, oneDNN's maximum
ISA, MKL's allowed instructions, OpenBLAS's core type): ``this`` (the CPU as it is), ``avx``
(no AVX2/FMA) and ``sse4.2`` (no AVX). A profile applies on top of the emulation, as it would on
such a machine. The ``avx2`` profile is driven only where the machine has AVX2 (here: ``this``).
This machine cannot emulate a CPU with more than it has (an AVX-512 machine).

    python benchmarks/bench_portable.py [--model pcsg] [--route smoke_00] [--attack fgsm@0.01]

Prints one JSON object: per (machine, profile) the record's SHA-256 (without its wall times), DS,
frames and ms per frame (the episode's own timing), and the verdicts: how many distinct native
records the machines gave, whether the baseline profile's records are equal across machines, and
the profiles' cost against native on this machine (same run, same load).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from robustdrive.numerics import profile_env

_HW_AVX = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX512F,-AVX512CD,-AVX512DQ,-AVX512BW,-AVX512VL"
_HW_SSE = "glibc.cpu.hwcaps=-AVX,-AVX2,-FMA,-FMA4,-F16C,-AVX512F,-AVX512CD,-AVX512DQ,-AVX512BW,-AVX512VL"
MACHINES = {
    "this": {},
    "avx": {"GLIBC_TUNABLES": _HW_AVX, "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
            "ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "AVX", "MKL_ENABLE_INSTRUCTIONS": "AVX",
            "OPENBLAS_CORETYPE": "SANDYBRIDGE"},
    "sse4.2": {"GLIBC_TUNABLES": _HW_SSE, "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL AVX512_SPR",
               "ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
               "OPENBLAS_CORETYPE": "NEHALEM"},
}
RUNS = [(m, "native") for m in MACHINES] + [(m, "baseline") for m in MACHINES] + [("this", "avx2")]

DRIVER = r"""
import hashlib, json, sys, tempfile
import robustdrive as rd
from robustdrive.numerics import active_profile
model, route, attack, out = sys.argv[1:5]
name, _, eps = attack.partition("@")
atk = rd.create_attack(name, {"eps": float(eps)} if eps else {}) if name != "clean" else None
ev = rd.evaluate(model, "smoke", attack=atk, routes=[route], executor="serial", out=out, progress=False)
(r,) = ev.results
d = r.to_dict()
d["record"].pop("duration_system_s")  # wall times
d["attack_stats"].pop("attack_ms_mean", None)
record = {k: d[k] for k in ("status", "record", "scores", "events", "attack_stats")}
print(json.dumps({"sha256": hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest(),
                  "ds": r.scores["driving_score"], "frames": r.timings["frames"], "ms_per_frame": r.timings["ms_per_frame"],
                  "profile": active_profile(), "cpu_capability": r.host["cpu_capability"]}))
"""


def drive(machine: str, profile: str, model: str, route: str, attack: str) -> dict:
    base = {k: v for k, v in os.environ.items() if k not in {"GLIBC_TUNABLES", "NPY_DISABLE_CPU_FEATURES"}}
    env = profile_env(profile, {**base, **MACHINES[machine]})
    with tempfile.TemporaryDirectory() as out:
        proc = subprocess.run([sys.executable, "-c", DRIVER, model, route, attack, out], env=env,
                              capture_output=True, text=True, check=False)
    if proc.returncode:
        raise RuntimeError(f"{machine}/{profile} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="pcsg")
    ap.add_argument("--route", default="smoke_00")
    ap.add_argument("--attack", default="fgsm@0.01", help="NAME@EPS, or clean")
    a = ap.parse_args()
    runs = {f"{m}/{p}": drive(m, p, a.model, a.route, a.attack) for m, p in RUNS}
    native = {runs[f"{m}/native"]["sha256"] for m in MACHINES}
    portable = {runs[f"{m}/baseline"]["sha256"] for m in MACHINES}
    print(json.dumps({
        "model": a.model, "route": a.route, "attack": a.attack, "runs": runs,
        "native_records_distinct_across_machines": len(native),
        "baseline_identical_across_machines": len(portable) == 1,
        "baseline_cost_x": round(runs["this/baseline"]["ms_per_frame"] / runs["this/native"]["ms_per_frame"], 2),
        "avx2_cost_x": round(runs["this/avx2"]["ms_per_frame"] / runs["this/native"]["ms_per_frame"], 2),
        "load_avg": os.getloadavg(),
    }, indent=1))


if __name__ == "__main__":
    main()
