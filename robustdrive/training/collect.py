"""Data collection: drive the privileged expert through a suite and store labelled frames.

The expert drives with steering-noise bursts (recovery data: the car drifts off and comes back),
while its labels stay clean. With a ``driver`` (a zoo model) the learner drives instead and the
expert only labels: its plan from the learner's own states is the waypoint target (DAgger, Ross et
al. 2011, with beta = 0), so the data covers the states the learner's mistakes lead to.

Every sensor is rendered; every ``every``-th policy frame is kept. One ``.npz`` shard per (route,
repetition) holds the observations of DESIGN §3 and the labels of
:data:`~robustdrive.training.shards.FRAME_KEYS`; ``manifest.json`` lists the shards.

Routes are cycled in suite order, then repetitions with new seeds, until ``frames`` frames are
kept. A shard is a pure function of (suite, route, repetition, seed, config) and of how many frames
it may hold, and a shorter shard is a prefix of a longer one, so the data set is the same for any
executor or worker count, and rerunning resumes: finished shards are skipped, and a larger
``frames`` extends the set. Shards are collected in parallel by :mod:`robustdrive.parallel`'s
executors (one episode per task, written by the worker itself).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from robustdrive.bench.episode import worker_policy
from robustdrive.bench.rollout import Rollout
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.config import config_hash, strict_json
from robustdrive.models.contract import N_WAYPOINTS, WAYPOINT_DT_S
from robustdrive.models.zoo import file_sha256
from robustdrive.parallel import Each, Executor, make_executor
from robustdrive.sim.env import BOX_CLASSES
from robustdrive.sim.geometry import ego_to_world, world_to_ego, yaw_world_to_ego
from robustdrive.sim.sensors import SensorConfig
from robustdrive.training.shards import (
    FORMAT,
    FRAME_KEYS,
    MANIFEST,
    MAX_BOXES,
    NO_STOP_LINE,
    SHARD_DIR,
    DataDirError,
    empty_arrays,
    read_manifest,
    read_meta,
    read_shard,
    shard_name,
    write_npz,
)

try:
    import fcntl
except ImportError:  # Windows: no advisory locks
    fcntl = None



class CollectConfigMismatch(ValueError):
    """The output directory holds data collected with another config."""


class CollectLockedError(RuntimeError):
    """Another collection is writing the same output directory."""


@contextmanager
def _locked(root: Path) -> Iterator[None]:
    """Hold an exclusive lock on the output directory; clear temp files a killed run left."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".collect.lock", "a") as fh:
        if fcntl is not None:
            try:
                fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise CollectLockedError(f"{root} is being written by another collection; wait for it or choose another --out") from None
        for stale in (root / SHARD_DIR).glob(".*.tmp"):
            stale.unlink(missing_ok=True)
        yield


@dataclass(frozen=True)
class CollectConfig:
    """What to collect. Everything but ``frames`` decides the content of each shard."""

    suite: str = "train"  # route suite
    frames: int = 10_000  # total frames to keep (a rerun with more extends the data set)
    seed: int = 0  # base seed; each (route, repetition) derives its own traffic seed
    noise: float = 0.2  # amplitude of the expert's steering-noise bursts, steer units [0, 1]
    every: int = 2  # keep every n-th policy frame (policy 10 Hz -> data 5 Hz)
    shard_frames: int | None = None  # most frames kept per (route, repetition); None: the whole episode
    sensors: dict[str, Any] = field(default_factory=dict)  # SensorConfig overrides
    traffic: dict[str, Any] | None = None  # TrafficConfig overrides; None: the suite's traffic
    driver: str | None = None  # zoo model (or .safetensors path) that drives, labelled by the expert (DAgger); None: the expert

    def __post_init__(self) -> None:
        from robustdrive.sim.routes import load_suite

        load_suite(self.suite)
        if self.driver is not None:
            driver_weights(self.driver)
        for name in ("frames", "every"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.shard_frames is not None and (not isinstance(self.shard_frames, int) or self.shard_frames < 1):
            raise ValueError(f"shard_frames must be a positive integer or None, got {self.shard_frames!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not 0.0 <= self.noise <= 1.0:
            raise ValueError(f"noise must be in [0, 1], got {self.noise!r}")
        SensorConfig.from_dict({**SensorConfig().to_dict(), **self.sensors})

    @property
    def sensor_dict(self) -> dict[str, Any]:
        """The full sensor config the shards are rendered with."""
        return SensorConfig.from_dict({**SensorConfig().to_dict(), **self.sensors}).to_dict()

    def identity(self) -> dict[str, Any]:
        """The fields that decide shard contents (all but ``frames``), with the sensors expanded and
        the driver's weights checksum (a retrained driver collects new data)."""
        d = dataclasses.asdict(self)
        del d["frames"]
        d["sensors"] = self.sensor_dict
        d["format"] = FORMAT
        if self.driver is None:
            del d["driver"]
        else:
            d["driver_sha256"] = file_sha256(driver_weights(self.driver))
        return d


def driver_weights(driver: str) -> Path:
    """The weights file of a zoo model or ``.safetensors`` path; ValueError naming the zoo when
    there is no such model, or when it is the (privileged) expert."""
    from robustdrive.models.zoo import checkpoint_paths, zoo_dir

    if driver == "expert":
        raise ValueError("driver 'expert' is the default (leave driver out); a driver is a learned zoo model")
    path = Path(driver) if driver.endswith(".safetensors") else checkpoint_paths(driver)[0]
    if not path.is_file():
        shipped = sorted(p.stem for p in zoo_dir().glob("*.safetensors"))
        raise ValueError(f"unknown driver {driver!r}; zoo models: {', '.join(shipped)} (or a .safetensors path)")
    return path


@dataclass
class Collection:
    """What a collection run produced."""

    root: Path
    manifest: dict[str, Any]
    collected_frames: int  # frames rendered in this run (0 when everything was on disk)
    wall_s: float  # wall time of this run
    failed: list[EpisodeResult]  # episodes that crashed (not in the data set)

    @property
    def frames(self) -> int:
        return int(self.manifest["frames"])

    @property
    def frames_per_s(self) -> float:
        return self.collected_frames / self.wall_s if self.wall_s > 0 else 0.0


# ---------------------------------------------------------------------- one shard (runs in a worker)
def _boxes(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``MAX_BOXES`` nearest box rows, zero-padded, and their mask."""
    order = np.argsort(np.hypot(rows[:, 1], rows[:, 2]), kind="stable")[:MAX_BOXES]
    boxes = np.zeros((MAX_BOXES, 7), np.float32)
    boxes[: len(order)] = rows[order]
    mask = np.zeros(MAX_BOXES, np.bool_)
    mask[: len(order)] = True
    return boxes, mask


def _frame(obs: dict[str, Any], info: dict[str, Any]) -> dict[str, np.ndarray]:
    """The observation and privileged labels of one frame (the future-based labels come later)."""
    p = info["privileged"]
    boxes, mask = _boxes(p["boxes"])
    stop_x = p["stop_line_x"]
    return {
        "rgb": np.array(obs["rgb"], np.uint8),
        "lidar_bev": np.array(obs["lidar_bev"], np.float16),
        "speed": np.array(obs["speed"], np.float32),
        "target_point": np.array(obs["target_point"], np.float32),
        "command": np.array(obs["command"], np.int8),
        "prev_control": np.array(obs["prev_control"], np.float32),
        "expert_waypoints": np.array(p["expert_waypoints"], np.float32),
        "seg_front": np.array(p["seg_front"], np.uint8),
        "seg_bev": np.array(p["seg_bev"], np.uint8),
        "depth_front": np.array(p["depth_front"], np.float16),
        "light_state": np.array(p["light_state"], np.int8),
        "stop_line_x": np.array(stop_x if np.isfinite(stop_x) else NO_STOP_LINE, np.float32),
        "stop_sign": np.array(p["stop_sign"], np.bool_),
        "boxes": boxes,
        "boxes_mask": mask,
    }


def future_labels(poses: np.ndarray, k: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Waypoints (T, 2) and headings (T + 1,) of frame ``k`` from the world poses ``(x, y, heading)``
    of every policy frame: the ego's actual positions ``step, 2 step, ...`` frames later in the ego
    frame of ``k``, and the headings at ``k`` and after relative to the heading at ``k``."""
    x, y, h = poses[k]
    future = poses[k + step : k + step * N_WAYPOINTS + 1 : step]
    waypoints = world_to_ego(future[:, :2], np.array([x, y]), h).astype(np.float32)
    headings = (np.asarray(yaw_world_to_ego(poses[k : k + step * N_WAYPOINTS + 1 : step, 2], h)) + 0.0).astype(np.float32)
    return waypoints, headings


BOX_MATCH_M = 0.05  # a box row is the NPC vehicle whose world position is this close, m
MAX_STEP_M = 10.0  # a vehicle that moves farther between two waypoint times (20 m/s) was relocated: no label, m
STANDING_MPS = 0.3  # a kept frame slower than this is standing (a DAgger round's driver that stands a lot visits other states), m/s


def box_futures(boxes: np.ndarray, mask: np.ndarray, pose: np.ndarray, fleet: list[np.ndarray], k: int, step: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """The future of every vehicle box of frame ``k`` (LAV's labels: it learns its planner from the
    trajectories of all the vehicles it sees): positions (MAX_BOXES, T, 2) ``step, 2 step, ...``
    policy frames later in the ego frame of ``k`` (the ego's ``pose`` then), and a validity mask
    (MAX_BOXES, T). ``fleet[i]`` holds the world positions (N_i, 2) of the NPC vehicles at policy
    frame i, indexed by vehicle (the traffic keeps its indices). A box is matched to the vehicle
    at its position; pedestrians, obstacles, padding, times past the episode and relocated
    vehicles (a jump over ``MAX_STEP_M``) are invalid."""
    futures = np.zeros((MAX_BOXES, N_WAYPOINTS, 2), np.float32)
    valid = np.zeros((MAX_BOXES, N_WAYPOINTS), np.bool_)
    rows = np.where(mask & (boxes[:, 0] == BOX_CLASSES["vehicle"]))[0]
    if not len(rows) or not len(fleet[k]):
        return futures, valid
    world = ego_to_world(boxes[rows, 1:3].astype(np.float64), pose[:2], pose[2])
    dist = np.linalg.norm(fleet[k][None] - world[:, None], axis=-1)
    for row, j, d in zip(rows, dist.argmin(1), dist.min(1)):
        if d > BOX_MATCH_M:
            continue
        prev = fleet[k][j]
        for t in range(N_WAYPOINTS):
            i = k + step * (t + 1)
            if i >= len(fleet) or j >= len(fleet[i]) or np.hypot(*(fleet[i][j] - prev)) > MAX_STEP_M:
                break
            prev = fleet[i][j]
            futures[row, t] = world_to_ego(prev[None], pose[:2], pose[2])[0]
            valid[row, t] = True
    return futures, valid


def shard_env_config(suite: str, route_id: str, sensors: dict[str, Any], traffic: dict[str, Any] | None, noise: float) -> dict[str, Any]:
    """The env config a shard is driven with (the expert's steering noise ``noise``, 0 when a
    learner drives); a replay of the shard (robustdrive.training.rails) drives the same."""
    return {"suite": suite, "route": route_id, "render_sensors": True, "sensors": sensors, "traffic": traffic,
            "expert": {"steer_noise": noise}}


def drive_shard(spec: EpisodeSpec) -> tuple[dict[str, np.ndarray], bool]:
    """Drive one (route, repetition) with the noisy expert, or with the driver ``spec.model``, and
    label its frames.

    ``spec.params``: ``cap`` (most frames to keep), ``every``, ``noise``, ``sensors``, ``traffic``.
    Returns the stacked arrays and whether the episode ran to its end (False: stopped at ``cap``).
    Frames whose 2 s future the episode end cuts off are dropped. A driver's frames take the
    expert's plan (waypoints and route headings) as their waypoint and heading labels: the
    learner's own future is not what it should have done.
    """
    from robustdrive.sim.env import TownEnv

    p = spec.params
    learner = spec.model != "expert"
    env = TownEnv(config=shard_env_config(spec.suite, spec.route_id, p["sensors"], p["traffic"], float(p["noise"]) if not learner else 0.0))
    rollout = Rollout(worker_policy(spec.model), 1)
    slot = rollout.start(0, env, spec.rng_seed)
    hold = env.config["physics_hz"] // env.config["policy_hz"]
    step = round(WAYPOINT_DT_S * env.config["policy_hz"])
    cap, every = int(p["cap"]), int(p["every"])
    last_needed = (cap - 1) * every + step * N_WAYPOINTS
    poses: list[tuple[float, float, float]] = []
    fleet: list[np.ndarray] = []  # NPC vehicle world positions per policy frame (box_futures)
    kept: dict[int, dict[str, np.ndarray]] = {}
    complete = False
    for k in count():
        obs, info = slot.obs, slot.info
        poses.append(info["privileged"]["ego_pose"])
        fleet.append(env.world.traffic.vehicles.xy.copy())
        if k % every == 0 and len(kept) < cap:
            kept[k] = _frame(obs, info)
            if learner:
                kept[k]["waypoints"] = kept[k]["expert_waypoints"].copy()
                kept[k]["headings"] = np.array(info["privileged"]["expert_headings"], np.float32)
        if k >= last_needed:
            break
        rollout.step()
        if slot.error is not None:
            raise RuntimeError(f"the collection episode crashed:\n{slot.error}")
        if slot.done:
            complete = True
            if slot.info["frame"] == (k + 1) * hold:  # not when the episode ended inside a control hold (off the grid)
                poses.append(slot.info["privileged"]["ego_pose"])
                fleet.append(env.world.traffic.vehicles.xy.copy())
            break
    pose_arr = np.array(poses, np.float64)
    frames = []
    for k, fr in kept.items():
        if k + step * N_WAYPOINTS < len(pose_arr):
            if not learner:
                fr["waypoints"], fr["headings"] = future_labels(pose_arr, k, step)
            fr["box_futures"], fr["box_futures_mask"] = box_futures(fr["boxes"], fr["boxes_mask"], pose_arr[k], fleet, k, step)
            frames.append(fr)
    if not frames:
        return empty_arrays(env.sensor_cfg.to_dict()), complete
    return {key: np.stack([fr[key] for fr in frames]) for key in FRAME_KEYS}, complete


def collect_shard(spec: EpisodeSpec) -> EpisodeResult:
    """Executor task: drive one shard and write it (atomically) under ``spec.params["out"]``."""
    t0 = time.perf_counter()
    arrays, complete = drive_shard(spec)
    n = len(arrays["speed"])
    path = Path(spec.params["out"]) / SHARD_DIR / shard_name(spec.route_id, spec.repetition)
    write_npz(path, arrays, _meta(spec, n, complete))
    wall = time.perf_counter() - t0
    return EpisodeResult(spec, "ok", None, {"frames": n, "complete": complete}, timings={"wall_s": wall, "frames_per_s": n / wall})


def _meta(spec: EpisodeSpec, frames: int, complete: bool) -> dict[str, Any]:
    return {"format": FORMAT, "route_id": spec.route_id, "repetition": spec.repetition, "episode_seed": spec.rng_seed,
            "frames": frames, "complete": complete, "config_hash": spec.config_hash}


# ---------------------------------------------------------------------- the run (parent process)
def _keys(route_ids: list[str]) -> Iterator[tuple[str, int]]:
    """(route, repetition) in collection order: every route, then the next repetition."""
    for rep in count():
        for rid in route_ids:
            yield rid, rep


def _usable(meta: dict[str, Any] | None, need: int, shard_frames: int | None) -> bool:
    """Whether a shard on disk holds all the frames the collection wants from it."""
    return meta is not None and (meta["complete"] or meta["frames"] >= min(need, shard_frames or need))


def _plan(route_ids: list[str], known: dict[tuple[str, int], dict[str, Any]], target: int, shard_frames: int | None
          ) -> tuple[list[tuple[tuple[str, int], int]], int | None, int]:
    """Walk the collection order over the shards on disk.

    Returns the (key, frames to use) taken so far, the position of the first shard that must be
    (re)collected (None when ``target`` is reached) and the frames still needed there.
    """
    taken: list[tuple[tuple[str, int], int]] = []
    total = 0
    for i, key in enumerate(_keys(route_ids)):
        need = target - total
        if need <= 0:
            return taken, None, 0
        meta = known.get(key)
        if not _usable(meta, need, shard_frames):
            return taken, i, need
        use = min(meta["frames"], need)
        if use:
            taken.append((key, use))
        total += use
        if key[0] == route_ids[-1] and total == 0:
            raise RuntimeError(f"a whole cycle of the suite's routes gave no labelled frame: every episode crashed "
                               f"or ended within {WAYPOINT_DT_S * N_WAYPOINTS} s")
    raise AssertionError("unreachable")


def _mismatch(old: dict[str, Any], new: dict[str, Any], where: Path) -> CollectConfigMismatch:
    keys = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    return CollectConfigMismatch(f"{where} holds data collected with another config (differing: {', '.join(keys) or 'format'}); "
                                 "choose another --out or remove it")


def _scan(root: Path, chash: str, identity: dict[str, Any]) -> tuple[dict[tuple[str, int], dict[str, Any]], dict[str, Any] | None]:
    """Meta records of the shards on disk and the manifest of an earlier run, refusing another config."""
    manifest = None
    if (root / MANIFEST).exists():
        manifest = read_manifest(root)
        if manifest.get("config_hash") != chash:
            raise _mismatch(manifest.get("identity", {}), identity, root)
    known = {}
    for path in sorted((root / SHARD_DIR).glob("*.npz")):
        meta = read_meta(path)
        if meta.get("config_hash") != chash:
            raise CollectConfigMismatch(f"shard {path} was collected with another config (hash {meta.get('config_hash')}, "
                                        f"this run {chash}); choose another --out or remove it")
        known[(meta["route_id"], int(meta["repetition"]))] = meta
    return known, manifest


def collect(cfg: CollectConfig, out: str | Path, *, executor: str = "process", workers: int | None = None,
            address: str | None = None, progress: bool = True, command: str | None = None) -> Collection:
    """Collect ``cfg.frames`` frames into ``out`` (see the module docstring); returns the run's summary.

    Rerunning resumes; a directory of another config raises :class:`CollectConfigMismatch`.
    An episode that crashes is left out of the data set and reported in ``Collection.failed``.
    """
    from robustdrive.sim.routes import load_suite

    t0 = time.perf_counter()
    root = Path(out)
    route_ids = [r.id for r in load_suite(cfg.suite).routes]
    identity = cfg.identity()
    chash = config_hash(identity)
    pool = make_executor(executor, workers=workers, address=address)
    with _locked(root):
        return _collect(cfg, root, route_ids, identity, chash, pool, progress, command, t0)


def _collect(cfg: CollectConfig, root: Path, route_ids: list[str], identity: dict[str, Any], chash: str, pool: Executor,
             progress: bool, command: str | None, t0: float) -> Collection:
    parallel = getattr(pool, "workers", None) or 1
    known, previous = _scan(root, chash, identity)
    params = {"out": str(root.resolve()), "every": cfg.every, "noise": cfg.noise, "sensors": cfg.sensor_dict, "traffic": cfg.traffic}
    failed: list[EpisodeResult] = []
    skip: set[tuple[str, int]] = set()  # crashed in this run: passed over
    collected = 0
    with tqdm(total=cfg.frames, disable=not progress, unit="frame", desc="collect") as bar:
        while True:
            taken, first, need = _plan(route_ids, {**known, **{k: {"frames": 0, "complete": True} for k in skip}}, cfg.frames, cfg.shard_frames)
            bar.n = sum(n for _k, n in taken)
            bar.refresh()
            if first is None:
                break
            rates = [m["frames"] for m in known.values() if m["frames"] and (m["complete"] or m["frames"] == cfg.shard_frames)]
            estimate = float(np.mean(rates)) if rates else cfg.shard_frames
            n_wave = max(parallel, math.ceil(need / estimate)) if estimate else parallel
            cap = min(need, cfg.shard_frames or need)
            wave = []
            for i, key in enumerate(_keys(route_ids)):
                if i < first:
                    continue
                if len(wave) == n_wave:
                    break
                if key not in skip and not _usable(known.get(key), need, cfg.shard_frames):
                    wave.append(EpisodeSpec(cfg.driver or "expert", "clean", cfg.suite, key[0], key[1], cfg.seed, chash, {**params, "cap": cap}))
            for result in pool.map_unordered(Each(collect_shard), [(spec,) for spec in wave]):
                key = (result.spec.route_id, result.spec.repetition)
                if result.ok:
                    known[key] = read_meta(root / SHARD_DIR / shard_name(*key))
                    collected += known[key]["frames"]
                    bar.n = min(cfg.frames, bar.n + known[key]["frames"])  # a wave can be the whole run: count shards as they land
                    bar.refresh()
                else:
                    failed.append(result)
                    skip.add(key)
                    bar.write(f"failed: {result.episode_id}: {result.error.strip().splitlines()[-1]}")
    manifest = _write_manifest(root, cfg, identity, chash, taken, known, previous, command, time.perf_counter() - t0, collected, failed)
    return Collection(root, manifest, collected, time.perf_counter() - t0, failed)


def _truncate(path: Path, frames: int, sensors: dict[str, Any]) -> None:
    """Cut a shard to its first ``frames`` frames (the same bytes a collection capped there writes)."""
    arrays, meta = read_shard(path, sensors)
    write_npz(path, {k: v[:frames] for k, v in arrays.items()}, {**meta, "frames": frames, "complete": False})


def _shard_speeds(path: Path) -> np.ndarray:
    """The ego speeds of a shard's frames, m/s (only that member of the archive is read)."""
    with np.load(path) as z:
        return z["speed"]


def _write_manifest(root: Path, cfg: CollectConfig, identity: dict[str, Any], chash: str,
                    taken: list[tuple[tuple[str, int], int]], known: dict[tuple[str, int], dict[str, Any]],
                    previous: dict[str, Any] | None, command: str | None, wall_s: float, collected: int,
                    failed: list[EpisodeResult]) -> dict[str, Any]:
    """Write ``manifest.json`` (atomically); an unchanged data set keeps its manifest file as it is.
    The timing stats add up over the runs that collected the shards."""
    shards = []
    for key, use in taken:
        path = root / SHARD_DIR / shard_name(*key)
        if use < known[key]["frames"]:
            _truncate(path, use, cfg.sensor_dict)
        meta = read_meta(path)
        shards.append({"file": f"{SHARD_DIR}/{path.name}", "route_id": key[0], "repetition": key[1],
                       "episode_seed": meta["episode_seed"], "frames": use, "complete": meta["complete"],
                       "bytes": path.stat().st_size, "sha256": file_sha256(path)})
    if previous is not None and previous["shards"] == shards and not collected and not failed:
        return previous
    total = sum(s["frames"] for s in shards)
    nbytes = sum(s["bytes"] for s in shards)
    speed = np.concatenate([_shard_speeds(root / s["file"]) for s in shards]) if shards else np.zeros(0)
    before = previous["stats"] if previous else {"wall_s": 0.0, "frames_collected": 0}
    wall_s += before["wall_s"]
    collected += before["frames_collected"]
    manifest = {
        "format": FORMAT,
        "config": dataclasses.asdict(cfg),
        "identity": identity,
        "config_hash": chash,
        "seed": cfg.seed,
        "frames": total,
        "routes": sorted({s["route_id"] for s in shards}),
        "shards": shards,
        "data_hash": config_hash({"config_hash": chash, "shards": [[s["file"], s["frames"], s["sha256"]] for s in shards]}),
        "command": command or f"robustdrive.training.collect({cfg!r}, out={str(root)!r})",
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "stats": {"wall_s": round(wall_s, 3), "frames_collected": collected,
                  "frames_per_s": round(collected / wall_s, 2) if wall_s > 0 else 0.0,
                  "bytes": nbytes, "bytes_per_10k_frames": round(nbytes / total * 10_000) if total else 0,
                  **({"standing_share": round(float((speed < STANDING_MPS).mean()), 4), "mean_speed_mps": round(float(speed.mean()), 3)}
                     if len(speed) else {})},
        "failed": [{"episode": r.episode_id, "error": r.error.strip().splitlines()[-1] if r.error else ""} for r in failed],
    }
    tmp = root / f".{MANIFEST}.tmp"
    tmp.write_text(strict_json(manifest, indent=1, sort_keys=True) + "\n")
    tmp.replace(root / MANIFEST)
    return manifest


def check_shards(root: str | Path) -> dict[str, Any]:
    """Read and verify every shard of a data set against its manifest (sha256 and contract);
    DataDirError on the first problem. Returns the manifest."""
    root = Path(root)
    manifest = read_manifest(root)
    for s in manifest["shards"]:
        path = root / s["file"]
        read_shard(path, manifest["identity"]["sensors"])
        if file_sha256(path) != s["sha256"]:
            raise DataDirError(f"shard {path} does not match its manifest checksum; rerun the collect command")
    return manifest
