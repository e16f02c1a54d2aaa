"""Driving policies (one family a file), their registry, controllers and the model zoo.

``list_models()`` names every registered model; ``create_model(name, preset="cpu"|"paper", **cfg)``
builds one with fresh weights; ``load_model(name)`` loads the trained zoo entry (eval mode);
:mod:`robustdrive.models.zoo` is the public API of the zoo's cards and checkpoint files.
The learned families (``pcsg*``, ``transfuser``, ``transfuser_plus``, ``interfuser``,
``latefusion``) import torch when first used; ``expert`` does not.
"""

from __future__ import annotations

from robustdrive.models import expert_policy  # noqa: F401  (registers "expert")
from robustdrive.models._registry import create_model, is_model, list_models, load_model, register_model, require_model

__all__ = ["create_model", "is_model", "list_models", "load_model", "register_model", "require_model"]
