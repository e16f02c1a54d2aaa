"""rd.make_vec_env: a gymnasium VectorEnv over town envs that steps, resets and autoresets as documented."""

from __future__ import annotations

import numpy as np
import pytest

import robustdrive as rd
from robustdrive.sim.env import TownEnv

GO = np.array([[0.0, 0.6, 0.0], [0.0, 0.6, 0.0]], np.float32)


def test_the_vector_env_steps_every_route_together():
    env = rd.make_vec_env("smoke", seeds=[0, 1], render_sensors=False, expert_labels=False)
    obs, info = env.reset()
    assert env.num_envs == 2 and obs["rgb"].shape == (2, 64, 160, 3) and obs["lidar_bev"].shape == (2, 2, 64, 64)
    assert info["privileged"]["route_progress"].shape == (2,) and info["_privileged"].all()
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(GO)
    assert obs["speed"].shape == (2,) and np.all(obs["speed"] > 0)
    assert reward.shape == terminated.shape == truncated.shape == (2,)
    # each env is the single env of its route and seed
    single = rd.make_env("smoke", route="smoke_01", seed=1, render_sensors=False, expert_labels=False)
    o, _ = single.reset()
    for _ in range(5):
        o, *_ = single.step(GO[1])
    assert obs["speed"][1] == o["speed"]
    env.close()


def test_the_vector_env_autoresets_on_the_step_after_an_episode_ends(monkeypatch):
    step = TownEnv.step

    def ends_early(self, action):
        obs, reward, terminated, truncated, info = step(self, action)
        return obs, reward, terminated or (self.route.id == "smoke_00" and self.world.frame >= 6), truncated, info

    monkeypatch.setattr(TownEnv, "step", ends_early)
    env = rd.make_vec_env("smoke", render_sensors=False, expert_labels=False)
    env.reset(seed=3)
    flags = [env.step(GO)[2].tolist() for _ in range(3)]
    assert flags == [[False, False], [False, False], [True, False]]  # 3 policy steps = 6 physics ticks
    obs, reward, terminated, truncated, _ = env.step(GO)  # the reset step of env 0
    assert reward[0] == 0.0 and not terminated[0] and not truncated[0] and obs["speed"][0] == 0.0
    assert obs["speed"][1] > 0  # env 1 drove on


def test_the_vector_env_names_bad_seeds_and_routes():
    with pytest.raises(ValueError, match="3 seeds for 2 routes"):
        rd.make_vec_env("smoke", seeds=[0, 1, 2])
    with pytest.raises(ValueError, match="smoke_00"):
        rd.make_vec_env("smoke", routes=["nope"])
