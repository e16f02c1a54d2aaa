"""Model registry, timm-style: ``@register_model`` factories, ``list_models``, ``create_model`` and
``load_model`` (the zoo entry, ready to drive)."""

from __future__ import annotations

import fnmatch
from collections.abc import Callable
from typing import Any

_MODELS: dict[str, Callable[..., Any]] = {}


def register_model(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Register a model factory under its function name."""
    if fn.__name__ in _MODELS:
        raise ValueError(f"model {fn.__name__!r} is registered twice")
    _MODELS[fn.__name__] = fn
    return fn


def list_models(filter: str = "") -> list[str]:
    """Registered model names, optionally filtered by an fnmatch pattern (``"pcsg*"``)."""
    names = sorted(_MODELS)
    return [n for n in names if fnmatch.fnmatch(n, filter)] if filter else names


def is_model(name: str) -> bool:
    return name in _MODELS


def create_model(name: str, **cfg: Any) -> Any:
    """Build a model by name; unknown names raise a ValueError listing the registered ones."""
    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; valid models: {', '.join(list_models())}")
    return _MODELS[name](**cfg)


def load_model(name: str) -> Any:
    """The zoo entry of a model, in eval mode and ready to drive."""
    return create_model(name)
