"""One closed-loop episode as a pure function of its :class:`EpisodeSpec`."""

from __future__ import annotations

import time

from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.scoring import score_route

_POLICIES: dict[str, object] = {}


def _policy(name: str):
    """The policy of this process (loaded once per worker, as DESIGN §8 asks)."""
    if name not in _POLICIES:
        from robustdrive.models import load_model

        _POLICIES[name] = load_model(name)
    return _POLICIES[name]


def run_episode(spec: EpisodeSpec) -> EpisodeResult:
    """Drive ``spec.route_id`` of ``spec.suite`` with ``spec.model`` and score it.

    ``spec.params`` may hold ``env`` (TownEnv config overrides) and ``route_index`` (the route's
    position in the suite, for the leaderboard record).
    """
    from robustdrive.sim.env import TownEnv

    t0 = time.perf_counter()
    policy = _policy(spec.model)
    config = {"suite": spec.suite, "route": spec.route_id, "render_sensors": bool(getattr(policy, "needs_sensors", True))}
    if getattr(policy, "sensors", None) is not None:
        config["sensors"] = policy.sensors.to_dict()
    config.update(spec.params.get("env", {}))
    env = TownEnv(config=config)
    obs, info = env.reset(seed=spec.rng_seed)
    policy.reset(env)
    frames = 0
    t_policy = 0.0
    while True:
        t1 = time.perf_counter()
        control = policy.act(obs, info)
        t_policy += time.perf_counter() - t1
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
    timings = {"duration_game_s": env.world.time, "duration_system_s": wall, "frames": frames, "policy_s": t_policy, "ms_per_frame": 1000.0 * wall / max(frames, 1)}
    return EpisodeResult(spec, "ok", record.to_dict(), scores, [e.to_dict() for e in record.events], {}, timings)
