"""``make_env`` and ``make_vec_env``: the one-call ways to get the driving environment (DESIGN §11)."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import gymnasium
import gymnasium.vector
import numpy as np

from robustdrive.sim import ENV_ID
from robustdrive.sim.sensors import SensorConfig


def make_env(suite: str = "smoke", route: str | int = 0, seed: int = 0, sensors: SensorConfig | dict | None = None,
             render_mode: str | None = None, **config) -> gymnasium.Env:
    """``gymnasium.make("robustdrive/Town-v0")`` on one route of a suite; ``sensors`` is what the
    policy needs rendered (``policy.sensors``), ``config`` any other env config key."""
    cfg = {"suite": suite, "route": route, "seed": seed, **config}
    if sensors is not None:
        cfg["sensors"] = sensors.to_dict() if isinstance(sensors, SensorConfig) else dict(sensors)
    return gymnasium.make(ENV_ID, config=cfg, render_mode=render_mode)


def make_vec_env(suite: str = "smoke", routes: Sequence[str | int] | None = None, seeds: int | Sequence[int] = 0,
                 sensors: SensorConfig | dict | None = None, **config) -> gymnasium.vector.VectorEnv:
    """A ``gymnasium.vector.SyncVectorEnv`` of one town env per route of ``suite`` (default: every
    route), stepping together: observations come stacked with a leading env axis.

    ``seeds``: one traffic seed for every env, or one per env; ``reset()`` without a seed uses
    them, ``reset(seed=s)`` seeds env ``i`` with ``s + i`` (gymnasium's rule). Autoreset is
    gymnasium's ``NextStep`` mode: the step on which env ``i`` terminates or truncates returns its
    last observation; the next ``step`` ignores env ``i``'s action, resets it and returns the first
    observation of its new episode with reward 0 and both flags False. ``info`` is gymnasium's
    vector info (each key an array over the envs, with a ``_key`` mask of the envs that set it).
    The benchmark itself drives through ``robustdrive.bench``'s lockstep rollout, not this class."""
    from robustdrive.sim.routes import load_suite

    s = load_suite(suite)
    route_ids = [s.route(r).id for r in routes] if routes is not None else [r.id for r in s.routes]
    if not route_ids:
        raise ValueError(f"make_vec_env needs at least one route; suite {suite!r} has: {', '.join(r.id for r in s.routes)}")
    seed_list = [int(seeds)] * len(route_ids) if isinstance(seeds, (int, np.integer)) else [int(x) for x in seeds]
    if len(seed_list) != len(route_ids):
        raise ValueError(f"{len(seed_list)} seeds for {len(route_ids)} routes; give one seed or one per route")
    fns = [partial(make_env, suite, rid, seed, sensors, **config) for rid, seed in zip(route_ids, seed_list)]
    return gymnasium.vector.SyncVectorEnv(fns, autoreset_mode=gymnasium.vector.AutoresetMode.NEXT_STEP)
