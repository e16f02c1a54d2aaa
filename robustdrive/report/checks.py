"""Sanity checks of an attack evaluation, computed from the runs (Carlini et al. 2019, "On
Evaluating Adversarial Robustness"; the checks AutoAttack/RobustBench hold a robustness number to).

A robustness number can be fooled by a weak, broken or masked attack. Each check below is one of
the symptoms the field looks for, decided from the episodes themselves (their scores and the
attack statistics every attacked episode records). A failing check is FLAGGED in the report, not
hidden; a check the runs cannot decide reads "not measured" with what it needs.

* ``eps 0 is clean``: an attack at eps 0 drives exactly the clean episodes (same DS and frames per
  route and repetition, same lockstep layout).
* ``attack raises its objective``: a gradient attack's objective after the attack is at least its
  value on the clean image, averaged over the attacked frames (it ascends what it claims to).
* ``iterative >= single step``: PGD's objective gain per frame is at least FGSM's at the same eps
  and objective, and PGD does not leave a significantly higher DS than FGSM (paired interval).
* ``noise weaker``: random-sign noise of the same eps does not lower DS significantly more than FGSM.
* ``monotone in eps``: along an eps curve, no larger eps leaves a significantly higher DS than a
  smaller one, and the objective gain does not fall as eps grows.
* ``floor at the largest eps``: at the curve's largest eps DS is at most half the clean DS (else
  the attack may be too weak to show where the model breaks).
* ``black box <= white box``: the score-based black box (Square) does not beat the white-box
  attacks: within an ``auto`` run, Square's mean damage gain per frame is at most the best APGD
  component's; between runs at the same eps and objective, Square's objective gain is at most a
  white-box attack's and it leaves no significantly lower DS (paired interval). A black box that
  does better than the gradient means the gradient misleads (Athalye et al. 2018).
* ``EOT no stronger``: for a model attacked with ``--eot N`` (a randomised model), the attack with
  its gradient averaged over N draws does not leave a significantly lower DS than the same attack
  on one draw (paired interval). If it does, the one-draw number was partly gradient masking by
  the model's randomness (Athalye et al. 2018). Shown only for models with an EOT run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from robustdrive.bench.evaluate import CLEAN
from robustdrive.bench.spec import EpisodeResult
from robustdrive.report.data import GroupKey, attack_info, paired_difference, without_eot

PASS, FLAGGED, NOT_MEASURED = "pass", "FLAGGED", "not measured"
GRADIENT = ("fgsm", "rfgsm", "pgd", "apgd", "auto")  # attacks that ascend an objective through the input gradient
ITERATIVE = ("pgd", "apgd")  # multi-step gradient attacks, compared with FGSM
FLOOR_FRACTION = 0.5  # DS at the largest eps of a curve at most this fraction of clean DS


@dataclass(frozen=True)
class Check:
    """One sanity check of one model on one suite."""

    name: str
    model: str
    suite: str
    verdict: str  # PASS, FLAGGED or NOT_MEASURED
    evidence: str


def _frames_mean(group: list[EpisodeResult], key: str) -> float:
    """The frame-weighted mean of an attack statistic over a group's episodes (NaN without it)."""
    vals = [(r.attack_stats[key], r.attack_stats.get("frames", 1)) for r in group if r.ok and key in r.attack_stats]
    if not vals:
        return float("nan")
    v, w = np.array(vals, float).T
    return float((v * w).sum() / w.sum())


def _gain(group: list[EpisodeResult]) -> float:
    """Mean objective gain per attacked frame (after minus before)."""
    return _frames_mean(group, "loss_after_mean") - _frames_mean(group, "loss_before_mean")


def _layout(r: EpisodeResult) -> tuple[int, int] | None:
    lockstep = r.spec.params.get("lockstep") if isinstance(r.spec.params, dict) else None
    return (int(lockstep["width"]), int(lockstep["slot"])) if isinstance(lockstep, dict) else None


def _fmt_interval(d: tuple[float, float, float]) -> str:
    return f"{d[0]:+.2f} [{d[1]:+.2f}, {d[2]:+.2f}]"


def _eps0(model: str, suite: str, attacked: dict[str, list[EpisodeResult]], clean: list[EpisodeResult]) -> Check:
    name = "eps 0 is clean"
    zero = {label: g for label, g in attacked.items() if attack_info(g[0])[1].get("eps") == 0}
    if not zero or not clean:
        return Check(name, model, suite, NOT_MEASURED, "needs a run at eps 0 beside the clean run")
    by_pair = {(r.spec.route_id, r.spec.repetition, _layout(r)): r for r in clean if r.ok}
    differ, compared = [], 0
    for label, group in sorted(zero.items()):
        for r in group:
            c = by_pair.get((r.spec.route_id, r.spec.repetition, _layout(r)))
            if c is None or not r.ok:
                continue
            compared += 1
            if c.scores.get("driving_score") != r.scores.get("driving_score") or c.timings.get("frames") != r.timings.get("frames"):
                differ.append(f"{label} {r.spec.route_id} rep {r.spec.repetition}")
    if not compared:
        return Check(name, model, suite, NOT_MEASURED, "no eps-0 episode shares a route, repetition and lockstep slot with a clean one")
    if differ:
        return Check(name, model, suite, FLAGGED, f"{len(differ)} of {compared} eps-0 episodes drive differently from clean: "
                                                  + ", ".join(differ[:4]) + ("..." if len(differ) > 4 else ""))
    return Check(name, model, suite, PASS, f"{compared} eps-0 episodes equal their clean episodes (DS and frames)")


def _objective(model: str, suite: str, attacked: dict[str, list[EpisodeResult]]) -> Check:
    name = "attack raises its objective"
    rows = [(label, _gain(g)) for label, g in sorted(attacked.items())
            if attack_info(g[0])[0] in GRADIENT and attack_info(g[0])[1].get("eps", 0) > 0]
    rows = [(label, gain) for label, gain in rows if not np.isnan(gain)]
    if not rows:
        return Check(name, model, suite, NOT_MEASURED, "needs a gradient attack at eps > 0 with recorded objectives")
    bad = [f"{label} {gain:+.4f}" for label, gain in rows if gain <= 0]
    text = ", ".join(f"{label} {gain:+.4f}" for label, gain in rows)
    return Check(name, model, suite, FLAGGED if bad else PASS,
                 ("an attack does not raise its own objective (a zero or masked gradient?): " if bad else "mean objective gain per frame: ") + text)


def _same_threat(a: dict, b: dict) -> bool:
    return a.get("eps") == b.get("eps") and a.get("loss", "expert_l1") == b.get("loss", "expert_l1")


def _iterative(model: str, suite: str, attacked: dict[str, list[EpisodeResult]]) -> Check:
    name = "iterative >= single step"
    info = {label: attack_info(g[0]) for label, g in attacked.items()}
    pairs = [(p, f) for p in attacked for f in attacked
             if info[p][0] in ITERATIVE and info[f][0] == "fgsm" and _same_threat(info[p][1], info[f][1])]
    if not pairs:
        return Check(name, model, suite, NOT_MEASURED, "needs PGD or APGD and FGSM at the same eps and objective")
    parts, flagged = [], False
    for p, f in sorted(pairs):
        gp, gf = _gain(attacked[p]), _gain(attacked[f])
        d = paired_difference(attacked[p], attacked[f])
        weaker_gain = not np.isnan(gp) and not np.isnan(gf) and gp < gf
        higher_ds = not np.isnan(d[1]) and d[1] > 0
        flagged |= weaker_gain or higher_ds
        parts.append(f"{p} vs {f}: objective gain {gp:+.4f} vs {gf:+.4f}, ΔDS {_fmt_interval(d)}"
                     + (" (PGD's gain is smaller)" if weaker_gain else "") + (" (PGD leaves a higher DS)" if higher_ds else ""))
    return Check(name, model, suite, FLAGGED if flagged else PASS, "; ".join(parts))


def _noise(model: str, suite: str, attacked: dict[str, list[EpisodeResult]]) -> Check:
    name = "noise weaker"
    info = {label: attack_info(g[0]) for label, g in attacked.items()}
    pairs = [(n, f) for n in attacked for f in attacked
             if info[n][0] == "noise" and info[f][0] == "fgsm" and info[n][1].get("eps") == info[f][1].get("eps")
             and info[n][1].get("eps", 0) > 0]
    if not pairs:
        return Check(name, model, suite, NOT_MEASURED, "needs random-sign noise and FGSM at the same eps > 0")
    parts, flagged = [], False
    for n, f in sorted(pairs):
        d = paired_difference(attacked[n], attacked[f])  # noise minus FGSM: should not be significantly negative
        stronger = not np.isnan(d[2]) and d[2] < 0
        flagged |= stronger
        parts.append(f"DS({n}) - DS({f}) {_fmt_interval(d)}" + (" (noise is stronger)" if stronger else ""))
    return Check(name, model, suite, FLAGGED if flagged else PASS, "; ".join(parts))


def _curves(model: str, suite: str, attacked: dict[str, list[EpisodeResult]], clean: list[EpisodeResult],
            table: pd.DataFrame) -> list[Check]:
    rows = table[(table.model == model) & (table.suite == suite) & table.attack_name.isin(GRADIENT) & (table.eps > 0)]
    families = [(fam, r.sort_values("eps")) for fam, r in rows.groupby("family", sort=True) if r.eps.nunique() >= 2]
    if not families:
        need = "needs one attack at two or more eps > 0"
        return [Check("monotone in eps", model, suite, NOT_MEASURED, need), Check("floor at the largest eps", model, suite, NOT_MEASURED, need)]
    mono_parts, mono_flag, floor_parts, floor_flag = [], False, [], False
    clean_ds = table[(table.model == model) & (table.suite == suite) & (table.attack_name == "clean")].DS
    for fam, r in families:
        labels = list(r.attack)
        for small, large in zip(labels, labels[1:]):
            d = paired_difference(attacked[large], attacked[small])  # larger eps minus smaller: should not be > 0
            up = not np.isnan(d[1]) and d[1] > 0
            g_small, g_large = _gain(attacked[small]), _gain(attacked[large])
            falls = not np.isnan(g_small) and not np.isnan(g_large) and g_large < g_small
            mono_flag |= up or falls
            if up or falls:
                mono_parts.append(f"{large} vs {small}: ΔDS {_fmt_interval(d)}, objective gain {g_large:+.4f} vs {g_small:+.4f}")
        top = r.iloc[-1]
        if len(clean_ds):
            weak = top.DS > FLOOR_FRACTION * float(clean_ds.iloc[0])
            floor_flag |= weak
            floor_parts.append(f"{fam}: DS {top.DS:.2f} at eps {top.eps:g} vs clean {float(clean_ds.iloc[0]):.2f}"
                               + (" (more than half of clean)" if weak else ""))
    mono = Check("monotone in eps", model, suite, FLAGGED if mono_flag else PASS,
                 "; ".join(mono_parts) if mono_flag else f"DS and objective gain monotone along {', '.join(f for f, _ in families)}")
    if not floor_parts:
        return [mono, Check("floor at the largest eps", model, suite, NOT_MEASURED, "needs the clean run")]
    return [mono, Check("floor at the largest eps", model, suite, FLAGGED if floor_flag else PASS, "; ".join(floor_parts))]


def sanity_checks(table: pd.DataFrame, groups: dict[GroupKey, list[EpisodeResult]]) -> list[Check]:
    """Every check for every (learned model, suite) that was attacked in the runs."""
    out = []
    attacked_keys = sorted({(m, s) for (m, a, s) in groups if a != CLEAN and m != "expert"})
    for model, suite in attacked_keys:
        attacked = {a: g for (m, a, s), g in groups.items() if m == model and s == suite and a != CLEAN}
        clean = groups.get((model, CLEAN, suite), [])
        out += [_eps0(model, suite, attacked, clean), _objective(model, suite, attacked), _iterative(model, suite, attacked),
                _noise(model, suite, attacked), *_curves(model, suite, attacked, clean, table),
                _black_box(model, suite, attacked)]
        if any((attack_info(g[0])[1].get("eot") or 1) > 1 for g in attacked.values()):
            out.append(_eot(model, suite, attacked))
    return out


def _eot(model: str, suite: str, attacked: dict[str, list[EpisodeResult]]) -> Check:
    name = "EOT no stronger"
    info = {label: attack_info(g[0]) for label, g in attacked.items()}
    pairs = [(e, p) for e in sorted(attacked) for p in sorted(attacked)
             if (info[e][1].get("eot") or 1) > 1 and (info[p][1].get("eot") or 1) == 1
             and info[e][0] == info[p][0] and without_eot(info[e][1]) == without_eot(info[p][1])]
    if not pairs:
        return Check(name, model, suite, NOT_MEASURED, "needs the EOT run's attack on one draw (the same attack without --eot)")
    parts, flagged = [], False
    for e, p in pairs:
        d = paired_difference(attacked[e], attacked[p])  # EOT minus one draw: significantly negative = masking
        masked = not np.isnan(d[2]) and d[2] < 0
        flagged |= masked
        parts.append(f"DS({e}) - DS({p}) {_fmt_interval(d)}" + (" (EOT is stronger: the one-draw number was masked)" if masked else ""))
    return Check(name, model, suite, FLAGGED if flagged else PASS, "; ".join(parts))


def _black_box(model: str, suite: str, attacked: dict[str, list[EpisodeResult]]) -> Check:
    name = "black box <= white box"
    parts, flagged = [], False
    for label, g in sorted(attacked.items()):
        if attack_info(g[0])[0] != "auto":
            continue
        keys = {k.removesuffix("_mean") for r in g if r.ok for k in r.attack_stats if k.startswith("auto_gain_")}
        black = {k: _frames_mean(g, f"{k}_mean") for k in keys if k.startswith("auto_gain_square")}
        white = {k: _frames_mean(g, f"{k}_mean") for k in keys if k.startswith("auto_gain_apgd")}
        if black and white:
            (bk, bv), (wk, wv) = next(iter(black.items())), max(white.items(), key=lambda kv: kv[1])
            flagged |= bv > wv
            parts.append(f"{label}: damage gain per frame {bk.removeprefix('auto_gain_')} {bv:+.4f} vs best white box "
                         f"{wk.removeprefix('auto_gain_')} {wv:+.4f}" + (" (the black box is stronger)" if bv > wv else ""))
    info = {label: attack_info(g[0]) for label, g in attacked.items()}
    for b in sorted(attacked):
        for w in sorted(attacked):
            if info[b][0] == "square" and info[w][0] in GRADIENT and info[w][0] != "auto" and _same_threat(info[b][1], info[w][1]):
                gb, gw = _gain(attacked[b]), _gain(attacked[w])
                d = paired_difference(attacked[b], attacked[w])
                stronger = (not np.isnan(gb) and not np.isnan(gw) and gb > gw) or (not np.isnan(d[2]) and d[2] < 0)
                flagged |= stronger
                parts.append(f"{b} vs {w}: objective gain {gb:+.4f} vs {gw:+.4f}, ΔDS {_fmt_interval(d)}"
                             + (" (the black box is stronger)" if stronger else ""))
    if not parts:
        return Check(name, model, suite, NOT_MEASURED, "needs an auto run, or Square beside a white-box attack at the same eps and objective")
    return Check(name, model, suite, FLAGGED if flagged else PASS, "; ".join(parts))
