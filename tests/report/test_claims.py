"""robustdrive.report.claims decides the paper's claims from a summary table."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from robustdrive.bench.grids import LAMBDA_ROWS
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.report.claims import (
    NOT_MEASURED,
    NOT_REPRODUCED,
    PARTLY,
    REPRODUCED,
    WITHIN_NOISE,
    _one_rep_caveat,
    claim_ablations,
    claim_attacks,
    claim_best_clean_ds,
    claim_lambda_rows,
    claim_penalties,
    is_ablation,
    rate_lower_p,
    verdict,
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
    ((1, 2), (0, 1), WITHIN_NOISE, "no significant difference"),  # fewer, but within Poisson noise
    ((12, 1), (0, 7), PARTLY, "(12 vs 1; more, p = 0.00"),  # one fewer, one more
    ((12, 1), (3, 2), NOT_REPRODUCED, "(12 vs 1; more, p = 0.00"),  # one more, one within noise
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
    star = claim_best_clean_ds(pd.concat([table, _clean({"interfuser_pid": 70.0})]))
    assert star.verdict == REPRODUCED and "interfuser_pid" not in star.evidence, "Table 4's Interfuser* is not a Table 1 row"
    ablations = claim_ablations(table)
    assert ablations.verdict == PARTLY and "vs pcsg_no_csg DS 50.00" in ablations.evidence
    assert claim_ablations(table.assign(DS=[60.0, 55.0, 50.0, 45.0])).verdict == REPRODUCED
    assert claim_ablations(table[table.model != "pcsg_no_csg"].assign(DS=[60.0, 55.0, 45.0])).verdict == PARTLY  # one not measured
    assert claim_ablations(table[table.model == "transfuser_plus"]).verdict == NOT_MEASURED


@pytest.mark.parametrize(("directions", "expected"), [
    ([1, 1], REPRODUCED), ([0, 0], WITHIN_NOISE), ([1, 0], PARTLY), ([1, -1], PARTLY), ([0, -1], NOT_REPRODUCED),
    ([-1], NOT_REPRODUCED),
])
def test_a_claim_is_reproduced_only_where_every_comparison_holds_beyond_noise(directions, expected):
    assert verdict(directions) == expected


def _episodes(model: str, ds: list[float], attack: str = "clean", ip: list[float] | None = None) -> list[EpisodeResult]:
    """Finished episodes of ``model`` on routes r0, r1, ... with these route scores."""
    ip = ip or [1.0] * len(ds)
    return [EpisodeResult(EpisodeSpec(model, attack, "long", f"r{i}", 0, i, "h", {}), "ok", {},
                          {"driving_score": d, "infraction_penalty": p}, [], {}, {}) for i, (d, p) in enumerate(zip(ds, ip))]


def _groups(**ds: list[float]) -> dict:
    return {(m, "clean", "long"): _episodes(m, v) for m, v in ds.items()}


def test_the_clean_ranking_is_decided_by_the_paired_interval():
    table = _clean({"pcsg": 50.0, "transfuser_plus": 40.0})
    steady = claim_best_clean_ds(table, _groups(pcsg=[52, 48, 51, 49, 50] * 2, transfuser_plus=[41, 39, 42, 38, 40] * 2))
    assert steady.verdict == REPRODUCED and "pcsg - transfuser_plus: DS +10.00, 95% CI [+" in steady.evidence
    assert "(beyond noise)" in steady.evidence
    noisy = claim_best_clean_ds(table, _groups(pcsg=[90, 10, 90, 10, 50] * 2, transfuser_plus=[10, 90, 10, 90, 0] * 2))
    assert noisy.verdict == WITHIN_NOISE and "(within noise)" in noisy.evidence
    assert claim_best_clean_ds(table).verdict == REPRODUCED, "without episodes: the ordering of the means"
    behind = claim_best_clean_ds(table.assign(DS=[40.0, 50.0]), _groups(pcsg=[41, 39, 42, 38, 40] * 2, transfuser_plus=[52, 48, 51, 49, 50] * 2))
    assert behind.verdict == NOT_REPRODUCED and "transfuser_plus is best" in behind.evidence
    few = claim_best_clean_ds(table, _groups(pcsg=[70, 70], transfuser_plus=[50, 50]))  # two smoke routes: CI [+20, +20]
    assert few.verdict == WITHIN_NOISE and "over 2 paired episodes (too few to test: fewer than 10)" in few.evidence


def test_the_attack_claim_compares_ds_and_is_each_with_its_best_rival():
    table = pd.DataFrame({"model": ["pcsg", "interfuser"], "attack_name": "dot", "attack": "dot[pcsg]", "suite": "long",
                          "DS": [45.0, 40.0], "IS": [0.50, 0.60], "DS_std": math.nan, "IS_std": math.nan, "reps": 1})
    groups = {("pcsg", "dot[pcsg]", "long"): _episodes("pcsg", [46, 44, 45, 46, 44] * 2, "dot[pcsg]", [0.5] * 10),
              ("interfuser", "dot[pcsg]", "long"): _episodes("interfuser", [41, 39, 40, 41, 39] * 2, "dot[pcsg]", [0.6] * 10)}
    claim = claim_attacks(table, groups)
    assert claim.verdict == PARTLY, "highest DS beyond noise, lower IS beyond noise"
    assert "highest DS, not highest IS" in claim.evidence and "pcsg - interfuser: IS -0.100" in claim.evidence
    assert "fgsm not measured" in claim.evidence


def test_the_attack_claim_says_what_the_attack_costs_pcsg_against_its_rival():
    """On the committed fair-zoo cells: pcsg and transfuser_plus clean and under the authors' FGSM
    on long. The verdict is about levels under attack; the evidence adds the paired difference of
    the two drops, which a table without the clean episodes cannot give."""
    from pathlib import Path

    from robustdrive.report.data import load_runs, summary_table

    runs = Path(__file__).resolve().parents[2] / "reports/fair_zoo/runs"
    cells = ["pcsg-clean-long-236b6700", "pcsg-fgsm@0.01,loss=authors_ref-long-c220729a",
             "transfuser_plus-clean-long-83469c2c", "transfuser_plus-fgsm@0.01,loss=authors_ref-long-6dea10ad"]
    pool = load_runs([runs / c for c in cells])
    table, groups = summary_table(pool), pool.groups()
    evidence = claim_attacks(table, groups).evidence
    assert ("the attack costs pcsg DS -37.32 and transfuser_plus -13.65, a difference of -23.67, 95% CI" in evidence
            and "over 30 paired episodes (beyond noise)" in evidence)
    attacked_only = {k: v for k, v in groups.items() if k[1] != "clean"}
    assert "the attack costs" not in claim_attacks(table, attacked_only).evidence, "no clean episodes: no drop to compare"


def test_the_lambda_claim_compares_pcsg_with_every_measured_lambda_row():
    assert all(is_ablation(m) for m in LAMBDA_ROWS), "lambda rows are not Table 1 rivals"
    two = _clean({"pcsg": 60.0, "pcsg_lambda1_0.3": 55.0, "pcsg_lambda3_0.7": 50.0})
    claim = claim_lambda_rows(two)
    assert claim.verdict == PARTLY and "vs pcsg_lambda1_0.3 DS 55.00" in claim.evidence
    assert "pcsg_lambda1_0.7, pcsg_lambda2_0.03, pcsg_lambda2_0.07, pcsg_lambda3_0.3 not measured" in claim.evidence
    every = _clean({"pcsg": 60.0, **{m: 50.0 for m in LAMBDA_ROWS}})
    assert claim_lambda_rows(every).verdict == REPRODUCED
    assert claim_lambda_rows(every.assign(DS=[40.0] + [50.0] * 6)).verdict == NOT_REPRODUCED
    assert claim_lambda_rows(_clean({"pcsg": 60.0, "transfuser": 50.0})).verdict == NOT_MEASURED
    assert "lambda1 = 0.3 56.80" in claim.paper


def test_the_attack_claim_counts_the_papers_table_4_rivals_where_they_ran():
    table = pd.DataFrame({"model": ["pcsg", "interfuser_pid", "interfuser"], "attack_name": "dot", "attack": "dot[pcsg]",
                          "suite": "long", "DS": [45.0, 30.0, 60.0], "IS": [0.50, 0.40, 0.70], "DS_std": math.nan,
                          "IS_std": math.nan, "reps": 1})
    claim = claim_attacks(table)
    assert claim.verdict == PARTLY, "Interfuser* (PID) is Table 4's InterFuser; fgsm not measured"
    assert "(others: interfuser_pid DS 30.00" in claim.evidence
    assert "not a Table 4 row, so not counted: interfuser DS 60.00" in claim.evidence
    assert claim_attacks(table[table.model != "interfuser_pid"]).evidence.count("not counted") == 0, "no Table 4 rival: every model"


def test_the_attack_claim_is_decided_by_the_authors_fgsm_and_dot_fit_where_they_ran():
    rows = [("pcsg", "fgsm", "fgsm@0.01,loss=authors_ref", 30.0), ("transfuser_plus", "fgsm", "fgsm@0.01,loss=authors_ref", 20.0),
            ("pcsg", "fgsm", "fgsm@0.01", 5.0), ("transfuser_plus", "fgsm", "fgsm@0.01", 10.0),
            ("pcsg", "dot", "dot,preset=pcsg,fit=authors", 40.0), ("transfuser_plus", "dot", "dot,preset=pcsg,fit=authors", 10.0),
            ("pcsg", "dot", "dot,preset=pcsg", 20.0), ("transfuser_plus", "dot", "dot,preset=pcsg", 30.0)]
    table = pd.DataFrame({"model": [r[0] for r in rows], "attack_name": [r[1] for r in rows], "attack": [r[2] for r in rows],
                          "suite": "long", "DS": [r[3] for r in rows], "IS": 0.5, "DS_std": math.nan, "IS_std": math.nan, "reps": 1})
    claim = claim_attacks(table)
    assert claim.verdict == REPRODUCED, "P-CSG leads under the authors' two attacks; the other variants are asides"
    assert "fgsm@0.01 on long is not the authors' FGSM, so not counted" in claim.evidence
    assert "dot,preset=pcsg on long is not the authors' Dot sticker fit, so not counted" in claim.evidence
    shipped_only = claim_attacks(table[table.attack != "dot,preset=pcsg,fit=authors"])
    assert shipped_only.verdict == PARTLY and "dot,preset=pcsg on long: P-CSG" in shipped_only.evidence, \
        "without the authors' fit the shipped sticker's rows decide the Dot half"
