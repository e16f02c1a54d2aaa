"""The gymnasium environment robustdrive/Town-v0: API conformance, the DESIGN §3 observation and
privileged-info contract, determinism in the seed, config validation, rendering, and the expert
completing a route through it."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import robustdrive.sim  # noqa: F401  (registers the env)
from robustdrive.scoring import EventType, score_route
from robustdrive.sim.actors import LightState
from robustdrive.sim.env import TownEnv
from robustdrive.sim.geometry import world_to_ego
from robustdrive.sim.sensors import SensorConfig

ENV_ID = "robustdrive/Town-v0"
CFG = SensorConfig()
H, W, HB, WB = CFG.camera_height_px, CFG.camera_width_px, CFG.bev_height_px, CFG.bev_width_px


def expert_action(env: TownEnv) -> np.ndarray:
    """What the ``expert`` policy does: the env's own privileged expert realising its last plan."""
    return env.expert.control(env.expert_plan)


def same(a, b) -> bool:
    """Deep equality of observations / infos (arrays compared exactly, NaN == NaN)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(a, b, equal_nan=np.asarray(a).dtype.kind == "f")
    if isinstance(a, float) and np.isnan(a):
        return isinstance(b, float) and np.isnan(b)
    return a == b


@pytest.fixture(scope="module")
def first_steps():
    """Reset on smoke_00 (seed 3, the suite's traffic) and step 20 frames of the expert."""
    env = gym.make(ENV_ID).unwrapped
    obs0, info0 = env.reset(seed=3)
    steps = []
    for _ in range(20):
        action = expert_action(env)
        steps.append((action, *env.step(action)))
    return env, obs0, info0, steps


def test_check_env():
    env = gym.make(ENV_ID)
    check_env(env.unwrapped, skip_render_check=True)
    assert isinstance(env.unwrapped, TownEnv)


def test_spaces():
    env = TownEnv()
    space = env.observation_space
    assert set(space.spaces) == {"rgb", "lidar_bev", "speed", "target_point", "command", "prev_control"}
    assert space["rgb"].shape == (H, W, 3) and space["rgb"].dtype == np.uint8
    assert space["lidar_bev"].shape == (2, HB, WB) and space["lidar_bev"].dtype == np.float32
    assert env.action_space.shape == (3,)
    assert env.action_space.low.tolist() == [-1.0, 0.0, 0.0] and env.action_space.high.tolist() == [1.0, 1.0, 1.0]


def test_observation_contract(first_steps):
    env, obs0, _, steps = first_steps
    for obs in [obs0] + [s[1] for s in steps]:
        assert set(obs) == {"rgb", "lidar_bev", "speed", "target_point", "command", "prev_control"}
        assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (64, 160, 3)
        assert obs["lidar_bev"].dtype == np.float32 and obs["lidar_bev"].shape == (2, 64, 64)
        assert obs["lidar_bev"].min() >= 0.0 and obs["lidar_bev"].max() <= 1.0
        # counts clipped at 5, divided by 5
        assert np.allclose(obs["lidar_bev"] * 5, np.round(obs["lidar_bev"] * 5), atol=1e-5)
        assert obs["speed"].dtype == np.float32 and obs["speed"].shape == () and obs["speed"] >= 0
        assert obs["target_point"].dtype == np.float32 and obs["target_point"].shape == (2,)
        assert obs["command"].dtype == np.int8 and obs["command"].shape == () and 0 <= obs["command"] <= 3
        assert obs["prev_control"].dtype == np.float32 and obs["prev_control"].shape == (3,)
        assert env.observation_space.contains(obs)
    assert obs0["rgb"].std() > 5  # a real picture, not a blank frame
    assert obs0["lidar_bev"][0].sum() > 0  # ground returns
    assert np.array_equal(obs0["prev_control"], np.zeros(3, np.float32))
    # The target point is a route point at least 4 m ahead; at the start, straight ahead.
    assert obs0["target_point"][0] >= 4.0 and abs(obs0["target_point"][1]) < 0.5
    last_action, last_obs = steps[-1][0], steps[-1][1]
    assert np.allclose(last_obs["prev_control"], np.clip(last_action, [-1, 0, 0], [1, 1, 1]))
    assert last_obs["speed"] == pytest.approx(env.world.ego.speed)
    assert last_obs["speed"] > 2.0  # the expert got going in 2 s


def test_privileged_contract(first_steps):
    env, _obs0, info0, steps = first_steps
    assert {"privileged", "events", "time", "frame"} <= set(info0)
    assert info0["time"] == 0.0 and info0["frame"] == 0
    p = info0["privileged"]
    assert {"seg_front", "seg_bev", "depth_front", "light_state", "stop_line_x", "stop_sign", "expert_waypoints", "boxes", "route_progress"} <= set(p)
    assert p["seg_front"].dtype == np.uint8 and p["seg_front"].shape == (H, W) and set(np.unique(p["seg_front"])) <= {0, 1, 2, 3}
    assert 0 in np.unique(p["seg_front"])  # the road ahead is drivable
    assert p["seg_bev"].dtype == np.uint8 and p["seg_bev"].shape == (HB, WB) and set(np.unique(p["seg_bev"])) <= {0, 1, 2, 3}
    assert p["depth_front"].dtype == np.float16 and p["depth_front"].shape == (H, W) and float(p["depth_front"].min()) > 0
    assert p["expert_waypoints"].dtype == np.float32 and p["expert_waypoints"].shape == (4, 2)
    assert p["boxes"].dtype == np.float32 and p["boxes"].ndim == 2 and p["boxes"].shape[1] == 7
    assert isinstance(p["stop_sign"], bool) and p["stop_sign"] is False
    assert p["route_progress"] == 0.0
    # smoke_00 starts on the approach lane of light 12: state and stop line distance of that light.
    w = env.world
    lane = w.town.lanes[w.path.lane_ids[0]]
    assert lane.light_id >= 0
    _, _, _, _, _, info = steps[-1]
    p = info["privileged"]
    assert p["light_state"] == int(w.signals.light_state(lane.light_id, w.time))
    assert p["light_state"] in (int(LightState.RED), int(LightState.YELLOW), int(LightState.GREEN))
    line_x = world_to_ego(lane.points[-1], w.ego.position, w.ego.heading)[0]
    assert p["stop_line_x"] == pytest.approx(line_x, abs=0.2)
    assert p["route_progress"] == pytest.approx(w.progress_m) and p["route_progress"] > 3.0
    assert info["frame"] == 2 * len(steps) and info["time"] == pytest.approx(0.1 * len(steps))


def test_boxes_are_nearby_actors_in_the_ego_frame(first_steps):
    env, *_ = first_steps
    w = env.world
    veh = w.traffic.vehicles
    assert len(veh) == 20  # the smoke suite's traffic
    boxes = env._boxes()
    local = world_to_ego(veh.xy, w.ego.position, w.ego.heading)
    near = np.hypot(*(veh.xy - w.ego.position).T) < 40.0
    vboxes = boxes[boxes[:, 0] == 0]
    assert len(vboxes) == int(near.sum())
    assert np.allclose(np.sort(vboxes[:, 1]), np.sort(local[near, 0]), atol=1e-3)


def test_same_seed_same_episode():
    runs = []
    for _ in range(2):
        env = gym.make(ENV_ID).unwrapped
        obs, info = env.reset(seed=11)
        trace = [(obs, info)]
        for _ in range(30):
            obs, r, term, trunc, info = env.step(expert_action(env))
            trace.append((obs, info, r, term, trunc))
        runs.append((trace, env.world.traffic.vehicles.xy.copy(), env.world.walkers.xy.copy()))
    (a, va, wa), (b, vb, wb) = runs
    assert len(a) == len(b) == 31
    for k, (x, y) in enumerate(zip(a, b)):
        assert same(x, y), f"step {k} differs"
    assert np.array_equal(va, vb) and np.array_equal(wa, wb)


@pytest.mark.parametrize("switch, keys", [("expert_labels", ("expert_waypoints", "expert_headings")),
                                          ("labels", ("seg_front", "seg_bev", "depth_front", "boxes"))])
def test_without_labels_the_episode_is_the_same_but_unlabelled(switch, keys):
    """A clean run of a learned model turns the expert's per-frame plan and the label images off:
    that must not change anything the world does or the policy sees, only leave those labels out."""
    controls = np.random.default_rng(3).uniform([-0.3, 0.2, 0.0], [0.3, 0.8, 0.1], (60, 3)).astype(np.float32)
    traces = {}
    for labels in (True, False):
        env = TownEnv(config={switch: labels})
        obs, info = env.reset(seed=5)
        trace = [(obs, info)]
        for c in controls:
            obs, r, term, trunc, info = env.step(c)
            trace.append((obs, info, r, term, trunc))
        traces[labels] = trace
    assert all(info["privileged"][k] is None for _, info, *_ in traces[False] for k in keys)
    assert all(info["privileged"][k] is not None for _, info, *_ in traces[True] for k in keys)
    for k, (x, y) in enumerate(zip(traces[True], traces[False])):
        for part in (x, y):
            for key in keys:
                part[1]["privileged"].pop(key)
        assert same(x, y), f"step {k} differs"


def test_different_seed_different_traffic():
    xy = []
    for seed in (0, 1):
        env = TownEnv(config={"render_sensors": False})
        env.reset(seed=seed)
        xy.append(env.world.traffic.vehicles.xy.copy())
    assert xy[0].shape == xy[1].shape == (20, 2)
    assert not np.allclose(xy[0], xy[1])


def test_reset_without_seed_uses_the_config_seed():
    a, b = TownEnv(config={"seed": 4, "render_sensors": False}), TownEnv(config={"render_sensors": False})
    a.reset()
    b.reset(seed=4)
    assert np.array_equal(a.world.traffic.vehicles.xy, b.world.traffic.vehicles.xy)


@pytest.mark.parametrize("config, expected", [
    ({"bogus": 1}, "valid keys: suite, route, seed, physics_hz, policy_hz"),
    ({"suite": "nope"}, "valid suites: dense, long, smoke, train"),
    ({"route": "smoke_99"}, "valid routes: smoke_00, smoke_01"),
    ({"route": 2}, "valid routes: smoke_00, smoke_01"),
    ({"physics_hz": 20, "policy_hz": 3}, "multiple of policy_hz"),
    ({"physics_hz": 25}, "multiple of policy_hz"),
    ({"scoring": "lb9"}, "valid modes: lb1, lb2, lb21"),
    ({"sensors": {"camera_px": 3}}, "valid: ["),
])
def test_bad_config_is_a_value_error_naming_the_choices(config, expected):
    with pytest.raises(ValueError) as exc:
        TownEnv(config=config)
    assert expected in str(exc.value)


@pytest.mark.parametrize("config, field", [({"traffic": {"n_cars": 3}}, "n_vehicles"), ({"expert": {"speed": 3.0}}, "target_speed_mps")])
def test_bad_override_fields_are_value_errors(config, field):
    with pytest.raises(ValueError) as exc:
        TownEnv(config=config)
    assert field in str(exc.value)


def test_rejected_reconfiguration_leaves_the_env_usable():
    env = TownEnv(config={"render_sensors": False})
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.reset(options={"config": {"route": 99}})
    assert env.config["route"] == 0
    env.reset(seed=0)


def test_reconfigure_on_reset():
    env = TownEnv(config={"render_sensors": False, "traffic": {"n_vehicles": 0, "n_walkers": 0}})
    env.reset(seed=0, options={"config": {"route": "smoke_01"}})
    assert env.route.id == "smoke_01"
    assert len(env.world.traffic.vehicles) == 0


def test_non_finite_action_is_rejected():
    env = TownEnv(config={"render_sensors": False})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0, 0.0]))


def test_render_returns_an_rgb_frame():
    env = gym.make(ENV_ID, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    env.step(np.array([0.0, 0.5, 0.0], np.float32))
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] >= 64 and frame.shape[1] >= 160
    assert frame.std() > 5
    assert TownEnv().render() is None  # no render mode


def test_expert_completes_smoke_route_through_the_env():
    env = TownEnv(config={"suite": "smoke", "route": 0, "render_sensors": False})
    env.reset(seed=0)
    total_reward, steps, terminated, truncated = 0.0, 0, False, False
    events = []
    while not (terminated or truncated) and steps < 2000:
        _obs, reward, terminated, truncated, info = env.step(expert_action(env))
        total_reward += reward
        events += info["events"]
        steps += 1
    assert terminated and not truncated
    assert len(env.world.traffic.vehicles) == 20  # with the suite's traffic
    assert events == []  # no infraction on the way
    assert total_reward == pytest.approx(env.criteria.route_completion_percent())
    record = env.route_record()
    assert [e.type for e in record.events] == [EventType.ROUTE_COMPLETION, EventType.ROUTE_COMPLETED]
    assert record.route_id == "smoke_00" and record.route_length_m == pytest.approx(env.world.path.length)
    score = score_route(record)
    assert score.driving_score == 100.0 and score.route_completion == 100.0 and score.infraction_penalty == 1.0
    assert score.status == "Completed"


def test_a_fresh_interpreter_makes_the_env_by_module_prefixed_id_with_keyword_config():
    """gymnasium 1.x has no plugin entry points: ``"robustdrive:<id>"`` imports robustdrive itself."""
    code = ("import sys, gymnasium; assert 'robustdrive' not in sys.modules; "
            "env = gymnasium.make('robustdrive:robustdrive/Town-v0', suite='long', route=3, render_sensors=False); "
            "c = env.unwrapped.config; print(c['suite'], c['route'], env.spec.max_episode_steps)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd="/")
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["long", "3", "None"]


def test_keyword_config_keys_override_the_config_dict():
    env = gym.make(ENV_ID, config={"suite": "long", "route": 1}, route=3, render_sensors=False).unwrapped
    assert (env.config["suite"], env.config["route"], env.config["render_sensors"]) == ("long", 3, False)


def test_an_unknown_keyword_is_a_value_error_naming_the_valid_keys():
    with pytest.raises(ValueError, match=r"unknown env config keys \['rout'\]; valid keys: suite, route, seed"):
        gym.make(ENV_ID, rout=3)


def test_the_route_timeout_truncates_at_max_episode_steps():
    """A car that never moves is truncated (not terminated) exactly at max_episode_steps; the
    reward is the RC gained, zero here."""
    env = gym.make(ENV_ID, suite="smoke", route=0, render_sensors=False, expert_labels=False,
                   traffic={"n_vehicles": 0, "n_walkers": 0}).unwrapped
    assert env.max_episode_steps is None
    env.reset(seed=0)
    limit = env.max_episode_steps
    assert limit == pytest.approx(env.criteria.timeout_s * env.config["policy_hz"], abs=1)
    rewards, steps = [], 0
    while True:
        _, reward, terminated, truncated, _ = env.step([0.0, 0.0, 1.0])
        rewards.append(reward)
        steps += 1
        if terminated or truncated:
            break
    assert (steps, terminated, truncated, env.criteria.timed_out) == (limit, False, True, True)
    assert sum(rewards) == pytest.approx(env.criteria.route_completion_percent())


def test_rewards_sum_to_the_route_completion():
    env = gym.make(ENV_ID, render_sensors=False).unwrapped
    env.reset(seed=0)
    total = sum(env.step(expert_action(env))[1] for _ in range(60))
    assert total > 0 and total == pytest.approx(env.criteria.route_completion_percent())
