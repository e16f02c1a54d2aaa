"""robustdrive.report.claims decides the paper's claims from a summary table."""

from __future__ import annotations

import pandas as pd
import pytest

from robustdrive.report.claims import NOT_MEASURED, NOT_REPRODUCED, PARTLY, REPRODUCED, _one_rep_caveat, claim_penalties, rate_lower_p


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
