"""robustdrive.report.claims decides the paper's claims from a summary table."""

from __future__ import annotations

import pandas as pd
import pytest

from robustdrive.report.claims import (
    NOT_MEASURED,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    _one_rep_caveat,
    claim_ablations,
    claim_best_clean_ds,
    claim_penalties,
    is_ablation,
    rate_lower_p,
)


@pytest.mark.parametrize(("k_a", "km_a", "k_b", "km_b", "expected"), [
    (0, 1.0, 7, 1.0, 0.5**7),  # all 7 events in b, equal distance
    (1, 1.0, 2, 1.0, (1 + 3) / 8),  # P(X <= 1), X ~ Bin(3, 1/2)
    (0, 1.0, 2, 3.0, 0.75**2),  # a drove a quarter of the distance
    (2, 1.0, 0, 3.0, 1.0),
    (0, 1.0, 0, 1.0, 1.0),  # no events: no evidence either way
])
def test_rate_lower_p_is_the_exact_conditional_binomial_tail(k_a, km_a, k_b, km_b, expected):
    assert rate_lower_p(k_a, km_a, k_b, km_b) == pytest.approx(expected)


def _ablation(red: tuple[int, int], stop: tuple[int, int], km: tuple[float, float] = (27.1, 28.6)) -> pd.DataFrame:
    return pd.DataFrame({"model": ["pcsg", "pcsg_no_penalty"], "attack_name": "clean", "suite": "long",
                         "red_light": red, "stop_infraction": stop, "km_driven": km})


@pytest.mark.parametrize(("red", "stop", "verdict", "evidence"), [
    ((16, 17), (0, 7), PARTLY, "red light 0.590 vs 0.594 /km (16 vs 17; no significant difference"),
    ((0, 9), (0, 7), REPRODUCED, "stop sign 0.000 vs 0.245 /km (0 vs 7; fewer, p = 0.00"),
    ((1, 2), (0, 1), NOT_REPRODUCED, "no significant difference"),  # fewer, but within Poisson noise
    ((12, 1), (0, 7), NOT_REPRODUCED, "(12 vs 1; more, p = 0.00"),  # one fewer, one more
])
def test_the_penalty_claim_counts_only_differences_beyond_poisson_noise(red, stop, verdict, evidence):
    claim = claim_penalties(_ablation(red, stop))
    assert claim.verdict == verdict
    assert evidence in claim.evidence


def test_the_penalty_claim_needs_both_models_on_one_suite():
    assert claim_penalties(_ablation((0, 9), (0, 7)).assign(suite=["long", "dense"])).verdict == NOT_MEASURED


def test_the_one_repetition_caveat_names_the_rows_it_applies_to():
    rows = pd.DataFrame({"model": ["pcsg", "transfuser", "latefusion"], "reps": [3, 1, 1]})
    assert _one_rep_caveat(rows).startswith(" (one repetition of transfuser, latefusion:")
    assert _one_rep_caveat(rows.assign(reps=1)).startswith(" (one repetition: no spread")
    assert _one_rep_caveat(rows.assign(reps=3)) == ""


def _clean(ds: dict[str, float]) -> pd.DataFrame:
    return pd.DataFrame({"model": list(ds), "attack_name": "clean", "suite": "long", "DS": list(ds.values()),
                         "DS_std": 1.0, "reps": 3})


def test_ablations_are_table_3_rows_not_table_1_rivals():
    assert is_ablation("pcsg_no_csg") and is_ablation("pcsg_lambda1_0.3") and not is_ablation("pcsg") and not is_ablation("transfuser")
    table = _clean({"pcsg": 60.0, "pcsg_no_penalty": 65.0, "pcsg_no_csg": 50.0, "transfuser_plus": 45.0})
    assert claim_best_clean_ds(table).verdict == REPRODUCED, "a stronger ablation does not beat P-CSG in Table 1"
    ablations = claim_ablations(table)
    assert ablations.verdict == PARTLY and "vs pcsg_no_csg DS 50.00" in ablations.evidence
    assert claim_ablations(table.assign(DS=[60.0, 55.0, 50.0, 45.0])).verdict == REPRODUCED
    assert claim_ablations(table[table.model != "pcsg_no_csg"].assign(DS=[60.0, 55.0, 45.0])).verdict == PARTLY  # one not measured
    assert claim_ablations(table[table.model == "transfuser_plus"]).verdict == NOT_MEASURED
