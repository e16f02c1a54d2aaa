"""What every command shares: exit statuses, the one-line usage error, argparse types, checks of
output paths before any work starts, and the executor flags (declared once)."""

from __future__ import annotations

import argparse
import shlex
import sys
import tempfile
from pathlib import Path

from robustdrive.numerics import PORTABLE

EXIT_OK, EXIT_FAILED_EPISODES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
RESUMABLE = ("eval", "attack", "bench", "collect", "train")  # commands whose rerun picks up where an interrupt left them


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        """One line, as every other error (argparse's default adds the usage lines before it)."""
        print(f"robustdrive: error: {message} (see: {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


positive_int, non_negative_int = int_at_least(1), int_at_least(0)


def positive_ints(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated integers >= 1, e.g. ``9600,14400``."""
    try:
        return tuple(positive_int(t) for t in text.split(","))
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 1, got {text!r}") from None


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def exit_status(failed: list) -> int:
    """Name each failed episode with the last line of its error; exit 1 when there is one."""
    for r in failed:
        last = r.error.strip().splitlines()[-1] if r.error else "unknown error"
        print(f"failed: {r.episode_id}: {last}", file=sys.stderr)
    return EXIT_FAILED_EPISODES if failed else EXIT_OK


def writable_dir(path: str | Path, what: str) -> Path:
    """``path`` as a directory this process can create or write into, checked before any work
    starts (a file there or above it, or a directory that refuses a file, is a UsageError naming
    ``what``). The probe is an unnamed temporary file: nothing is left behind."""
    p = Path(path)
    nearest = next(a for a in (p, *p.parents) if a.exists())
    if not nearest.is_dir():
        raise UsageError(f"{what}: {nearest} is not a directory")
    try:
        tempfile.TemporaryFile(dir=nearest).close()
    except OSError as exc:
        raise UsageError(f"{what}: cannot write into {nearest} ({exc.strerror})") from None
    return p


def writable_file(path: str, flag: str, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` as a file this process can write (its directory as :func:`writable_dir`, which may
    not exist yet: write it with :func:`write_file`), with one of ``suffixes`` when given; checked
    before the work that makes it."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise UsageError(f"{flag} must end in {' or '.join(suffixes)}, got {path!r}")
    if p.is_dir():
        raise UsageError(f"{flag} {path} is a directory; name a file")
    writable_dir(p.parent, f"{flag} {path}")
    return p


def write_file(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` (checked by :func:`writable_file`), creating its directories."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)
    return p


def run_dirs_in(d: Path) -> list[Path]:
    """``d`` if it is a run directory (episodes.jsonl), the runs directly under it if it holds some, else []."""
    if (d / "episodes.jsonl").exists():
        return [d]
    return [p.parent for p in sorted(d.glob("*/episodes.jsonl"))] if d.is_dir() else []


def run_dirs_of(paths: list[str]) -> list[Path]:
    """Every run directory that ``paths`` name (each a run directory or a directory of runs)."""
    found = []
    for d in map(Path, paths):
        runs = run_dirs_in(d)
        if not runs:
            raise UsageError(f"{d} is neither a run directory (episodes.jsonl) nor a directory of runs")
        found += runs
    return found


def model_named(name: str, paths: bool = True) -> str:
    """``name`` if it names a model (registered, or with ``paths`` a ``.safetensors`` checkpoint), else a
    UsageError listing them."""
    from robustdrive.models import require_model

    try:
        require_model(name, paths)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return name


def suite_named(name: str):
    from robustdrive.sim.routes import load_suite

    try:
        return load_suite(name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def route_named(suite, route_id: str):
    try:
        return suite.route(route_id.strip())
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def command_line(args: argparse.Namespace, flags: list[str]) -> str:
    """The command with every given flag spelled out (defaults included), for manifests and cards."""
    tokens = ["robustdrive", args.command]
    for flag in flags:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None or value is False:
            continue
        if isinstance(value, list):
            tokens += [flag, *map(str, value)]
        else:
            tokens += [flag] if value is True else [flag, str(value)]
    return shlex.join(tokens)


def shard(text: str) -> tuple[int, int]:
    """An argparse type: ``K/N`` with 0 <= K < N."""
    try:
        k, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (e.g. 0/2), got {text!r}") from None
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N, got {text!r}")
    return k, n


def add_executor_flags(s: argparse.ArgumentParser, ray_note: str = "") -> None:
    """--executor, --workers, --address and --portable: how a command's episodes or shards run (eval, attack, bench, collect)."""
    s.add_argument("--executor", default="process", help=f"serial, process (default) or ray{ray_note}")
    s.add_argument("--workers", type=positive_int, default=None, help="parallel workers (default: CPU count)")
    s.add_argument("--address", default=None, help="Ray cluster address (with --executor ray), e.g. auto")
    s.add_argument("--portable", nargs="?", const="baseline", choices=PORTABLE, default=None, metavar="LEVEL",
                   help="pin every library's SIMD paths so the episodes are the same on every x86-64 CPU: baseline "
                        "(default: any x86-64 CPU, slower) or avx2 (any CPU with AVX2 and FMA); the run header names it "
                        "(robustdrive.numerics)")


def executor_args(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`add_executor_flags`' flags, as the library's runners take them."""
    return {"executor": args.executor, "workers": args.workers, "address": args.address}
