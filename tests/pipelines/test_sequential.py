"""Repetitions until the interval is tight: the stopping rule on scripted cells, the DS interval on
hand-made episodes, and --ci-width end to end on the real simulator with its report section."""

from __future__ import annotations

import json
import math

import pytest

from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.cli import main
from robustdrive.pipelines.sequential import StoppingRule, drive_until
from robustdrive.report.data import STOPPING_FILE, load_runs, score_interval


def _episode(route: str, rep: int, ds: float, attack: str = "clean") -> EpisodeResult:
    return EpisodeResult(EpisodeSpec("m", attack, "long", route, rep, 0, "h", {}), "ok", {},
                         {"driving_score": ds, "infraction_penalty": 1.0}, [], {}, {})


def _cell(spread: list[float], attack_gap: float | None):
    """``drive(reps)`` of a scripted cell: two routes; repetition k of route r0 scores 50 + spread[k]
    (r1: 20 - spread[k]); the attacked cell scores ``attack_gap`` less on each."""
    def drive(reps: int):
        clean = [_episode(r, k, base + sign * spread[k]) for k in range(reps) for r, base, sign in (("r0", 50, 1), ("r1", 20, -1))]
        if attack_gap is None:
            return clean, None
        attacked = [_episode(e.spec.route_id, e.spec.repetition, e.scores["driving_score"] - attack_gap + (e.spec.repetition % 3), "fgsm")
                    for e in clean]
        return attacked, clean
    return drive


def test_it_stops_at_the_first_look_narrower_than_the_width():
    spread = [10, -10, 5, -5, 1, -1, 0, 0, 0, 0, 0, 0]
    looks = []
    stopped = drive_until(StoppingRule(width=12.0, min_reps=2, max_reps=12, min_pairs=2), _cell(spread, None), report=looks.append)
    assert stopped.statistic == "DS" and stopped.reason == "width"
    widths = [k.width for k in stopped.looks]
    assert all(w >= 12.0 for w in widths[:-1]) and widths[-1] < 12.0
    assert [k.reps for k in stopped.looks] == list(range(2, stopped.reps + 1)) and looks == list(stopped.looks)
    assert stopped.looks[-1].estimate == pytest.approx(35.0 + 0.0)  # r0 and r1 offsets cancel in the mean


def test_an_attacked_cell_is_judged_by_its_paired_gap_and_stops_at_the_cap():
    stopped = drive_until(StoppingRule(width=0.1, min_reps=2, max_reps=4, min_pairs=2), _cell([3, -3, 2, -2], attack_gap=20.0))
    assert stopped.statistic == "dDS" and stopped.reason == "cap" and stopped.reps == 4
    assert stopped.looks[-1].estimate == pytest.approx(-20.0 + (0 + 1 + 2 + 0) / 4)
    assert stopped.looks[-1].lo < stopped.looks[-1].estimate < stopped.looks[-1].hi


def test_a_narrow_interval_over_too_few_pairs_does_not_stop():
    spread = [0.0] * 8  # every look has width 0
    stopped = drive_until(StoppingRule(width=5.0, min_reps=2, max_reps=8, min_pairs=10), _cell(spread, None))
    assert [k.pairs for k in stopped.looks] == [4, 6, 8, 10] and stopped.reason == "width" and stopped.reps == 5
    assert all(k.width == 0.0 for k in stopped.looks)


@pytest.mark.parametrize("kwargs, match", [({"width": 5, "min_pairs": 1}, "min_pairs"), ({"width": 0}, "positive"), ({"width": 5, "min_reps": 1}, "min_reps"),
                                           ({"width": 5, "min_reps": 4, "max_reps": 3}, "max_reps"), ({"width": math.inf}, "positive")])
def test_a_bad_rule_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StoppingRule(**kwargs)


def test_the_ds_interval_resamples_repetitions_within_routes():
    steady = [_episode("r0", k, 80.0) for k in range(3)] + [_episode("r1", k, 10.0) for k in range(3)]
    assert score_interval(steady) == (45.0, 45.0, 45.0)  # the routes differ, each route's drive does not: no width
    noisy = [_episode("r0", k, v) for k, v in enumerate([70.0, 90.0, 80.0])] + [_episode("r1", k, 10.0) for k in range(3)]
    est, lo, hi = score_interval(noisy)
    assert est == 45.0 and 40.0 <= lo < est < hi <= 50.0
    assert all(math.isnan(x) for x in score_interval(steady[:1] + steady[3:]))  # one repetition of r0: no interval


def test_ci_width_drives_until_tight_and_the_report_shows_the_looks(tmp_path, capsys):
    out, report = tmp_path / "run", tmp_path / "report"
    argv = ["eval", "--model", "expert", "--suite", "smoke", "--ci-width", "50", "--reps", "2", "--max-reps", "3",
            "--executor", "serial", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    stopping = json.loads((out / STOPPING_FILE).read_text())
    assert stopping["statistic"] == "DS" and stopping["rule"]["width"] == 50.0 and stopping["looks"][0]["reps"] == 2
    assert f"stopped at {stopping['reps']} repetitions" in printed
    assert load_runs([out]).runs[0].stopping == stopping
    assert main(["report", str(out), "--out", str(report), "--no-frames"]) == 0
    md = (report / "report.md").read_text()
    assert "## Repetitions until the interval is tight" in md and "2 (4): +" in md
