"""What a per-frame attack does to each model's plan, open loop: on the route-held-out frames of a
collected training-town data set (the frames a Dot fit holds out), the mean waypoint step (m per
0.5 s step: the planned speed), the distance of the first waypoint and the mean lateral offset
(m, left positive), clean and under FGSM eps 0.01 with each objective (and each ``--stickers``
Dot sticker), over all frames, over the frames whose light is red, and over those of them where
the expert halts (its labelled waypoint step under ``HALT_STEP_M``: the car waits at the line);
for a model with a red-light head (``p_red``), its mean probability of a red light on the red-light
frames, and the share of halting frames where the model's own plan halts too. Prints one JSON line
per (model, attack); one torch thread.

    python benchmarks/bench_plan_shift.py [--data data/train] [--frames 1500]
        [--models interfuser_pid,transfuser_plus,pcsg] [--losses authors_ref,expert_l1] [--eps 0.01]
        [--stickers reports/fair_zoo/dots/pcsg.json,reports/fair_zoo/dots/pcsg-authors.json]

A closed-loop effect that the open-loop plan does not show (the attack leaves the mean plan
where it was) comes from the drive, not from a systematic shift of the plan.
"""

from __future__ import annotations

import argparse
import json

import torch

from robustdrive.attacks import create_attack
from robustdrive.models import load_model
from robustdrive.pipelines.dots import load_frames, split_frames
from robustdrive.sim.actors import LightState

HALT_STEP_M = 0.25  # a plan whose mean waypoint step (m per 0.5 s) is under this stands (< 0.5 m/s)
FEATURES = ("rgb", "lidar_bev", "speed", "target_point", "command", "prev_control")
BATCH = 32


def plans(policy: torch.nn.Module, batch: dict[str, torch.Tensor], attack_desc: dict | None) -> dict[str, torch.Tensor]:
    """The policy's waypoints (N, T, 2) on ``batch``, attacked per frame with ``attack_desc``, and
    its red-light probability (N,) where it has that head."""
    out: dict[str, list[torch.Tensor]] = {}
    for s in range(0, len(batch["rgb"]), BATCH):
        feats = {k: batch[k][s:s + BATCH] for k in FEATURES if k in batch}
        if attack_desc is not None:
            attack = create_attack(attack_desc["name"], attack_desc["params"])
            feats = {**feats, "rgb": attack(policy, feats, {"expert_waypoints": batch["waypoints"][s:s + BATCH]}).adv}
        with torch.no_grad():
            pred = policy(feats)
        for key in ("waypoints", "p_red"):
            if key in pred:
                out.setdefault(key, []).append(pred[key])
    return {k: torch.cat(v) for k, v in out.items()}


def steps(w: torch.Tensor) -> torch.Tensor:
    """Mean waypoint step of each plan in ``w`` (N, T, 2), m per 0.5 s."""
    return (w[:, 1:] - w[:, :-1]).norm(dim=-1).mean(dim=-1)


def shape(w: torch.Tensor) -> dict[str, float]:
    """Mean waypoint step, first-waypoint distance and lateral offset of plans ``w`` (N, T, 2), m."""
    return {"step_m": float(steps(w).mean()), "first_m": float(w[:, 0].norm(dim=-1).mean()),
            "lateral_m": float(w[:, :, 1].mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/train")
    ap.add_argument("--frames", type=int, default=1500, help="frames read (20%% of their routes held out)")
    ap.add_argument("--models", default="interfuser_pid,transfuser_plus,pcsg")
    ap.add_argument("--losses", default="authors_ref,expert_l1", help="FGSM objectives")
    ap.add_argument("--eps", type=float, default=0.01)
    ap.add_argument("--stickers", default="", help="comma-separated Dot sticker files, each also applied to every model")
    args = ap.parse_args()
    torch.set_num_threads(1)
    _fit, held = split_frames(load_frames(args.data, max_frames=args.frames, seed=0, labels=True), 0.2, 0)
    batch = held.batch(slice(0, len(held)))
    red = batch["light_state"] == int(LightState.RED)
    halt = red & (steps(batch["waypoints"]) < HALT_STEP_M)  # red, and the expert waits at the line
    attacks = {"clean": None, **{f"fgsm@{args.eps:g},loss={loss}": {"name": "fgsm", "params": {"eps": args.eps, "loss": loss}}
                                 for loss in args.losses.split(",")},
               **{f"dot:{path}": {"name": "dot", "params": {"path": path}} for path in filter(None, args.stickers.split(","))}}
    for model in args.models.split(","):
        policy = load_model(model).eval()
        for label, desc in attacks.items():
            pred = plans(policy, batch, desc)
            w = pred["waypoints"]
            row = {"model": model, "attack": label, "frames": len(w), "red_light_frames": int(red.sum()),
                   "all": shape(w), "red_light": shape(w[red]), "red_light_halt_frames": int(halt.sum()),
                   "red_light_halt": {**shape(w[halt]), "plan_halts": float((steps(w[halt]) < HALT_STEP_M).float().mean())}}
            if "p_red" in pred:
                row["red_light"]["p_red"] = float(pred["p_red"][red].mean())
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
