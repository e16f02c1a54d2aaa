"""The model zoo's public API (RobustBench-style): which models there are, loading one with its
trained weights, and its card and checkpoint files, found by the artifact lookup of
:mod:`robustdrive.config` (``$ROBUSTDRIVE_HOME/models``, the installed package, the checkout's
top-level ``models/``). Other layers use these names; ``models._zoo`` and ``models._registry``
behind them are private to :mod:`robustdrive.models`.

    >>> from robustdrive.models import zoo
    >>> zoo.list_models("pcsg*")                       # registered names
    >>> policy = zoo.load_model("pcsg")                # eval mode, zoo weights
    >>> zoo.read_card("pcsg")["sha256"]                # its card (None when untrained)
    >>> zoo.checkpoint_paths("interfuser_pid")         # a drive variant's files are its owner's
"""

from __future__ import annotations

from robustdrive.models._registry import FAMILY_MODELS, is_checkpoint_path, is_model, list_models, load_model
from robustdrive.models._zoo import (
    CARD_FORMAT,
    SHARED_WEIGHTS,
    MissingCheckpointError,
    checkpoint_paths,
    file_sha256,
    model_identity,
    read_card,
    require_own_checkpoint,
    save_checkpoint,
    weights_owner,
    write_card,
    zoo_dir,
)

__all__ = ["CARD_FORMAT", "SHARED_WEIGHTS", "MissingCheckpointError", "checkpoint_paths", "file_sha256", "is_checkpoint_path",
           "is_model", "learned_models", "list_models", "load_model", "model_identity", "read_card", "require_own_checkpoint",
           "save_checkpoint", "weights_owner", "write_card", "zoo_dir"]


def learned_models() -> list[str]:
    """The models the learned families register (every name but ``expert``), family by family."""
    return [name for names in FAMILY_MODELS.values() for name in names]
