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

from robustdrive.bench.spec import EpisodeResult
from robustdrive.scoring import LB1_INFRACTION_KEYS, RouteRecord, score_global


def route_records(results: list[EpisodeResult]) -> list[RouteRecord]:
    """Leaderboard records of the episodes that finished (failed episodes have none)."""
    return [RouteRecord.from_dict(r.record) for r in results if r.ok and r.record]


def summarize(results: list[EpisodeResult], n_routes: int, mode: str = "lb1") -> pd.DataFrame:
    """One row per (model, attack, suite): DS/RC/IS mean and std over repetitions, infraction
    counts (total over all episodes) and per-km rates, episode counts."""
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
        rows.append(row)
    return pd.DataFrame(rows)


def _std(values: list[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else math.nan


def format_table(df: pd.DataFrame) -> str:
    """The DS/RC/IS table as aligned text (mean +- std over repetitions) with infraction counts."""
    short = {"collisions_pedestrian": "ped", "collisions_vehicle": "veh", "collisions_layout": "static", "red_light": "red",
             "stop_infraction": "stop", "outside_route_lanes": "offlane", "route_dev": "dev", "route_timeout": "timeout", "vehicle_blocked": "blocked"}

    def pm(m, s):
        return f"{m:6.1f} ± {s:4.1f}" if not math.isnan(s) else f"{m:6.1f}       "

    head = f"{'model':<16} {'attack':<14} {'suite':<7} {'reps':>4} {'DS':>13} {'RC':>13} {'IS':>13}  " + " ".join(f"{v:>7}" for v in short.values())
    lines = [head, "-" * len(head)]
    for _, r in df.iterrows():
        is_cell = f"{r.IS:6.3f} ± {r.IS_std:5.3f}" if not math.isnan(r.IS_std) else f"{r.IS:6.3f}        "
        lines.append(f"{r.model:<16} {r.attack:<14} {r.suite:<7} {r.reps:>4} {pm(r.DS, r.DS_std):>13} {pm(r.RC, r.RC_std):>13} {is_cell:>13}  "
                     + " ".join(f"{int(r[k]):>7}" for k in short))
        if r.failed:
            lines.append(f"  ({int(r.failed)} of {int(r.episodes)} episodes failed; see episodes.jsonl)")
    return "\n".join(lines)
