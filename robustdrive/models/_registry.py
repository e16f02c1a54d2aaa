"""Model registry, timm-style: ``@register_model`` factories, ``list_models``, ``create_model`` and
``load_model`` (the zoo entry, ready to drive).

The learned families register when their module is imported; the registry knows their names up
front (:data:`FAMILY_MODELS`) and imports a family on first use, so listing models or driving the
expert does not import torch.
"""

from __future__ import annotations

import fnmatch
import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

_MODELS: dict[str, Callable[..., Any]] = {}

FAMILY_MODELS: dict[str, tuple[str, ...]] = {
    "robustdrive.models.pcsg": ("pcsg", "pcsg_no_csg", "pcsg_no_penalty", "pcsg_lambda1_0.3", "pcsg_lambda1_0.7",
                                "pcsg_lambda2_0.03", "pcsg_lambda2_0.07", "pcsg_lambda3_0.3", "pcsg_lambda3_0.7", "pcsg_sampled",
                                "pcsg_quantized"),
    "robustdrive.models.transfuser": ("transfuser", "transfuser_plus"),
    "robustdrive.models.interfuser": ("interfuser", "interfuser_pid"),
    "robustdrive.models.latefusion": ("latefusion",),
    "robustdrive.models.lav": ("lav",),
    "robustdrive.models.wor": ("wor",),
}  # module -> the model names it registers
_MODULE_OF = {name: module for module, names in FAMILY_MODELS.items() for name in names}


def register_model(fn: Callable[..., Any] | None = None, *, name: str | None = None) -> Any:
    """Register a model factory under ``name`` (default: its function name); usable as
    ``@register_model``, ``@register_model(name="x")`` or ``register_model(fn, name="x")``."""

    def add(f: Callable[..., Any]) -> Callable[..., Any]:
        key = name or f.__name__
        if key in _MODELS:
            raise ValueError(f"model {key!r} is registered twice")
        _MODELS[key] = f
        return f

    return add(fn) if fn is not None else add


def list_models(filter: str = "") -> list[str]:
    """Registered model names, optionally filtered by an fnmatch pattern (``"pcsg*"``)."""
    names = sorted(set(_MODELS) | set(_MODULE_OF))
    return [n for n in names if fnmatch.fnmatch(n, filter)] if filter else names


def is_model(name: str) -> bool:
    """A registered name, or the path of a ``.safetensors`` checkpoint (its card beside it)."""
    return _registered(name) or is_checkpoint_path(name)


def _registered(name: str) -> bool:
    return name in _MODELS or name in _MODULE_OF


def is_checkpoint_path(name: str) -> bool:
    return str(name).endswith(".safetensors")


def require_model(name: str, paths: bool = True) -> None:
    """Raise a ValueError naming the valid models unless ``name`` is registered, or with ``paths``
    a checkpoint's path (:func:`is_model`; training needs a registered name)."""
    if _registered(name) or (paths and is_checkpoint_path(name)):
        return
    raise ValueError(f"unknown model {name!r}; valid models: {', '.join(list_models())}" + (" (or a .safetensors path)" if paths else ""))


def _factory(name: str) -> Callable[..., Any]:
    if name not in _MODELS and name in _MODULE_OF:
        importlib.import_module(_MODULE_OF[name])
    if name not in _MODELS:
        raise ValueError(f"unknown model {name!r}; valid models: {', '.join(list_models())}")
    return _MODELS[name]


def create_model(name: str, **cfg: Any) -> Any:
    """Build a model by name with fresh weights: ``preset="cpu"|"paper"``, ``sensors=`` and config
    field overrides; unknown names raise a ValueError listing the registered ones."""
    return _factory(name)(**cfg)


def load_model(name: str, zoo_dir: str | Path | None = None) -> Any:
    """The zoo entry of a model, in eval mode and ready to drive.

    A learned model is rebuilt from its model card and loaded from ``models/<name>.safetensors``
    (a corrupt or mismatched file raises a ValueError naming it); one without a checkpoint raises
    :class:`~robustdrive.models._zoo.MissingCheckpointError` with the command that trains it.
    Models without weights (``expert``) are returned as built. ``name`` may also be the path of a
    ``.safetensors`` checkpoint with its card (``.json``) beside it. A loaded model carries
    ``identity`` (:func:`~robustdrive.models._zoo.model_identity`: its weights checksum, which the
    file was verified against, and its card's build hash; a randomised model adds its ``randomness``).
    """
    from robustdrive.models import _zoo

    if is_checkpoint_path(name):
        path = Path(name)
        if not path.is_file():
            raise ValueError(f"checkpoint {path} does not exist; give a zoo model name ({', '.join(list_models())}) "
                             "or the path of a .safetensors file with its .json card beside it")
        name, zoo_dir = path.stem, path.parent
        card = _zoo.read_card(name, zoo_dir)
        if card is None:
            raise ValueError(f"checkpoint {path} has no model card {path.with_suffix('.json')}")
        factory = _factory(str(card.get("name", name)))
    else:
        factory = _factory(name)
        card = _zoo.read_card(name, zoo_dir)
    weights, card_path = _zoo.checkpoint_paths(name, zoo_dir)
    if card is None:
        model = None if name in _MODULE_OF else factory()
        if model is None or (hasattr(model, "state_dict") and model.state_dict()):
            raise _zoo.MissingCheckpointError(f"model {name!r} has no trained checkpoint yet ({weights} is missing); "
                                              f"train it with: robustdrive train --model {name} --data DIR")
        return model
    try:
        model = factory(preset=card["preset"], sensors=card["sensors"], **card["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"model card {card_path} does not describe a buildable {name!r}: {exc}") from None
    _zoo.load_weights(model, weights, card)
    identity = _zoo.model_identity(card)
    randomness = getattr(model, "randomness", None)  # a randomised model says so in its run headers (the report reads it)
    model.identity = identity if randomness is None else {**identity, "randomness": randomness}
    return model.eval()
