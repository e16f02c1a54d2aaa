"""The report's PNG figures (matplotlib, Agg backend): score bars, infraction breakdown,
robustness curves and route maps with infraction markers.

Every function draws from the summary table (:func:`robustdrive.report.data.summary_table`) or
the pooled episodes, writes one PNG and returns its path.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from robustdrive.bench.spec import EpisodeResult  # noqa: E402
from robustdrive.report.data import INFRACTION_KEYS, INFRACTION_LABELS, METRICS  # noqa: E402
from robustdrive.report.scenes import TownMap  # noqa: E402

DPI = 100
METRIC_LABELS = {"DS": "Driving Score (%)", "RC": "Route Completion (%)", "IS": "Infraction Score"}
# Event types of EpisodeResult.events that carry a position, and how the map marks them.
EVENT_STYLE = {
    "collision_pedestrian": ("ped. collision", "tab:red", "X"),
    "collision_vehicle": ("veh. collision", "tab:orange", "o"),
    "collision_static": ("static collision", "tab:brown", "s"),
    "traffic_light_infraction": ("red light", "magenta", "^"),
    "stop_infraction": ("stop sign", "tab:purple", "8"),
    "route_deviation": ("route deviation", "black", "D"),
    "vehicle_blocked": ("blocked", "tab:gray", "P"),
}


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _err(values: pd.Series) -> np.ndarray | None:
    """Error bar lengths (std); None (no bars) where no row has a std, i.e. one repetition."""
    v = values.to_numpy(dtype=float)
    return None if np.isnan(v).all() else np.nan_to_num(v, nan=0.0)


def score_bars(table: pd.DataFrame, suite: str, path: Path) -> Path:
    """DS, RC and IS per model, one bar per attack, error bars = std over repetitions."""
    t = table[table.suite == suite]
    models = list(dict.fromkeys(t.model))
    attacks = list(dict.fromkeys(t.attack))
    fig, axes = plt.subplots(1, 3, figsize=(max(9.0, 1.0 + 1.1 * len(models) * 3 * max(1, len(attacks)) / 3), 3.6))
    width = 0.8 / max(len(attacks), 1)
    x = np.arange(len(models))
    for ax, m in zip(axes, METRICS):
        for k, atk in enumerate(attacks):
            rows = t[t.attack == atk].set_index("model").reindex(models)
            ax.bar(x + (k - (len(attacks) - 1) / 2) * width, rows[m].fillna(0).to_numpy(), width,
                   yerr=_err(rows[f"{m}_std"]), capsize=3, label=atk)
        ax.set_xticks(x, models, rotation=30, ha="right")
        ax.set_title(METRIC_LABELS[m])
        ax.set_ylim(0, 1.05 if m == "IS" else 105)
        ax.grid(axis="y", alpha=0.3)
    axes[-1].legend(title="attack", fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.suptitle(f"suite {suite}: mean ± std over repetitions", y=1.03)
    return _save(fig, path)


def infraction_bars(table: pd.DataFrame, suite: str, path: Path) -> Path:
    """Infractions per km driven, stacked by type, one bar per (model, attack)."""
    t = table[table.suite == suite]
    labels = [f"{r.model}\n{r.attack}" for r in t.itertuples()]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(t) + 2), 4.0))
    bottom = np.zeros(len(t))
    cmap = plt.get_cmap("tab10")
    for k, key in enumerate(INFRACTION_KEYS):
        vals = np.nan_to_num(t[f"{key}_per_km"].to_numpy(dtype=float))
        if not vals.any():
            continue
        ax.bar(np.arange(len(t)), vals, 0.7, bottom=bottom, label=INFRACTION_LABELS[key], color=cmap(k % 10))
        bottom += vals
    ax.set_xticks(np.arange(len(t)), labels, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("infractions per km driven")
    ax.set_title(f"suite {suite}: infractions by type")
    ax.grid(axis="y", alpha=0.3)
    if bottom.any():
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
    else:
        ax.text(0.5, 0.5, "no infractions", transform=ax.transAxes, ha="center", va="center")
    return _save(fig, path)


def curve_data(table: pd.DataFrame) -> dict[tuple[str, str], pd.DataFrame]:
    """(suite, attack family) -> its rows (with each model's clean row as eps 0), for every
    family measured at two or more eps values."""
    out = {}
    attacked = table[(table.attack_name != "clean") & table.eps.notna()]
    for (suite, family), rows in attacked.groupby(["suite", "family"], sort=True):
        if rows.eps.nunique() < 2:
            continue
        clean = table[(table.suite == suite) & (table.attack_name == "clean") & table.model.isin(rows.model)]
        out[(suite, family)] = pd.concat([clean, rows]).sort_values(["model", "eps"], kind="stable")
    return out


def robustness_curve(rows: pd.DataFrame, suite: str, family: str, path: Path) -> Path:
    """DS, RC and IS against eps, one line per model (eps 0 = the clean row)."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for ax, m in zip(axes, METRICS):
        for model, r in rows.groupby("model", sort=False):
            ax.errorbar(r.eps.to_numpy(), r[m].to_numpy(), yerr=_err(r[f"{m}_std"]), marker="o", capsize=3, label=model)
        ax.set_xlabel("eps (L-inf, [0, 1] pixels)")
        ax.set_title(METRIC_LABELS[m])
        ax.set_ylim(0, 1.05 if m == "IS" else 105)
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1))
    fig.suptitle(f"suite {suite}: robustness to {family}", y=1.03)
    return _save(fig, path)


def route_map(group: list[EpisodeResult], town: TownMap, title: str, path: Path) -> Path:
    """The town with the group's routes, where each episode ended (when short of the goal) and
    every positioned infraction event, one marker style per type."""
    step = max(1, int(round(max(town.rgb.shape[:2]) / 900)))
    img = town.rgb[::step, ::step]
    ox, oy = town.origin_xy
    h, w = town.rgb.shape[:2]
    fig, ax = plt.subplots(figsize=(7.5, 7.5 * h / w))
    ax.imshow(img, extent=(ox, ox + w * town.resolution_m, oy + h * town.resolution_m, oy), interpolation="nearest")
    paths = town.routes
    for rid, p in paths.items():
        ax.plot(p.points[:, 0], p.points[:, 1], color="deepskyblue", lw=1.5, alpha=0.8)
        ax.annotate(rid, p.points[0], fontsize=6, color="navy", xytext=(3, 3), textcoords="offset points",
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "alpha": 0.7, "lw": 0})
    seen: set[str] = set()
    for r in group:
        if not r.ok or r.spec.route_id not in paths:
            continue
        p = paths[r.spec.route_id]
        rc = float((r.scores or {}).get("route_completion", 100.0))
        if rc < 99.0:
            xy = p.point_at(rc / 100.0 * p.length)
            ax.plot(*xy, marker="*", ms=11, color="yellow", mec="black", ls="none",
                    label="episode ended" if "end" not in seen else None)
            seen.add("end")
        for e in r.events:
            data = e.get("data") or {}
            if e.get("type") not in EVENT_STYLE or "x" not in data:
                continue
            label, color, marker = EVENT_STYLE[e["type"]]
            ax.plot(data["x"], data["y"], marker=marker, ms=7, color=color, mec="black", mew=0.6, ls="none",
                    label=label if label not in seen else None)
            seen.add(label)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m, down)")
    if seen:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1))
    return _save(fig, path)


def count_positioned_events(group: list[EpisodeResult]) -> int:
    """How many of the group's events the route map can place (for the caption)."""
    return sum(1 for r in group for e in r.events if e.get("type") in EVENT_STYLE and "x" in (e.get("data") or {}))
