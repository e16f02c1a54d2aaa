"""The configuration leaf (DESIGN §1): canonical JSON and the config hash every record and run
directory is named by, the one way a frozen dataclass config is built from a dict
(:func:`from_dict`) or changed by name (:func:`with_overrides`), and where the shipped artifacts
are found (:func:`artifact_dirs`), and the one atomic file write (:func:`atomic_write`). It imports
nothing of robustdrive, so every layer may use it."""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path, PurePath
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")
HOME_ENV = "ROBUSTDRIVE_HOME"  # a user directory of artifacts: <dir>/models, <dir>/dots (robustdrive --home DIR sets it)
ZOO_ENV = "ROBUSTDRIVE_ZOO"  # a whole zoo in one directory, replacing the lookup of models (isolated zoos, tests)
_PACKAGE = Path(__file__).resolve().parent
# kind -> (the installed package's copy, the source checkout's); the wheel maps the checkout's
# top-level models/ to robustdrive/zoo and attacks/dots/ to robustdrive/dots (pyproject's package-dir)
_SHIPPED = {"models": (_PACKAGE / "zoo", _PACKAGE.parent / "models"), "dots": (_PACKAGE / "dots", _PACKAGE.parent / "attacks" / "dots")}


def artifact_dirs(kind: str) -> list[Path]:
    """Where artifacts of ``kind`` are looked up, first match wins: ``$ROBUSTDRIVE_HOME/<kind>``
    when set, then the installed package's copy, then the source checkout's (``models/`` and
    ``attacks/dots/`` beside ``pyproject.toml``; :func:`shipped_dirs`). ``kind``: ``models``
    (checkpoints and cards) or ``dots`` (Dot stickers).
    ``$ROBUSTDRIVE_ZOO``, when set, is the only place models are looked up."""
    if kind == "models" and os.environ.get(ZOO_ENV):
        shipped_dirs(kind)  # the kind is checked all the same
        return [Path(os.environ[ZOO_ENV])]
    home = os.environ.get(HOME_ENV)
    return ([Path(home) / kind] if home else []) + shipped_dirs(kind)


def shipped_dirs(kind: str) -> list[Path]:
    """The copies of the artifacts of ``kind`` that ship with robustdrive and exist here: the
    installed package's, then the source checkout's (a top-level directory counts only beside the
    checkout's ``pyproject.toml``, so another project's ``models/`` in site-packages is not the zoo)."""
    if kind not in _SHIPPED:
        raise ValueError(f"unknown artifact kind {kind!r}; valid kinds: {', '.join(_SHIPPED)}")
    checkout = _PACKAGE.parent
    return [d for d in _SHIPPED[kind] if d.is_dir()
            and (checkout not in d.parents or _PACKAGE in d.parents or (checkout / "pyproject.toml").is_file())]


def artifact_dir(kind: str) -> Path:
    """Where new artifacts of ``kind`` go (a trained model, a fitted sticker): the first of
    :func:`artifact_dirs` (the user directory when one is set)."""
    dirs = artifact_dirs(kind)
    return dirs[0] if dirs else _SHIPPED[kind][-1]


def atomic_write(path: str | Path, write: Callable[[Path], Any]) -> Path:
    """Write ``path`` with ``write(tmp)`` into a temporary file beside it, then ``os.replace`` it:
    a reader (or a run killed mid-write and restarted) never sees half a file, and a write that
    fails leaves the old file and no temporary one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def find_artifact(kind: str, filename: str) -> Path:
    """``filename`` in the first of :func:`artifact_dirs` that holds it, else in :func:`artifact_dir`."""
    return next((d / filename for d in artifact_dirs(kind) if (d / filename).exists()), artifact_dir(kind) / filename)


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


def with_overrides(cfg: T, overrides: Mapping[str, Any], what: str | None = None) -> T:
    """``cfg`` (a frozen dataclass) with the fields in ``overrides`` replaced, the values coerced
    back from JSON (a list where the field holds a tuple becomes a tuple, a mapping where it holds
    a dataclass overrides that one's fields). An unknown name is a ValueError naming the valid
    fields (``what`` names the config in it; default its class name)."""
    _field_names(type(cfg), overrides, what)
    return dataclasses.replace(cfg, **{k: _coerced(getattr(cfg, k), v) for k, v in overrides.items()})


def from_dict(cls: type[T], data: Mapping[str, Any], what: str | None = None) -> T:
    """An instance of the dataclass ``cls`` from a JSON-like mapping (the inverse of
    :func:`dataclasses.asdict`), values coerced as :func:`with_overrides` does against the field's
    default. An unknown name, or a missing field that has no default, is a ValueError naming the
    valid fields."""
    fields = _field_names(cls, data, what)
    missing = [f.name for f in fields if f.name not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{what or cls.__name__} needs the fields {missing}; valid: {', '.join(f.name for f in fields)}")
    return cls(**{f.name: _coerced(_default(f), data[f.name]) for f in fields if f.name in data})


def _field_names(cls: type, data: Mapping[str, Any], what: str | None) -> tuple[dataclasses.Field, ...]:
    """The init fields of ``cls``; a ValueError naming them when ``data`` has a key that is none of them."""
    fields = tuple(f for f in dataclasses.fields(cls) if f.init)
    unknown = sorted(set(data) - {f.name for f in fields})
    if unknown:
        raise ValueError(f"unknown {what or cls.__name__} fields {unknown}; valid: {', '.join(f.name for f in fields)}")
    return fields


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def _coerced(current: Any, value: Any) -> Any:
    """``value`` (parsed JSON) in the shape of the field's ``current`` value."""
    if dataclasses.is_dataclass(current) and not isinstance(current, type) and isinstance(value, Mapping):
        return with_overrides(current, value)
    if isinstance(current, tuple) and isinstance(value, list):
        return tuple(tuple(x) if isinstance(x, list) else x for x in value)
    return value
