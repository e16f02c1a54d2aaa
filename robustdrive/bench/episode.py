"""One closed-loop episode as a pure function of its :class:`EpisodeSpec`."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from robustdrive.bench.host import host_info
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.scoring import score_route

_POLICIES: dict[str, object] = {}


def worker_policy(name: str):
    """The policy of this process (loaded once per worker, as DESIGN §8 asks)."""
    if name not in _POLICIES:
        from robustdrive.models import load_model

        _POLICIES[name] = load_model(name)
    return _POLICIES[name]


class AttackMeter:
    """Per-episode attack statistics: L-inf of the perturbation, the attack objective before and
    after, the expert-L1 error of the clean and attacked predictions, the waypoint deviation of the
    attacked from the clean prediction, and the time per frame.

    The clean-prediction statistics need the policy's clean outputs. Gradient attacks compute them
    anyway; for the others (stickers, noise, corruptions) a clean forward pass is paid only every
    ``reference_every``-th frame, so measuring does not double the cost of the episode."""

    def __init__(self, reference_every: int = 10) -> None:
        from robustdrive.attacks.losses import WaypointLoss

        self.expert_l1 = WaypointLoss("expert_l1")
        self.reference_every = reference_every
        self.frame = 0
        self.values: dict[str, list[float]] = {k: [] for k in ("linf", "loss_before", "loss_after", "expert_l1_clean",
                                                               "expert_l1_attacked", "waypoint_deviation_m", "attack_ms")}

    def add(self, policy: Any, attack: Any, feats: Mapping[str, Any], adv_out: Mapping[str, Any], adv_rgb: Any,
            privileged: Mapping[str, Any], attack_s: float) -> None:
        v = self.values
        v["linf"].append(float((adv_rgb - feats["rgb"]).abs().max()))
        v["attack_ms"].append(1000.0 * attack_s)
        if attack.loss_before is not None:
            v["loss_before"].append(attack.loss_before)
        if attack.loss_after is not None:
            v["loss_after"].append(attack.loss_after)
        elif attack.objective is not None and attack.ctx is not None:
            v["loss_after"].append(float(attack.objective(adv_out, attack.ctx).mean()))
        clean_out = attack.clean_out
        if clean_out is None and self.frame % self.reference_every == 0:
            clean_out = policy.plan(feats)
        self.frame += 1
        if clean_out is not None:  # the clean/attacked comparisons are made on the same frames
            ctx = self.expert_l1.prepare(policy, feats, privileged)
            v["expert_l1_attacked"].append(float(self.expert_l1(adv_out, ctx).mean()))
            v["expert_l1_clean"].append(float(self.expert_l1(clean_out, ctx).mean()))
            dev = (adv_out["waypoints"] - clean_out["waypoints"]).norm(dim=-1).mean()
            v["waypoint_deviation_m"].append(float(dev))

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frames": len(self.values["linf"]), "reference_frames": len(self.values["expert_l1_clean"])}
        for k, vals in self.values.items():
            out[f"{k}_mean"] = float(np.mean(vals)) if vals else None
        out["linf_max"] = float(np.max(self.values["linf"])) if self.values["linf"] else None
        return out


def make_episode_attack(spec: EpisodeSpec):
    """The attack of ``spec`` (``params["attack"]`` = ``{"name", "params"}``), reset to the
    episode's attack seed; None for a clean episode."""
    desc = spec.params.get("attack")
    if not desc:
        return None
    from robustdrive.attacks import create_attack

    attack = create_attack(desc["name"], desc.get("params") or {})
    attack.reset(spec.attack_seed)
    return attack


def run_episode(spec: EpisodeSpec) -> EpisodeResult:
    """Drive ``spec.route_id`` of ``spec.suite`` with ``spec.model`` (under ``spec``'s attack) and score it.

    ``spec.params`` may hold ``env`` (TownEnv config overrides), ``route_index`` (the route's
    position in the suite, for the leaderboard record) and ``attack`` (``Attack.to_spec()``).
    """
    from robustdrive.sim.env import TownEnv

    t0 = time.perf_counter()
    policy = worker_policy(spec.model)
    attack = make_episode_attack(spec)
    privileged = bool(getattr(policy, "privileged", False))
    if attack is not None and privileged:
        raise ValueError(f"model {spec.model!r} is privileged (it reads the simulator's state, not the camera) and cannot be attacked")
    config = {"suite": spec.suite, "route": spec.route_id, "render_sensors": bool(getattr(policy, "needs_sensors", True)),
              "expert_labels": attack is not None or privileged}  # only an attack's objective and meter, or the expert itself, read the plan
    if getattr(policy, "sensors", None) is not None:
        config["sensors"] = policy.sensors.to_dict()
    config.update(spec.params.get("env", {}))
    env = TownEnv(config=config)
    obs, info = env.reset(seed=spec.rng_seed)
    policy.reset(env)
    meter = AttackMeter() if attack is not None else None
    frames = 0
    t_policy = 0.0
    while True:
        t1 = time.perf_counter()
        if attack is None:
            control = policy.act(obs, info)
            t_policy += time.perf_counter() - t1
        else:
            feats = policy.preprocess(obs)
            adv = attack.perturb(policy, feats, info["privileged"])
            adv_feats = {**feats, "rgb": adv}
            out = policy.plan(adv_feats)
            control = policy.control(out, adv_feats)
            dt = time.perf_counter() - t1
            t_policy += dt
            meter.add(policy, attack, feats, out, adv, info["privileged"], dt)
        obs, _reward, terminated, truncated, info = env.step(control)
        frames += 1
        if terminated or truncated:
            break
    wall = time.perf_counter() - t0
    record = env.route_record(index=int(spec.params.get("route_index", 0)), duration_system_s=wall, route_id=f"{spec.route_id}_rep{spec.repetition}")
    score = score_route(record, mode=env.config["scoring"])
    scores = {
        "driving_score": score.driving_score,
        "route_completion": score.route_completion,
        "infraction_penalty": score.infraction_penalty,
        "status": score.status,
        "infractions": {k: len(v) for k, v in score.infractions.items()},
        "route_length_m": record.route_length_m,
        "stats": dict(env.criteria.stats),
    }
    timings = {"duration_game_s": env.world.time, "duration_system_s": wall, "frames": frames, "policy_s": t_policy,
               "ms_per_frame": 1000.0 * wall / max(frames, 1), "policy_ms_per_frame": 1000.0 * t_policy / max(frames, 1)}
    attack_stats = {"attack": repr(attack), **meter.summary()} if attack is not None else {}
    return EpisodeResult(spec, "ok", record.to_dict(), scores, [e.to_dict() for e in record.events], attack_stats, timings,
                         host=host_info())
