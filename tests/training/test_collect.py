"""Data collection: the shard contract, labels equal to the real future, resume, determinism."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from conftest import SMOKE

from robustdrive.models.zoo import file_sha256
from robustdrive.sim.env import TownEnv
from robustdrive.sim.geometry import world_to_ego, yaw_world_to_ego
from robustdrive.training.collect import (
    STANDING_MPS,
    CollectConfig,
    CollectConfigMismatch,
    _boxes,
    box_futures,
    check_shards,
    collect,
)
from robustdrive.training.shards import FRAME_KEYS, MAX_BOXES, NO_STOP_LINE

H, W, HB, WB = 64, 160, 64, 64
EVERY = SMOKE.every  # policy frames (0.1 s) between kept frames
STEP = 5 // EVERY  # kept frames per 0.5 s
SHAPES = {
    "rgb": (H, W, 3), "lidar_bev": (2, HB, WB), "speed": (), "target_point": (2,), "command": (), "prev_control": (3,),
    "waypoints": (4, 2), "expert_waypoints": (4, 2), "seg_front": (H, W), "seg_bev": (HB, WB), "depth_front": (H, W),
    "light_state": (), "stop_line_x": (), "stop_sign": (), "headings": (5,), "boxes": (MAX_BOXES, 7), "boxes_mask": (MAX_BOXES,),
    "box_futures": (MAX_BOXES, 4, 2), "box_futures_mask": (MAX_BOXES, 4),
}
DTYPES = {
    "rgb": np.uint8, "lidar_bev": np.float16, "speed": np.float32, "target_point": np.float32, "command": np.int8,
    "prev_control": np.float32, "waypoints": np.float32, "expert_waypoints": np.float32, "seg_front": np.uint8,
    "seg_bev": np.uint8, "depth_front": np.float16, "light_state": np.int8, "stop_line_x": np.float32, "stop_sign": np.bool_,
    "headings": np.float32, "boxes": np.float32, "boxes_mask": np.bool_, "box_futures": np.float32, "box_futures_mask": np.bool_,
}


def load(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_manifest_lists_both_routes_with_their_frames(smoke_collection):
    m = smoke_collection.manifest
    assert m["frames"] == 40 and smoke_collection.collected_frames == 40 and not smoke_collection.failed
    assert m["config"] == dataclasses.asdict(SMOKE) and m["seed"] == 0
    assert [(s["route_id"], s["repetition"], s["frames"]) for s in m["shards"]] == [("smoke_00", 0, 20), ("smoke_01", 0, 20)]
    assert m["routes"] == ["smoke_00", "smoke_01"]
    assert m["command"] and m["stats"]["frames_per_s"] > 0 and m["stats"]["bytes_per_10k_frames"] > 0
    assert json.loads((smoke_collection.root / "manifest.json").read_text()) == m
    check_shards(smoke_collection.root)


def test_manifest_says_how_the_driver_drove_from_the_shards_speeds(smoke_collection):
    speed = np.concatenate([load(smoke_collection.root / s["file"])["speed"] for s in smoke_collection.manifest["shards"]])
    st = smoke_collection.manifest["stats"]
    assert st["standing_share"] == round(float((speed < STANDING_MPS).mean()), 4)
    assert st["mean_speed_mps"] == round(float(speed.mean()), 3) > 0
    assert 0 < st["standing_share"] < 1, "the expert starts from standstill and then drives"


def test_every_shard_has_every_key_with_its_dtype_and_shape(smoke_data):
    for path in sorted((smoke_data / "shards").glob("*.npz")):
        z = load(path)
        assert set(z) == set(FRAME_KEYS) | {"meta"} == set(SHAPES) | {"meta"}
        for k, shape in SHAPES.items():
            assert z[k].dtype == DTYPES[k], k
            assert z[k].shape == (20, *shape), k
        meta = json.loads(str(z["meta"]))
        assert meta["frames"] == 20 and meta["complete"] is False
        # Plausible values.
        assert z["rgb"].std() > 10 and 0 <= z["lidar_bev"].min() and z["lidar_bev"].max() <= 1 and z["lidar_bev"].max() > 0
        assert set(np.unique(z["seg_front"])) <= {0, 1, 2, 3} and set(np.unique(z["seg_bev"])) <= {0, 1, 2, 3}
        assert np.all((0 <= z["command"]) & (z["command"] <= 3)) and np.all((0 <= z["light_state"]) & (z["light_state"] <= 3))
        assert np.all(z["stop_line_x"][z["light_state"] == 0] == NO_STOP_LINE)
        assert np.all(z["headings"][:, 0] == 0.0)
        assert np.all(z["speed"] >= 0) and z["speed"].max() > 3.0
        # Boxes: a valid prefix, nearest first, zero padding.
        mask, boxes = z["boxes_mask"], z["boxes"]
        n = mask.sum(1)
        assert np.array_equal(mask, np.arange(MAX_BOXES)[None] < n[:, None])
        assert np.all(boxes[~mask] == 0)
        for b, k in zip(boxes, n):
            d = np.hypot(b[:k, 1], b[:k, 2])
            assert np.all(np.diff(d) >= 0)


def test_boxes_keep_the_nearest_sixteen_in_order():
    rng = np.random.default_rng(0)
    rows = np.zeros((20, 7), np.float32)
    rows[:, 1:3] = rng.uniform(-30, 30, (20, 2))
    rows[:, 0] = np.arange(20) % 3
    boxes, mask = _boxes(rows)
    order = np.argsort(np.hypot(rows[:, 1], rows[:, 2]))[:MAX_BOXES]
    assert mask.all() and np.array_equal(boxes, rows[order])
    boxes, mask = _boxes(rows[:3])
    assert mask.sum() == 3 and np.all(boxes[3:] == 0) and set(boxes[:3, 0]) == {0, 1, 2}
    assert np.all(np.diff(np.hypot(boxes[:3, 1], boxes[:3, 2])) >= 0)


def test_box_futures_follow_the_matched_vehicle_and_stop_at_a_relocation():
    """The ego at world (10, 0) heading along world +y (screen down; world +x is then its left).
    Vehicle 0 starts 5 m ahead and is relocated after policy frame 4; vehicle 1 starts 2 m ahead,
    3 m left, and drives on; a pedestrian box gets no future."""
    pose = np.array([10.0, 0.0, np.pi / 2])
    fleet = [np.array([[10.0, 5.0 + i], [13.0, 2.0 + 0.5 * i]]) for i in range(11)]
    for i in range(5, 11):
        fleet[i][0] = [500.0, 500.0]
    boxes = np.zeros((MAX_BOXES, 7), np.float32)
    boxes[0, :3] = [0, 5.0, 0.0]
    boxes[1, :3] = [1, 4.0, -1.0]
    boxes[2, :3] = [0, 2.0, 3.0]
    mask = np.arange(MAX_BOXES) < 3
    fut, valid = box_futures(boxes, mask, pose, fleet, 0, 2)  # times: policy frames 2, 4, 6, 8
    np.testing.assert_allclose(fut[0, :2], [[7.0, 0.0], [9.0, 0.0]], atol=1e-5)
    assert valid[0].tolist() == [True, True, False, False]
    np.testing.assert_allclose(fut[2], [[3.0, 3.0], [4.0, 3.0], [5.0, 3.0], [6.0, 3.0]], atol=1e-5)
    assert valid[2].all() and not valid[1].any() and not valid[3:].any() and np.all(fut[~valid] == 0)
    _fut, valid = box_futures(boxes, mask, pose, fleet[:5], 0, 2)  # the episode ends after frame 4
    assert valid[2].tolist() == [True, True, False, False]


def test_box_futures_continue_each_vehicle_at_its_speed(smoke_data):
    """Independent of the matching: 0.5 s after a frame, a vehicle box is about its speed x 0.5 s
    along its heading (IDM accelerations move it by at most a few decimetres more)."""
    err = []
    for path in sorted((smoke_data / "shards").glob("*.npz")):
        z = load(path)
        b, valid = z["boxes"], z["box_futures_mask"]
        assert not valid[~z["boxes_mask"]].any() and not valid[z["boxes"][..., 0] != 0].any()
        assert np.all(valid[..., 1:] <= valid[..., :-1])  # a prefix of the times
        sel = valid[..., 0]
        step = b[sel][:, 6:7] * 0.5 * np.stack([np.cos(b[sel][:, 3]), np.sin(b[sel][:, 3])], -1)
        err.extend(np.linalg.norm(z["box_futures"][sel][:, 0] - (b[sel][:, 1:3] + step), axis=-1))
    assert len(err) >= 5 and np.median(err) < 0.2 and np.max(err) < 1.0


def test_a_shard_sees_other_actors(smoke_data):
    z = load(smoke_data / "shards" / "smoke_01_rep0.npz")
    assert z["boxes_mask"].any() and set(z["light_state"]) >= {1}


def test_waypoints_and_headings_are_the_real_future_of_the_drive(smoke_data):
    """Re-drive smoke_00 with the shard's seed and noise (sensors off: the same dynamics) and
    compare every label with the ego's actual poses 0.5 .. 2 s later."""
    z = load(smoke_data / "shards" / "smoke_00_rep0.npz")
    meta = json.loads(str(z["meta"]))
    env = TownEnv(config={"suite": "smoke", "route": "smoke_00", "render_sensors": False, "expert": {"steer_noise": SMOKE.noise}})
    obs, info = env.reset(seed=meta["episode_seed"])
    poses, speeds = [info["privileged"]["ego_pose"]], [float(obs["speed"])]
    for _ in range(EVERY * 19 + 20):
        obs, _r, _te, _tr, info = env.step(env.expert.control(env.expert_plan))
        poses.append(info["privileged"]["ego_pose"])
        speeds.append(float(obs["speed"]))
    poses = np.array(poses)
    for i in range(20):
        k = EVERY * i
        future = poses[k + 5 : k + 21 : 5]
        np.testing.assert_allclose(z["waypoints"][i], world_to_ego(future[:, :2], poses[k, :2], poses[k, 2]), atol=1e-4)
        np.testing.assert_allclose(z["headings"][i], yaw_world_to_ego(poses[k : k + 21 : 5, 2], poses[k, 2]), atol=1e-5)
        assert z["speed"][i] == np.float32(speeds[k])
    # Independent of the frame conversion: the path length to +1 s is the integral of the speed.
    for i in range(20):
        k = EVERY * i
        travelled = np.trapezoid(speeds[k : k + 11], dx=0.1)
        assert abs(np.linalg.norm(z["waypoints"][i, 1]) - travelled) < 0.05 + 0.03 * travelled
    # Moving forward means positive x; the clean plan stays near the real (noisy) path.
    moving = z["speed"] > 2.0
    assert np.all(z["waypoints"][moving, :, 0] > 0)
    assert np.median(np.abs(z["waypoints"] - z["expert_waypoints"]).max(axis=(1, 2))) < 1.0


def test_labels_of_overlapping_frames_compose(smoke_data):
    """The frame 1 s after frame i: its waypoints, rotated by the heading label, continue i's."""
    later = 2 * STEP
    for path in sorted((smoke_data / "shards").glob("*.npz")):
        z = load(path)
        for i in range(len(z["speed"]) - later):
            wp, h, wp5, h5 = z["waypoints"][i], z["headings"][i], z["waypoints"][i + later], z["headings"][i + later]
            c, s = np.cos(h[2]), np.sin(h[2])
            rot = np.array([[c, -s], [s, c]])
            np.testing.assert_allclose(wp[3], wp[1] + rot @ wp5[1], atol=1e-3)
            np.testing.assert_allclose(h[4], h[2] + h5[2], atol=1e-5)


def test_rerun_resumes_without_rewriting_and_extends(smoke_data, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(smoke_data, root)
    stale = root / "shards" / ".smoke_01_rep1.npz.999.tmp"
    stale.write_bytes(b"half a shard")  # what a killed worker leaves behind
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in root.rglob("*") if p.is_file() and p != stale}
    again = collect(SMOKE, root, executor="serial", progress=False)
    assert again.collected_frames == 0 and again.manifest == json.loads((smoke_data / "manifest.json").read_text())
    after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in root.rglob("*") if p.is_file()}
    assert after == before  # nothing rewritten, the stale temp file is gone
    more = collect(dataclasses.replace(SMOKE, frames=50), root, executor="serial", progress=False)
    assert more.collected_frames == 10 and more.frames == 50
    assert [(s["route_id"], s["repetition"], s["frames"]) for s in more.manifest["shards"]][-1] == ("smoke_00", 1, 10)
    for name in ("smoke_00_rep0.npz", "smoke_01_rep0.npz"):
        assert (root / "shards" / name).read_bytes() == before[name][1]
    rep1 = load(root / "shards" / "smoke_00_rep1.npz")
    assert not np.array_equal(rep1["rgb"], load(root / "shards" / "smoke_00_rep0.npz")["rgb"][:10])  # a new seed


def test_two_collections_are_byte_identical_across_executors(smoke_data, tmp_path):
    """The fixture ran serially; a spawned worker process gives the same bytes."""
    other = collect(SMOKE, tmp_path / "other", executor="process", workers=1, progress=False)
    ref = json.loads((smoke_data / "manifest.json").read_text())
    assert other.manifest["data_hash"] == ref["data_hash"]
    for s in ref["shards"]:
        assert file_sha256(tmp_path / "other" / s["file"]) == s["sha256"]
        a, b = load(smoke_data / s["file"]), load(tmp_path / "other" / s["file"])
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_another_config_in_the_same_directory_is_refused(smoke_data):
    with pytest.raises(CollectConfigMismatch, match="noise"):
        collect(dataclasses.replace(SMOKE, noise=0.1), smoke_data, executor="serial", progress=False)


@pytest.mark.parametrize("changes, message", [
    ({"suite": "nope"}, "unknown suite 'nope'"),
    ({"frames": 0}, "frames must be a positive integer"),
    ({"every": 0}, "every must be a positive integer"),
    ({"noise": 2.0}, "noise must be in"),
    ({"sensors": {"camera_height_px": 0}}, "camera_height_px"),
])
def test_bad_config_is_a_value_error(changes, message):
    with pytest.raises(ValueError, match=message):
        CollectConfig(**{**dataclasses.asdict(SMOKE), **changes})
