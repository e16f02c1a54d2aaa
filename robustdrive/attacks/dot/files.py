"""Sticker files: the JSON record :meth:`Dot.save <robustdrive.attacks.dot.attack.Dot.save>` writes
(format :data:`FORMAT`), where the zoo models' stickers are kept (:func:`sticker_path`, through the
artifact lookup of :mod:`robustdrive.config`) and whether one still matches its model's weights."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from robustdrive.attacks.dot.fit import FIT_PRESETS
from robustdrive.config import HOME_ENV, find_artifact, shipped_dirs

FORMAT = 1  # layout of the sticker JSON
# the committed stickers of the zoo models: the installed package's robustdrive/dots, else the checkout's attacks/dots
DOTS_DIR = next(iter(shipped_dirs("dots")), Path(__file__).resolve().parents[3] / "attacks" / "dots")


def read_sticker_json(path: str | Path) -> dict[str, Any]:
    """The record :meth:`Dot.save` wrote; ValueError naming the file if it is not one."""
    path = Path(path)
    try:
        rec = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"dot sticker {path} does not exist") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"dot sticker {path} is not valid JSON ({exc})") from None
    if not isinstance(rec, dict) or rec.get("attack") != "dot" or not all(k in rec for k in ("n_dots", "preset", "optimize_beta", "sticker")):
        raise ValueError(f"{path} is not a dot sticker (Dot.save writes one)")
    return rec


def model_info(model_name: str, policy: Any = None) -> dict[str, Any]:
    """What a sticker records of the zoo model it was fitted to: name, weights' sha256, preset, parameters."""
    from robustdrive.models import zoo

    card = zoo.read_card(model_name) or {}
    return {"name": model_name, "sha256": card.get("sha256"), "preset": card.get("preset"),
            "parameters": card.get("parameters", getattr(policy, "num_parameters", lambda: None)())}


def stale_reason(path: str | Path) -> str | None:
    """Why the sticker at ``path`` no longer matches its model's weights (None when it does, or
    when the model has no card)."""
    rec = read_sticker_json(path)
    model = rec.get("model") or {}
    if not model.get("name"):
        return None
    from robustdrive.models import zoo

    card = zoo.read_card(model["name"])
    if card is None or card.get("sha256") == model.get("sha256"):
        return None
    return (f"{path} was fitted to {model['name']} weights {str(model.get('sha256'))[:12]}, the zoo now holds "
            f"{str(card.get('sha256'))[:12]}")


class StaleStickerError(ValueError):
    """A zoo model's sticker was fitted to other weights than the checkpoint the lookup finds now:
    ``reason`` says which, ``refit`` is the command that fits one for them."""

    def __init__(self, message: str, reason: str, refit: str):
        super().__init__(message)
        self.reason, self.refit = reason, refit


def stale_error(path: str | Path, model_name: str, fit: str) -> StaleStickerError | None:
    """The :class:`StaleStickerError` of the sticker at ``path`` (``model_name``'s, recipe ``fit``),
    naming the refit under the same ``--home``; None while it matches the model's weights."""
    reason = stale_reason(path)
    if reason is None:
        return None
    home = os.environ.get(HOME_ENV)
    refit = f"robustdrive{f' --home {home}' if home else ''} dots fit --model {model_name} --fit {fit}"
    return StaleStickerError(f"{reason}: a Dot attack with it would not be fitted to the model it attacks; fit one "
                             f"for these weights with: {refit}", reason, refit)


def sticker_path(model_name: str, dots_dir: str | Path | None = None, fit: str = "robustdrive") -> Path:
    """Where the sticker of zoo model ``model_name`` fitted with recipe ``fit`` (a
    :data:`FIT_PRESETS` key) is kept: ``<dots_dir>/<model>.json`` (``<model>-<fit>.json`` for a
    recipe other than ``robustdrive``), by default the first of
    :func:`~robustdrive.config.artifact_dirs` ``("dots")`` that has it (``$ROBUSTDRIVE_HOME/dots``,
    then the shipped :data:`DOTS_DIR`), else where a fit saves it; a drive variant
    (``interfuser_pid``) has its owner's network, so its owner's sticker."""
    from robustdrive.models.zoo import weights_owner

    if fit not in FIT_PRESETS:
        raise ValueError(f"unknown dot fit recipe {fit!r}; valid recipes: {', '.join(FIT_PRESETS)}")
    name = f"{weights_owner(model_name)}{'' if fit == 'robustdrive' else '-' + fit}.json"
    return Path(dots_dir) / name if dots_dir is not None else find_artifact("dots", name)
