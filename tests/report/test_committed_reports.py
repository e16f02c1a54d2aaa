"""The committed reports are what their runs give, and the README's headline tables are the reference
report's: no number in either is typed by hand.

A report that commits its run directories (``reports/<name>/runs``) is checked against them: its
summary is their aggregate and its command names them. The reference report is reports/fair_zoo
(the paper grid on the zoo trained on equal terms): every row of its summary is a row of the
README's headline tables, with the same counts and scores."""

from __future__ import annotations

import math
import re
import shlex
from pathlib import Path

import pandas as pd
import pytest

from robustdrive.report.data import load_runs, summary_table

ROOT = Path(__file__).resolve().parents[2]
WITH_RUNS = sorted({p.parents[2] for p in (ROOT / "reports").glob("*/runs/*/episodes.jsonl")})
KEY = ["model", "attack", "suite"]
COUNTS = ["reps", "episodes", "failed", "red_light", "stop_infraction", "collisions_vehicle", "collisions_pedestrian"]
REFERENCE = "fair_zoo"  # the report the README's headline tables are
SCORES = ["DS", "DS_std", "RC", "RC_std", "IS", "IS_std", "km_driven", "dDS", "dDS_lo", "dDS_hi"]


def _summary(report: Path) -> pd.DataFrame:
    return pd.read_csv(report / "summary.csv").set_index(KEY).sort_index()


@pytest.mark.parametrize("report", WITH_RUNS, ids=lambda p: p.name)
def test_a_report_with_its_runs_is_their_aggregate(report):
    command = next(shlex.split(line) for line in (report / "report.md").read_text().splitlines()
                   if re.match(r"robustdrive (--home \S+ )?report ", line))
    runs_arg = command[command.index("report") + 1]
    assert runs_arg == f"reports/{report.name}/runs", "the report is rerun from the run directories committed beside it"
    committed = _summary(report)
    runs = sorted(p.parent for p in (report / "runs").glob("*/episodes.jsonl"))
    recomputed = summary_table(load_runs(runs)).set_index(KEY).sort_index()
    assert list(committed.index) == list(recomputed.index)
    assert (committed[COUNTS] == recomputed[COUNTS]).all().all()
    for column in SCORES:
        assert committed[column].to_numpy() == pytest.approx(recomputed[column].to_numpy(), abs=1e-9, nan_ok=True), column


def test_the_readme_headline_is_the_report():
    committed = _summary(ROOT / "reports" / REFERENCE)
    readme = (ROOT / "README.md").read_text()
    headline = readme[readme.index("## Headline results"):readme.index("## Reference numbers")]
    suite, rows = None, 0
    for line in headline.splitlines():
        if re.fullmatch(r"`(\w+)`:", line):
            suite = line.strip("`:")
        cells = [c.strip().replace("**", "") for c in line.strip("|").split("|")]
        if suite is None or len(cells) < 7 or not re.fullmatch(r"[\d.]+( ± [\d.]+)?", cells[4]):
            continue
        row = committed.loc[(cells[0], cells[1], suite)]
        assert int(cells[2]) == row.reps and int(cells[3]) == row.episodes
        for text, metric, digits in ((cells[4], "DS", 2), (cells[5], "RC", 2), (cells[6], "IS", 3)):
            mean, *std = text.split(" ± ")
            assert mean == f"{row[metric]:.{digits}f}", (cells[:2], suite, metric)
            if std and not math.isnan(row[f"{metric}_std"]):
                assert std[0] == f"{row[f'{metric}_std']:.{digits}f}", (cells[:2], suite, metric)
        rows += 1
    assert rows == len(committed.drop(index="expert", level="model", errors="ignore")), "every report row is in the headline"


def test_the_readme_claims_are_the_report_verdicts():
    report = (ROOT / "reports" / REFERENCE / "report.md").read_text()
    claims = report[report.index("### The paper's claims"):]
    verdicts = dict(re.findall(r"^\| (\d) \|.*\| \*\*([a-z ]+)\*\* \|$", claims, flags=re.M))
    readme = (ROOT / "README.md").read_text()
    headline = readme[readme.index("## Headline results"):readme.index("## Reference numbers")]
    stated = dict((n, v.strip("* ")) for n, v in re.findall(r"^\| (\d) \| [^|]+ \| ([^|]+) \|", headline, flags=re.M))
    assert verdicts and stated == verdicts
