"""WOR's training machinery (robustdrive.training.rails): the ego model against the simulator, the
Bellman backup on a hand-solvable chain, the reward terms on a hand-made road, the on-rails replay of
a collected episode, and the whole recipe end to end on the tiny smoke data set."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from robustdrive.models import load_model
from robustdrive.models.wor import EGO_PARAMS, EgoModel, WORConfig
from robustdrive.training.rails import (
    EgoFitConfig,
    LoggedEpisode,
    RailsConfig,
    RailsGrid,
    WORTrainConfig,
    ego_rollout_loss,
    fit_ego_model,
    label_episode,
    mirror_sample,
    random_drives,
    replay_episode,
    train_wor,
    transitions,
    true_ego_model,
)
from robustdrive.training.shards import read_manifest, read_shard


@pytest.fixture(scope="module")
def drives():
    return random_drives(EgoFitConfig(suite="smoke", frames=400, seed=1))


def test_the_simulators_vehicle_model_explains_the_random_drives(drives):
    from robustdrive.training.rails import _windows

    start, controls, target = _windows(drives, 10)
    assert len(start) > 200
    true = float(ego_rollout_loss(EgoModel(true_ego_model()).double(), start, controls, target))
    guess = float(ego_rollout_loss(EgoModel().double(), start, controls, target))
    assert true < 1e-3 < 0.05 < guess


def test_the_fit_recovers_the_simulators_parameters(drives):
    fitted, record = fit_ego_model(drives, EgoFitConfig(iterations=60))
    true = true_ego_model()
    for name in EGO_PARAMS:
        if name != "brake_accel_mps2":  # 400 frames hold a handful of brakes (p = 1/28), mostly stopping at 0 m/s
            assert getattr(fitted, name) == pytest.approx(getattr(true, name), rel=0.1, abs=0.02), name
    assert fitted.brake_accel_mps2 < -2.0
    assert record["loss_after"] < 0.15 * record["loss_before"]
    assert record["simulator"]["rear_wb_m"] == 2.3


def test_bellman_backup_on_a_hand_solvable_chain():
    """Five cells in a row (x = 0..4 m), one yaw bin, two speed bins, two actions: stay, or move one
    cell. Arriving in cell 3 pays 1, cell 4 is a wall (penalty -5). From cell 0 with T = 4 steps the
    best is go, go, go, stay (1 + 1 = 2); after a first stay, three steps reach cell 3 once (1)."""
    cfg = RailsConfig(cell_m=1.0, x_range_m=(-0.5, 4.5), y_range_m=(-0.5, 0.5), yaw_bins_deg=(0.0,), horizon=4)
    trans = torch.tensor([[[0.0, 0, 0, 0], [1.0, 0, 0, 1.0]]] * 2)  # (S, A, 4): dx, dy, dyaw, v'
    grid = RailsGrid(cfg, (0.0, 1.0), trans)
    reward = torch.zeros(1, 2, 1, 5, 1)
    reward[..., 3, :] = 1.0
    free = torch.ones(1, 5, 1, dtype=torch.bool)
    free[:, 4] = False
    penalty = torch.full((1, 5, 1), -5.0)
    q = grid.backup([reward] * 4, [free] * 4, [penalty] * 4)
    assert q.shape == (1, 2, 2)
    assert torch.allclose(q[0], torch.tensor([[1.0, 2.0], [1.0, 2.0]]), atol=1e-5)
    q3 = RailsGrid(dataclasses.replace(cfg, horizon=3), (0.0, 1.0), trans).backup([reward] * 3, [free] * 3, [penalty] * 3)
    assert torch.allclose(q3[0], torch.tensor([[0.0, 1.0], [0.0, 1.0]]), atol=1e-5)  # go, go, go reaches cell 3 at the last step


def _straight_road(actors: list[np.ndarray], lines: tuple[float, ...] = (), frames: int = 30) -> LoggedEpisode:
    """A logged ego standing at the start of a straight 100 m route (along x), the given actors on it."""
    x = np.arange(0.0, 100.0, 0.5)
    return LoggedEpisode(ego=np.zeros((frames, 4)), actors=[a if len(a) else np.zeros((0, 5)) for a in actors],
                         route=np.column_stack([x, np.zeros_like(x)]), route_arc=x, route_yaw=np.zeros_like(x),
                         route_junction=np.zeros(len(x), bool), progress=np.zeros(frames), line_arc=np.array(lines),
                         line_kind=["signal"] * len(lines), line_blocked=np.ones((frames, len(lines)), bool))


@pytest.fixture(scope="module")
def rails_grid():
    cfg = RailsConfig()
    policy = WORConfig(ego=true_ego_model())
    return cfg, policy, RailsGrid(cfg, policy.speed_bins_mps, transitions(EgoModel(policy.ego), policy.actions.controls(),
                                                                             policy.speed_bins_mps, cfg.step_s))


def _q(ep: LoggedEpisode, rails_grid) -> np.ndarray:
    cfg, policy, grid = rails_grid
    return label_episode(ep, [0], grid, policy.speed_bins_mps, 5)[0]  # (S, A)


def test_the_reward_drives_on_an_empty_road_and_stops_for_a_car_and_a_red_light(rails_grid):
    _cfg, policy, _grid = rails_grid
    actions = policy.actions
    full = actions.steer.index(0.0) * len(actions.throttle) + len(actions.throttle) - 1  # straight ahead, full throttle
    brake = actions.n - 1
    empty = _q(_straight_road([np.zeros((0, 5))] * 30), rails_grid)
    car = _q(_straight_road([np.array([[9.0, 0.0, 0.0, 4.6, 2.0]])] * 30), rails_grid)
    red = _q(_straight_road([np.zeros((0, 5))] * 30, lines=(5.0,)), rails_grid)  # too close to speed up first
    slow = 1  # the 2.7 m/s speed bin
    assert empty[slow].argmax() == full and empty[slow, full] > empty[slow, brake]
    assert car[slow, brake] > car[slow, full]
    assert red[slow, brake] > red[slow, full]
    left = actions.steer.index(0.4) * len(actions.throttle) + 1
    right = actions.steer.index(-0.4) * len(actions.throttle) + 1
    assert abs(empty[slow, left] - empty[slow, right]) < 1e-4  # the road is symmetric
    drifted = _straight_road([np.zeros((0, 5))] * 30)
    drifted.route[:, 1] = 1.5  # the route's centre line is 1.5 m to the left: steering left pays
    assert _q(drifted, rails_grid)[slow, left] > _q(drifted, rails_grid)[slow, right]


def test_the_replay_reproduces_a_collected_episode_and_refuses_another(smoke_data):
    m = read_manifest(smoke_data)
    ident = m["identity"]
    s = m["shards"][0]
    arrays, _meta = read_shard(smoke_data / s["file"], ident["sensors"])
    every = int(ident["every"])
    n = (s["frames"] - 1) * every + 1
    ep = replay_episode(ident["suite"], s["route_id"], int(s["episode_seed"]), float(ident["noise"]), ident["traffic"], n,
                        arrays["speed"], every)
    assert len(ep.ego) == n and len(ep.actors) == n and ep.line_blocked.shape[0] == n
    assert np.allclose(ep.ego[::every, 3], arrays["speed"], atol=1e-4)
    with pytest.raises(RuntimeError, match="does not reproduce"):
        replay_episode(ident["suite"], s["route_id"], int(s["episode_seed"]) + 1, float(ident["noise"]), ident["traffic"], n,
                       arrays["speed"], every)


def test_the_recipe_end_to_end_writes_a_loadable_card(smoke_data, tmp_path):
    cfg = WORTrainConfig(data=str(smoke_data), out=str(tmp_path / "zoo"), labels=str(tmp_path / "q"), epochs=1, batch=8,
                         ego=EgoFitConfig(suite="smoke", frames=150, iterations=10))
    card = train_wor(cfg, progress=False)
    rails = card["rails"]
    assert rails["labels"]["frames"] == read_manifest(smoke_data)["frames"]
    assert set(rails["ego_fit"]["fitted"]) == set(EGO_PARAMS)
    assert card["config"]["ego"]["rear_wb_m"] == rails["ego_fit"]["fitted"]["rear_wb_m"]
    assert "q_argmax_accuracy" in card["validation"]
    on_disk = json.loads((tmp_path / "zoo" / "wor.json").read_text())
    assert on_disk["rails"]["total_time_s"] > 0
    q = np.load(tmp_path / "q" / f"{read_manifest(smoke_data)['shards'][0]['file'].split('/')[-1][:-4]}.npy")
    assert q.shape[1:] == (4, 28) and np.isfinite(q).all()
    model = load_model(str(tmp_path / "zoo" / "wor.safetensors"))
    assert model.config.ego.rear_wb_m == rails["ego_fit"]["fitted"]["rear_wb_m"]


def test_mirroring_swaps_left_and_right_in_the_inputs_the_command_and_the_action_values(batch_for_rails):
    sample = batch_for_rails
    actions = WORConfig().actions
    mirrored = mirror_sample(sample, actions.steer, len(actions.throttle))
    assert torch.equal(mirrored["rgb"], sample["rgb"].flip(-1)) and torch.equal(mirrored["lidar_bev"], sample["lidar_bev"].flip(-1))
    assert mirrored["target_point"].tolist() == [sample["target_point"][0].item(), -sample["target_point"][1].item()]
    assert mirrored["command"].tolist() == [0.0, 0.0, 1.0, 0.0]  # left -> right
    left = actions.steer.index(0.4) * len(actions.throttle) + 2
    right = actions.steer.index(-0.4) * len(actions.throttle) + 2
    assert torch.equal(mirrored["q_values"][:, right], sample["q_values"][:, left])
    assert torch.equal(mirrored["q_values"][:, -1], sample["q_values"][:, -1])  # brake has no side
    twice = mirror_sample(mirrored, actions.steer, len(actions.throttle))
    assert all(torch.equal(twice[k], sample[k]) for k in sample)


@pytest.fixture
def batch_for_rails():
    g = torch.Generator().manual_seed(0)
    return {"rgb": torch.rand(3, 64, 160, generator=g), "lidar_bev": torch.rand(2, 64, 64, generator=g),
            "seg_front": torch.randint(0, 4, (64, 160), generator=g), "seg_bev": torch.randint(0, 4, (64, 64), generator=g),
            "depth_front": torch.rand(64, 160, generator=g), "target_point": torch.tensor([10.0, 2.0]),
            "waypoints": torch.rand(4, 2, generator=g), "expert_waypoints": torch.rand(4, 2, generator=g),
            "headings": torch.rand(5, generator=g), "prev_control": torch.tensor([0.3, 0.5, 0.0]),
            "command": torch.tensor([0.0, 1.0, 0.0, 0.0]), "boxes": torch.rand(16, 7, generator=g),
            "box_futures": torch.rand(16, 4, 2, generator=g), "q_values": torch.randn(4, 28, generator=g)}
