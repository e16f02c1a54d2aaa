"""``robustdrive dots fit|show|compare``: the zoo's Dot stickers."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from robustdrive.attacks.catalog import PRESET_CHOICES
from robustdrive.cli.common import EXIT_OK, Parser, UsageError, non_negative_int, positive_int, run_dirs_of, writable_dir


def cmd_dots(args: argparse.Namespace) -> int:
    """``robustdrive dots fit|show|compare``: fit (and cache) the zoo's Dot stickers; their held-out objectives."""
    from robustdrive.attacks.dot import sticker_path
    from robustdrive.pipelines.dots import format_summary, sticker_for, summary_rows

    if args.dots_command == "compare":
        from robustdrive.pipelines.dots import compare_stickers, format_comparison

        try:
            print(format_comparison(compare_stickers(args.paths, args.data, max_frames=args.frames, seed=args.seed,
                                                     n_random=args.random)))
        except (ValueError, FileNotFoundError) as exc:
            raise UsageError(str(exc)) from None
        return EXIT_OK
    paths = args.paths if args.dots_command == "show" else []
    if args.dots_command == "fit":
        if args.out:
            writable_dir(Path(args.out), f"--out {args.out}")
        for m in args.model:
            t0 = time.perf_counter()
            try:
                path = sticker_for(m, data_dir=args.data, dots_dir=args.out, fit=args.fit, refit=args.refit, fit_stale=True,
                                   max_frames=args.frames, epochs=args.epochs, batch=args.batch, lr=args.lr,
                                   restarts=args.restarts, seed=args.seed, n_random=args.random,
                                   preset=args.preset, n_dots=args.n_dots, eot=args.eot, optimize_beta=args.optimize_beta,
                                   threads=args.threads, start=args.start, progress=not args.quiet)
            except (ValueError, FileNotFoundError) as exc:
                raise UsageError(str(exc)) from None
            print(f"{m}: {path} ({time.perf_counter() - t0:.0f} s)", flush=True)
        paths = [sticker_path(m, args.out, args.fit) for m in args.model]
    try:
        print(format_summary(summary_rows(paths)))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if getattr(args, "runs", None):
        from robustdrive.pipelines.dots import closed_loop_rows, format_closed_loop

        try:
            rows = closed_loop_rows(run_dirs_of(args.runs))
        except (ValueError, FileNotFoundError) as exc:
            raise UsageError(str(exc)) from None
        print()
        print(format_closed_loop(rows) if rows else f"no Dot run in {', '.join(args.runs)}")
    return EXIT_OK


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The sticker commands."""
    s = sub.add_parser("dots", help="fit the zoo's Dot stickers (robustdrive dots fit) or show their held-out objectives")
    dots = s.add_subparsers(dest="dots_command", required=True, parser_class=Parser)
    f = dots.add_parser("fit", help="fit (and cache) the sticker of zoo models on collected training-town data; "
                                    "a killed fit run again resumes after its last finished epoch")
    f.add_argument("--model", nargs="+", required=True)
    f.add_argument("--data", default="data/train", help="a collected data set (robustdrive collect --suite train)")
    f.add_argument("--out", default=None, help="sticker directory (default: $ROBUSTDRIVE_HOME/dots when set, else the shipped one)")
    f.add_argument("--frames", type=positive_int, default=3000, help="frames read from --data (20%% of its routes held out)")
    f.add_argument("--fit", default="robustdrive", choices=("robustdrive", "authors"),
                   help="recipe: robustdrive (Adam on the waypoint objective, lr 1e-2, batch 32) or authors (the P-CSG "
                        "authors': plain gradient steps on the model's whole training loss, lr 0.008 halved every 5 "
                        "epochs, the gradient accumulated over an epoch, batch 8; saved as <model>-authors.json)")
    f.add_argument("--epochs", type=positive_int, default=5)
    f.add_argument("--batch", type=positive_int, default=None, help="default: the recipe's")
    f.add_argument("--lr", type=float, default=None, help="default: the recipe's")
    f.add_argument("--restarts", type=positive_int, default=1,
                   help="stickers fitted, the first from the initial grid (or --start), the others from random stickers; "
                        "the best on the held-out frames is kept")
    f.add_argument("--start", default=None, metavar="JSON",
                   help="start the first restart from this sticker (same preset and dot count), e.g. one fitted to an "
                        "earlier checkpoint of the model, where ascent from the grid stalls")
    f.add_argument("--seed", type=non_negative_int, default=0)
    f.add_argument("--random", type=non_negative_int, default=5, help="random-dot control stickers measured on the held-out frames")
    f.add_argument("--preset", default="pcsg", choices=PRESET_CHOICES)
    f.add_argument("--n-dots", type=positive_int, default=9)
    f.add_argument("--eot", action="store_true", help="fit with expectation over jitter, blur, opacity and brightness")
    f.add_argument("--optimize-beta", action="store_true")
    f.add_argument("--threads", type=positive_int, default=1)
    f.add_argument("--refit", action="store_true", help="fit even where a sticker exists")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(fn=cmd_dots)
    sh = dots.add_parser("show", help="held-out objective of stickers: clean, initial grid, random dots, fitted")
    sh.add_argument("paths", nargs="*", help="sticker JSON files (default: the shipped ones)")
    sh.add_argument("--runs", nargs="+", default=None, metavar="DIR",
                    help="run directories (or grids of them): also print each Dot run's closed-loop DS against the "
                         "same model's clean and random-dots runs")
    sh.set_defaults(fn=cmd_dots)
    cm = dots.add_parser("compare", help="stickers measured on the same held-out frames: both objectives, against random dots")
    cm.add_argument("paths", nargs="+", help="sticker JSON files")
    cm.add_argument("--data", default="data/train", help="a collected data set (robustdrive collect --suite train)")
    cm.add_argument("--frames", type=positive_int, default=1500, help="frames read from --data (20%% of its routes held out)")
    cm.add_argument("--seed", type=non_negative_int, default=0)
    cm.add_argument("--random", type=positive_int, default=5, help="random-dot control stickers")
    cm.set_defaults(fn=cmd_dots)
