"""Closed-loop benchmark harness: episode specs and results, executors, result store, run loop."""

from __future__ import annotations

from robustdrive.bench.episode import run_episode, run_group
from robustdrive.bench.executors import (
    EXECUTORS,
    Each,
    Executor,
    ProcessExecutor,
    Progress,
    RayExecutor,
    SerialExecutor,
    WorkerInitError,
    default_workers,
    make_executor,
)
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
    "EXECUTORS",
    "Each",
    "EpisodeResult",
    "EpisodeSpec",
    "Executor",
    "FramePlan",
    "ProcessExecutor",
    "Progress",
    "RayExecutor",
    "ResultStore",
    "Rollout",
    "RunConfigMismatch",
    "RunContents",
    "SerialExecutor",
    "StoreCorruptError",
    "StoreLockedError",
    "WorkerInitError",
    "canonical_json",
    "config_hash",
    "default_workers",
    "make_executor",
    "pack_groups",
    "plan_frame",
    "read_run",
    "run_episode",
    "run_group",
    "run_specs",
]
