"""The configuration leaf (DESIGN §1): canonical JSON and the config hash every record and run
directory is named by. It imports nothing of robustdrive, so every layer may use it."""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
from pathlib import PurePath
from typing import Any

import numpy as np


def json_default(obj: Any) -> Any:
    """Map the non-JSON types that configs and results commonly hold onto JSON ones."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable: {obj!r}")


def canonical_json(obj: Any) -> str:
    """Canonical JSON text of ``obj``: sorted keys, compact separators, finite floats only.

    Dataclasses are expanded with :func:`dataclasses.asdict`; enums, numpy scalars/arrays, paths and
    sets are mapped to their JSON equivalents. NaN or infinity raise ``ValueError``: they have no
    canonical JSON form, and a config that contains one is almost certainly a bug.
    """
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True, default=json_default
    )


def config_hash(obj: Any) -> str:
    """First 12 hex digits of the sha256 of :func:`canonical_json` of ``obj``.

    Stable across processes, machines and Python sessions (no ``hash()``), so it can name a run
    directory and decide whether a rerun may resume it.
    """
    return hashlib.sha256(canonical_json(obj).encode("ascii")).hexdigest()[:12]


def to_jsonable(obj: Any) -> Any:
    """A plain JSON value equal to ``obj`` after a JSON round trip (non-finite floats are kept)."""
    return json.loads(json.dumps(obj, default=json_default))


def strict_json(obj: Any, **dumps_kwargs: Any) -> str:
    """JSON text of ``obj`` that every JSON parser reads: NaN and infinities are written as null
    (Python's ``json`` writes a bare ``NaN``, which is not JSON), other types as
    :func:`json_default` maps them. The one writer of model cards, run and result files."""
    return json.dumps(_finite(to_jsonable(obj)), allow_nan=False, **dumps_kwargs)


def _finite(value: Any) -> Any:
    """``value`` (plain JSON types) with every non-finite float replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    return value
