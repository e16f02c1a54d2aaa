"""The DrivingPolicy interface on real simulator observations: preprocess to the feature contract,
reset/act as the harness calls them, and the sensor check."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robustdrive.models import create_model, load_model
from robustdrive.models.driver import Driver
from robustdrive.models.policy import FEATURE_KEYS
from robustdrive.sim.env import TownEnv
from robustdrive.sim.sensors import SensorConfig


@pytest.fixture(scope="module")
def env_frame():
    env = TownEnv(config={"suite": "smoke", "route": 0})
    obs, info = env.reset(seed=0)
    return env, obs, info


def test_preprocess_turns_one_observation_into_the_feature_contract(env_frame):
    _env, obs, _info = env_frame
    model = create_model("latefusion")
    f = model.preprocess(obs)
    assert set(f) == set(FEATURE_KEYS)
    h, w = obs["rgb"].shape[:2]
    assert f["rgb"].shape == (1, 3, h, w) and f["rgb"].dtype == torch.float32
    assert torch.allclose(f["rgb"][0, :, 5, 7], torch.tensor(obs["rgb"][5, 7] / 255.0, dtype=torch.float32))
    assert f["lidar_bev"].shape == (1, *obs["lidar_bev"].shape)
    assert f["speed"].shape == (1,) and f["target_point"].shape == (1, 2) and f["prev_control"].shape == (1, 3)
    assert f["command"].tolist() == [np.eye(4)[int(obs["command"])].tolist()]
    again = model.preprocess(f)  # an already preprocessed batch comes back unchanged
    assert all(torch.equal(again[k], f[k]) for k in f)
    stacked = {k: np.stack([obs[k], obs[k]]) for k in obs}
    fb = model.preprocess(stacked)
    assert fb["rgb"].shape[0] == 2 and torch.equal(fb["rgb"][1], f["rgb"][0]) and fb["command"].shape == (2, 4)
    with pytest.raises(KeyError, match="prev_control"):
        model.preprocess({k: v for k, v in obs.items() if k != "prev_control"})


@pytest.mark.parametrize("name", ["pcsg", "transfuser_plus", "interfuser"])
def test_policy_drives_the_env_through_the_harness_interface(name, env_frame):
    env, obs, info = env_frame
    policy = create_model(name)
    assert isinstance(policy, Driver) and policy.attackable and policy.sensors == env.sensor_cfg
    policy.reset(env)
    assert not policy.training and policy.control_dt == pytest.approx(1.0 / env.config["policy_hz"])
    for _ in range(2):
        control = policy.act(obs, info)
        assert control.shape == (3,) and control.dtype == np.float32
        assert -1 <= control[0] <= 1 and 0 <= control[1] <= 1 and 0 <= control[2] <= 1
    feats = policy.preprocess(obs)
    feats["rgb"] = (feats["rgb"] + 0.01).clamp(0, 1)  # what an attack hands back
    assert policy.plan(feats)["waypoints"].shape == (1, 4, 2)


def test_the_expert_is_a_driver_that_cannot_be_attacked(env_frame):
    env, obs, _info = env_frame
    expert = load_model("expert")
    assert isinstance(expert, Driver) and not expert.attackable and expert.sensors is None
    controller = expert.start(env)
    assert expert.plan(expert.preprocess(obs)) == {}
    np.testing.assert_array_equal(controller.step({}, float(obs["speed"])), env.expert.control(env.expert_plan))


def test_reset_refuses_an_env_rendering_other_sensors(env_frame):
    env, _obs, _info = env_frame
    policy = create_model("latefusion", sensors=SensorConfig(camera_height_px=96))
    with pytest.raises(ValueError, match="camera_height_px"):
        policy.reset(env)
