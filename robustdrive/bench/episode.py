"""Closed-loop episodes as a pure function of their :class:`EpisodeSpec` and lockstep layout.

:func:`run_group` drives a group of episodes of one model and attack through the lockstep
:class:`~robustdrive.bench.rollout.Rollout`, each in the slot its spec names, and yields each
episode's result as it finishes.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from datetime import datetime, timezone
from typing import Any

from robustdrive.bench.host import host_info
from robustdrive.bench.rollout import Rollout, Slot
from robustdrive.bench.runner import lockstep_layout
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.config import canonical_json
from robustdrive.parallel import Progress
from robustdrive.scoring import score_route

_POLICIES: dict[str, object] = {}
PROGRESS_EVERY = 50  # rollout frames between the progress reports of a group


def worker_policy(name: str):
    """The policy of this process (loaded once per worker, as DESIGN §8 asks), frozen for driving:
    eval mode, no weight needs a gradient (an attack's per-frame freeze then has nothing to do)."""
    if name not in _POLICIES:
        from robustdrive.models import load_model

        policy = load_model(name)
        if hasattr(policy, "parameters"):
            policy.eval()
            for p in policy.parameters():
                p.requires_grad_(False)
        _POLICIES[name] = policy
    return _POLICIES[name]


def make_attack(spec: EpisodeSpec):
    """The attack of ``spec`` (``params["attack"]`` = ``{"name", "params"}``); None for a clean episode."""
    desc = spec.params.get("attack")
    if not desc:
        return None
    from robustdrive.attacks import create_attack

    return create_attack(desc["name"], desc.get("params") or {})


def attack_eot(attack_spec: Mapping[str, Any] | None) -> int | None:
    """The EOT draws of a gradient attack given by its ``Attack.to_spec()`` (``eot``, 1 when the
    spec has none); None for no attack, an unknown one, or one that takes no gradient."""
    if not attack_spec:
        return None
    from robustdrive.attacks import attack_class

    try:
        cls = attack_class(str(attack_spec.get("name")))
    except ValueError:
        return None
    return int((attack_spec.get("params") or {}).get("eot", 1)) if cls.needs_gradient else None


def _result(spec: EpisodeSpec, slot: Slot, width: int, index: int, attack: Any) -> EpisodeResult:
    env = slot.env
    record = env.route_record(index=int(spec.params.get("route_index", 0)), duration_system_s=slot.share_s,
                              route_id=f"{spec.route_id}_rep{spec.repetition}")
    score = score_route(record, mode=env.config["scoring"])
    scores = {
        "driving_score": score.driving_score,
        "route_completion": score.route_completion,
        "infraction_penalty": score.infraction_penalty,
        "status": score.status,
        "infractions": {k: len(v) for k, v in score.infractions.items()},
        "route_length_m": record.route_length_m,
        "stats": {**env.criteria.stats, **(slot.creep.summary() if slot.creep is not None else {})},
    }
    frames = slot.frames
    timings = {"duration_game_s": env.world.time, "duration_system_s": slot.share_s, "frames": frames, "policy_s": slot.policy_s,
               "ms_per_frame": 1000.0 * slot.share_s / max(frames, 1), "policy_ms_per_frame": 1000.0 * slot.policy_s / max(frames, 1),
               "lockstep_width": width, "lockstep_slot": index,
               "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    attack_stats = {"attack": repr(attack), **slot.meter.summary()} if attack is not None else {}
    return EpisodeResult(spec, "ok", record.to_dict(), scores, [e.to_dict() for e in record.events], attack_stats, timings,
                         host=host_info())


def run_group(specs: Sequence[EpisodeSpec]) -> Iterator[EpisodeResult | Progress]:
    """Drive ``specs`` (one model, attack and width) in lockstep and yield each episode's result when
    it ends, and a :class:`Progress` every ``PROGRESS_EVERY`` frames. Episodes of one slot are
    driven one after another in that slot: a slot whose episode ended is refilled at the next frame
    that is a multiple of the meter's reference period (so every episode sees the same frame phase
    as when driven alone). ``spec.params`` may hold ``env``
    (TownEnv config overrides), ``route_index`` (the route's position in the suite, for the
    leaderboard record), ``attack`` (``Attack.to_spec()``) and ``lockstep`` (``{"width", "slot"}``;
    default width 1).

    An episode whose env cannot be built, or whose controller or env raises, is yielded as failed
    with its traceback while its companions drive on; an error in the batched policy or attack ends
    the group (the executor fails its unfinished episodes)."""
    if not specs:
        return
    first = specs[0]
    widths = {lockstep_layout(s)[0] for s in specs}
    if len(widths) != 1 or len({(s.model, canonical_attack(s)) for s in specs}) != 1:
        raise ValueError("a lockstep group holds episodes of one model, attack and width")
    width = widths.pop()
    attack = make_attack(first)
    rollout = Rollout(worker_policy(first.model), width, attack)
    queues: dict[int, list[EpisodeSpec]] = {}
    for spec in specs:
        queues.setdefault(lockstep_layout(spec)[1], []).append(spec)
    driving: dict[int, EpisodeSpec] = {}
    every = rollout.reference_every
    unreported = 0  # frames driven since the last Progress
    while True:
        if not driving:  # nothing live: skip ahead to the next aligned frame instead of stepping padding
            rollout.frame = -(-rollout.frame // every) * every
        if rollout.frame % every == 0:
            for slot, queue in queues.items():
                while queue and slot not in driving:
                    spec = queue.pop(0)
                    failed = _start(rollout, slot, spec)
                    if failed is None:
                        driving[slot] = spec
                    else:
                        yield failed
        if not driving:
            return
        unreported += len(driving)
        rollout.step()
        if rollout.frame % PROGRESS_EVERY == 0:
            yield Progress(unreported)
            unreported = 0
        for slot in list(driving):
            s = rollout.slots[slot]
            if s.done:
                spec = driving.pop(slot)
                rollout.release(slot)
                if s.error is not None:
                    yield EpisodeResult.failed(spec, s.error, {"wall_s": s.share_s, "frames": s.frames})
                else:
                    yield _result(spec, s, width, slot, attack)


def _start(rollout: Rollout, slot: int, spec: EpisodeSpec) -> EpisodeResult | None:
    """Start ``spec`` in ``slot``; its failed result when its env cannot be built or reset."""
    from robustdrive.sim.env import TownEnv

    started = time.perf_counter()
    try:
        env = TownEnv(config={"suite": spec.suite, "route": spec.route_id, **rollout.env_config(), **spec.params.get("env", {})})
        rollout.start(slot, env, spec.rng_seed, spec.attack_seed)
    except Exception:
        return EpisodeResult.failed(spec, traceback.format_exc(), {"wall_s": time.perf_counter() - started})
    return None


def canonical_attack(spec: EpisodeSpec) -> str:
    """The attack of a spec as one comparable string."""
    return canonical_json(spec.params.get("attack"))


def run_episode(spec: EpisodeSpec) -> EpisodeResult:
    """One episode, driven alone in its lockstep slot (padded to its width): the same record as in
    its group."""
    return next(r for r in run_group([spec]) if isinstance(r, EpisodeResult))
