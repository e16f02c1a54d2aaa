"""Does EOT change FGSM's effect on P-CSG with a sampled latent? On held-out frames (the expert
driving a route of the evaluation town), FGSM eps 0.01 with the authors' objective (``authors_ref``)
against ``pcsg_sampled`` (latent sampled every pass) and ``pcsg`` (its mean), with ``eot=1`` and
``eot=N``: the objective and the expert-L1 error at the clean and the attacked frames, mean over frames.

    python benchmarks/bench_eot.py [--frames 50] [--route long_00] [--eot 8] [--eval-draws 32]

A sampled model's objective at an image is its expectation, estimated over ``--eval-draws`` draws
of its latent from generators apart from the attack's; the mean model needs one pass.
``gain_m``: after minus before; ``eotN_minus_eot1``: the paired difference of the attacked
objective over frames, with its standard error. ``sign_agreement``: the share of pixels whose
attack step (gradient sign) with that ``eot`` matches the step from the ``--eval-draws``-draw
gradient, the best estimate of the expected gradient. Prints one JSON object; one torch thread.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import robustdrive as rd
from robustdrive.attacks import AttackState, WaypointLoss, create_attack
from robustdrive.attacks.base import input_gradient
from robustdrive.bench.rollout import stack_rows
from robustdrive.models.driver import drawing_from, is_randomised, noise_generator

EVAL_SEED = 10_000  # the evaluation draws' streams: apart from the attack states' (seeded by frame index)


def held_out_frames(policy, route: str, frames: int, every: int, warmup: int) -> tuple[dict, dict]:
    """``frames`` observations (preprocessed, batched) and their expert plans, every ``every``-th
    policy step of the expert on ``route`` after ``warmup`` steps."""
    suite = route.rsplit("_", 1)[0]
    env = rd.make_env(suite=suite, route=route, seed=0, sensors=policy.sensors).unwrapped
    obs, info = env.reset(seed=0)
    kept_obs, kept_priv = [], []
    step = 0
    while len(kept_obs) < frames:
        if step >= warmup and (step - warmup) % every == 0:
            kept_obs.append(obs)
            kept_priv.append({"expert_waypoints": np.array(info["privileged"]["expert_waypoints"])})
        obs, _r, terminated, truncated, info = env.step(env.expert.control(env.expert_plan))
        step += 1
        if terminated or truncated:
            raise SystemExit(f"route {route} ended after {len(kept_obs)} frames; ask for fewer --frames or a smaller --every")
    return policy.preprocess(stack_rows(kept_obs)), stack_rows(kept_priv)


def expected(policy, feats, rgb, loss: WaypointLoss, ctx, draws: int) -> torch.Tensor:
    """Per frame, the loss at ``rgb`` averaged over ``draws`` evaluation draws (one pass for a
    deterministic policy)."""
    n = draws if is_randomised(policy) else 1
    b = rgb.shape[0]
    gens = [noise_generator(EVAL_SEED + i) for i in range(b)]
    with torch.no_grad(), drawing_from(policy, gens):
        return torch.stack([loss(policy({**feats, "rgb": rgb}, aux=False), ctx) for _ in range(n)]).mean(dim=0)


def reference_sign(policy, feats, priv, draws: int) -> torch.Tensor:
    """The sign of the ``draws``-draw mean gradient of the authors' objective at the clean frames."""
    loss = WaypointLoss("authors_ref")
    gens = [noise_generator(EVAL_SEED + 5_000 + i) for i in range(feats["rgb"].shape[0])]
    with drawing_from(policy, gens):
        _v, grad, _o = input_gradient(policy, feats, feats["rgb"], loss, loss.prepare(policy, feats, priv), eot=draws)
    return grad.sign()


def condition(policy, feats, priv, eot: int, eval_draws: int, ref_sign: torch.Tensor) -> dict:
    atk = create_attack("fgsm", eps=0.01, loss="authors_ref", eot=eot)
    b = feats["rgb"].shape[0]
    t0 = time.perf_counter()
    res = atk(policy, feats, priv, [AttackState.seeded(i) for i in range(b)])
    attack_s = time.perf_counter() - t0
    x, adv = feats["rgb"], res.adv
    out: dict = {"attack": atk.tag, "attack_ms_per_frame": round(1000 * attack_s / b, 1)}
    for name in ("authors_ref", "expert_l1"):
        loss = WaypointLoss(name)
        ctx = loss.prepare(policy, feats, priv)
        before, after = expected(policy, feats, x, loss, ctx, eval_draws), expected(policy, feats, adv, loss, ctx, eval_draws)
        out[name] = {"before_m": float(before.mean()), "after_m": float(after.mean()), "gain_m": float((after - before).mean())}
        out[f"_{name}_after"] = after
    step = (adv - x).sign()
    moved = step != 0
    out["sign_agreement"] = float((step[moved] == ref_sign[moved]).float().mean())
    out["_adv"] = adv
    return out


def paired(a: torch.Tensor, b: torch.Tensor) -> dict:
    d = (a - b).double()
    return {"mean_m": float(d.mean()), "stderr_m": float(d.std() / np.sqrt(len(d)))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--route", default="long_00")
    p.add_argument("--every", type=int, default=6, help="policy steps between kept frames")
    p.add_argument("--warmup", type=int, default=20, help="policy steps driven before the first kept frame")
    p.add_argument("--eot", type=int, default=8)
    p.add_argument("--eval-draws", type=int, default=32)
    args = p.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    models = {m: rd.load_model(m) for m in ("pcsg_sampled", "pcsg")}
    feats, priv = held_out_frames(models["pcsg"], args.route, args.frames, args.every, args.warmup)
    report: dict = {"route": args.route, "frames": args.frames, "every": args.every, "eps": 0.01, "loss": "authors_ref",
                    "eval_draws": args.eval_draws, "torch_threads": 1, "models": {}}
    for name, policy in models.items():
        ref = reference_sign(policy, feats, priv, args.eval_draws if is_randomised(policy) else 1)
        runs = {eot: condition(policy, feats, priv, eot, args.eval_draws, ref) for eot in (1, args.eot)}
        one, many = runs[1], runs[args.eot]
        row = {"randomness": policy.randomness,
               f"eot{args.eot}_minus_eot1": {k: paired(many[f"_{k}_after"], one[f"_{k}_after"]) for k in ("authors_ref", "expert_l1")},
               f"eot{args.eot}_adv_equals_eot1": bool(torch.equal(many["_adv"], one["_adv"]))}
        for eot, r in runs.items():
            row[f"eot{eot}"] = {k: v for k, v in r.items() if not k.startswith("_")}
        report["models"][name] = row
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
