"""robustdrive.report.tables lays our numbers beside the paper's."""

from __future__ import annotations

import math

import pandas as pd

from robustdrive.report.tables import paper_tables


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
    assert rows["LAV"][1:3] == ["45.20 ± 6.36", "not run"], "a model robustdrive does not implement"
    assert rows["Late Fusion (`latefusion`)"][1:3] == ["—", "30.00 ± 1.50"], "the paper has no Town05 Long late fusion row"
    assert len(rows) == len(table.rows), "one row a model"


def test_the_dense_suite_stands_beside_longest6():
    (heading, table), = paper_tables(_clean({"pcsg": 40.0, "transfuser_plus": 45.0}, suite="dense"))
    assert "Longest6" in heading
    rows = {r[0]: r for r in table.rows}
    assert rows["TransFuser+ (`transfuser_plus`)"][1:3] == ["47.30 ± 5.72", "45.00 ± 1.50"]
    assert "lambda1 = 0.3 (`pcsg_lambda1_0.3`)" not in rows, "the ablation table is Town05 Long's"
