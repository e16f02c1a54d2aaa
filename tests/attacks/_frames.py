"""Real frames for the attack tests: a shipped zoo policy and the smoke route's camera, LiDAR and
expert plan after a few seconds of expert driving (cached per process)."""

from __future__ import annotations

from functools import cache

import numpy as np
import torch

import robustdrive as rd


@cache
def real_frame(model: str = "latefusion", steps: int = 40):
    """(policy, feats, privileged) of the smoke route's first route after ``steps`` expert steps."""
    policy = rd.load_model(model)
    env = rd.make_env(suite="smoke", route=0, seed=0, sensors=policy.sensors).unwrapped
    obs, info = env.reset(seed=0)
    for _ in range(steps):
        obs, _r, _t, _tr, info = env.step(env.expert.control(env.expert_plan))
    feats = policy.preprocess(obs)
    privileged = {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in info["privileged"].items()}
    return policy, feats, privileged


def clone(feats: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in feats.items()}
