"""``robustdrive report`` and ``robustdrive leaderboard``: reports and robustness cards from run directories."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from robustdrive import __version__
from robustdrive.cli.common import EXIT_OK, UsageError, run_dirs_in, run_dirs_of, writable_dir, writable_file, write_file

if TYPE_CHECKING:
    from robustdrive.report.data import Run


def cmd_report(args: argparse.Namespace) -> int:
    run_dirs = run_dirs_of(args.runs)
    out = Path(args.out) if args.out else (Path(args.runs[0]) / "report")
    writable_dir(out, f"--out {out}")
    files = write_report_files(run_dirs, out, title=args.title, frames=not args.no_frames, notes=args.note)
    for note in files.notes:
        print(f"note: {note}")
    print(f"wrote {files.markdown}, {files.html}, {files.latex} and {len(files.figures)} figures from {len(run_dirs)} runs")
    return EXIT_OK


def cmd_leaderboard(args: argparse.Namespace) -> int:
    """Robustness cards from run directories (written to ``--cards``) and card files, ranked."""
    from robustdrive.report.cards import CardError, leaderboard, read_card, robustness_cards, write_cards
    from robustdrive.report.data import load_runs

    cards, run_dirs = [], []
    try:
        for p in map(Path, args.inputs):
            found = run_dirs_in(p)
            files = [p] if p.is_file() else sorted(p.glob("*.json")) if p.is_dir() and not found else []
            if not found and not files:
                raise UsageError(f"{p} is neither a run directory, a directory of runs, a robustness card nor a directory of cards")
            run_dirs += found
            cards += [read_card(f) for f in files]
    except CardError as exc:
        raise UsageError(str(exc)) from None
    if args.cards:
        writable_dir(Path(args.cards), f"--cards {args.cards}")
    if args.out:
        writable_file(args.out, "--out")
    if run_dirs:
        try:
            made = robustness_cards(load_runs(run_dirs), __version__)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        cards += made
        if args.cards:
            print(f"wrote {len(write_cards(made, Path(args.cards)))} robustness cards into {args.cards}", file=sys.stderr)
    if not cards:
        raise UsageError("no attacked model with its clean run beside it in the inputs: nothing to rank")
    text = leaderboard(cards, command=shlex.join(["robustdrive", "leaderboard", *args.inputs]) + (f" --cards {shlex.quote(args.cards)}" if args.cards else ""))
    if args.out:
        write_file(args.out, text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return EXIT_OK


def _read_runs(paths: list[str]) -> list[Run]:
    """The run directories at ``paths`` as report.data.Run objects; a UsageError naming a path that
    is not one or whose episodes cannot be read."""
    from robustdrive.bench.store import StoreCorruptError, read_run
    from robustdrive.report.data import Run

    runs = []
    for d in map(Path, paths):
        if not (d / "episodes.jsonl").is_file():
            raise UsageError(f"{d} is not a run directory (no episodes.jsonl)")
        try:
            c = read_run(d)
        except StoreCorruptError as exc:
            raise UsageError(str(exc)) from None
        runs.append(Run(d, c.config, c.config_hash, c.results))
    return runs


def _describe(tag: str, run: Run, cpus: list[str] | None = None) -> str:
    """One line naming a run: its directory, model, attack, weights and (given) SIMD levels."""
    c = run.config
    weights = str(c.get("weights_sha256") or "no weights")[:12]
    return f"  {tag}  {run.path}  {c.get('model')}, {c.get('attack')}, weights {weights}" + (f", {', '.join(cpus)}" if cpus else "")


DIGITS = {"DS": 2, "RC": 2, "IS": 3}


def cmd_compare(args: argparse.Namespace) -> int:
    """Run B minus run A, paired over their common episodes, with the report's bootstrap intervals;
    with ``--against C D``, (B - A) - (D - C): whether one change costs more than another."""
    from robustdrive.report.claims import MIN_PAIRS
    from robustdrive.report.data import pair_runs, paired_verdict

    if args.against:
        return _contrast(_read_runs([args.a, args.b, *args.against]))
    runs = _read_runs([args.a, args.b])
    try:
        pair = pair_runs(*runs)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(f"B - A over {pair.pairs} paired episodes of suite {runs[0].config.get('suite')} (same route, repetition and seeds):")
    for tag, run, cpus in zip("AB", runs, pair.cpus, strict=True):
        print(_describe(tag, run, cpus))
    print(f"{'':4}{'A':>9}{'B':>9}{'B - A':>10}  {'95% CI':<20}")
    for m, (mean, lo, hi) in pair.diffs.items():
        d = DIGITS[m]
        a, b = pair.means[m]
        print(f"{m:4}{a:9.{d}f}{b:9.{d}f}{mean:+10.{d}f}  {f'[{lo:+.{d}f}, {hi:+.{d}f}]':<20}{paired_verdict(pair.pairs, lo, hi, MIN_PAIRS)}")
    if pair.identical:
        print(f"{pair.identical} of {pair.pairs} pairs drove identically (same frames, events and scores)"
              + (": B reproduces A" if pair.identical == pair.pairs else ""))
    if not pair.same_level and pair.identical < pair.pairs:
        print("note: A and B ran at different SIMD levels; float32 outputs differ at ~1e-7 across them and a closed-loop "
              "route amplifies that into another drive, so part of the difference is the machines'")
    return EXIT_OK


def _contrast(runs: list[Run]) -> int:
    """(B - A) - (D - C) of four runs, paired, printed as :func:`cmd_compare` prints B - A."""
    from robustdrive.report.claims import MIN_PAIRS
    from robustdrive.report.data import contrast_runs, paired_verdict

    try:
        con = contrast_runs(*runs)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(f"(B - A) - (D - C) over {con.pairs} episodes all four runs finished on suite {runs[0].config.get('suite')} "
          "(same route, repetition and seeds):")
    for tag, run in zip("ABCD", runs, strict=True):
        print(_describe(tag, run))
    print(f"{'':4}{'B - A':>9}{'D - C':>9}{'(B-A)-(D-C)':>13}  {'95% CI':<20}")
    for m, (mean, lo, hi) in con.diffs.items():
        d = DIGITS[m]
        first, second = con.effects[m]
        print(f"{m:4}{first:+9.{d}f}{second:+9.{d}f}{mean:+13.{d}f}  {f'[{lo:+.{d}f}, {hi:+.{d}f}]':<20}{paired_verdict(con.pairs, lo, hi, MIN_PAIRS)}")
    return EXIT_OK


def write_report_files(run_dirs: list[Path], out: Path, title: str | None = None, frames: bool = True,
                  notes: list[str] | None = None):
    from robustdrive.pipelines.report import write_report

    try:
        return write_report(run_dirs, out, title=title, command=" ".join(["robustdrive", *map(shlex.quote, sys.argv[1:])]),
                            frames=frames, notes=notes)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The report commands."""
    s = sub.add_parser("report", help="write report.md, report.html, tables.tex and figures from run directories")
    s.add_argument("runs", nargs="+", help="run directories, or directories of runs (a bench grid)")
    s.add_argument("--out", default=None, help="report directory (default <first run>/report)")
    s.add_argument("--title", default=None, help="report title")
    s.add_argument("--no-frames", action="store_true", help="no example-frame figure (it loads a model and drives the simulator)")
    s.add_argument("--note", action="append", default=None, help="a line for the report's notes (e.g. the command that made the runs); repeatable")
    s.set_defaults(fn=cmd_report)

    s = sub.add_parser("compare", help="run B minus run A (two checkpoints, attacks or machines on one suite), DS/RC/IS "
                                       "paired over their common episodes with 95%% bootstrap intervals")
    s.add_argument("a", help="run directory A (the reference)")
    s.add_argument("b", help="run directory B")
    s.add_argument("--against", nargs=2, metavar=("C", "D"), default=None,
                   help="two more run directories: print (B - A) - (D - C), e.g. A, B one model clean and attacked "
                        "and C, D another's, paired over the episodes all four finished")
    s.set_defaults(fn=cmd_compare)

    s = sub.add_parser("leaderboard", help="robustness cards (one JSON per model, threat model and suite) and their ranked table")
    s.add_argument("inputs", nargs="+", help="run directories, directories of runs, robustness cards or directories of cards")
    s.add_argument("--cards", default=None, help="write the cards made from run directories into this directory")
    s.add_argument("--out", default=None, help="write the Markdown table here (default: print it)")
    s.set_defaults(fn=cmd_leaderboard)
