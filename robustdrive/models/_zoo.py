"""The model zoo on disk: ``<zoo>/<name>.safetensors`` (weights) + ``<zoo>/<name>.json`` (model card).

The zoo is found by :func:`robustdrive.config.artifact_dirs` (``$ROBUSTDRIVE_HOME/models``, the
installed package's ``robustdrive/zoo``, the checkout's top-level ``models/``; first match per model;
``$ROBUSTDRIVE_ZOO`` alone when set), or is the directory a caller names. A card records what
rebuilds the architecture (name, preset, sensors, full config), the parameter
count, the SHA-256 of the weights file, and whatever the trainer adds (data, epochs, losses).
Loading checks the file against the card and the model, and names the file in every error.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from robustdrive.config import ZOO_ENV as ZOO_ENV  # re-exported: $ROBUSTDRIVE_ZOO is the whole zoo
from robustdrive.config import artifact_dir, atomic_write, find_artifact, strict_json

CARD_FORMAT = 1  # version of the model-card layout
# Drive variants: a model that drives another's checkpoint with another control law (interfuser_pid)
# or inference (pcsg_sampled samples its latents, pcsg_quantized rounds its camera). It has no files of its own; it is not trained,
# and its card (closed-loop record included) is the owner's.
SHARED_WEIGHTS = {"interfuser_pid": "interfuser", "pcsg_sampled": "pcsg", "pcsg_quantized": "pcsg"}


class MissingCheckpointError(FileNotFoundError, ValueError):
    """A registered learned model has no trained checkpoint in the zoo yet."""


def zoo_dir(directory: str | Path | None = None) -> Path:
    """``directory``, else the first zoo of :func:`~robustdrive.config.artifact_dirs` (where a
    trained model is saved: the user directory when one is set)."""
    return Path(directory) if directory is not None else artifact_dir("models")


def weights_owner(name: str) -> str:
    """The model whose checkpoint ``name`` drives: itself, or the owner of a drive variant."""
    return SHARED_WEIGHTS.get(name, name)


def require_own_checkpoint(name: str, action: str) -> None:
    """Raise a ValueError naming the owner when ``name`` is a drive variant: ``action`` (train,
    save, record into its card) needs a checkpoint of its own."""
    if name in SHARED_WEIGHTS:
        raise ValueError(f"cannot {action} {name}: it drives the {SHARED_WEIGHTS[name]} checkpoint and has none of its own "
                         f"(train {SHARED_WEIGHTS[name]})")


def checkpoint_paths(name: str, directory: str | Path | None = None) -> tuple[Path, Path]:
    """(weights, card) paths of ``name`` in ``directory``, else in the first zoo that has its card
    (a drive variant's are its owner's)."""
    owner = weights_owner(name)
    d = Path(directory) if directory is not None else find_artifact("models", f"{owner}.json").parent
    return d / f"{owner}.safetensors", d / f"{owner}.json"


def file_sha256(path: Path) -> str:
    """SHA-256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(model: Any, directory: str | Path | None = None, card: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write the weights and the model card of ``model`` (a DrivingPolicy) into the zoo; ``card``
    adds fields (e.g. ``{"training": {...}}``). Files are replaced atomically."""
    from safetensors.torch import save_file

    require_own_checkpoint(model.name, "save")
    weights, card_path = checkpoint_paths(model.name, directory)
    weights.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    atomic_write(weights, lambda tmp: save_file(tensors, str(tmp), metadata={"name": model.name, "format": str(CARD_FORMAT)}))
    write_card(card_path, {"format": CARD_FORMAT, **model.describe(), "weights": weights.name, "sha256": file_sha256(weights), **(card or {})})
    return weights, card_path


def write_card(card_path: Path, card: dict[str, Any]) -> None:
    """Write a model card (atomically: a reader never sees half a card)."""
    atomic_write(card_path, lambda tmp: tmp.write_text(strict_json(card, indent=2, sort_keys=True) + "\n"))


def read_card(name: str, directory: str | Path | None = None) -> dict[str, Any] | None:
    """The model card of ``name``, or None when the zoo has no checkpoint for it."""
    weights, card_path = checkpoint_paths(name, directory)
    if not card_path.exists():
        if weights.exists():
            raise ValueError(f"checkpoint {weights} has no model card {card_path}")
        return None
    try:
        card = json.loads(card_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"corrupt model card {card_path}: {exc}") from None
    for key in ("preset", "sensors", "config"):
        if key not in card:
            raise ValueError(f"model card {card_path} lacks {key!r}")
    if not weights.exists():
        raise ValueError(f"model card {card_path} has no weights file {weights}")
    return card


def model_identity(card: dict[str, Any]) -> dict[str, str]:
    """What a learned model drives by, for run headers: the SHA-256 of its weights and the hash of
    the build its card records (preset, sensors, config). Both count: the same weights under a
    changed controller threshold drive differently, and must not resume the old runs."""
    from robustdrive.config import config_hash

    return {"weights_sha256": card["sha256"], "config_hash": config_hash({k: card[k] for k in ("preset", "sensors", "config")})}


def load_weights(model: Any, weights: Path, card: dict[str, Any] | None = None) -> None:
    """Load ``weights`` into ``model``; a corrupt file or one whose keys or shapes differ from the
    model's raises a ValueError naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if card and card.get("sha256") and card["sha256"] != file_sha256(weights):
        raise ValueError(f"corrupt checkpoint {weights}: its SHA-256 differs from the model card's")
    try:
        state = load_file(str(weights))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"corrupt checkpoint {weights}: {exc}") from None
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in expected.items() if k in state and state[k].shape != v.shape]
    if missing or unexpected or shapes:
        parts = [f"missing {missing[:5]}" if missing else "", f"unexpected {unexpected[:5]}" if unexpected else "",
                 f"shape mismatch {shapes[:5]}" if shapes else ""]
        raise ValueError(f"checkpoint {weights} does not match model {getattr(model, 'name', '?')!r}: " + "; ".join(p for p in parts if p))
    model.load_state_dict(state, strict=True)
