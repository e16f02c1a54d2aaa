"""LAV-like family: both presets run forward and backward with the contract's shapes; the
all-vehicle planner loss on a hand-made two-vehicle example; the camera painting geometry on real
simulator frames; crops, detection decoding, LAV's controller and a checkpoint round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from robustdrive.models import create_model, load_model
from robustdrive.models.controllers import LAVController, LAVControllerConfig
from robustdrive.models.lav import LAV, paint_grid, rotate
from robustdrive.models.zoo import save_checkpoint
from robustdrive.sim.env import TownEnv
from robustdrive.sim.sensors import SensorConfig

from .test_zoo import trained_copy


@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_both_presets_run_forward_and_backward_with_the_contract_shapes(preset, batch_for):
    model = create_model("lav", preset=preset)
    assert isinstance(model, LAV) and model.original_frame == "tf21"
    b = 2 if preset == "cpu" else 1
    batch = batch_for(model, b)
    out = model(batch)
    assert out["waypoints"].shape == (b, 4, 2) and out["p_brake"].shape == (b,)
    assert out["plans"].shape == (b, model.config.plan_iters, 4, 2) and out["ego_cast"].shape == (b, 4, 4, 2)
    terms = model.loss(out, batch)
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()
    with torch.no_grad():
        full, drive = model(batch), model(batch, aux=False)
    n = model.config.max_detections
    assert full["detections"].shape == (b, n, 4) and full["forecast"].shape == (b, n, 4, 4, 2) and full["forecast_p"].shape == (b, n, 4)
    assert set(drive) == {"waypoints", "p_brake", "detections", "forecast", "forecast_p"}
    assert all(torch.equal(drive[k], full[k]) for k in drive)
    if preset == "paper":
        assert model.sensors.camera_width_px == 768 and model.sensors.bev_height_px == 256 and model.config.plan_iters == 5
    cell_m = model.sensors.bev_forward_m / full["heatmap"].shape[-2]  # the detection grid: 2 m cells on cpu, 0.25 m on paper
    assert full["heatmap"].shape[-2:] == full["crop_features"].shape[-2:] == full["seg_bev"].shape[-2:]
    assert cell_m == {"cpu": 2.0, "paper": 0.25}[preset]


def test_the_bev_network_takes_stride_2_or_4_only():
    from robustdrive.models.lav import BEVNet

    assert BEVNet(10, (8, 16), 16, stride=2)(torch.zeros(1, 10, 64, 64)).shape == (1, 16, 32, 32)
    assert BEVNet(10, (8, 16), 16, stride=4)(torch.zeros(1, 10, 64, 64)).shape == (1, 16, 16, 16)
    with pytest.raises(ValueError, match="stride must be 2 or 4, got 8"):
        BEVNet(10, (8, 16), 16, stride=8)


def test_the_all_vehicle_loss_takes_the_best_branch_of_each_vehicle_in_its_own_frame():
    """Branch k of every vehicle casts (k t, 0), t = 1..4, in the vehicle's frame. Vehicle A at
    (10, 0) heading 0 drives (2 t, 0): branch 2 is exact. Vehicle B at (5, 3) heading +90 deg drives
    1 m per step along its heading 1 m to its left, ego frame (4, 3 + t), i.e. (t, 1) in its own
    frame: branch 1 is off by 1 m in y only, mean L1 (0 + 1) / 2 = 0.5. A third, masked vehicle is
    far off and does not count. Loss (0 + 0.5) / 2 = 0.25; the command BCE of zero logits is log 2."""
    model = create_model("lav")
    t = torch.arange(1, 5, dtype=torch.float32)
    casts = torch.stack([torch.stack([k * t, torch.zeros(4)], dim=-1) for k in range(4)])  # (K, T, 2)
    casts = casts.expand(1, 3, -1, -1, -1)
    boxes = torch.zeros(1, 3, 7)
    boxes[0, 0, 1:4] = torch.tensor([10.0, 0.0, 0.0])
    boxes[0, 1, 1:4] = torch.tensor([5.0, 3.0, math.pi / 2])
    boxes[0, 2, 1:4] = torch.tensor([8.0, -4.0, 0.3])
    futures = torch.zeros(1, 3, 4, 2)
    futures[0, 0] = torch.stack([10 + 2 * t, torch.zeros(4)], dim=-1)
    futures[0, 1] = torch.stack([torch.full((4,), 4.0), 3 + t], dim=-1)
    futures[0, 2] = 100.0
    valid = torch.tensor([[True, True, False]])
    loss, bce, winner = model.other_vehicle_loss(casts, torch.zeros(1, 3, 4), boxes, futures, valid)
    assert loss.item() == pytest.approx(0.25, abs=1e-6)
    assert bce.item() == pytest.approx(math.log(2), abs=1e-6)
    assert winner[0, :2].tolist() == [2, 1]


def test_planner_labels_are_the_vehicles_in_range_seen_at_every_future_time(batch_for):
    model = create_model("lav")
    batch = batch_for(model, 1)
    batch["boxes"][0, :4, :3] = torch.tensor([[0, 5.0, 1.0], [1, 4.0, 0.0], [0, 14.0, 9.0], [0, 6.0, -2.0]])
    batch["boxes_mask"][0] = torch.arange(16) < 4
    batch["box_futures_mask"][0] = True
    batch["box_futures_mask"][0, 3, 3] = False
    boxes, futures, valid = model.other_vehicles(batch)
    assert valid.tolist() == [[True]]  # the pedestrian, the one 16.6 m away and the one lost at 2 s drop out
    assert boxes[0, 0, 1:3].tolist() == [5.0, 1.0] and torch.equal(futures[0, 0], batch["box_futures"][0, 0])


@pytest.fixture(scope="module")
def frames():
    """Frames of smoke_01 (traffic in view) every second over 20 s of the expert's drive."""
    env = TownEnv(config={"suite": "smoke", "route": "smoke_01"})
    obs, info = env.reset(seed=0)
    out = []
    for i in range(200):
        if i % 10 == 0:
            out.append((obs, info["privileged"]))
        obs, _r, term, trunc, info = env.step(env.expert.control(env.expert_plan))
        if term or trunc:
            break
    return out


def test_painting_projects_the_cameras_semantics_onto_the_bev_cells_they_show(frames):
    """With the true camera semantics painted, LiDAR ground returns take the class the BEV
    semantics give their cell, and above-ground returns on object cells are painted as objects."""
    paint = torch.stack([paint_grid(SensorConfig(), h) for h in (0.0, 0.8)])
    ground, objects = [], []
    for obs, priv in frames:
        onehot = F.one_hot(torch.from_numpy(priv["seg_front"]).long(), 4).permute(2, 0, 1).float()[None]
        seg_bev = torch.from_numpy(priv["seg_bev"]).long()
        lidar = torch.from_numpy(obs["lidar_bev"])
        for h in (0, 1):
            painted = F.grid_sample(onehot, paint[h][None], align_corners=False)[0]
            hit = (painted.sum(0) > 0.5) & (lidar[h] > 0)
            cls = painted.argmax(0)
            if h == 0:
                ground.append((cls[hit] == seg_bev[hit]).float())
            else:
                objects.append((cls[hit & (seg_bev == 2)] == 2).float())
    assert torch.cat(ground).mean() > 0.85
    obj = torch.cat(objects)
    assert len(obj) > 20 and obj.mean() > 0.9


def test_a_cell_straight_ahead_projects_to_the_image_centre_column_below_the_horizon():
    s = SensorConfig()
    grid = paint_grid(s, 0.0)
    row = round(s.bev_height_px * (1 - 10.0 / s.bev_forward_m))  # about 10 m ahead
    left, right = grid[row, s.bev_width_px // 2 - 1], grid[row, s.bev_width_px // 2]
    assert left[0] < 0 < right[0] and abs(left[0] + right[0]) < 1e-5  # the ego's left is the image's left
    assert 0 < left[1] < 1  # ground below the horizon (the camera looks level)
    assert (grid[-1, 0] == 2.0).all()  # at the ego's side, out of the 100-degree view


def test_crops_sample_the_feature_map_in_the_agents_frame():
    """Channels 0 and 1 of a feature map hold each cell's ego-frame x and y; a crop around an
    agent at (10, 2) heading +90 deg holds the ego positions of its local sample points."""
    model = create_model("lav")
    s = model.sensors
    hf = wf = 32
    x = s.bev_forward_m - (torch.arange(hf) + 0.5) * s.bev_forward_m / hf
    y = s.bev_lateral_m - (torch.arange(wf) + 0.5) * 2 * s.bev_lateral_m / wf
    fmap = torch.stack(torch.meshgrid(x, y, indexing="ij"))[None]
    crop = model.crops(fmap, torch.tensor([[[10.0, 2.0]]]), torch.tensor([[math.pi / 2]]))
    want = torch.tensor([10.0, 2.0]) + rotate(model.crop_local, torch.full(model.crop_local.shape[:1], math.pi / 2))
    inside = (want[..., 0] > 1) & (want[..., 0] < s.bev_forward_m - 1) & (want[..., 1].abs() < s.bev_lateral_m - 1)
    assert inside.sum() > 50
    assert torch.allclose(crop[0].permute(1, 2, 0)[inside], want[inside], atol=1e-4)


def test_detection_decodes_a_heatmap_peak_to_its_cell_and_heading():
    model = create_model("lav").eval()
    heat = torch.full((1, 2, 32, 32), -10.0)
    heat[0, 0, 12, 10] = 3.0  # cell centre x = 32 - 12.5 = 19.5 m, y = 16 - 10.5 = 5.5 m
    heat[0, 0, 31, 16] = 2.0  # the ego's own cell: dropped
    heat[0, 1, 5, 5] = 3.0  # a pedestrian: not forecast
    ori = torch.zeros(1, 2, 32, 32)
    ori[0, :, 12, 10] = torch.tensor([0.0, -2.0])  # heading -90 deg
    det = model.detect(heat, ori)
    assert det[0, 0, 0] == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item())
    assert det[0, 0, 1:].tolist() == pytest.approx([19.5, 5.5, -math.pi / 2])
    assert (det[0, 1:, 0] == 0).all()


def straight(speed: float) -> np.ndarray:
    return np.stack([speed * 0.5 * np.arange(1, 5), np.zeros(4)], axis=1)


def no_forecast(n: int = 1) -> dict[str, np.ndarray]:
    return {"forecast": np.zeros((n, 4, 4, 2)), "forecast_p": np.zeros((n, 4)), "detections": np.zeros((n, 4))}


def test_lav_controller_follows_the_plan_with_its_gains():
    ctl = LAVController()
    steer, throttle, brake = ctl.step({"waypoints": straight(4.0), "p_brake": 0.0, **no_forecast()}, 2.0)
    assert steer == 0.0 and throttle == pytest.approx(0.8) and brake == 0.0  # 5.0 x 0.25 + 0.5 x 0.25 / 20 + 1.0 x 0.25 > 0.8
    left = straight(4.0) + [[0, 0.5], [0, 1.0], [0, 1.5], [0, 2.0]]
    steer, _t, _b = LAVController().step({"waypoints": left, "p_brake": 0.0, **no_forecast()}, 4.0)
    aim = math.degrees(math.atan2(1.0, 4.0)) / 90
    assert steer == pytest.approx(1.0 * aim + 0.5 * aim / 20 + 0.2 * aim, rel=1e-5)
    _s, throttle, brake = LAVController().step({"waypoints": straight(0.5), "p_brake": 0.0, **no_forecast()}, 0.0)
    assert brake == 1.0 and throttle == 0.0  # target 0.5 m/s < 0.8 m/s
    _s, throttle, brake = LAVController().step({"waypoints": straight(12.0), "p_brake": 0.0, **no_forecast()}, 10.0)
    assert throttle == 0.0 and brake == 0.0  # above 35 km/h
    _s, throttle, brake = LAVController().step({"waypoints": straight(4.0), "p_brake": 0.31, **no_forecast()}, 2.0)
    assert brake == 1.0 and throttle == 0.0


def test_lav_controller_brakes_for_a_likely_forecast_that_meets_the_plan():
    plan = straight(4.0)  # (1, 0), (2, 0), (3, 0), (4, 0) ... at 4 m/s: 2, 4, 6, 8 m
    crossing = np.stack([np.full(4, 6.0), np.array([6.0, 3.0, 0.5, -2.0])], axis=1)  # at (6, 0.5) when the ego is at (6, 0)
    out = {"waypoints": plan, "p_brake": 0.0, "detections": np.array([[0.9, 6.0, 8.0, -math.pi / 2]]),
           "forecast": np.stack([crossing + [0, 20], crossing, crossing + [0, 20], crossing + [0, 20]])[None],
           "forecast_p": np.array([[0.9, 0.25, 0.0, 0.0]])}
    assert LAVController().step(out, 4.0)[2] == 1.0
    assert LAVController().step({**out, "forecast_p": np.array([[0.9, 0.1, 0.0, 0.0]])}, 4.0)[2] == 0.0  # unlikely branch
    assert LAVController().step({**out, "detections": np.array([[0.0, 6.0, 8.0, 0.0]])}, 4.0)[2] == 0.0  # no detection
    behind = {**out, "forecast": out["forecast"] - [20.0, 0.0]}
    assert LAVController().step(behind, 4.0)[2] == 0.0
    assert LAVController(LAVControllerConfig(collide_m=0.4)).step(out, 4.0)[2] == 0.0


def test_lav_controller_forces_a_move_after_standing_thirty_seconds():
    """LAV v2's unsticking rule: 300 policy steps (30 s) below 0.1 m/s, then 10 steps (1 s) of at
    least 0.4 throttle without brake, whatever the brake classifier says."""
    ctl = LAVController(dt=0.1)
    braking = {"waypoints": straight(4.0), "p_brake": 0.9, **no_forecast()}
    assert all(ctl.step(braking, 0.0)[2] == 1.0 for _ in range(299))
    forced = [ctl.step(braking, 0.0) for _ in range(11)]
    assert all(c[1] >= 0.4 and c[2] == 0.0 for c in forced[:10]) and ctl.debug["reason"] == "brake_head"
    assert forced[10][2] == 1.0, "then the brake classifier rules again"


def test_round_trip_gives_equal_outputs(tmp_path, batch_for):
    model = trained_copy("lav")
    save_checkpoint(model, tmp_path)
    loaded = load_model("lav", zoo_dir=tmp_path)
    assert loaded.config == model.config and not loaded.training
    feats = batch_for(model, 2)
    with torch.no_grad():
        a, b = model(feats), loaded(feats)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
