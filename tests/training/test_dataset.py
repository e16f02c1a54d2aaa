"""The Dataset: route-disjoint split, the batch contract, lazy loading, clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from robustdrive.training.dataset import (
    DrivingDataset,
    ShardGroupedSampler,
    split_routes,
)
from robustdrive.training.shards import DataDirError

CONTRACT = {  # key -> (dtype, shape of one sample)
    "rgb": (torch.float32, (3, 64, 160)), "lidar_bev": (torch.float32, (2, 64, 64)), "speed": (torch.float32, ()),
    "target_point": (torch.float32, (2,)), "command": (torch.float32, (4,)), "prev_control": (torch.float32, (3,)),
    "waypoints": (torch.float32, (4, 2)), "expert_waypoints": (torch.float32, (4, 2)), "seg_front": (torch.int64, (64, 160)),
    "seg_bev": (torch.int64, (64, 64)), "depth_front": (torch.float32, (64, 160)), "light_state": (torch.int64, ()),
    "stop_line_x": (torch.float32, ()), "stop_sign": (torch.float32, ()), "headings": (torch.float32, (5,)),
    "boxes": (torch.float32, (16, 7)), "boxes_mask": (torch.bool, (16,)),
    "box_futures": (torch.float32, (16, 4, 2)), "box_futures_mask": (torch.bool, (16, 4)),
}


def test_split_routes_is_disjoint_seeded_and_order_independent():
    routes = [f"train_{i:02d}" for i in range(48)]
    train, val = split_routes(routes, 0.2, seed=0)
    assert not set(train) & set(val) and sorted(train + val) == routes and len(val) == 10
    assert split_routes(routes[::-1], 0.2, seed=0) == (train, val)
    assert split_routes(routes, 0.2, seed=1)[1] != val
    assert split_routes(["a", "b"], 0.2) in ((["a"], ["b"]), (["b"], ["a"]))
    assert split_routes(["a"], 0.2) == (["a"], [])
    assert split_routes(routes, 0.0) == (routes, [])


def test_train_and_val_share_no_route_and_cover_the_data(smoke_data):
    train, val = DrivingDataset(smoke_data, "train"), DrivingDataset(smoke_data, "val")
    assert len(train.routes) == len(val.routes) == 1 and train.routes != val.routes
    assert {s["route_id"] for s in train.shards} == set(train.routes) and {s["route_id"] for s in val.shards} == set(val.routes)
    assert len(train) + len(val) == 40 == len(DrivingDataset(smoke_data, "all"))
    assert train.in_memory and train.disk_bytes > 0
    pinned = DrivingDataset(smoke_data, "val", val_routes=["smoke_00"])
    assert pinned.routes == ["smoke_00"] and len(pinned) == 20


def test_samples_and_batches_follow_the_contract(smoke_data):
    ds = DrivingDataset(smoke_data, "all")
    raw = ds.raw(3)
    sample = ds[3]
    assert set(sample) == set(CONTRACT)
    for k, (dtype, shape) in CONTRACT.items():
        assert sample[k].dtype == dtype and tuple(sample[k].shape) == shape, k
    assert 0.0 <= float(sample["rgb"].min()) and float(sample["rgb"].max()) <= 1.0
    np.testing.assert_array_equal(sample["rgb"].permute(1, 2, 0).numpy(), raw["rgb"] / np.float32(255.0))
    assert float(sample["command"].sum()) == 1.0 and int(sample["command"].argmax()) == int(raw["command"])
    np.testing.assert_array_equal(sample["waypoints"].numpy(), raw["waypoints"])
    batch = next(iter(DataLoader(ds, batch_size=8)))
    for k, (dtype, shape) in CONTRACT.items():
        assert batch[k].dtype == dtype and tuple(batch[k].shape) == (8, *shape), k


def test_lazy_loading_gives_the_same_samples(smoke_data):
    eager = DrivingDataset(smoke_data, "all", in_memory=True)
    lazy = DrivingDataset(smoke_data, "all", in_memory=False, cache_shards=1)
    assert not lazy.in_memory
    for i in (0, 19, 20, 39, -1):
        a, b = eager[i], lazy[i]
        assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(IndexError):
        lazy[40]


def test_shard_grouped_sampler_is_a_seeded_permutation_by_shard(smoke_data):
    ds = DrivingDataset(smoke_data, "all", in_memory=False, cache_shards=1)
    sampler = ShardGroupedSampler(ds, seed=3, group=1)
    first = list(sampler)
    assert sorted(first) == list(range(40)) and len(sampler) == 40
    assert {i // 20 for i in first[:20]} in ({0}, {1})  # one shard at a time
    assert list(ShardGroupedSampler(ds, seed=3, group=1)) == first
    sampler.set_epoch(1)
    assert list(sampler) != first
    mixed = list(ShardGroupedSampler(ds, seed=3))
    assert sorted(mixed) == list(range(40)) and {i // 20 for i in mixed[:20]} == {0, 1}


def test_augmentation_is_off_by_default_and_light(smoke_data):
    plain, aug = DrivingDataset(smoke_data, "all"), DrivingDataset(smoke_data, "all", augment=True)
    torch.manual_seed(0)
    a, b = plain[5], aug[5]
    assert not torch.equal(a["rgb"], b["rgb"]) and float((a["rgb"] - b["rgb"]).abs().mean()) < 0.2
    assert 0.0 <= float(b["rgb"].min()) and float(b["rgb"].max()) <= 1.0
    assert all(torch.equal(a[k], b[k]) for k in a if k != "rgb")


def test_missing_and_corrupt_data_directories_raise_clear_errors(smoke_data, tmp_path):
    with pytest.raises(DataDirError, match="does not exist"):
        DrivingDataset(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataDirError, match="has no manifest.json"):
        DrivingDataset(tmp_path / "empty")
    bad = tmp_path / "bad"
    shutil.copytree(smoke_data, bad)
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(DataDirError, match="not valid JSON"):
        DrivingDataset(bad)
    (bad / "manifest.json").write_text(json.dumps({"format": 99}))
    with pytest.raises(DataDirError, match="not a robustdrive data manifest"):
        DrivingDataset(bad)
    shutil.copy(smoke_data / "manifest.json", bad / "manifest.json")
    (bad / "shards" / "smoke_01_rep0.npz").write_bytes(b"garbage")
    with pytest.raises(DataDirError, match="smoke_01_rep0.npz is corrupt"):
        DrivingDataset(bad, "all")
    (bad / "shards" / "smoke_01_rep0.npz").unlink()
    with pytest.raises(DataDirError, match="lacks 1 shard"):
        DrivingDataset(bad, "all")
    one = tmp_path / "one"
    shutil.copytree(smoke_data, one)
    m = json.loads((one / "manifest.json").read_text())
    m["shards"], m["routes"] = m["shards"][:1], m["routes"][:1]
    (one / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataDirError, match="needs at least 2 routes"):
        DrivingDataset(one, "val")
    with pytest.raises(ValueError, match="unknown split"):
        DrivingDataset(smoke_data, "test")
