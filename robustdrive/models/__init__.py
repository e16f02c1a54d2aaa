"""Driving policies (one family a file), their registry and controllers."""

from __future__ import annotations

from robustdrive.models import expert_policy  # noqa: F401  (registers "expert")
from robustdrive.models._registry import create_model, is_model, list_models, load_model, register_model

__all__ = ["create_model", "is_model", "list_models", "load_model", "register_model"]
