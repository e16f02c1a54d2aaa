"""The report's tables: built once from the summary table, rendered as document tables
(Markdown/HTML) and as LaTeX in the paper's layout (``tables.tex``).

Numbers are formatted from :func:`robustdrive.report.data.summary_table`, itself
``bench.aggregate.summarize``; nothing here computes a score. "Best" (bold) is per column among
the learned models of one attack block; the privileged expert is a calibration row and is never
bold.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable

import pandas as pd

from robustdrive.bench.aggregate import INFRACTION_HEADERS
from robustdrive.config import find_artifact
from robustdrive.report import paper
from robustdrive.report.data import INFRACTION_KEYS, INFRACTION_LABELS, METRICS, dot_fit, fgsm_objective, paired_verdict
from robustdrive.report.document import Table

DIGITS = {"DS": 2, "RC": 2, "IS": 3}
NOT_BEST = ("expert",)


def fmt(v: float, digits: int) -> str:
    return "n/a" if v is None or math.isnan(v) else f"{v:.{digits}f}"


def pm(m: float, s: float, digits: int) -> str:
    """"m ± s", or "m" where the std is undefined (one repetition)."""
    return fmt(m, digits) if s is None or math.isnan(s) else f"{fmt(m, digits)} ± {fmt(s, digits)}"


def signed(v: float, digits: int) -> str:
    return "" if v is None or math.isnan(v) else f"{v:+.{digits}f}"


def interval(lo: float, hi: float, digits: int) -> str:
    return "" if lo is None or math.isnan(lo) else f"[{lo:+.{digits}f}, {hi:+.{digits}f}]"


def blocks_of(t: pd.DataFrame) -> Iterable[tuple[str, pd.DataFrame]]:
    """(attack label, rows) in table order: clean first, then by attack family and eps."""
    for label in dict.fromkeys(t.attack):
        yield label, t[t.attack == label]


def best_rows(rows: pd.DataFrame, metric: str) -> set[int]:
    """Index labels of the rows holding the best value of ``metric`` among learned models (none
    when fewer than two learned models, or when they all tie)."""
    cand = rows[~rows.model.isin(NOT_BEST) & rows[metric].notna()]
    if len(cand) < 2:
        return set()
    top = cand[metric].max()
    if (cand[metric] == top).all():  # everyone ties: nothing to single out
        return set()
    return set(cand.index[cand[metric] == top])


# ------------------------------------------------------------------ document tables
def scores_table(table: pd.DataFrame, suite: str) -> Table:
    t = table[table.suite == suite]
    header = ["model", "attack", "reps", "episodes", "DS", "RC", "IS", "ΔDS", "ΔRC", "ΔIS", "ΔDS 95% CI"]
    rows, bold = [], set()
    for _label, block in blocks_of(t):
        best = {m: best_rows(block, m) for m in METRICS}
        for idx, r in block.iterrows():
            i = len(rows)
            planned = int(r.routes) * int(r.reps)
            episodes = f"{int(r.episodes)}" + (f" of {planned}" if int(r.episodes) != planned else "") + (f" ({int(r.failed)} failed)" if r.failed else "")
            rows.append([r.model, r.attack, str(int(r.reps)), episodes,
                         *(pm(r[m], r[f"{m}_std"], DIGITS[m]) for m in METRICS),
                         *(signed(r[f"d{m}"], DIGITS[m]) for m in METRICS), interval(r.dDS_lo, r.dDS_hi, 1)])
            bold |= {(i, 4 + k) for k, m in enumerate(METRICS) if idx in best[m]}
    caption = (f"Suite `{suite}`: mean ± std over repetitions (DS, RC in %, IS in [0, 1]); Δ = minus the same model's "
               "clean score over the same routes and repetitions (paired); its 95% CI is a bootstrap over those "
               "(route, repetition) pairs, shown when every pair finished. Bold: best learned model per attack. "
               "A missing or failed route counts 0, as on the leaderboard.")
    return Table(header, rows, bold, caption)


def against_table(paired: pd.DataFrame, suite: str, min_pairs: int) -> Table:
    """:func:`robustdrive.report.data.paired_against`'s rows of ``suite``: each model minus the
    reference under the same attack, with its intervals and whether DS differs beyond noise."""
    t = paired[paired.suite == suite]
    header = ["model", "attack", "pairs", "ΔDS", "ΔDS 95% CI", "ΔRC", "ΔRC 95% CI", "ΔIS", "ΔIS 95% CI", "DS difference"]
    rows = []
    for r in t.itertuples():
        verdict = paired_verdict(r.pairs, r.dDS_lo, r.dDS_hi, min_pairs)
        rows.append([r.model, r.attack, str(r.pairs),
                     *(x for m in METRICS for x in (signed(getattr(r, f"d{m}"), DIGITS[m]),
                                                    interval(getattr(r, f"d{m}_lo"), getattr(r, f"d{m}_hi"), DIGITS[m] - 1))),
                     verdict])
    reference = t.reference.iloc[0] if len(t) else ""
    return Table(header, rows, set(), f"Suite `{suite}`: each model minus `{reference}` under the same attack, paired over the "
                                      "(route, repetition) episodes both finished (the same seeds: the same traffic and "
                                      "scenarios); 95% percentile-bootstrap intervals over those pairs. Pairs of different CPUs "
                                      "(see the run table) are still pairs of the same route and seed.")


HALT_LABELS = {"red_light_stops": "red-light halts", "stop_sign_stops": "stop-sign halts"}  # aggregate.HALT_KEYS
CREEP_LABELS = {"creep_starts": "creep starts", "red_lights_creeping": "red lights creeping"}  # aggregate.CREEP_KEYS


def _per_km(row: dict, key: str) -> str:
    return f"{int(row[key])} ({fmt(row[f'{key}_per_km'], 2)}/km)"


def infractions_table(table: pd.DataFrame, suite: str) -> Table:
    t = table[table.suite == suite]
    header = ["model", "attack", "km driven", *(INFRACTION_LABELS[k] for k in INFRACTION_KEYS), *HALT_LABELS.values(),
              *CREEP_LABELS.values()]
    rows = []
    for r in t.itertuples():
        row = r._asdict()
        halts = ["—" if math.isnan(row.get(k, math.nan)) else _per_km(row, k) for k in HALT_LABELS]
        recorded = not math.isnan(row.get("creep_starts", math.nan))
        creep = [str(int(row["creep_starts"])), f"{int(row['red_lights_creeping'])} of {int(row['red_light'])}"] if recorded else ["—", "—"]
        rows.append([r.model, r.attack, f"{r.km_driven:.2f}", *(_per_km(row, k) for k in INFRACTION_KEYS), *halts, *creep])
    return Table(header, rows, set(), f"Suite `{suite}`: infraction counts over all episodes (per km driven). Halts are "
                                      "not infractions: the standstills before a red light and in a stop sign's zone (each time "
                                      "the speed falls below 0.1 m/s there, so a car inching up to the line halts "
                                      "several times). Creep starts: how often a controller with the creep "
                                      "rule (crawl after 55 s at a standstill unless the traffic-light head says red) began "
                                      "to creep; red lights creeping: the red lights of the red column it ran while creeping "
                                      "(— where the runs did not record them, or the controller has no creep rule).")


def _paper_pair(p: tuple[float, float] | None, digits: int) -> str:
    return "—" if p is None else pm(p[0], p[1], digits)


def paper_tables(table: pd.DataFrame) -> list[tuple[str, Table]]:
    """(heading, table) for every paper table our runs can stand beside: clean suites (Town05 Long
    with the ablation rows / Longest6) and the attack table (FGSM eps 0.01, Dot)."""
    out = []
    header = ["model", "DS CARLA (paper)", "DS this simulator", "RC CARLA (paper)", "RC this simulator",
              "IS CARLA (paper)", "IS this simulator"]

    def rows_for(ours: pd.DataFrame, ref: dict) -> list[list[str]]:
        rows = []
        models = list(ref) + [m for m in ours.model if m not in ref]
        for m in models:
            o = ours[ours.model == m]
            ref_row = ref.get(m)
            cells = [paper.PAPER_NAMES.get(m, m) + (f" (`{m}`)" if m in paper.PAPER_NAMES else "")]
            for metric in METRICS:
                cells.append(_paper_pair(ref_row[metric] if ref_row else None, DIGITS[metric]))
                cells.append(pm(o.iloc[0][metric], o.iloc[0][f"{metric}_std"], DIGITS[metric]) if len(o) else "not run")
            rows.append(cells)
        return rows

    for suite, (name, ref) in paper.SUITE_TABLES.items():
        ours = table[(table.suite == suite) & (table.attack_name == "clean")]
        if len(ours):
            out.append((f"Clean, suite `{suite}` vs the paper's {name} (+ ablation)" if suite == "long" else
                        f"Clean, suite `{suite}` vs the paper's {name}",
                        Table(header, rows_for(ours, ref), set(), f"CARLA (paper): the paper's {name} table. "
                              f"This simulator: suite `{suite}`. Models or ablations we did not run read \"not run\"; "
                              "models the paper did not report read \"—\".")))
    for name, ref in paper.ATTACKS.items():
        rows = table[table.attack_name == name]
        if name in paper.ATTACK_EPS:
            rows = rows[(rows.eps - paper.ATTACK_EPS[name]).abs() < 1e-9]
        for (suite, label), ours in rows.groupby(["suite", "attack"], sort=True):
            eps = f" (eps = {paper.ATTACK_EPS[name]})" if name in paper.ATTACK_EPS else ""
            if name == "fgsm":
                objective = fgsm_objective(label)
                eps += (", the authors' objective" if objective == "authors_ref" else
                        ", an informed attacker (the expert's plan as its target), not the paper's" if objective == "expert_l1" else "")
            if name == "dot":
                eps += (", the sticker fitted as the authors fit theirs" if dot_fit(label) == "authors" else
                        ", a sticker fitted by robustdrive's recipe (Adam on the waypoint objective), not the authors'")
            out.append((f"{name.upper()} attack{eps}: `{label}` on suite `{suite}` vs the paper's attack table",
                        Table(header, rows_for(ours, ref), set(), "CARLA (paper): Table \"Attack Results\". Its "
                              "\"Interfuser*\" drives with P-CSG's PID controller, as `interfuser_pid` does here; "
                              "`interfuser` drives with its own safety controller.")))
    return out


PENALTIES = {"lambda_red": "lambda1 (red light)", "lambda_speed": "lambda2 (curvature speed)",
             "lambda_stop": "lambda3 (stop sign)"}  # P-CSG's penalty-weight config fields, as Table 3 names them
COLLISIONS = ("collisions_vehicle", "collisions_pedestrian", "collisions_layout")


def _count_rate(r: pd.Series, cols: tuple[str, ...]) -> str:
    n = int(sum(r[c] for c in cols))
    return f"{n} ({fmt(n / r.km_driven if r.km_driven > 0 else math.nan, 2)}/km)"


def _card_config(model: str) -> dict | None:
    """The architecture config in ``model``'s card (the zoo's JSON beside its weights), or None."""
    path = find_artifact("models", f"{model}.json")
    return json.loads(path.read_text()).get("config") if path.is_file() else None


def penalty_weights_table(table: pd.DataFrame, suite: str = "long") -> Table | None:
    """Table 3's lambda rows regrouped by the penalty weight they change: per weight, the
    infractions per km next to DS, so a reader sees whether a penalty acts on the infraction it
    targets (does a larger lambda_1 run fewer red lights?). P-CSG's own weight sits in every
    group; No Penalty (all three 0, no label surgery) closes the table. The weights are read from
    the model cards: a row is a lambda row when its config differs from pcsg's in that one weight.
    None without a lambda row."""
    clean = table[(table.suite == suite) & (table.attack_name == "clean")].set_index("model")
    cfg = _card_config("pcsg")
    if "pcsg" not in clean.index or cfg is None:
        return None
    configs = {m: c for m in clean.index if m != "pcsg" and (c := _card_config(m)) is not None}
    # a field only one card has was added after the other card was written: it holds its default there
    changed = {m: {k for k in cfg.keys() & c.keys() if cfg[k] != c[k]} for m, c in configs.items()}

    def row(penalty: str, weight: str, model: str) -> list[str]:
        r = clean.loc[model]
        return [penalty, weight, model, str(int(r.reps)), f"{r.km_driven:.2f}", _count_rate(r, ("red_light",)),
                _count_rate(r, ("stop_infraction",)), _count_rate(r, COLLISIONS), pm(r.DS, r.DS_std, DIGITS["DS"])]

    rows = []
    for field_name, label in PENALTIES.items():
        varied = {m: configs[m][field_name] for m, keys in changed.items() if keys == {field_name}}
        if varied:
            weights = sorted({**varied, "pcsg": cfg[field_name]}.items(), key=lambda kv: kv[1])
            rows += [row(label, f"{w:g}" + (" (paper)" if m == "pcsg" else ""), m) for m, w in weights]
    if not rows:
        return None
    if "pcsg_no_penalty" in clean.index:
        rows.append(row("all three", "0, no label surgery", "pcsg_no_penalty"))
    header = ["penalty", "weight", "model", "reps", "km driven", "red light", "stop sign", "collisions", "DS"]
    return Table(header, rows, set(), (
        f"Suite `{suite}`, clean: infraction counts over all episodes (per km driven). lambda1 penalises "
        "waypoints past a red or yellow light's stop line, lambda3 planned speed over "
        f"{cfg['eps_stop_mps']:g} m/s in a stop-sign zone, lambda2 planned speed over {cfg['eps_speed_mps']:g} m/s in curves "
        "(no infraction of its own). Each lambda row changes one weight of P-CSG's "
        f"({cfg['lambda_red']:g}, {cfg['lambda_speed']:g}, {cfg['lambda_stop']:g})."))


# ------------------------------------------------------------------ LaTeX
_TEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def tex_escape(text: str) -> str:
    return "".join(_TEX_ESCAPES.get(c, c) for c in str(text))


def _tex_cell(m: float, s: float, digits: int, bold: bool) -> str:
    if m is None or math.isnan(m):
        return "n/a"
    mean = f"\\textbf{{{m:.{digits}f}}}" if bold else f"{m:.{digits}f}"
    return f"${mean}$" if s is None or math.isnan(s) else f"${mean} \\pm {s:.{digits}f}$"


_UNITS = r"$\%, \uparrow$ & $\%, \uparrow$ & $[0, 1], \uparrow$"
_HEAD = r"Driving score & Route compl. & Infrac. score"


def _label(*parts: str) -> str:
    return "tab:" + "-".join("".join(c if c.isalnum() else "-" for c in p) for p in parts)


def _reps_text(rows: pd.DataFrame) -> str:
    reps = sorted({int(r) for r in rows.reps})
    return ("1 repetition (no std)" if reps == [1] else
            f"{'/'.join(map(str, reps))} repetitions")


def latex_tables(table: pd.DataFrame, command: str | None = None) -> str:
    """``tables.tex``: per suite a clean table (Model | DS | RC | IS) and an attack table
    (Attack | Model | DS | RC | IS) in the paper's layout, plus infractions per km."""
    lines = ["% robustdrive report tables (plain tabular; mean $\\pm$ std over repetitions; bold: best learned model",
             "% per column within each attack block). Numbers from robustdrive.bench.aggregate.summarize."]
    if command:
        lines.append("% made by: " + tex_escape(command).replace("\n", " "))
    for suite in dict.fromkeys(table.suite):
        t = table[table.suite == suite]
        clean = t[t.attack_name == "clean"]
        attacked = t[t.attack_name != "clean"]
        s = tex_escape(suite)
        if len(clean):
            best = {m: best_rows(clean, m) for m in METRICS}
            lines += ["", r"\begin{table}[t]", r"\centering", r"\begin{tabular}{l c c c}", r"\hline",
                      f"Model & {_HEAD} \\\\", f" & {_UNITS} \\\\", r"\hline"]
            for idx, r in clean.iterrows():
                cells = [_tex_cell(r[m], r[f"{m}_std"], DIGITS[m], idx in best[m]) for m in METRICS]
                lines.append(f"{tex_escape(r.model)} & {' & '.join(cells)} \\\\")
            lines += [r"\hline", r"\end{tabular}",
                      f"\\caption{{Suite \\texttt{{{s}}}, no attack; {_reps_text(clean)}.}}",
                      f"\\label{{{_label(suite, 'clean')}}}", r"\end{table}"]
        if len(attacked):
            lines += ["", r"\begin{table}[t]", r"\centering", r"\begin{tabular}{l l c c c}", r"\hline",
                      f"Attack & Model & {_HEAD} \\\\", f" & & {_UNITS} \\\\"]
            for label, block in blocks_of(attacked):
                best = {m: best_rows(block, m) for m in METRICS}
                lines.append(r"\hline")
                for k, (idx, r) in enumerate(block.iterrows()):
                    cells = [_tex_cell(r[m], r[f"{m}_std"], DIGITS[m], idx in best[m]) for m in METRICS]
                    lines.append(f"{tex_escape(label) if k == 0 else ''} & {tex_escape(r.model)} & {' & '.join(cells)} \\\\")
            lines += [r"\hline", r"\end{tabular}",
                      f"\\caption{{Suite \\texttt{{{s}}}, attacked camera; {_reps_text(attacked)}.}}",
                      f"\\label{{{_label(suite, 'attacks')}}}", r"\end{table}"]
        keys = list(INFRACTION_KEYS)
        lines += ["", r"\begin{table}[t]", r"\centering", r"\begin{tabular}{l l c " + " ".join("c" for _ in keys) + "}", r"\hline",
                  "Model & Attack & km & " + " & ".join(tex_escape(INFRACTION_HEADERS[k]) for k in keys) + r" \\", r"\hline"]
        for r in t.itertuples():
            row = r._asdict()
            lines.append(f"{tex_escape(r.model)} & {tex_escape(r.attack)} & {r.km_driven:.2f} & "
                         + " & ".join(fmt(row[f"{k}_per_km"], 2) for k in keys) + r" \\")
        lines += [r"\hline", r"\end{tabular}",
                  f"\\caption{{Suite \\texttt{{{s}}}: infractions per km driven.}}",
                  f"\\label{{{_label(suite, 'infractions')}}}", r"\end{table}"]
    return "\n".join(lines) + "\n"
