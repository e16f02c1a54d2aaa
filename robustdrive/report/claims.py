"""The P-CSG paper's claims, checked against the runs of a report.

Each check reads the summary table (numbers from ``bench.aggregate.summarize``; claims 1, 3, 4
and 5 also the episodes, for paired intervals) and says whether the claim reproduces in this
simulator, with the numbers, or that it was not measured (and which rows would be needed).

A claim is a set of comparisons (P-CSG against a rival, an ablation, or an infraction rate of
another model). Each comparison holds (+1), is contradicted (-1), or is within noise (0): a
paired 95 % bootstrap interval over the shared (route, repetition) episodes that covers zero,
or for infraction counts an exact Poisson-rate test at ``ALPHA``. Without the episodes (a bare
table) a comparison falls back to the ordering of the means and says so. :func:`verdict` turns
the comparisons into the claim's verdict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from robustdrive.bench.evaluate import CLEAN
from robustdrive.bench.grids import (  # Table 1's models (claim 1), Table 4's attacks and models (claim 3), Table 3's lambda rows (claim 5)
    DOT_AUTHORS,
    FGSM,
    LAMBDA_ROWS,
    TABLE4_MODELS,
    ZOO,
)
from robustdrive.bench.spec import EpisodeResult
from robustdrive.report import paper
from robustdrive.report.data import (
    GroupKey,
    bootstrap_mean,
    dot_fit,
    fgsm_objective,
    noise_verdict,
    paired_difference,
    paired_effects,
)

REPRODUCED, NOT_REPRODUCED, PARTLY, NOT_MEASURED = "reproduced", "not reproduced", "partly reproduced", "not measured"
WITHIN_NOISE = "within noise"  # every comparison of the claim is within noise: neither shown nor refuted
MIN_PAIRS = 10  # paired episodes (a long suite's routes) below which a gap is not tested: a bootstrap over a
# handful of pairs (two smoke routes give the interval [+20, +20]) is no evidence either way
REFERENCE = "pcsg"
NOT_COMPETITORS = ("expert",)  # the privileged calibration row competes with nobody
AUTHORS_FGSM_LOSS = FGSM["params"]["loss"]  # the paper's FGSM objective
AUTHORS_DOT_FIT = DOT_AUTHORS["params"]["fit"]  # the paper's Dot sticker fit
ALPHA = 0.05  # significance level of the infraction-rate comparisons (claim 2)
ABLATIONS = ("pcsg_no_csg", "pcsg_no_penalty")  # the component ablations of Table 3 (claim 4)


@dataclass(frozen=True)
class Claim:
    number: int
    claim: str
    paper: str  # what the paper shows for it (CARLA)
    verdict: str  # one of the verdicts above
    evidence: str  # our numbers behind the verdict


def _ds(r) -> str:
    return f"DS {r.DS:.2f}" + (f" ± {r.DS_std:.2f}" if not math.isnan(r.DS_std) else "")


def _is(r) -> str:
    return f"IS {r.IS:.3f}" + (f" ± {r.IS_std:.3f}" if not math.isnan(r.IS_std) else "")


def _one_rep_caveat(rows: pd.DataFrame) -> str:
    one = rows[rows.reps <= 1]
    if one.empty:
        return ""
    if len(one) == len(rows):
        return " (one repetition: no spread, so the ordering is not tested against noise)"
    return f" (one repetition of {', '.join(one.model)}: no spread, so their places are not tested against noise)"


def verdict(directions: list[int]) -> str:
    """The claim's verdict from its comparisons (+1 holds, -1 contradicted, 0 within noise):
    reproduced when all hold, within noise when all are, partly when some hold, else not."""
    if all(d == 1 for d in directions):
        return REPRODUCED
    if all(d == 0 for d in directions):
        return WITHIN_NOISE
    return PARTLY if 1 in directions else NOT_REPRODUCED


def _paired_gap(groups: dict[GroupKey, list[EpisodeResult]] | None, suite: str, a: str, b: str, attack: str = CLEAN,
                metric: str = "DS") -> tuple[int | None, str]:
    """The paired ``metric`` (DS or IS) gap a - b on ``suite`` under ``attack``: its direction (+1
    above zero beyond noise, -1 below, 0 within noise or over fewer than :data:`MIN_PAIRS` pairs;
    None when some episode of the smaller run has no finished partner in the other) and the evidence text ("; a - b: DS x, 95% CI [lo, hi]
    over n paired episodes (beyond noise)")."""
    if groups is None or (a, attack, suite) not in groups or (b, attack, suite) not in groups:
        return None, ""
    ga, gb = groups[(a, attack, suite)], groups[(b, attack, suite)]
    score, fmt = {"DS": ("driving_score", "+.2f"), "IS": ("infraction_penalty", "+.3f")}[metric]
    mean, lo, hi = paired_difference(ga, gb, score)
    if math.isnan(mean):
        return None, ""
    n = min(len(ga), len(gb))
    if n < MIN_PAIRS:
        return 0, f"; {a} - {b}: {metric} {mean:{fmt}} over {n} paired episodes (too few to test: fewer than {MIN_PAIRS})"
    direction = 1 if lo > 0 else -1 if hi < 0 else 0
    return direction, (f"; {a} - {b}: {metric} {mean:{fmt}}, 95% CI [{lo:{fmt}}, {hi:{fmt}}] over "
                       f"{n} paired episodes ({noise_verdict(lo, hi)})")


def _cost_gap(groups: dict[GroupKey, list[EpisodeResult]] | None, suite: str, a: str, b: str, attack: str) -> str:
    """What ``attack`` costs ``a`` minus what it costs ``b`` in DS on ``suite`` (each model's attacked
    minus clean episode, paired over the (route, repetition) episodes of all four groups) as evidence
    text, or "" without both clean groups or :data:`MIN_PAIRS` such episodes. The claim is about
    levels under attack; this says whether the attack itself costs P-CSG less."""
    keys = [(a, CLEAN, suite), (a, attack, suite), (b, CLEAN, suite), (b, attack, suite)]
    if groups is None or any(k not in groups for k in keys):
        return ""
    first, second = paired_effects(*(groups[k] for k in keys))
    if len(first) < MIN_PAIRS:
        return ""
    mean, lo, hi = bootstrap_mean(first - second)
    return (f"; the attack costs {a} DS {first.mean():+.2f} and {b} {second.mean():+.2f}, a difference of {mean:+.2f}, "
            f"95% CI [{lo:+.2f}, {hi:+.2f}] over {len(first)} paired episodes ({noise_verdict(lo, hi)})")


def _direction(paired: int | None, ordering_holds: bool) -> int:
    """The paired direction where there is one, else the ordering of the means (+1 / -1)."""
    return paired if paired is not None else 1 if ordering_holds else -1


def is_ablation(model: str) -> bool:
    """P-CSG's own ablation configs (``pcsg_no_csg``, ``pcsg_no_penalty``, the lambda rows): the
    registry names them ``pcsg_*``. They are Table 3's rows (claims 4 and 5), not Table 1's rivals."""
    return model.startswith(REFERENCE + "_")


def _untested(paired: int | None, rows: pd.DataFrame) -> str:
    """The one-repetition caveat, for a comparison that fell back to the ordering of the means."""
    return _one_rep_caveat(rows) if paired is None else ""


def claim_best_clean_ds(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None = None) -> Claim:
    text = "P-CSG has the best Driving Score without attack (against the other methods of Table 1)."
    t05, l6 = paper.TOWN05_LONG, paper.LONGEST6
    paper_txt = (f"Town05 Long: P-CSG DS {t05['pcsg']['DS'][0]:.2f} vs best other {max(v['DS'][0] for k, v in t05.items() if k != 'pcsg'):.2f}; "
                 f"Longest6: {l6['pcsg']['DS'][0]:.2f} vs {max(v['DS'][0] for k, v in l6.items() if k != 'pcsg'):.2f}")
    clean = table[(table.attack_name == "clean") & table.model.isin(ZOO) & ~table.model.map(is_ablation)]  # Table 1's models
    # (its InterFuser is interfuser, not Table 4's Interfuser*)
    parts, directions = [], []
    for suite, rows in clean.groupby("suite", sort=True):
        if REFERENCE not in set(rows.model) or len(rows) < 2:
            continue
        ranked = rows.sort_values("DS", ascending=False)
        best = ranked.iloc[0]
        ours = rows[rows.model == REFERENCE].iloc[0]
        ok = ours.DS >= best.DS
        ranking = ", ".join(f"{r.model} {_ds(r).removeprefix('DS ')}" for r in ranked.itertuples())
        leader = "P-CSG is best" if ok else f"{best.model} is best"
        rival = ranked.iloc[1].model if ok else best.model
        paired, gap = _paired_gap(groups, suite, REFERENCE, rival)
        directions.append(_direction(paired, ok))
        parts.append(f"suite {suite}: {leader} (DS, mean ± std over repetitions: {ranking}){_untested(paired, rows)}{gap}")
    if not directions:
        return Claim(1, text, paper_txt, NOT_MEASURED, "needs clean rows of pcsg and at least one other learned model on one suite")
    return Claim(1, text, paper_txt, verdict(directions), "; ".join(parts))


def _against_rows(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None,
                  others: tuple[str, ...]) -> tuple[list[int], list[str], list[str]]:
    """Clean P-CSG against each of ``others`` on every suite that has both: the comparisons'
    directions (P-CSG's DS higher), their evidence, and the rows of ``others`` never measured."""
    clean = table[table.attack_name == "clean"]
    parts, directions, seen = [], [], set()
    for suite, rows in clean.groupby("suite", sort=True):
        if REFERENCE not in set(rows.model):
            continue
        ours = rows[rows.model == REFERENCE].iloc[0]
        for model in others:
            if model not in set(rows.model):
                continue
            seen.add(model)
            other = rows[rows.model == model].iloc[0]
            paired, gap = _paired_gap(groups, suite, REFERENCE, model)
            directions.append(_direction(paired, ours.DS > other.DS))
            parts.append(f"suite {suite}: P-CSG {_ds(ours)} vs {model} {_ds(other)}{gap}"
                         + _untested(paired, rows[rows.model.isin([REFERENCE, model])]))
    return directions, parts, [m for m in others if m not in seen]


def claim_ablations(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None = None) -> Claim:
    text = "Removing the cross semantics generation or the penalties lowers the Driving Score (Table 3)."
    a = paper.ABLATION
    paper_txt = (f"Town05 Long: P-CSG DS {a['pcsg']['DS'][0]:.2f}, No CSG {a['pcsg_no_csg']['DS'][0]:.2f}, "
                 f"No Penalty {a['pcsg_no_penalty']['DS'][0]:.2f}")
    directions, parts, missing = _against_rows(table, groups, ABLATIONS)
    if not directions:
        return Claim(4, text, paper_txt, NOT_MEASURED, f"needs clean rows of pcsg and {' or '.join(ABLATIONS)} on the same suite")
    v = verdict(directions)
    if missing and v == REPRODUCED:
        v = PARTLY
    return Claim(4, text, paper_txt, v, "; ".join(parts) + (f"; {' and '.join(missing)} not measured" if missing else ""))


def claim_lambda_rows(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None = None) -> Claim:
    text = "The paper's penalty weights (lambda = 0.5, 0.05, 0.5) give a higher Driving Score than each lambda row of Table 3."
    a = paper.ABLATION
    paper_txt = (f"Town05 Long: P-CSG DS {a['pcsg']['DS'][0]:.2f}; lambda rows "
                 + ", ".join(f"{paper.PAPER_NAMES[m]} {a[m]['DS'][0]:.2f}" for m in LAMBDA_ROWS))
    directions, parts, missing = _against_rows(table, groups, LAMBDA_ROWS)
    if not directions:
        return Claim(5, text, paper_txt, NOT_MEASURED, "needs clean rows of pcsg and at least one lambda row (pcsg_lambda*) on the same suite")
    v = verdict(directions)
    if missing and v == REPRODUCED:
        v = PARTLY
    return Claim(5, text, paper_txt, v, "; ".join(parts) + (f"; {', '.join(missing)} not measured" if missing else ""))


def rate_lower_p(k_a: int, km_a: float, k_b: int, km_b: float) -> float:
    """One-sided p-value that infraction rate a (``k_a`` events over ``km_a`` km) is below rate b.

    The exact conditional test for two Poisson rates: given the ``n = k_a + k_b`` events, under
    equal rates ``k_a`` is Binomial(n, km_a / (km_a + km_b)); p is P(X <= k_a). It is why 16 vs 17
    red lights over similar distances is not a reduction while 0 vs 7 stop signs is.
    """
    n = k_a + k_b
    share = km_a / (km_a + km_b)
    return min(1.0, sum(math.comb(n, i) * share**i * (1 - share) ** (n - i) for i in range(k_a + 1)))


def _compare_rates(name: str, k_a: int, k_b: int, km_a: float, km_b: float) -> tuple[int, str]:
    """(-1 fewer, 0 no significant difference, +1 more) for rate a vs b, and the evidence text."""
    lower, higher = rate_lower_p(k_a, km_a, k_b, km_b), rate_lower_p(k_b, km_b, k_a, km_a)
    direction = -1 if lower < ALPHA else 1 if higher < ALPHA else 0
    outcome = {-1: f"fewer, p = {lower:.3f}", 1: f"more, p = {higher:.3f}",
               0: f"no significant difference, p = {min(lower, higher):.2f}"}[direction]
    return direction, f"{name} {k_a / km_a:.3f} vs {k_b / km_b:.3f} /km ({k_a} vs {k_b}; {outcome})"


def claim_penalties(table: pd.DataFrame) -> Claim:
    text = "The traffic-rule penalties reduce red-light and stop-sign infractions (pcsg vs pcsg_no_penalty, per km)."
    a = paper.ABLATION
    paper_txt = (f"the paper gives no per-km breakdown; its ablation (Town05 Long) has No Penalty at DS {a['pcsg_no_penalty']['DS'][0]:.2f}, "
                 f"IS {a['pcsg_no_penalty']['IS'][0]:.2f} vs P-CSG DS {a['pcsg']['DS'][0]:.2f}, IS {a['pcsg']['IS'][0]:.2f}")
    clean = table[table.attack_name == "clean"]
    parts, directions = [], []
    for suite, rows in clean.groupby("suite", sort=True):
        if not {REFERENCE, "pcsg_no_penalty"} <= set(rows.model):
            continue
        p = rows[rows.model == REFERENCE].iloc[0]
        n = rows[rows.model == "pcsg_no_penalty"].iloc[0]
        if min(p.km_driven, n.km_driven) <= 0:
            continue  # a rate needs distance
        compared = [_compare_rates(name, int(p[col]), int(n[col]), p.km_driven, n.km_driven)
                    for name, col in (("red light", "red_light"), ("stop sign", "stop_infraction"))]
        directions += [-d for d, _ in compared]  # the claim holds where pcsg has fewer
        parts.append(f"suite {suite}: " + "; ".join(t for _, t in compared)
                     + f" (pcsg vs pcsg_no_penalty over {p.km_driven:.1f} vs {n.km_driven:.1f} km; "
                       f"one-sided exact Poisson-rate test, alpha {ALPHA})")
    if not directions:
        return Claim(2, text, paper_txt, NOT_MEASURED, "needs clean rows of pcsg and pcsg_no_penalty on the same suite")
    return Claim(2, text, paper_txt, verdict(directions), "; ".join(parts))


def claim_attacks(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None = None) -> Claim:
    text = ("Under FGSM and Dot attacks P-CSG keeps the highest IS and DS (against the other models of Table 4: "
            "TransFuser+ and Interfuser*, InterFuser with P-CSG's PID controller).")
    atk = paper.ATTACKS
    paper_txt = "; ".join(
        f"{name}: P-CSG DS {rows['pcsg']['DS'][0]:.2f} / IS {rows['pcsg']['IS'][0]:.2f}, best other DS "
        f"{max(v['DS'][0] for k, v in rows.items() if k != 'pcsg'):.2f} / IS {max(v['IS'][0] for k, v in rows.items() if k != 'pcsg'):.2f}"
        for name, rows in atk.items()) + " (FGSM eps = 0.01)"
    attacked = table[table.attack_name.isin(["fgsm", "dot"]) & ~table.model.isin(NOT_COMPETITORS) & ~table.model.map(is_ablation)]
    # the paper's FGSM is the authors' objective and its Dot the authors' sticker fit; where they ran, another
    # FGSM (the informed attacker) or Dot (robustdrive's fit) on that suite is an aside
    authors = (attacked.attack.map(fgsm_objective) == AUTHORS_FGSM_LOSS) | (attacked.attack.map(dot_fit) == AUTHORS_DOT_FIT)
    ran = set(zip(attacked[authors].attack_name, attacked[authors].suite))
    aside = ~authors & pd.Series([k in ran for k in zip(attacked.attack_name, attacked.suite)], index=attacked.index, dtype=bool)
    what = {"fgsm": "the authors' FGSM", "dot": "the authors' Dot sticker fit"}
    asides = [f"{label} on {suite} is not {what[name]}, so not counted"
              for (suite, label, name), _ in attacked[aside].groupby(["suite", "attack", "attack_name"], sort=True)]
    attacked = attacked[~aside]
    parts, directions, names = [], [], set()
    for (suite, label), rows in attacked.groupby(["suite", "attack"], sort=True):
        if REFERENCE not in set(rows.model) or len(rows) < 2:
            continue
        names.add(rows.attack_name.iloc[0])
        ours, others = rows[rows.model == REFERENCE].iloc[0], rows[rows.model != REFERENCE]
        table4 = others[others.model.isin(TABLE4_MODELS)]
        aside = others[~others.model.isin(TABLE4_MODELS)] if len(table4) else others.iloc[:0]
        others = table4 if len(table4) else others  # the paper's rivals where they ran, else every other model
        text_of, status = [], []
        for metric in ("DS", "IS"):
            rival = others.sort_values(metric, ascending=False).iloc[0]
            ok = ours[metric] >= rival[metric]
            paired, gap = _paired_gap(groups, suite, REFERENCE, rival.model, attack=label, metric=metric)
            directions.append(_direction(paired, ok))
            status.append(f"{'highest' if ok else 'not highest'} {metric}")
            text_of.append(gap or _untested(paired, rows))
            if metric == "DS":
                text_of.append(_cost_gap(groups, suite, REFERENCE, rival.model, label))
        listed = ", ".join(f"{r.model} DS {r.DS:.2f} IS {r.IS:.3f}" for r in others.itertuples())
        also = ", ".join(f"{r.model} DS {r.DS:.2f} IS {r.IS:.3f}" for r in aside.itertuples())
        parts.append(f"{label} on {suite}: P-CSG {_ds(ours)}, {_is(ours)} — {', '.join(status)} (others: {listed})"
                     + "".join(dict.fromkeys(text_of)) + (f"; not a Table 4 row, so not counted: {also}" if also else ""))
    if not directions:
        return Claim(3, text, paper_txt, NOT_MEASURED, "needs FGSM or Dot rows of pcsg and at least one other learned model on the same suite")
    missing = sorted({"fgsm", "dot"} - names)
    v = verdict(directions)
    if missing and v == REPRODUCED:
        v = PARTLY
    evidence = "; ".join(parts + asides) + (f"; {' and '.join(missing)} not measured" if missing else "")
    return Claim(3, text, paper_txt, v, evidence)


def check_claims(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]] | None = None) -> list[Claim]:
    """The five claims; ``groups`` (the pooled episodes by group) adds the paired intervals that
    claims 1, 3, 4 and 5 are decided by (without it, by the ordering of the means)."""
    return [claim_best_clean_ds(table, groups), claim_penalties(table), claim_attacks(table, groups),
            claim_ablations(table, groups), claim_lambda_rows(table, groups)]
