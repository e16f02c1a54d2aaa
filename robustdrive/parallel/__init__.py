"""Generic parallel machinery (DESIGN §1, §8): executors that run groups of picklable tasks serially,
in spawned local processes or on Ray, behind one interface, with stated failure semantics (a
crashing task or worker fails only the unfinished tasks of its group). bench runs episode groups on
them and training its data-collection shards; this part imports nothing of robustdrive but config."""

from __future__ import annotations

from robustdrive.parallel.executors import (
    EXECUTORS,
    Each,
    Executor,
    Group,
    GroupFn,
    ProcessExecutor,
    Progress,
    RayExecutor,
    SerialExecutor,
    Task,
    WorkerInitError,
    default_workers,
    make_executor,
)

__all__ = ["EXECUTORS", "Each", "Executor", "Group", "GroupFn", "ProcessExecutor", "Progress", "RayExecutor", "SerialExecutor",
           "Task", "WorkerInitError", "default_workers", "make_executor"]
