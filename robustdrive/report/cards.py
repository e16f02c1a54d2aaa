"""Robustness cards and the leaderboard they make (RobustBench-style): one JSON card per (model,
threat model, suite) with the clean and the attacked DS/RC/IS, the paired ΔDS with its interval,
the sanity checks' verdicts, the weights' hash and where the numbers came from — read back and
ranked into a Markdown table by ``robustdrive leaderboard``.

A card is strict JSON (every parser reads it) in the format :data:`CARD_FORMAT`; :func:`read_card`
refuses anything else with a one-line error naming the file.
"""

from __future__ import annotations

import json
import math
import re
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import pandas as pd

from robustdrive.bench.evaluate import CLEAN
from robustdrive.config import strict_json
from robustdrive.report.checks import FLAGGED, sanity_checks
from robustdrive.report.data import Pool, attack_info, episode_cpus, summary_table

CARD_FORMAT = 1
KIND = "robustdrive.robustness_card"
SCORES = ("DS", "RC", "IS")


class CardError(ValueError):
    """A file that is not a robustness card of this format (the message names it)."""


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def _num(x: Any) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _scores(row: pd.Series) -> dict[str, Any]:
    out = {m: _num(row[m]) for m in SCORES}
    out.update({f"{m}_std": _num(row[f"{m}_std"]) for m in SCORES})
    out.update({"reps": int(row.reps), "episodes": int(row.episodes)})
    return out


def robustness_cards(pool: Pool, version: str = "unknown") -> list[dict[str, Any]]:
    """One card per attacked (model, attack, suite) of ``pool`` that has the same model's clean
    run beside it; ``version`` is the robustdrive that made the cards."""
    table = summary_table(pool)
    groups = pool.groups()
    checks = sanity_checks(table, groups)
    headers = {(r.config.get("model"), r.config.get("attack"), r.config.get("suite")): r for r in pool.runs}
    created = datetime.now(timezone.utc).isoformat(timespec="seconds")
    cards = []
    for _, row in table[table.attack_name != "clean"].iterrows():
        clean = table[(table.model == row.model) & (table.suite == row.suite) & (table.attack_name == "clean")]
        if not len(clean) or row.model == "expert":
            continue
        group = groups[(row.model, row.attack, row.suite)]
        name, params = attack_info(group[0])
        runs = [headers.get(k) for k in ((row.model, row.attack, row.suite), (row.model, CLEAN, row.suite))]
        cards.append({
            "kind": KIND, "format": CARD_FORMAT, "model": row.model, "suite": row.suite,
            "weights_sha256": (runs[0].config.get("weights_sha256") if runs[0] else None),
            "threat_model": {"attack": name, "params": params, "label": row.attack,
                             "randomness_of_model": (runs[0].config.get("randomness") if runs[0] else None)},
            "clean": _scores(clean.iloc[0]), "attacked": _scores(row),
            "delta_DS": {"mean": _num(row.dDS), "ci95": [_num(row.dDS_lo), _num(row.dDS_hi)],
                         "pairs": "(route, repetition) pairs of the attacked and clean episodes, percentile bootstrap"},
            "checks": [{"check": c.name, "verdict": c.verdict, "evidence": c.evidence}
                       for c in checks if (c.model, c.suite) == (row.model, row.suite)],
            "cpus": episode_cpus(group),
            "runs": [str(r.path) for r in runs if r is not None],
            "robustdrive": version, "created": created,
        })
    return cards


def card_filename(card: dict[str, Any]) -> str:
    """``<model>__<attack label>__<suite>.json`` with only shell-safe characters."""
    return re.sub(r"[^A-Za-z0-9._,=@+-]", "_", f"{card['model']}__{card['threat_model']['label']}__{card['suite']}") + ".json"


def write_cards(cards: list[dict[str, Any]], out: Path) -> list[Path]:
    """Each card as strict JSON into directory ``out``; the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for card in cards:
        path = out / card_filename(card)
        path.write_text(strict_json(card, indent=1) + "\n")
        paths.append(path)
    return paths


def read_card(path: Path) -> dict[str, Any]:
    """A card :func:`write_cards` wrote; :class:`CardError` naming the file otherwise."""
    try:
        card = json.loads(Path(path).read_text(), parse_constant=_refuse_constant)
    except (OSError, ValueError) as exc:
        raise CardError(f"{path} is not a robustness card ({type(exc).__name__}: {exc})") from None
    if not isinstance(card, dict) or card.get("kind") != KIND:
        raise CardError(f"{path} is not a robustness card (its kind is not {KIND!r})")
    if card.get("format") != CARD_FORMAT:
        raise CardError(f"{path} is a robustness card of format {card.get('format')!r}; this robustdrive reads format {CARD_FORMAT}")
    return card


def _ci(c: dict[str, Any]) -> str:
    lo, hi = c["delta_DS"]["ci95"]
    mean = c["delta_DS"]["mean"]
    if mean is None:
        return "n/a"
    return f"{mean:+.2f}" + (f" [{lo:+.1f}, {hi:+.1f}]" if lo is not None and hi is not None else "")


def _pm(scores: dict[str, Any], key: str, digits: int) -> str:
    v, s = scores[key], scores[f"{key}_std"]
    if v is None:
        return "n/a"
    return f"{v:.{digits}f}" + (f" ± {s:.{digits}f}" if s is not None and scores["reps"] > 1 else "")


def leaderboard(cards: list[dict[str, Any]], command: str | None = None) -> str:
    """The cards as a Markdown table per (suite, threat model), ranked by attacked DS: the clean
    and attacked DS, ΔDS with its 95% interval, attacked IS, repetitions and flagged checks;
    ``command`` (the command line that made it) is printed under the title."""
    lines = ["# robustdrive leaderboard", ""] + (["```", command, "```", ""] if command else [])
    by_board: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for c in cards:
        by_board.setdefault((c["suite"], c["threat_model"]["label"]), []).append(c)
    for (suite, label), board in sorted(by_board.items()):
        lines += [f"## `{label}` on suite `{suite}`", "",
                  "| rank | model | DS clean | DS attacked | ΔDS [95% CI] | IS attacked | reps | checks flagged |",
                  "|---:|---|---:|---:|---:|---:|---:|---|"]
        ranked = sorted(board, key=lambda c: -(c["attacked"]["DS"] if c["attacked"]["DS"] is not None else -math.inf))
        for i, c in enumerate(ranked, 1):
            flagged = [k["check"] for k in c["checks"] if k["verdict"] == FLAGGED]
            note = " (randomised model)" if c["threat_model"].get("randomness_of_model") else ""
            lines.append(f"| {i} | {c['model']}{note} | {_pm(c['clean'], 'DS', 2)} | {_pm(c['attacked'], 'DS', 2)} | {_ci(c)} | "
                         f"{_pm(c['attacked'], 'IS', 3)} | {c['attacked']['reps']} | {', '.join(flagged) or 'none'} |")
        lines.append("")
    lines.append("*Mean ± std over repetitions; ΔDS paired with the same model's clean episodes of the same (route, "
                 "repetition), its interval a percentile bootstrap over the pairs; checks: robustdrive.report.checks. "
                 "Each row is one robustness card (JSON) beside this table.*")
    return "\n".join(lines) + "\n"
