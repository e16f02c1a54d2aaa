"""A report with everything drawn: :func:`robustdrive.report.write_report` given the simulator's
scenes (route maps on the towns, example frames)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from robustdrive.pipelines.scenes import SimScenes
from robustdrive.report import ReportFiles
from robustdrive.report import write_report as _write_report


def write_report(run_dirs: list[Path], out: Path, **kwargs: Any) -> ReportFiles:
    """:func:`robustdrive.report.write_report` with :class:`SimScenes`; same arguments."""
    return _write_report(run_dirs, out, scenes=SimScenes(), **kwargs)
