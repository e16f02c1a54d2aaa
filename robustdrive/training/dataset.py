"""A torch Dataset over a collected data directory, split by route.

Samples follow the batch contract of the policies (DESIGN §6): ``rgb`` float (3, H, W) in [0, 1],
``lidar_bev`` float (2, Hb, Wb), ``speed``, ``target_point``, ``command`` (one-hot, 4 floats),
``prev_control``, and the labels (:data:`LABEL_KEYS`). Training and validation never share a route,
so validation measures generalisation to unseen roads, not to the next frame of the same drive.

Shards are read into RAM when the split fits ``ram_budget_mb`` (stored dtypes: about 82 kB a frame at
the default sensor sizes); otherwise they are decompressed on demand into a small LRU cache, and
:class:`ShardGroupedSampler` shuffles shard by shard so the cache is hit.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from robustdrive.config import config_hash
from robustdrive.models.contract import N_COMMANDS
from robustdrive.training.shards import FRAME_KEYS, DataDirError, frame_shapes, read_manifest, read_shard

LABEL_KEYS = ("waypoints", "expert_waypoints", "seg_front", "seg_bev", "depth_front", "light_state", "stop_line_x",
              "stop_sign", "headings", "boxes", "boxes_mask", "box_futures", "box_futures_mask")
SPLITS = ("train", "val", "all")
PULLAWAY_MAX_SPEED = 0.5  # m/s: a pull-away frame starts (nearly) at standstill ...
PULLAWAY_MIN_AHEAD_M = 1.0  # ... and the expert's last waypoint (2 s ahead) is more than this far forward, m


def split_routes(routes: list[str], val_fraction: float = 0.2, seed: int = 0) -> tuple[list[str], list[str]]:
    """(train, val) route ids: a seeded, order-independent pick of ``round(val_fraction * n)`` routes
    (at least one when there are two or more routes and ``val_fraction > 0``) for validation."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    ranked = sorted(set(routes), key=lambda r: hashlib.sha256(f"{seed}/{r}".encode()).hexdigest())
    n_val = 0 if val_fraction == 0 or len(ranked) < 2 else min(len(ranked) - 1, max(1, round(val_fraction * len(ranked))))
    val = set(ranked[:n_val])
    return sorted(set(routes) - val), sorted(val)


def frame_nbytes(sensors: dict) -> int:
    """Bytes of one frame in RAM at the stored dtypes."""
    shapes = frame_shapes(sensors)
    return sum(int(np.prod(shapes[k], dtype=np.int64)) * dt.itemsize for k, (dt, _s) in FRAME_KEYS.items())


def to_sample(raw: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """One stored frame -> the tensors of the batch contract."""
    t = {k: torch.from_numpy(np.asarray(v)) for k, v in raw.items()}
    return {
        "rgb": t["rgb"].permute(2, 0, 1).float().div_(255.0),
        "lidar_bev": t["lidar_bev"].float(),
        "speed": t["speed"].float(),
        "target_point": t["target_point"].float(),
        "command": torch.nn.functional.one_hot(t["command"].long(), N_COMMANDS).float(),
        "prev_control": t["prev_control"].float(),
        "waypoints": t["waypoints"].float(),
        "expert_waypoints": t["expert_waypoints"].float(),
        "seg_front": t["seg_front"].long(),
        "seg_bev": t["seg_bev"].long(),
        "depth_front": t["depth_front"].float(),
        "light_state": t["light_state"].long(),
        "stop_line_x": t["stop_line_x"].float(),
        "stop_sign": t["stop_sign"].float(),
        "headings": t["headings"].float(),
        "boxes": t["boxes"].float(),
        "boxes_mask": t["boxes_mask"].bool(),
        "box_futures": t["box_futures"].float(),
        "box_futures_mask": t["box_futures_mask"].bool(),
    }


def is_pullaway(speed: np.ndarray | torch.Tensor, waypoints: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Frames where the expert pulls away from standstill: ``speed < 0.5 m/s`` and its last waypoint
    (2 s ahead) more than 1 m forward. ``speed`` (N,), ``waypoints`` (N, 4, 2); a bool mask (N,).

    They are few (about 3% of the frames; a quarter of the frames stand still), and a policy with
    a speed input learns "standing -> keep standing" from the rest (inertia, causal confusion):
    the trainer can repeat them (``pullaway_repeat``) and reports its validation metrics on them."""
    return (speed < PULLAWAY_MAX_SPEED) & (waypoints[..., -1, 0] > PULLAWAY_MIN_AHEAD_M)


def photometric(rgb: torch.Tensor, strength: float = 0.2) -> torch.Tensor:
    """Light camera augmentation: random brightness and contrast (x in [1 - s, 1 + s]), clipped to
    [0, 1]. Draws from torch's global generator, so a seeded run is reproducible."""
    b, c = 1.0 + strength * (2 * torch.rand(2) - 1)
    mean = rgb.mean()
    return ((rgb - mean) * c + mean * b).clamp_(0.0, 1.0)


class DrivingDataset(Dataset):
    """The frames of the routes in one split of one or more data directories (see the module
    docstring). Several directories (e.g. the expert's data and DAgger rounds) are aggregated:
    they must share the sensors, and are split by route name together, so a validation route is
    held out of every directory."""

    def __init__(self, root: str | Path | Sequence[str | Path], split: str = "train", *, val_fraction: float = 0.2,
                 split_seed: int = 0, val_routes: list[str] | None = None, augment: bool = False,
                 in_memory: bool | None = None, ram_budget_mb: float = 4096.0, cache_shards: int = 4) -> None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(SPLITS)}")
        self.roots = [Path(r) for r in ([root] if isinstance(root, (str, Path)) else root)]
        if not self.roots:
            raise ValueError("no data directory given")
        self.root = self.roots[0]
        self.manifests = [read_manifest(r) for r in self.roots]
        self.manifest = self.manifests[0]
        self.sensors = self.manifest["identity"]["sensors"]
        for r, m in zip(self.roots[1:], self.manifests[1:]):
            if m["identity"]["sensors"] != self.sensors:
                raise DataDirError(f"{r} was collected with other sensors than {self.root}; aggregated data sets must share them")
        routes = sorted({rid for m in self.manifests for rid in m["routes"]})
        if val_routes is not None:
            unknown = sorted(set(val_routes) - set(routes))
            if unknown:
                raise ValueError(f"val_routes {unknown} are not in {self.root}; its routes: {', '.join(routes)}")
            self.train_routes, self.val_routes = sorted(set(routes) - set(val_routes)), sorted(set(val_routes))
        else:
            self.train_routes, self.val_routes = split_routes(routes, val_fraction, split_seed)
        chosen = {"train": self.train_routes, "val": self.val_routes, "all": routes}[split]
        if not chosen:
            raise DataDirError(f"{self.root} has {len(routes)} route(s) ({', '.join(routes)}): no {split} split; a route-disjoint "
                               "split needs at least 2 routes (collect more, or use split='all' / val_fraction=0)")
        self.split = split
        self.routes = sorted(chosen)
        self.shards = [{**s, "root": r, "path": r / s["file"]} for r, m in zip(self.roots, self.manifests)
                       for s in m["shards"] if s["route_id"] in set(chosen) and s["frames"] > 0]
        for r in self.roots:
            missing = [s["file"] for s in self.shards if s["root"] == r and not s["path"].is_file()]
            if missing:
                raise DataDirError(f"{r} lacks {len(missing)} shard(s) listed in its manifest, e.g. {missing[0]}; "
                                   "rerun the collect command to restore them")
        counts = np.array([s["frames"] for s in self.shards], np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)])
        self.augment = augment
        self.frame_bytes = frame_nbytes(self.sensors)
        self.in_memory = bool(len(self) * self.frame_bytes <= ram_budget_mb * 2**20) if in_memory is None else in_memory
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.cache_shards = max(1, cache_shards)
        self._all: dict[str, np.ndarray] | None = None
        if self.in_memory:
            parts = [self._read(i) for i in range(len(self.shards))]
            self._all = {k: np.concatenate([p[k] for p in parts]) for k in FRAME_KEYS} if parts else {}

    @property
    def data_hash(self) -> str:
        """The data set's identity: the manifest's ``data_hash`` for one directory, a hash of all
        of them (in order) for an aggregate."""
        if len(self.manifests) == 1:
            return self.manifest["data_hash"]
        return config_hash([m["data_hash"] for m in self.manifests])

    def __len__(self) -> int:
        return int(self._starts[-1])

    @property
    def disk_bytes(self) -> int:
        """Compressed size of this split's shards."""
        return int(sum(s["bytes"] for s in self.shards))

    def shard_ranges(self) -> list[range]:
        """Sample indices of each shard (for shard-aware samplers)."""
        return [range(int(a), int(b)) for a, b in zip(self._starts[:-1], self._starts[1:])]

    def pullaway_mask(self) -> np.ndarray:
        """Bool (len,): the frames where the expert pulls away from standstill (:func:`is_pullaway`)."""
        if self._all is not None:
            return np.asarray(is_pullaway(self._all["speed"], self._all["waypoints"]), bool)
        parts = [is_pullaway(a["speed"], a["waypoints"]) for a in (self._read(i) for i in range(len(self.shards)))]
        return np.concatenate(parts).astype(bool) if parts else np.zeros(0, bool)

    def _read(self, i: int) -> dict[str, np.ndarray]:
        s = self.shards[i]
        arrays, meta = read_shard(s["path"], self.sensors)
        if meta["frames"] != s["frames"] or meta["route_id"] != s["route_id"]:
            raise DataDirError(f"shard {s['path']} holds {meta['frames']} frames of {meta['route_id']}, but the "
                               f"manifest lists {s['frames']} of {s['route_id']}; rerun the collect command")
        return arrays

    def _shard(self, i: int) -> dict[str, np.ndarray]:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        arrays = self._read(i)
        self._cache[i] = arrays
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return arrays

    def raw(self, index: int) -> dict[str, np.ndarray]:
        """The stored arrays of one frame."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frames")
        index %= len(self)
        if self._all is not None:
            return {k: v[index] for k, v in self._all.items()}
        i = int(np.searchsorted(self._starts, index, side="right") - 1)
        return {k: v[index - self._starts[i]] for k, v in self._shard(i).items()}

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        sample = to_sample(self.raw(index))
        if self.augment:
            sample["rgb"] = photometric(sample["rgb"])
        return sample

    def __repr__(self) -> str:
        where = str(self.root) if len(self.roots) == 1 else [str(r) for r in self.roots]
        return (f"DrivingDataset({where!r}, split={self.split!r}, frames={len(self)}, routes={len(self.routes)}, "
                f"in_memory={self.in_memory}, disk={self.disk_bytes / 2**20:.1f} MiB)")


class ShardGroupedSampler(Sampler[int]):
    """A seeded shuffle that visits the shards in random groups of ``group`` and shuffles the frames
    within each group: with ``group`` at least the dataset's shard cache, every shard is decompressed
    once per epoch. ``group=None`` shuffles all frames together (for in-memory data).
    ``repeats`` (ints >= 1, one per frame) visits frame i ``repeats[i]`` times per epoch
    (oversampling, e.g. the pull-away frames). Call :meth:`set_epoch` before each epoch for a new,
    reproducible order."""

    def __init__(self, dataset: DrivingDataset, seed: int = 0, group: int | None = None,
                 repeats: np.ndarray | None = None) -> None:
        self.ranges = dataset.shard_ranges()
        self.seed = seed
        self.group = group or max(1, len(self.ranges))
        self.epoch = 0
        n = sum(len(r) for r in self.ranges)
        if repeats is not None:
            repeats = np.asarray(repeats, np.int64)
            if repeats.shape != (n,) or (repeats < 1).any():
                raise ValueError(f"repeats must hold one integer >= 1 per frame ({n}), got shape {repeats.shape}")
        self.repeats = repeats

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return int(self.repeats.sum()) if self.repeats is not None else sum(len(r) for r in self.ranges)

    def __iter__(self) -> Iterator[int]:
        rng = np.random.default_rng([self.seed, self.epoch])
        order = rng.permutation(len(self.ranges))
        for g in range(0, len(order), self.group):
            idx = np.concatenate([np.arange(self.ranges[i].start, self.ranges[i].stop) for i in order[g : g + self.group]])
            if self.repeats is not None:
                idx = np.repeat(idx, self.repeats[idx])
            yield from (int(i) for i in rng.permutation(idx))
