"""Append-only, resumable result store: ``runs/<run-id>/episodes.jsonl`` (DESIGN §8).

Line 1 is a header record ``{"kind": "header", "config": ..., "config_hash": ...}``; every further
line is one finished episode ``{"kind": "episode", ...EpisodeResult.to_dict()}``. Each line is
written with a single write, then flushed and fsync'd, so a run killed at any point (SIGKILL, power
cut) leaves at most one partial line, at the end. Reopening discards that line with a warning and
cuts the file back to the last complete line, so later appends stay valid; corruption anywhere else
is not something an interrupted run produces, and raises.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from robustdrive.bench.spec import EpisodeResult
from robustdrive.config import config_hash, strict_json, to_jsonable

try:
    import fcntl
except ImportError:  # Windows: no advisory locks; a second concurrent writer is not detected there
    fcntl = None

EPISODES_FILE = "episodes.jsonl"
STORE_FORMAT = 1


class RunConfigMismatch(ValueError):
    """The run directory holds results of a different config; resuming it would mix two runs."""


class StoreCorruptError(ValueError):
    """``episodes.jsonl`` is damaged somewhere an interrupted write cannot explain."""


class StoreLockedError(RuntimeError):
    """Another process has the run directory open for writing."""


@dataclass(frozen=True)
class RunContents:
    """What a run directory holds: its config, the config's hash and the episode results."""

    config: dict[str, Any]
    config_hash: str
    results: list[EpisodeResult]  # file order, last record wins for a repeated episode id


@dataclass(frozen=True)
class _Scan:
    """Parse of a store file: the valid prefix and what (if anything) follows it."""

    header: dict[str, Any] | None
    results: list[EpisodeResult]
    good_end: int  # byte length of the valid prefix
    discarded: str  # what lies past good_end, for the warning ("" when nothing)


def _parse_header(line: bytes, path: Path) -> dict[str, Any]:
    try:
        header = json.loads(line)
    except ValueError as exc:
        raise StoreCorruptError(f"{path}: line 1 is not a JSON header record ({exc})") from None
    if not isinstance(header, dict) or header.get("kind") != "header" or "config_hash" not in header:
        raise StoreCorruptError(f"{path}: line 1 is not a robustdrive header record; is this a result file of a run?")
    return header


def _parse_episode(line: bytes) -> EpisodeResult:
    obj = json.loads(line)
    if not isinstance(obj, dict) or obj.get("kind") != "episode":
        raise ValueError("not an episode record")
    return EpisodeResult.from_dict(obj)


def _scan(data: bytes, path: Path) -> _Scan:
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline, as a complete file does
    if not lines:
        return _Scan(None, [], 0, f"a truncated header ({len(tail)} bytes)" if tail else "")
    header = _parse_header(lines[0], path)
    pos = len(lines[0]) + 1
    results: list[EpisodeResult] = []
    for lineno, line in enumerate(lines[1:], start=2):
        try:
            results.append(_parse_episode(line))
        except (ValueError, KeyError, TypeError) as exc:
            if lineno == len(lines) and not tail:
                return _Scan(header, results, pos, f"a corrupt last line {lineno} ({exc})")
            raise StoreCorruptError(
                f"{path}: line {lineno} of {len(lines) + bool(tail)} is corrupt ({exc}); an interrupted run only "
                "damages the last line, so inspect the file or move it away"
            ) from None
        pos += len(line) + 1
    return _Scan(header, results, pos, f"a truncated last line {len(lines) + 1} ({len(tail)} bytes)" if tail else "")


def _last_wins(results: Iterable[EpisodeResult]) -> dict[str, EpisodeResult]:
    """Episode id -> result; a repeated id keeps its last record, at that record's position."""
    out: dict[str, EpisodeResult] = {}
    for result in results:
        out.pop(result.episode_id, None)
        out[result.episode_id] = result
    return out


def _mismatch_message(run_dir: Path, stored: dict[str, Any], config: dict[str, Any], new_hash: str) -> str:
    old_config = stored.get("config")
    differing = ""
    if isinstance(old_config, dict):
        keys = sorted(k for k in set(old_config) | set(config) if old_config.get(k) != config.get(k))
        differing = f" (differing keys: {', '.join(keys)})" if keys else ""
    return (
        f"run directory {run_dir} holds a run with config hash {stored['config_hash']}, but this run's config "
        f"hashes to {new_hash}{differing}; choose another --out (or remove {run_dir}) to start a new run"
    )


def read_header(run_dir: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The header record of a run directory (its first line), or None when it has no complete
    header yet; read without locking, and without reading the episodes."""
    path = Path(run_dir) / EPISODES_FILE
    try:
        with open(path, "rb") as f:
            line = f.readline()
    except FileNotFoundError:
        return None
    return _parse_header(line, path) if line.endswith(b"\n") else None


def read_run(run_dir: str | os.PathLike[str]) -> RunContents:
    """Read a run directory without modifying or locking it (for reports and aggregation).

    A truncated last line (a run still writing, or killed) is skipped with a warning.
    """
    path = Path(run_dir) / EPISODES_FILE
    scan = _scan(path.read_bytes(), path)
    if scan.header is None:
        raise StoreCorruptError(f"{path} has no complete header line")
    if scan.discarded:
        warnings.warn(f"{path}: ignoring {scan.discarded}", stacklevel=2)
    results = list(_last_wins(scan.results).values())
    return RunContents(config=scan.header.get("config", {}), config_hash=scan.header["config_hash"], results=results)


class ResultStore:
    """The episode results of one run, persisted to ``<run_dir>/episodes.jsonl`` as they finish.

    ``header`` is the run config: its :func:`config_hash` is recorded in the header line, and
    reopening a directory whose header has another hash raises :class:`RunConfigMismatch`. The
    file is locked while the store is open, so two processes cannot write the same run.
    """

    def __init__(self, run_dir: str | os.PathLike[str], header: dict[str, Any]) -> None:
        self.run_dir = Path(run_dir)
        self.config: dict[str, Any] = to_jsonable(header)
        self.config_hash = config_hash(header)
        self.path = self.run_dir / EPISODES_FILE
        self._results: dict[str, EpisodeResult] = {}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a+b", buffering=0)  # O_APPEND: every write lands at the end
        try:
            self._lock()
            self._load()
        except BaseException:
            self._file.close()
            raise

    def _lock(self) -> None:
        if fcntl is None:
            return
        try:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise StoreLockedError(
                f"{self.path} is open in another process (is that run still going?); "
                "wait for it or choose another --out"
            ) from None

    def _load(self) -> None:
        self._file.seek(0)
        scan = _scan(self._file.read(), self.path)
        if scan.header is None:
            if scan.discarded:
                warnings.warn(f"{self.path}: discarding {scan.discarded} and starting the run afresh", stacklevel=3)
            self._truncate(0)
            self._write_header()
            return
        if scan.header["config_hash"] != self.config_hash:
            raise RunConfigMismatch(_mismatch_message(self.run_dir, scan.header, self.config, self.config_hash))
        if scan.discarded:
            warnings.warn(f"{self.path}: discarding {scan.discarded} left by an interrupted run", stacklevel=3)
            self._truncate(scan.good_end)
        self._results = _last_wins(scan.results)

    def _truncate(self, size: int) -> None:
        self._file.truncate(size)
        os.fsync(self._file.fileno())

    def _write_header(self) -> None:
        record = {
            "kind": "header",
            "format": STORE_FORMAT,
            "config_hash": self.config_hash,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "config": self.config,
        }
        self._write_line(strict_json(record))
        self._fsync_dir()

    def _fsync_dir(self) -> None:
        """Persist the directory entry of a new file (no-op where directories cannot be opened)."""
        try:
            fd = os.open(self.run_dir, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)

    def _write_line(self, text: str) -> None:
        if self._file.closed:
            raise ValueError(f"ResultStore({self.run_dir}) is closed")
        data = memoryview((text + "\n").encode("utf-8"))
        while data:
            data = data[self._file.write(data) :]
        os.fsync(self._file.fileno())

    @property
    def header(self) -> dict[str, Any]:
        """The run config and its hash, as recorded in the header line."""
        return {"config": self.config, "config_hash": self.config_hash}

    def append(self, result: EpisodeResult) -> None:
        """Persist one finished episode (one line, fsync'd) before returning.

        Raises ``TypeError``/``ValueError`` without writing anything if the result is not JSON-able.
        """
        text = strict_json({"kind": "episode", **result.to_dict()})
        self._write_line(text)
        self._results.pop(result.episode_id, None)
        self._results[result.episode_id] = result

    def done_ids(self) -> set[str]:
        """Ids of episodes that finished with status "ok"; failed ones are retried on resume."""
        return {eid for eid, result in self._results.items() if result.ok}

    def results(self) -> list[EpisodeResult]:
        """All stored results in file order; a repeated episode id keeps only its last record."""
        return list(self._results.values())

    def close(self) -> None:
        """Close the file and release the lock."""
        self._file.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ResultStore({str(self.run_dir)!r}, config_hash={self.config_hash!r}, episodes={len(self._results)})"
