"""The executors moved to :mod:`robustdrive.parallel` (DESIGN §1: generic machinery shared by bench
and training); this module keeps the names importable where code still imports them from here
(robustdrive.training.collect)."""

from __future__ import annotations

from robustdrive.parallel import Each, Executor, make_executor

__all__ = ["Each", "Executor", "make_executor"]
