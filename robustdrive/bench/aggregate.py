"""Aggregation of episode results into the paper's tables (pandas).

Each (model, attack, suite) group is scored per repetition with the leaderboard's global
arithmetic over all routes of the run (a missing or failed route counts 0, as on the
leaderboard), then reported as mean +- sample std over repetitions, as the paper's tables are.
"""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pandas as pd

from robustdrive.bench.rollout import CreepMeter
from robustdrive.bench.spec import EpisodeResult
from robustdrive.scoring import LB1_INFRACTION_KEYS, RouteRecord, score_global


def route_records(results: list[EpisodeResult]) -> list[RouteRecord]:
    """Leaderboard records of the episodes that finished (failed episodes have none)."""
    return [RouteRecord.from_dict(r.record) for r in results if r.ok and r.record]


HALT_KEYS = ("red_light_stops", "stop_sign_stops")  # sim.criteria.Criteria.stats: standstills before a red light, in a stop sign's zone
CREEP_KEYS = CreepMeter.KEYS  # for a controller with a creep rule


def summarize(results: list[EpisodeResult], n_routes: int, mode: str = "lb1") -> pd.DataFrame:
    """One row per (model, attack, suite): DS/RC/IS mean and std over repetitions, infraction
    counts (total over all episodes) and per-km rates, halts (:data:`HALT_KEYS`, not infractions:
    how often the car stopped for a light or sign; NaN where no episode recorded them) and their
    per-km rates, the creep rule's starts and the red lights run while creeping (:data:`CREEP_KEYS`,
    summed over the episodes that recorded them; NaN where none did), episode counts."""
    groups: dict[tuple[str, str, str], list[EpisodeResult]] = defaultdict(list)
    for r in results:
        groups[(r.spec.model, r.spec.attack, r.spec.suite)].append(r)
    rows = []
    for (model, attack, suite), group in sorted(groups.items()):
        reps = sorted({r.spec.repetition for r in group})
        per_rep = []
        for k in reps:
            recs = route_records([r for r in group if r.spec.repetition == k])
            per_rep.append(score_global(recs, total_routes=n_routes, mode=mode) if recs else None)
        ds = [g.driving_score if g else 0.0 for g in per_rep]
        rc = [g.route_completion if g else 0.0 for g in per_rep]
        ip = [g.infraction_penalty if g else 0.0 for g in per_rep]
        everything = route_records(group)
        overall = score_global(everything, total_routes=n_routes * len(reps), mode=mode) if everything else None
        row = {
            "model": model, "attack": attack, "suite": suite, "reps": len(reps),
            "episodes": len(group), "failed": sum(not r.ok for r in group),
            "DS": float(np.mean(ds)), "DS_std": _std(ds), "RC": float(np.mean(rc)), "RC_std": _std(rc),
            "IS": float(np.mean(ip)), "IS_std": _std(ip),
            "km_driven": overall.km_driven if overall else 0.0,
        }
        for key in LB1_INFRACTION_KEYS:
            row[key] = sum(r.scores["infractions"].get(key, 0) for r in group if r.ok and r.scores)
            row[f"{key}_per_km"] = overall.infractions_per_km_driven.get(key, 0.0) if overall else math.nan
        stats = [r.scores["stats"] for r in group if r.ok and r.scores and "stats" in r.scores]
        for key in HALT_KEYS:
            row[key] = float(sum(s.get(key, 0) for s in stats)) if stats else math.nan
            row[f"{key}_per_km"] = row[key] / row["km_driven"] if row["km_driven"] > 0 else math.nan
        for key in CREEP_KEYS:
            recorded = [s[key] for s in stats if key in s]
            row[key] = float(sum(recorded)) if recorded else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _std(values: list[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


INFRACTION_HEADERS = {"collisions_pedestrian": "ped", "collisions_vehicle": "veh", "collisions_layout": "static", "red_light": "red",
                      "stop_infraction": "stop", "outside_route_lanes": "offlane", "route_dev": "dev", "route_timeout": "timeout",
                      "vehicle_blocked": "blocked"}  # summary column -> the infraction table's short header
INFRACTION_LEGEND = ("ped/veh/static: collisions with pedestrians/vehicles/layout; red/stop: red lights/stop signs run;\n"
                     "offlane: outside route lanes; dev: route deviations; timeout: route timeouts; blocked: ego blocked")


def aligned_columns(head: list[str], rows: list[list[str]], numeric: list[bool]) -> list[str]:
    """``head``, a dash rule under each column and ``rows`` as text lines: columns two spaces apart,
    text left-aligned and numbers right-aligned under their headers."""
    widths = [max(len(c) for c in col) for col in zip(head, *rows)]

    def line(cells: list[str]) -> str:
        return "  ".join(c.rjust(w) if num else c.ljust(w) for c, w, num in zip(cells, widths, numeric)).rstrip()

    return [line(head), "  ".join("-" * w for w in widths), *(line(r) for r in rows)]


def format_table(df: pd.DataFrame) -> str:
    """The DS/RC/IS table as aligned text (mean ± std over repetitions; a ``dDS`` column, where
    present, as ΔDS), then the infraction counts (over all episodes) in a second table, so each
    fits a 100-column terminal."""

    def pm(mean: float, std: float, digits: int) -> str:
        return f"{mean:.{digits}f}" + (f" ± {std:.{digits}f}" if not math.isnan(std) else "")

    delta = "dDS" in df.columns and bool(df["dDS"].notna().any())
    head = ["model", "attack", "suite", "reps", "DS", "RC", "IS"] + (["ΔDS"] if delta else [])
    rows, failed = [], []
    for _, r in df.iterrows():
        rows.append([str(r.model), str(r.attack), str(r.suite), str(int(r.reps)), pm(r.DS, r.DS_std, 1), pm(r.RC, r.RC_std, 1),
                     pm(r.IS, r.IS_std, 3)] + ([f"{r.dDS:+.1f}" if not math.isnan(r.dDS) else ""] if delta else []))
        if r.failed:
            failed.append(f"({int(r.failed)} of {int(r.episodes)} episodes of {r.model} {r.attack} failed; see episodes.jsonl)")
    lines = aligned_columns(head, rows, [False] * 3 + [True] * (len(head) - 3)) + failed
    counts = [[str(r.model), str(r.attack)] + [str(int(r[k])) for k in INFRACTION_HEADERS] for _, r in df.iterrows()]
    lines += ["", "infractions (count over all episodes):"]
    lines += aligned_columns(["model", "attack", *INFRACTION_HEADERS.values()], counts, [False] * 2 + [True] * len(INFRACTION_HEADERS))
    return "\n".join([*lines, INFRACTION_LEGEND])
