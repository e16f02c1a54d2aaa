"""The on-disk format of a collected data set: one ``.npz`` shard per (route, repetition) plus a
``manifest.json`` (DESIGN §3 observations and the training labels).

Per-frame arrays are stacked along a leading frame axis; :data:`FRAME_KEYS` is the contract the
models code against. Each shard also holds ``meta``, a JSON string (route, repetition, seed,
frame count, whether the episode ran to its end, the collection config hash), so a resumed
collection can tell a finished shard from one that needs more frames. Shards are written as
deterministic zip files (fixed member order and timestamps), so the same collection gives
byte-identical files and a stable ``sha256``.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from robustdrive.models.contract import MAX_BOXES

NO_STOP_LINE = 1000.0  # stop_line_x when no light governs the ego's lane, m
MANIFEST = "manifest.json"
SHARD_DIR = "shards"
FORMAT = 2  # 2: + box_futures, box_futures_mask (the future of every vehicle box, for LAV)

# key -> (dtype, per-frame shape); "H", "W" are the camera size, "Hb", "Wb" the BEV size.
FRAME_KEYS: dict[str, tuple[np.dtype, tuple[int | str, ...]]] = {
    "rgb": (np.dtype(np.uint8), ("H", "W", 3)),
    "lidar_bev": (np.dtype(np.float16), (2, "Hb", "Wb")),
    "speed": (np.dtype(np.float32), ()),
    "target_point": (np.dtype(np.float32), (2,)),
    "command": (np.dtype(np.int8), ()),
    "prev_control": (np.dtype(np.float32), (3,)),
    "waypoints": (np.dtype(np.float32), (4, 2)),
    "expert_waypoints": (np.dtype(np.float32), (4, 2)),
    "seg_front": (np.dtype(np.uint8), ("H", "W")),
    "seg_bev": (np.dtype(np.uint8), ("Hb", "Wb")),
    "depth_front": (np.dtype(np.float16), ("H", "W")),
    "light_state": (np.dtype(np.int8), ()),
    "stop_line_x": (np.dtype(np.float32), ()),
    "stop_sign": (np.dtype(np.bool_), ()),
    "headings": (np.dtype(np.float32), (5,)),
    "boxes": (np.dtype(np.float32), (MAX_BOXES, 7)),
    "boxes_mask": (np.dtype(np.bool_), (MAX_BOXES,)),
    "box_futures": (np.dtype(np.float32), (MAX_BOXES, 4, 2)),
    "box_futures_mask": (np.dtype(np.bool_), (MAX_BOXES, 4)),
}


class DataDirError(ValueError):
    """A data directory is missing, incomplete or corrupt."""


def frame_shapes(sensors: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Per-frame shape of every key for a sensor config (``SensorConfig.to_dict()``)."""
    dims = {"H": int(sensors["camera_height_px"]), "W": int(sensors["camera_width_px"]),
            "Hb": int(sensors["bev_height_px"]), "Wb": int(sensors["bev_width_px"])}
    return {k: tuple(dims[d] if isinstance(d, str) else d for d in shape) for k, (_dt, shape) in FRAME_KEYS.items()}


def empty_arrays(sensors: dict[str, Any]) -> dict[str, np.ndarray]:
    """Zero-frame arrays of every key (the shard of an episode too short to label)."""
    shapes = frame_shapes(sensors)
    return {k: np.zeros((0, *shapes[k]), FRAME_KEYS[k][0]) for k in FRAME_KEYS}


def shard_name(route_id: str, repetition: int) -> str:
    return f"{route_id}_rep{repetition}.npz"


def write_npz(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write a compressed shard atomically (temp file, fsync, ``os.replace``), byte-deterministic."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    members = {**{k: np.ascontiguousarray(v) for k, v in arrays.items()}, "meta": np.array(json.dumps(meta, sort_keys=True))}
    try:
        with open(tmp, "wb") as fh:
            with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_DEFLATED) as zf:
                for key in sorted(members):
                    info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    info.compress_type = zipfile.ZIP_DEFLATED
                    with zf.open(info, "w", force_zip64=True) as member:
                        np.lib.format.write_array(member, members[key], allow_pickle=False)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_meta(path: Path) -> dict[str, Any]:
    """The ``meta`` record of a shard (reads only that member); DataDirError if unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise DataDirError(f"shard {path} is unreadable ({type(exc).__name__}: {exc}); delete it to collect it again") from None


def read_shard(path: Path, sensors: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """All arrays and the meta record of a shard, checked against :data:`FRAME_KEYS` (and the
    sensor sizes when given); DataDirError naming the file if anything is off."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in FRAME_KEYS if k in z.files}
            meta = json.loads(str(z["meta"]))
    except FileNotFoundError:
        raise DataDirError(f"shard {path} is missing; rerun the collect command to restore it") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise DataDirError(f"shard {path} is corrupt ({type(exc).__name__}: {exc}); delete it and rerun the collect command") from None
    missing = sorted(set(FRAME_KEYS) - set(arrays))
    if missing:
        raise DataDirError(f"shard {path} lacks the keys {missing}")
    n = int(meta.get("frames", -1))
    shapes = frame_shapes(sensors) if sensors else None
    for k, a in arrays.items():
        want_shape = (n, *shapes[k]) if shapes else (n, *a.shape[1:])
        if a.dtype != FRAME_KEYS[k][0] or a.shape != want_shape:
            raise DataDirError(f"shard {path}: {k} is {a.dtype}{list(a.shape)}, expected {FRAME_KEYS[k][0]}{list(want_shape)}")
    return arrays, meta


def read_manifest(root: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a data directory; DataDirError saying what is wrong and how to fix it."""
    root = Path(root)
    if not root.is_dir():
        raise DataDirError(f"data directory {root} does not exist; create it with `robustdrive collect --out {root}`")
    path = root / MANIFEST
    if not path.is_file():
        raise DataDirError(f"{root} has no {MANIFEST}: not a collected data set, or its collection did not finish; "
                           f"(re)run `robustdrive collect --out {root}`")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataDirError(f"{path} is not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or not isinstance(manifest.get("shards"), list):
        raise DataDirError(f"{path} is not a robustdrive data manifest (format {FORMAT})")
    return manifest
