"""The ``robustdrive`` command line, one module a command group (thin: parse, call the library, print).

Exit status: 0 done; 1 the run finished but some episodes failed (they are in the results with
their error); 2 bad usage or input, with one line that names the valid choices; 130 interrupted
(Ctrl-C), with one line saying whether a rerun resumes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from robustdrive import __version__
from robustdrive.cli import data, dots, grids, listings, reports, runs
from robustdrive.cli.common import EXIT_INTERRUPTED, EXIT_USAGE, RESUMABLE, Parser, UsageError
from robustdrive.config import HOME_ENV
from robustdrive.numerics import active_profile, reexec

GROUPS = (listings, runs, grids, dots, reports, data)  # the order of the commands in --help


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (each group module adds its own)."""
    p = Parser(prog="robustdrive", description="Adversarial-robustness benchmarking of end-to-end driving policies.")
    p.add_argument("--version", action="version", version=f"robustdrive {__version__}")
    p.add_argument("--home", metavar="DIR", help="your own artifacts, looked up before the shipped ones: DIR/models "
                                                 "(checkpoints and cards), DIR/dots (stickers); default $ROBUSTDRIVE_HOME")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for group in GROUPS:
        group.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one command; its errors and Ctrl-C end in one line on stderr (no traceback)."""
    args = argparse.Namespace(command=None)
    try:
        args = build_parser().parse_args(argv)
        if getattr(args, "portable", None) and active_profile() != args.portable:
            reexec(args.portable, sys.argv[1:] if argv is None else argv)  # the libraries read the profile when they load
        if args.home:
            os.environ[HOME_ENV] = str(Path(args.home).resolve())  # worker processes inherit it
        return args.fn(args)
    except UsageError as exc:
        print(f"robustdrive: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a path or the disk refused mid-run (removed, read-only, full)
        print(f"robustdrive: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        resume = "; rerun the same command to resume" if args.command in RESUMABLE else ""
        print(f"robustdrive: interrupted{resume}", file=sys.stderr)
        return EXIT_INTERRUPTED

