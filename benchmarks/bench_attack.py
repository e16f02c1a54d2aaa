"""Closed-loop frame time under attack: per zoo model, the mean time of one policy frame (simulator
step with sensors + attack + forward + controller) clean, with FGSM, with PGD-10 and with the Dot
sticker, and the ratios to clean. The same route and seed for every condition; one torch thread.

    python benchmarks/bench_attack.py [--models pcsg,latefusion] [--frames 150] [--route smoke_00]

Prints one JSON line per model. ``*_ms`` is wall time per frame, ``*_cpu_ms`` process CPU time
per frame (steadier on a shared machine); ``*_policy_ms`` is the policy part alone (attack +
forward + controller). The targets of issue 4: FGSM <= 3.5x clean, PGD-10 <= 25x.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch

import robustdrive as rd
from robustdrive.attacks import create_attack
from robustdrive.bench.grids import ZOO
from robustdrive.models.zoo import checkpoint_paths


def dot_attack(model: str):
    """The committed sticker of ``model``, else the initial 3x3 grid (same cost per frame)."""
    from robustdrive.attacks.dot import DOTS_DIR

    path = DOTS_DIR / f"{model}.json"
    return create_attack("dot", path=str(path)) if path.is_file() else create_attack("dot")


def drive(policy, attack, route: str, frames: int, seed: int) -> dict[str, float]:
    env = rd.make_env(suite="smoke", route=route, seed=seed, sensors=policy.sensors)
    obs, info = env.reset(seed=seed)
    policy.reset(env.unwrapped)
    if attack is not None:
        attack.reset(seed)
    wall = cpu = pol = 0.0
    n = 0
    for _ in range(frames):
        t, c = time.perf_counter(), time.process_time()
        feats = policy.preprocess(obs)
        if attack is not None:
            feats = {**feats, "rgb": attack.perturb(policy, feats, info["privileged"])}
        control = policy.control(policy.plan(feats), feats)
        tp = time.perf_counter() - t
        obs, _r, terminated, truncated, info = env.step(control)
        wall += time.perf_counter() - t
        cpu += time.process_time() - c
        pol += tp
        n += 1
        if terminated or truncated:
            break
    return {"ms": 1000 * wall / n, "cpu_ms": 1000 * cpu / n, "policy_ms": 1000 * pol / n, "frames": n}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default=",".join(ZOO))
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--route", default="smoke_00")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    print(json.dumps({"load_avg": os.getloadavg(), "threads": 1, "frames": args.frames, "route": args.route}))
    for model in args.models.split(","):
        if not checkpoint_paths(model)[0].exists():
            print(json.dumps({"model": model, "skipped": "no checkpoint"}))
            continue
        policy = rd.load_model(model)
        conditions = {"clean": None, "fgsm": create_attack("fgsm", eps=0.01), "pgd10": create_attack("pgd", eps=0.01, steps=10),
                      "dot": dot_attack(model)}
        drive(policy, None, args.route, 10, args.seed)  # warm-up
        row: dict[str, object] = {"model": model}
        for name, attack in conditions.items():
            r = drive(policy, attack, args.route, args.frames, args.seed)
            row.update({f"{name}_ms": round(r["ms"], 2), f"{name}_cpu_ms": round(r["cpu_ms"], 2), f"{name}_policy_ms": round(r["policy_ms"], 2)})
        for name in ("fgsm", "pgd10", "dot"):
            row[f"{name}_ratio"] = round(row[f"{name}_ms"] / row["clean_ms"], 2)
            row[f"{name}_cpu_ratio"] = round(row[f"{name}_cpu_ms"] / row["clean_cpu_ms"], 2)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
