"""The report's sanity checks of an attack evaluation, each decided on hand-made runs."""

from __future__ import annotations

import pandas as pd
import pytest

from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.report.checks import FLAGGED, NOT_MEASURED, PASS, sanity_checks

ROUTES = 12


def _group(label: str, attack: dict | None, ds: list[float], *, gain: tuple[float, float] = (1.0, 1.5),
           frames: int = 100) -> list[EpisodeResult]:
    params = {"lockstep": {"width": 1, "slot": 0}, **({"attack": attack} if attack else {})}
    stats = {"frames": frames, "loss_before_mean": gain[0], "loss_after_mean": gain[1]} if attack else {}
    return [EpisodeResult(EpisodeSpec("pcsg", label, "long", f"long_{k:02d}", 0, 0, "h", params), "ok", {},
                          {"driving_score": d}, [], dict(stats), {"frames": frames + k}) for k, d in enumerate(ds)]


def _atk(name: str, eps: float, **extra) -> dict:
    return {"name": name, "params": {"eps": eps, **extra}}


def _checks(groups: dict[str, list[EpisodeResult]]) -> dict[str, object]:
    rows = []
    for label, g in groups.items():
        attack = g[0].spec.params.get("attack")
        name = attack["name"] if attack else "clean"
        eps = attack["params"].get("eps", float("nan")) if attack else 0.0
        family = name if not attack or "steps" not in attack["params"] else f"{name}(steps={attack['params']['steps']})"
        rows.append({"model": "pcsg", "suite": "long", "attack": label, "attack_name": name, "family": family,
                     "eps": eps, "DS": sum(r.scores["driving_score"] for r in g) / len(g)})
    keyed = {("pcsg", label, "long"): g for label, g in groups.items()}
    return {c.name: c for c in sanity_checks(pd.DataFrame(rows), keyed)}


CLEAN_DS = [60.0 + (k % 3) for k in range(ROUTES)]


def test_a_sound_evaluation_passes_every_check_it_can_decide():
    checks = _checks({
        "clean": _group("clean", None, CLEAN_DS),
        "fgsm@0": _group("fgsm@0", _atk("fgsm", 0.0), CLEAN_DS),
        "fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), [d - 20 for d in CLEAN_DS], gain=(1.0, 1.4)),
        "fgsm@0.05": _group("fgsm@0.05", _atk("fgsm", 0.05), [d - 50 for d in CLEAN_DS], gain=(1.0, 2.0)),
        "pgd10@0.01": _group("pgd10@0.01", _atk("pgd", 0.01, steps=10), [d - 30 for d in CLEAN_DS], gain=(1.0, 1.8)),
        "noise@0.01": _group("noise@0.01", _atk("noise", 0.01), [d - 2 for d in CLEAN_DS]),
    })
    assert {n: c.verdict for n, c in checks.items()} == {
        "eps 0 is clean": PASS, "attack raises its objective": PASS, "iterative >= single step": PASS,
        "noise weaker": PASS, "monotone in eps": PASS, "floor at the largest eps": PASS, "black box <= white box": NOT_MEASURED}


def test_eps_0_driving_another_episode_is_flagged():
    other = list(CLEAN_DS)
    other[3] += 1.0
    checks = _checks({"clean": _group("clean", None, CLEAN_DS), "fgsm@0": _group("fgsm@0", _atk("fgsm", 0.0), other)})
    assert checks["eps 0 is clean"].verdict == FLAGGED and "long_03" in checks["eps 0 is clean"].evidence


def test_a_masked_gradient_is_flagged():
    # a model that quantises its input has a zero gradient almost everywhere: FGSM's step is zero
    # and its objective does not move
    checks = _checks({"clean": _group("clean", None, CLEAN_DS),
                      "fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), CLEAN_DS, gain=(1.0, 1.0))})
    assert checks["attack raises its objective"].verdict == FLAGGED
    assert "fgsm@0.01 +0.0000" in checks["attack raises its objective"].evidence


def test_pgd_weaker_than_fgsm_is_flagged():
    checks = _checks({"fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), [10.0] * ROUTES, gain=(1.0, 1.5)),
                      "pgd10@0.01": _group("pgd10@0.01", _atk("pgd", 0.01, steps=10), [40.0 + k % 2 for k in range(ROUTES)],
                                           gain=(1.0, 1.2))})
    check = checks["iterative >= single step"]
    assert check.verdict == FLAGGED and "PGD's gain is smaller" in check.evidence and "PGD leaves a higher DS" in check.evidence


def test_noise_stronger_than_fgsm_is_flagged():
    checks = _checks({"fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), [50.0 + k % 2 for k in range(ROUTES)]),
                      "noise@0.01": _group("noise@0.01", _atk("noise", 0.01), [5.0 + k % 3 for k in range(ROUTES)])})
    assert checks["noise weaker"].verdict == FLAGGED


@pytest.mark.parametrize("large_ds,large_gain,flag", [(40.0, (1.0, 2.0), True), (5.0, (1.0, 1.2), True), (5.0, (1.0, 2.0), False)])
def test_a_curve_that_rises_with_eps_is_flagged(large_ds, large_gain, flag):
    checks = _checks({
        "clean": _group("clean", None, CLEAN_DS),
        "fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), [10.0 + k % 2 for k in range(ROUTES)], gain=(1.0, 1.5)),
        "fgsm@0.02": _group("fgsm@0.02", _atk("fgsm", 0.02), [large_ds + k % 3 for k in range(ROUTES)], gain=large_gain),
    })
    assert (checks["monotone in eps"].verdict == FLAGGED) == flag
    assert (checks["floor at the largest eps"].verdict == FLAGGED) == (large_ds > 30)


def test_without_the_runs_a_check_needs_it_is_not_measured():
    checks = _checks({"dot": _group("dot,preset=pcsg", {"name": "dot", "params": {}}, CLEAN_DS)})
    assert all(c.verdict == NOT_MEASURED for c in checks.values())
    assert "needs a run at eps 0" in checks["eps 0 is clean"].evidence


def _auto(square_gain: float, apgd_gains: tuple[float, float]) -> list[EpisodeResult]:
    g = _group("auto@0.01,ensemble=cheap", _atk("auto", 0.01, ensemble="cheap"), [d - 40 for d in CLEAN_DS], gain=(1.0, 2.0))
    for r in g:
        r.attack_stats.update({"auto_gain_apgd:expert_l1_mean": apgd_gains[0], "auto_gain_apgd:left_mean": apgd_gains[1],
                               "auto_gain_square:expert_l1_mean": square_gain})
    return g


@pytest.mark.parametrize("square_gain, verdict", [(0.3, PASS), (0.9, FLAGGED)])
def test_a_black_box_stronger_than_the_white_boxes_inside_auto_is_flagged(square_gain, verdict):
    checks = _checks({"clean": _group("clean", None, CLEAN_DS), "auto": _auto(square_gain, (0.5, 0.8))})
    check = checks["black box <= white box"]
    assert check.verdict == verdict and "apgd:left +0.8000" in check.evidence


@pytest.mark.parametrize("square_ds, verdict", [(+5.0, PASS), (-15.0, FLAGGED)])
def test_a_square_run_beating_fgsm_is_flagged(square_ds, verdict):
    fgsm = [d - 20 for d in CLEAN_DS]
    checks = _checks({"clean": _group("clean", None, CLEAN_DS), "fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), fgsm, gain=(1.0, 1.4)),
                      "square100@0.01": _group("square100@0.01", _atk("square", 0.01), [d + square_ds for d in fgsm], gain=(1.0, 1.2))})
    assert checks["black box <= white box"].verdict == verdict


@pytest.mark.parametrize("eot_ds, verdict", [(+1.0, PASS), (-25.0, FLAGGED)])
def test_eot_stronger_than_one_draw_is_flagged_as_masking(eot_ds, verdict):
    """A randomised model's FGSM on one draw against the same FGSM with its gradient averaged over
    8 draws: an EOT run leaving a significantly lower DS says the one-draw number was masked."""
    plain = [d - 10 + k % 2 for k, d in enumerate(CLEAN_DS)]
    checks = _checks({"clean": _group("clean", None, CLEAN_DS),
                      "fgsm@0.01,loss=authors_ref": _group("fgsm@0.01,loss=authors_ref", _atk("fgsm", 0.01, loss="authors_ref"), plain),
                      "fgsm@0.01,loss=authors_ref,eot=8": _group("fgsm@0.01,loss=authors_ref,eot=8",
                                                                 _atk("fgsm", 0.01, loss="authors_ref", eot=8),
                                                                 [d + eot_ds for d in plain]),
                      "fgsm@0.01,eot=8": _group("fgsm@0.01,eot=8", _atk("fgsm", 0.01, eot=8), [0.0] * ROUTES)})  # another objective: no pair
    check = checks["EOT no stronger"]
    assert check.verdict == verdict
    assert check.evidence.startswith("DS(fgsm@0.01,loss=authors_ref,eot=8) - DS(fgsm@0.01,loss=authors_ref) ")
    assert "DS(fgsm@0.01,eot=8)" not in check.evidence
    assert ("masked" in check.evidence) == (verdict == FLAGGED)


def test_the_eot_check_is_shown_for_models_with_an_eot_run_only():
    no_eot = _checks({"clean": _group("clean", None, CLEAN_DS), "fgsm@0.01": _group("fgsm@0.01", _atk("fgsm", 0.01), CLEAN_DS)})
    assert "EOT no stronger" not in no_eot
    alone = _checks({"fgsm@0.01,eot=4": _group("fgsm@0.01,eot=4", _atk("fgsm", 0.01, eot=4), CLEAN_DS)})
    assert alone["EOT no stronger"].verdict == NOT_MEASURED
