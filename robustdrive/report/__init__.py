"""Reports (DESIGN §9): tables, figures and the paper comparison, rendered as Markdown,
self-contained HTML and LaTeX from one or more run directories.

``write_report(run_dirs, out)`` is the entry point (``robustdrive report`` calls it);
``example_frames(model, route, attacks)`` makes the clean/attacked frame figure on its own.
"""

from __future__ import annotations

from robustdrive.report.build import ReportFiles, write_report
from robustdrive.report.data import load_runs, summary_table
from robustdrive.report.frames import ExampleFramesUnavailable, example_frames

__all__ = ["ExampleFramesUnavailable", "ReportFiles", "example_frames", "load_runs", "summary_table", "write_report"]
