"""Closed-loop throughput: frames/s of the long suite's routes driven one episode at a time
(lockstep width 1, the per-episode path) against all of them in lockstep (width W), per model and
attack, in one run, with a per-part profile of a frame (simulator, sensors, criteria, expert plan,
policy, attack, controller). One torch thread, one process: the figure of one worker. Prints one
JSON line per (model, attack) with every width.

    python benchmarks/bench_rollout.py [--models pcsg,transfuser_plus,interfuser_pid] [--attacks clean,fgsm,dot]
                                       [--frames 300] [--widths 1,5,10] [--routes 10]

Every width drives the same episodes (route k of the suite, seed 0) for ``--frames`` policy frames
each (or to their end); width 1 is the per-episode path, ``speedup`` is frames/s against it.
Compare figures of one run only, and say the machine's load (printed).

The attacks are the paper grid's (robustdrive.bench.grids): ``fgsm`` the informed FGSM (the
expert's plan as its target), ``fgsm_authors`` the authors' (Table 4's), ``dot`` and ``dot_authors``
the model's two committed stickers. ``--project RUNS`` (e.g. reports/paper_t4_lockstep/runs) prices
the paper grid's Table 4 cells found there: each cell's committed frames at the last width's
ms/frame, and at its policy + attack share alone (the floor a free simulator would leave), summed
over the measured (model, attack) pairs and divided by ``--workers``; printed as a last JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from contextlib import contextmanager

import torch

from robustdrive.bench.episode import worker_policy
from robustdrive.bench.grids import DOT, DOT_AUTHORS, FGSM, FGSM_INFORMED, grid_status
from robustdrive.bench.rollout import Rollout
from robustdrive.sim.criteria import Criteria
from robustdrive.sim.env import TownEnv
from robustdrive.sim.expert import Expert
from robustdrive.sim.routes import load_suite
from robustdrive.sim.sensors import SensorSuite
from robustdrive.sim.world import World

ATTACKS = {"clean": None, "fgsm": FGSM_INFORMED, "fgsm_authors": FGSM, "dot": DOT, "dot_authors": DOT_AUTHORS,
           "pgd": {"name": "pgd", "params": {"eps": 0.01, "steps": 10}}, "noise": {"name": "noise", "params": {"eps": 0.01}}}


def attack_of(model: str, name: str) -> dict | None:
    """The attack spec ``name`` for ``model``: a Dot names the model's committed sticker of its fit."""
    from robustdrive.attacks.dot import sticker_path

    desc = ATTACKS[name]
    if desc is not None and desc["name"] == "dot":
        desc = {"name": "dot", "params": {"path": str(sticker_path(model, fit=desc["params"]["fit"]))}}
    return desc


def table4_frames(runs: str) -> dict[tuple[str, str], int]:
    """Committed frames of each Table 4 cell of the paper grid found in ``runs``, by (model, attack name)."""
    from robustdrive.bench.store import read_run
    from robustdrive.report.data import episode_cost

    out = {}
    for status in grid_status("paper", runs, tables=["T4"]):
        name = next((n for n, spec in ATTACKS.items() if spec == status.cell.attack), None)
        if name is not None and status.run_dir is not None and status.run_dir.is_dir():
            out[(status.cell.model, name)] = episode_cost(read_run(status.run_dir).results)[1]
    return out


@contextmanager
def timed_parts(acc: dict[str, float]):
    """Wrap the simulator's parts with timers that add into ``acc`` (seconds)."""
    parts = {"physics": (World, "tick"), "criteria": (Criteria, "tick"), "sensors": (SensorSuite, "render"), "expert_plan": (Expert, "plan")}
    saved = {}
    for name, (cls, attr) in parts.items():
        orig = getattr(cls, attr)
        saved[name] = (cls, attr, orig)

        def wrapper(*a, _orig=orig, _name=name, **k):
            t = time.perf_counter()
            try:
                return _orig(*a, **k)
            finally:
                acc[_name] += time.perf_counter() - t
        setattr(cls, attr, wrapper)
    try:
        yield
    finally:
        for cls, attr, orig in saved.values():
            setattr(cls, attr, orig)


def drive(model: str, attack_desc: dict | None, route_ids: list[str], width: int, frames: int) -> dict:
    """Drive ``route_ids`` in groups of ``width`` for ``frames`` policy frames each; frames/s and parts."""
    from robustdrive.attacks import create_attack

    policy = worker_policy(model)
    acc: dict[str, float] = defaultdict(float)
    n_frames, wall = 0, 0.0
    with timed_parts(acc):
        for g in range(0, len(route_ids), width):
            attack = create_attack(attack_desc["name"], attack_desc["params"]) if attack_desc else None
            ro = Rollout(policy, width, attack)
            for slot, rid in enumerate(route_ids[g:g + width]):
                ro.start(slot, TownEnv(config={"suite": "long", "route": rid, **ro.env_config()}), seed=0, attack_seed=slot)
            t0 = time.perf_counter()
            for _ in range(frames):
                if not ro.live:
                    break
                n = len(ro.live)
                ta = time.perf_counter()
                plan = ro.step()
                acc["frame"] += time.perf_counter() - ta
                acc["attack"] += plan.attack_s
                n_frames += n
            wall += time.perf_counter() - t0
            acc["policy_and_attack"] += sum(s.policy_s for s in ro.slots if s is not None)
    sim = acc["physics"] + acc["criteria"] + acc["sensors"] + acc["expert_plan"]
    parts = {k: 1000.0 * v / n_frames for k, v in acc.items() if k != "frame"}
    parts["other"] = 1000.0 * (acc["frame"] - sim - acc["policy_and_attack"]) / n_frames
    return {"frames": n_frames, "wall_s": wall, "frames_per_s": n_frames / wall, "ms_per_frame": 1000.0 * wall / n_frames,
            "parts_ms_per_frame": {k: round(v, 3) for k, v in sorted(parts.items())}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default="pcsg,transfuser_plus,interfuser_pid")
    ap.add_argument("--attacks", default="clean,fgsm,dot")
    ap.add_argument("--frames", type=int, default=300, help="policy frames per episode")
    ap.add_argument("--widths", default="1,5,10", help="lockstep widths to compare (the first is the baseline)")
    ap.add_argument("--routes", type=int, default=10, help="routes of the long suite to drive")
    ap.add_argument("--project", default=None, help="a grid directory whose Table 4 cells to price (see above)")
    ap.add_argument("--workers", type=int, default=2, help="processes the projection divides by (default 2)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    route_ids = [r.id for r in load_suite("long").routes][: args.routes]
    unknown = [n for n in args.attacks.split(",") if n not in ATTACKS]
    if unknown:
        raise SystemExit(f"unknown attack {unknown[0]!r}; choose from {', '.join(ATTACKS)}")
    cells = table4_frames(args.project) if args.project else {}
    widths = [int(w) for w in args.widths.split(",")]
    priced = {"cells": 0, "frames": 0, "episode_s": 0.0, "policy_and_attack_s": 0.0}
    for model in args.models.split(","):
        for name in args.attacks.split(","):
            rows = {w: drive(model, attack_of(model, name), route_ids, w, args.frames) for w in widths}
            base = rows[widths[0]]["frames_per_s"]
            line = {"model": model, "attack": name, "routes": len(route_ids), "frames_per_episode": args.frames,
                    "widths": {str(w): {**r, "speedup": r["frames_per_s"] / base} for w, r in rows.items()},
                    "load_avg_1min": os.getloadavg()[0], "torch_threads": torch.get_num_threads()}
            if (model, name) in cells:
                last = rows[widths[-1]]
                frames = cells[model, name]
                line["table4_cell_frames"] = frames
                priced["cells"] += 1
                priced["frames"] += frames
                priced["episode_s"] += frames * last["ms_per_frame"] / 1000.0
                priced["policy_and_attack_s"] += frames * last["parts_ms_per_frame"]["policy_and_attack"] / 1000.0
            print(json.dumps(line), flush=True)
    if args.project:
        print(json.dumps({"project": args.project, "table": "T4", "width": widths[-1], "workers": args.workers,
                          "cells_priced": priced["cells"], "cells_found": len(cells), "frames": priced["frames"],
                          "wall_min": round(priced["episode_s"] / 60.0 / args.workers, 1),
                          "policy_and_attack_floor_min": round(priced["policy_and_attack_s"] / 60.0 / args.workers, 1),
                          "load_avg_1min": os.getloadavg()[0]}), flush=True)


if __name__ == "__main__":
    main()
