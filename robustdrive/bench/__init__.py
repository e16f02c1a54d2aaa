"""Closed-loop benchmark harness: episode specs and results, executors, result store, run loop."""

from __future__ import annotations

from robustdrive.bench.episode import run_episode
from robustdrive.bench.executors import (
    EXECUTORS,
    Executor,
    ProcessExecutor,
    RayExecutor,
    SerialExecutor,
    WorkerInitError,
    default_workers,
    make_executor,
)
from robustdrive.bench.runner import run_specs
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec, canonical_json, config_hash
from robustdrive.bench.store import (
    ResultStore,
    RunConfigMismatch,
    RunContents,
    StoreCorruptError,
    StoreLockedError,
    read_run,
)

__all__ = [
    "EXECUTORS",
    "EpisodeResult",
    "EpisodeSpec",
    "Executor",
    "ProcessExecutor",
    "RayExecutor",
    "ResultStore",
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
    "read_run",
    "run_episode",
    "run_specs",
]
