"""Repetitions until the interval is tight: a cell is driven one repetition at a time until the
95 % interval of its statistic is narrower than a target width, or a cap is reached.

The statistic is the cell's paired ΔDS against its clean baseline (an attacked cell) or its DS (a
clean cell), with the report's intervals (:func:`~robustdrive.report.data.paired_difference`,
:func:`~robustdrive.report.data.score_interval`). The rule looks only at the interval's width,
never at the estimate, so it cannot stop because an effect looks large or small (Stein's
two-stage idea); the width and the mean of non-normal scores are not independent, though, so the
final interval's coverage is close to, not exactly, its nominal level. Every look (repetitions,
estimate, interval) and the rule are written beside the run as ``stopping.json``, and the report
shows them.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robustdrive.bench.spec import EpisodeResult
from robustdrive.report.claims import MIN_PAIRS
from robustdrive.report.data import STOPPING_FILE, paired_difference, score_interval

Results = Sequence[EpisodeResult]


@dataclass(frozen=True)
class StoppingRule:
    """When to stop adding repetitions to a cell."""

    width: float  # target width of the interval, DS points (hi - lo)
    min_reps: int = 2  # repetitions at the first look (an interval needs two)
    max_reps: int = 10  # the cap: stop here whatever the width
    level: float = 0.95  # the interval's nominal coverage
    min_pairs: int = MIN_PAIRS  # a look stops only over this many (route, repetition) pairs or episodes: a bootstrap
    # over a handful of them is too narrow (pcsg FGSM on the 2-route smoke suite: 14.1 wide at 4 pairs, 24.7 at 8)

    def __post_init__(self) -> None:
        if not (isinstance(self.width, (int, float)) and self.width > 0 and math.isfinite(self.width)):
            raise ValueError(f"the interval width must be a positive number of DS points, got {self.width!r}")
        if not 2 <= self.min_reps <= self.max_reps:
            raise ValueError(f"need 2 <= min_reps <= max_reps, got min_reps {self.min_reps}, max_reps {self.max_reps}")
        if not 0 < self.level < 1:
            raise ValueError(f"level must be in (0, 1), got {self.level}")
        if isinstance(self.min_pairs, bool) or not isinstance(self.min_pairs, int) or self.min_pairs < 2:
            raise ValueError(f"min_pairs must be an integer >= 2, got {self.min_pairs!r}")


@dataclass(frozen=True)
class Look:
    """The interval after ``reps`` repetitions."""

    reps: int
    pairs: int  # (route, repetition) pairs (or episodes) the interval is over
    estimate: float
    lo: float
    hi: float

    @property
    def width(self) -> float:
        return self.hi - self.lo


@dataclass(frozen=True)
class Stopped:
    """How a sequential cell ended: every look, and why it stopped ("width" or "cap")."""

    rule: StoppingRule
    statistic: str  # "dDS" (paired with the clean run) or "DS"
    looks: tuple[Look, ...]
    reason: str

    @property
    def reps(self) -> int:
        return self.looks[-1].reps

    def to_dict(self) -> dict[str, Any]:
        return {"rule": dataclasses.asdict(self.rule), "statistic": self.statistic, "reason": self.reason, "reps": self.reps,
                "looks": [{**dataclasses.asdict(k), "width": k.width} for k in self.looks]}

    def write(self, run_dir: str | Path) -> Path:
        """``run_dir/stopping.json``, which the report reads."""
        path = Path(run_dir, STOPPING_FILE)
        path.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def interval(results: Results, clean: Results | None, level: float) -> Look:
    """The cell's statistic and interval at its current repetitions (``reps`` from the results)."""
    reps = 1 + max(r.spec.repetition for r in results)
    done = {(r.spec.route_id, r.spec.repetition) for r in results if r.ok and r.scores}
    if clean is None:
        est, lo, hi = score_interval(list(results), level=level)
    else:
        est, lo, hi = paired_difference(list(results), list(clean), level=level)
        done &= {(r.spec.route_id, r.spec.repetition) for r in clean if r.ok and r.scores}
    return Look(reps, len(done), est, lo, hi)


def drive_until(rule: StoppingRule, drive: Callable[[int], tuple[Results, Results | None]],
                report: Callable[[Look], None] | None = None) -> Stopped:
    """Call ``drive(reps)`` (which drives, or resumes, the cell at ``reps`` repetitions and returns
    its episodes, and those of its clean baseline or None) from ``rule.min_reps`` up, one repetition
    more each time, until the interval is narrower than ``rule.width`` over at least
    ``rule.min_pairs`` pairs, or ``rule.max_reps`` is reached; ``report`` sees every look. A rerun resumes: the repetitions already driven are read
    back, and the looks come out the same."""
    looks: list[Look] = []
    statistic = "DS"
    reason = "cap"
    for reps in range(rule.min_reps, rule.max_reps + 1):
        results, clean = drive(reps)
        statistic = "DS" if clean is None else "dDS"
        look = interval(results, clean, rule.level)
        looks.append(look)
        if report is not None:
            report(look)
        if look.width < rule.width and look.pairs >= rule.min_pairs:
            reason = "width"
            break
    return Stopped(rule, statistic, tuple(looks), reason)
