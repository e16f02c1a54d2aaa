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
    python benchmarks/bench_portable.py --cost [--rounds 3]

``--cost`` measures instead, in fresh processes under each profile, interleaved over ``--rounds``:
the model's forward and forward + input-gradient backward at batch 5 (the default lockstep width)
and one env step with every sensor, in CPU ms (process time, one thread).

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
COST = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from robustdrive.models import load_model
from robustdrive.numerics import active_profile
from robustdrive.sim.env import TownEnv
policy = load_model(sys.argv[1]).eval().requires_grad_(False)
env = TownEnv(config={"suite": "long", "route": "long_00"})
obs, _ = env.reset(seed=1)
feats = policy.preprocess({k: np.stack([obs[k]] * 5) for k in ("rgb", "lidar_bev", "speed", "target_point", "command", "prev_control")})
def forward():
    with torch.no_grad():
        policy(feats)
def backward():
    x = feats["rgb"].clone().requires_grad_(True)
    policy({**feats, "rgb": x})["waypoints"].abs().sum().backward()
def cpu_ms(fn, n):
    fn()
    t = time.process_time()
    for _ in range(n):
        fn()
    return round((time.process_time() - t) / n * 1e3, 2)
print(json.dumps({"profile": active_profile(), "forward_ms": cpu_ms(forward, 20), "forward_backward_ms": cpu_ms(backward, 10),
                  "env_step_ms": cpu_ms(lambda: env.step(np.zeros(3)), 50)}))
"""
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


def cost(model: str, rounds: int) -> None:
    per: dict[str, list[dict]] = {}
    for _ in range(rounds):
        for profile in ("native", "baseline", "avx2"):
            env = profile_env(profile) if profile != "native" else dict(os.environ)
            proc = subprocess.run([sys.executable, "-c", COST, model], env=env, capture_output=True, text=True, check=True)
            per.setdefault(profile, []).append(json.loads(proc.stdout.strip().splitlines()[-1]))
    keys = ("forward_ms", "forward_backward_ms", "env_step_ms")
    median = {p: {k: float(sorted(r[k] for r in rows)[len(rows) // 2]) for k in keys} for p, rows in per.items()}
    print(json.dumps({"model": model, "rounds": rounds, "median_cpu_ms": median,
                      "cost_x": {p: {k: round(median[p][k] / median["native"][k], 2) for k in keys} for p in ("baseline", "avx2")},
                      "load_avg": os.getloadavg()}, indent=1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="pcsg")
    ap.add_argument("--route", default="smoke_00")
    ap.add_argument("--attack", default="fgsm@0.01", help="NAME@EPS, or clean")
    ap.add_argument("--cost", action="store_true", help="measure the profiles' cost instead of comparing records")
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    if a.cost:
        cost(a.model, a.rounds)
        return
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
