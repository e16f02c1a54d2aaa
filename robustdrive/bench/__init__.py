"""Closed-loop benchmark harness: episode specs and results, result store, run loop (on the
executors of :mod:`robustdrive.parallel`)."""

from __future__ import annotations

from robustdrive.bench.episode import run_episode, run_group
from robustdrive.bench.rollout import FramePlan, Rollout, plan_frame
from robustdrive.bench.runner import pack_groups, run_specs
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import (
    ResultStore,
    RunConfigMismatch,
    RunContents,
    StoreCorruptError,
    StoreLockedError,
    read_run,
)
from robustdrive.config import canonical_json, config_hash

__all__ = [
    "EpisodeResult",
    "EpisodeSpec",
    "FramePlan",
    "ResultStore",
    "Rollout",
    "RunConfigMismatch",
    "RunContents",
    "StoreCorruptError",
    "StoreLockedError",
    "canonical_json",
    "config_hash",
    "pack_groups",
    "plan_frame",
    "read_run",
    "run_episode",
    "run_group",
    "run_specs",
]
