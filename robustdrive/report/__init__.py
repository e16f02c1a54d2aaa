"""Reports: tables, figures and the paper comparison, rendered as Markdown, self-contained HTML and
LaTeX from one or more run directories (it reads files only).

``write_report(run_dirs, out, scenes=...)`` is the entry point; the route maps and example frames
need the towns and the simulator, which :func:`robustdrive.pipelines.report.write_report` (what
``robustdrive report`` calls) passes in as :class:`~robustdrive.report.scenes.Scenes`.
"""

from __future__ import annotations

from robustdrive.report.build import ReportFiles, write_report
from robustdrive.report.data import load_runs, summary_table
from robustdrive.report.scenes import ExampleFramesUnavailable, Scenes, TownMap

__all__ = ["ExampleFramesUnavailable", "ReportFiles", "Scenes", "TownMap", "load_runs", "summary_table", "write_report"]
