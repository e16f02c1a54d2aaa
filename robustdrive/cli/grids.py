"""``robustdrive bench --grid NAME``: a named grid run (or its status) and its report."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from robustdrive.bench import grids
from robustdrive.cli.common import EXIT_FAILED_EPISODES, EXIT_OK, UsageError, add_executor_flags, executor_args, non_negative_int, positive_int, writable_dir
from robustdrive.cli.reports import write_report_files
from robustdrive.pipelines.grids import run_grid


def cmd_bench(args: argparse.Namespace) -> int:
    from robustdrive.bench.store import StoreLockedError

    out = Path(args.out or Path("runs") / args.grid)
    models = [m.strip() for m in args.models.split(",")] if args.models else None
    attacks = [a.strip() for a in args.attacks.split(",")] if args.attacks else None
    tables = [t.strip() for t in args.tables.split(",")] if args.tables else None
    if args.status:
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out} is not a directory")
        return _print_grid_status(args, out, models, attacks, tables)
    writable_dir(out, f"--out {out}")
    try:
        res = run_grid(args.grid, out, reps=args.reps, seed=args.seed, max_routes=args.max_routes, suite=args.suite,
                       models=models, attacks=attacks, tables=tables, **executor_args(args),
                       train_missing=not args.no_train, data=args.data, progress=not args.quiet)
    except (ValueError, ImportError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from None
    for cell, why in res.skipped:
        print(f"skipped {cell.table} {cell.model} {cell.attack_name}: {why}", file=sys.stderr)
    if res.runs and not args.no_report:
        notes = [f"grid {args.grid}: {len(res.cells)} cells, {args.reps} repetition(s)"
                 + (f", tables {args.tables}" if args.tables else "")
                 + (f", models {args.models}" if args.models else "") + (f", attacks {args.attacks}" if args.attacks else "")
                 + (f", the first {args.max_routes} routes of each suite" if args.max_routes else ", every route")
                 + (f", every cell on suite {args.suite}" if args.suite else "")]
        notes += [f"not run: {c.table} {c.model} {c.attack_name} ({why})" for c, why in res.skipped]
        files = write_report_files(res.run_dirs, out / "report", title=f"robustdrive bench --grid {args.grid}", notes=notes)
        print(f"report: {files.markdown}, {files.html}, {files.latex}")
    print(f"{len(res.runs)} runs in {out}; {res.failed} failed episodes, {len(res.skipped)} cells skipped")
    return EXIT_FAILED_EPISODES if res.failed else EXIT_OK


def _print_grid_status(args: argparse.Namespace, out: Path, models: list[str] | None, attacks: list[str] | None,
                       tables: list[str] | None) -> int:
    try:
        status = grids.grid_status(args.grid, out, reps=args.reps, seed=args.seed, max_routes=args.max_routes,
                                   suite=args.suite, models=models, attacks=attacks, tables=tables)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    every = grids.GRIDS[args.grid]()
    for st in status:
        c = st.cell
        where = st.note if st.run_dir is None else f"{st.run_dir}" + (f" ({st.note})" if st.note else "")
        print(f"{c.table:<7} {c.model:<18} {grids.cell_selector(c, every):<22} {c.suite:<6} "
              f"{st.done:>4}/{st.planned:<4} {where}")
    done, planned = sum(st.done for st in status), sum(st.planned for st in status)
    complete = sum(st.done == st.planned for st in status)
    elsewhere = sum(st.done < st.planned <= st.done_elsewhere for st in status)
    print(f"{complete} of {len(status)} cells complete"
          + (f" ({elsewhere} more under another numeric profile)" if elsewhere else "")
          + f"; {done} of {planned} episodes in {out} ({args.reps} repetition(s))")
    return EXIT_OK


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The grid command."""
    s = sub.add_parser("bench", help="run a named grid (paper, curve, attacks, ablation, eot) and write its report")
    s.add_argument("--grid", required=True, help="paper, curve, attacks, ablation or eot")
    s.add_argument("--reps", type=positive_int, default=grids.REPS, help=f"repetitions per route (default {grids.REPS})")
    s.add_argument("--seed", type=non_negative_int, default=0, help="base seed (default 0)")
    s.add_argument("--max-routes", type=positive_int, default=None, help="only the first N routes of each suite")
    s.add_argument("--suite", default=None, help="run every cell on this suite instead of the grid's")
    s.add_argument("--models", default=None, help="comma-separated subset of the grid's models")
    s.add_argument("--attacks", default=None, help="comma-separated subset of the grid's attacks: names (clean for the clean cells), or name:param=value "
                   "for one variant, e.g. fgsm:loss=authors_ref (--status lists each cell's)")
    s.add_argument("--tables", default=None, help="comma-separated subset of the grid's tables, e.g. T4 (with the cells it shares)")
    s.add_argument("--no-train", action="store_true", help="skip models without a checkpoint instead of training them")
    s.add_argument("--data", default="data/train", help="training data for missing checkpoints (default data/train)")
    add_executor_flags(s)
    s.add_argument("--no-report", action="store_true", help="do not write <out>/report")
    s.add_argument("--status", action="store_true", help="print each cell's finished episodes in --out and exit (runs nothing)")
    s.add_argument("--out", default=None, help="grid directory (default runs/<grid>); rerunning resumes")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_bench)
