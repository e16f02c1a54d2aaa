"""robustdrive.report.tables lays our numbers beside the paper's."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pandas as pd

from robustdrive.config import HOME_ENV
from robustdrive.report.tables import paper_tables, penalty_weights_table

ROOT = Path(__file__).resolve().parents[2]


def _clean(models: dict[str, float], suite: str = "long") -> pd.DataFrame:
    n = len(models)
    return pd.DataFrame({"model": list(models), "attack_name": "clean", "attack": "clean", "suite": suite, "eps": 0.0,
                         "DS": list(models.values()), "DS_std": [1.5] * n, "RC": [90.0] * n, "RC_std": [math.nan] * n,
                         "IS": [0.5] * n, "IS_std": [math.nan] * n})


def test_each_run_lands_in_the_paper_row_of_its_model():
    (heading, table), = paper_tables(_clean({"pcsg": 60.0, "pcsg_lambda1_0.3": 55.0, "latefusion": 30.0}))
    assert "Town05 Long" in heading
    rows = {r[0]: r for r in table.rows}
    assert rows["lambda1 = 0.3 (`pcsg_lambda1_0.3`)"][1:3] == ["56.80 ± 2.22", "55.00 ± 1.50"], "the paper's lambda_1 = 0.3 row"
    assert rows["P-CSG (Ours) (`pcsg`)"][1:3] == ["59.10 ± 4.07", "60.00 ± 1.50"]
    assert rows["lambda3 = 0.7 (`pcsg_lambda3_0.7`)"][2] == "not run"
    assert rows["LAV (`lav`)"][1:3] == ["45.20 ± 6.36", "not run"], "the LAV-like family's row, not run here"
    assert rows["Late Fusion (`latefusion`)"][1:3] == ["—", "30.00 ± 1.50"], "the paper has no Town05 Long late fusion row"
    assert len(rows) == len(table.rows), "one row a model"


def test_the_dense_suite_stands_beside_longest6():
    (heading, table), = paper_tables(_clean({"pcsg": 40.0, "transfuser_plus": 45.0}, suite="dense"))
    assert "Longest6" in heading
    rows = {r[0]: r for r in table.rows}
    assert rows["TransFuser+ (`transfuser_plus`)"][1:3] == ["47.30 ± 5.72", "45.00 ± 1.50"]
    assert "lambda1 = 0.3 (`pcsg_lambda1_0.3`)" not in rows, "the ablation table is Town05 Long's"


def _with_infractions(rows: dict[str, tuple[int, int, int, float]]) -> pd.DataFrame:
    """Clean long rows: model -> (red lights, stop signs, vehicle collisions, km driven)."""
    t = _clean({m: 50.0 for m in rows})
    t["reps"] = 1
    t["red_light"] = [v[0] for v in rows.values()]
    t["stop_infraction"] = [v[1] for v in rows.values()]
    t["collisions_vehicle"] = [v[2] for v in rows.values()]
    t["collisions_pedestrian"] = 0
    t["collisions_layout"] = 0
    t["km_driven"] = [v[3] for v in rows.values()]
    return t


def test_penalty_weights_group_each_lambda_row_with_pcsg_by_the_weight_it_changes(tmp_path, monkeypatch):
    """The weights come from the cards: the shipped ones, and a lambda_3 row's card (the previous
    zoo's) in a home."""
    (tmp_path / "models").mkdir()
    shutil.copy(ROOT / "reports" / "pcsg_dagger_zoo" / "models" / "pcsg_lambda3_0.3.json", tmp_path / "models")
    monkeypatch.setenv(HOME_ENV, str(tmp_path))
    t = _with_infractions({"pcsg": (4, 0, 2, 10.0), "pcsg_lambda1_0.7": (1, 1, 3, 10.0), "pcsg_lambda1_0.3": (8, 0, 1, 8.0),
                           "pcsg_lambda3_0.3": (3, 5, 0, 10.0), "pcsg_no_penalty": (5, 7, 4, 10.0), "pcsg_no_csg": (9, 9, 9, 10.0)})
    table = penalty_weights_table(t)
    got = [(r[0], r[1], r[2]) for r in table.rows]
    assert got == [("lambda1 (red light)", "0.3", "pcsg_lambda1_0.3"), ("lambda1 (red light)", "0.5 (paper)", "pcsg"),
                   ("lambda1 (red light)", "0.7", "pcsg_lambda1_0.7"),
                   ("lambda3 (stop sign)", "0.3", "pcsg_lambda3_0.3"), ("lambda3 (stop sign)", "0.5 (paper)", "pcsg"),
                   ("all three", "0, no label surgery", "pcsg_no_penalty")], \
        "sorted by weight within a penalty; no lambda2 group (none ran); No CSG changes no weight"
    lam1_03 = table.rows[0]
    assert lam1_03[5:8] == ["8 (1.00/km)", "0 (0.00/km)", "1 (0.12/km)"], "counts with their rate per km driven"


def test_no_penalty_weights_table_without_a_lambda_row_or_pcsg():
    assert penalty_weights_table(_with_infractions({"pcsg": (1, 0, 0, 5.0), "pcsg_no_penalty": (1, 1, 0, 5.0)})) is None
    assert penalty_weights_table(_with_infractions({"pcsg_lambda1_0.3": (1, 0, 0, 5.0)})) is None


def test_the_against_table_says_beyond_noise_only_over_enough_pairs():
    from robustdrive.report.tables import against_table

    row = {"suite": "long", "attack": "clean", "reference": "pcsg", **{f"d{m}{x}": v for m in ("DS", "RC", "IS")
                                                                        for x, v in (("", -5.0), ("_lo", -8.0), ("_hi", -2.0))}}
    paired = pd.DataFrame([{**row, "model": "lav", "pairs": 30}, {**row, "model": "wor", "pairs": 4},
                           {**row, "model": "transfuser", "pairs": 30, "dDS_hi": 1.0}, {**row, "suite": "dense", "model": "lav", "pairs": 30}])
    t = against_table(paired, "long", min_pairs=10)
    assert [r[0] for r in t.rows] == ["lav", "wor", "transfuser"]
    assert [r[-1] for r in t.rows] == ["beyond noise", "not tested (< 10 pairs)", "within noise"]
    assert t.rows[0][3:5] == ["-5.00", "[-8.0, -2.0]"] and "`pcsg`" in t.caption


def test_the_infraction_table_shows_the_creep_meter_where_recorded():
    from robustdrive.bench.aggregate import summarize
    from robustdrive.bench.store import read_run
    from robustdrive.report.tables import infractions_table

    run = next((Path(__file__).resolve().parents[2] / "reports" / "paper_t4" / "runs").glob("pcsg-clean-long-*"))
    results = read_run(run).results
    before = infractions_table(summarize(results, n_routes=10), "long")
    assert before.header[-2:] == ["creep starts", "red lights creeping"] and before.rows[0][-2:] == ["—", "—"]
    for r in results:
        if r.ok:
            r.scores["stats"].update(creep_starts=1, red_lights_creeping=0)
    red = sum(r.scores["infractions"].get("red_light", 0) for r in results if r.ok)
    after = infractions_table(summarize(results, n_routes=10), "long")
    assert after.rows[0][-2:] == [str(sum(r.ok for r in results)), f"0 of {red}"]
