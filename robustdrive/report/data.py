"""Reading run directories and turning their episodes into the report's summary table.

All numbers come from :func:`robustdrive.bench.aggregate.summarize`; this module only decides
what to pass it (the routes each group was planned over, the scoring mode) and adds the columns
a report needs beside them: the attack's name and eps, and deltas to the clean row.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from robustdrive.bench.aggregate import summarize
from robustdrive.bench.evaluate import CLEAN, current_label
from robustdrive.bench.spec import EpisodeResult
from robustdrive.bench.store import read_run
from robustdrive.scoring import LB1_INFRACTION_KEYS

GroupKey = tuple[str, str, str]  # (model, attack label, suite)
METRICS = ("DS", "RC", "IS")

INFRACTION_LABELS = {
    "collisions_pedestrian": "ped. collision", "collisions_vehicle": "veh. collision",
    "collisions_layout": "static collision", "red_light": "red light", "stop_infraction": "stop sign",
    "outside_route_lanes": "outside lanes", "route_dev": "route deviation", "route_timeout": "timeout",
    "vehicle_blocked": "blocked",
}


STOPPING_FILE = "stopping.json"  # a run's sequential stopping rule and its looks (pipelines.sequential)


@dataclass
class Run:
    """One run directory as read."""

    path: Path
    config: dict[str, Any]
    config_hash: str
    results: list[EpisodeResult]
    stopping: dict[str, Any] | None = None  # STOPPING_FILE, where repetitions were added until the interval was tight


@dataclass
class Pool:
    """The episodes of every run of a report, pooled, and what is known about each group."""

    runs: list[Run]
    results: list[EpisodeResult]  # every episode once (a repeated episode id keeps the last run's)
    n_routes: dict[GroupKey, int]  # routes each group was planned over (missing routes score 0)
    modes: dict[GroupKey, str]  # scoring mode of each group
    notes: list[str] = field(default_factory=list)  # things the reader must know (duplicates, ...)

    def groups(self) -> dict[GroupKey, list[EpisodeResult]]:
        out: dict[GroupKey, list[EpisodeResult]] = {}
        for r in self.results:
            out.setdefault(group_key(r), []).append(r)
        return out


def group_key(r: EpisodeResult) -> GroupKey:
    return (r.spec.model, r.spec.attack, r.spec.suite)


def attack_info(r: EpisodeResult) -> tuple[str, dict[str, Any]]:
    """(attack name, its params) of an episode; ("clean", {}) for a clean one.

    Read from ``spec.params["attack"]`` (``{"name": ..., "params": {...}}``) where the harness put
    it, else parsed from the short label (``"fgsm@0.01"`` -> fgsm, eps 0.01; ``"dot,preset=pcsg"``
    or an older run's ``"dot[pcsg]"`` -> dot, preset pcsg).
    """
    spec = r.spec
    info = spec.params.get("attack") if isinstance(spec.params, dict) else None
    if isinstance(info, dict) and info.get("name"):
        return str(info["name"]), dict(info.get("params") or {})
    return parse_label(spec.attack)


def parse_label(label: str) -> tuple[str, dict[str, Any]]:
    """Best-effort parse of a short attack label into (name, params): ``name[@eps][,key=value|,flag]...``
    (``"dot,preset=pcsg"``), or the bracketed form of older runs (``"dot[pcsg]"``: preset pcsg)."""
    if label in ("", "clean", "none"):
        return "clean", {}
    params: dict[str, Any] = {}
    name, *options = label.split(",")
    if "[" in label and label.endswith("]"):  # runs made before labels were shell-safe
        name, preset = label[:-1].split("[", 1)
        params["preset"] = preset
    else:
        for option in options:
            key, _, value = option.partition("=")
            params[key] = value or True
    if "@" in name:
        name, eps = name.split("@", 1)
        try:
            params["eps"] = float(eps)
        except ValueError:
            params["eps_label"] = eps
    return name, params


def fgsm_objective(label: str) -> str | None:
    """The objective of an FGSM label (``"fgsm@0.01,loss=authors_ref"`` -> ``authors_ref``; the
    default ``expert_l1`` when the label names none); None for any other attack."""
    name, params = parse_label(label)
    return str(params.get("loss", "expert_l1")) if name == "fgsm" else None


def dot_fit(label: str) -> str | None:
    """The fit recipe of a Dot label (``"dot,preset=pcsg,fit=authors"`` -> ``authors``; the default
    ``robustdrive`` when the label names none); None for any other attack."""
    name, params = parse_label(label)
    return str(params.get("fit", "robustdrive")) if name == "dot" else None


def family_of(name: str, params: dict[str, Any]) -> str:
    """The attack with its eps left out: the curve a row belongs to (``"pgd(steps=10)"``)."""
    extras = {k: v for k, v in sorted(params.items()) if k not in ("eps", "seed") and isinstance(v, (str, int, float, bool))}
    return name + (f"({', '.join(f'{k}={v}' for k, v in extras.items())})" if extras else "")


def load_runs(run_dirs: list[str | os.PathLike[str]]) -> Pool:
    """Read every run directory and pool its episodes."""
    if not run_dirs:
        raise ValueError("no run directories given")
    runs: list[Run] = []
    notes: list[str] = []
    unique = list(dict.fromkeys(Path(d).resolve() for d in run_dirs))  # the same directory twice is read once
    for path in unique:
        if not (path / "episodes.jsonl").is_file():
            raise FileNotFoundError(f"{path} is not a run directory (it has no episodes.jsonl)")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            contents = read_run(path)
        stopping = json.loads((path / STOPPING_FILE).read_text()) if (path / STOPPING_FILE).is_file() else None
        config = dict(contents.config)
        if isinstance(config.get("attack"), str):
            config["attack"] = current_label(config["attack"])
        results = [r if r.spec.attack == current_label(r.spec.attack)
                   else dataclasses.replace(r, spec=dataclasses.replace(r.spec, attack=current_label(r.spec.attack)))
                   for r in contents.results]
        runs.append(Run(path, config, contents.config_hash, results, stopping))
        notes += [str(w.message) for w in caught]
    _one_checkpoint_per_model(runs)
    by_id: dict[str, tuple[EpisodeResult, Path]] = {}
    planned: dict[GroupKey, set[str]] = {}
    modes: dict[GroupKey, set[str]] = {}
    for run in runs:
        routes = run.config.get("routes")
        mode = str(run.config.get("scoring", "lb1"))
        for r in run.results:
            key = group_key(r)
            if r.episode_id in by_id and by_id[r.episode_id][1] != run.path:
                notes.append(f"episode {r.episode_id} is in both {by_id[r.episode_id][1]} and {run.path}; "
                             f"the report uses the one in {run.path}")
                by_id.pop(r.episode_id)
            by_id[r.episode_id] = (r, run.path)
            p = planned.setdefault(key, set())
            p.add(r.spec.route_id)
            if isinstance(routes, list):
                p.update(str(x) for x in routes)
            modes.setdefault(key, set()).add(str(r.spec.params.get("env", {}).get("scoring", mode)))
    for key, m in modes.items():
        if len(m) > 1:
            notes.append(f"{'/'.join(key)} mixes scoring modes {sorted(m)}; scored as {sorted(m)[0]}")
    results, left_out = _complete_repetitions([r for r, _ in by_id.values()], planned)
    return Pool(runs, results, {k: len(v) for k, v in planned.items()}, {k: sorted(v)[0] for k, v in modes.items()},
                notes + left_out + masking_notes(runs))


def _one_checkpoint_per_model(runs: list[Run]) -> None:
    """Refuse runs where one model name stands for two checkpoints: a report row is one model, and
    pooling (or pairing) episodes of different weights under its name would report neither."""
    weights: dict[str, dict[str, list[Path]]] = {}
    for run in runs:
        sha = run.config.get("weights_sha256")
        if sha is not None:
            weights.setdefault(str(run.config.get("model")), {}).setdefault(str(sha), []).append(run.path)
    for model, by_sha in weights.items():
        if len(by_sha) > 1:
            found = "; ".join(f"{sha[:12]} in {', '.join(str(p) for p in paths)}" for sha, paths in by_sha.items())
            raise ValueError(f"model {model!r} is {len(by_sha)} checkpoints in these runs ({found}); "
                             "report each checkpoint's runs separately")


def without_eot(params: dict[str, Any]) -> dict[str, Any]:
    """An attack's params on one draw: the same attack as ``params`` without its ``eot``."""
    return {k: v for k, v in params.items() if k != "eot"}


def masking_notes(runs: list[Run]) -> list[str]:
    """One line per run of a randomised model (its header names its ``randomness``) under a gradient
    attack without EOT: part of the robustness it shows may be gradient masking (Athalye et al. 2018),
    which averaging the gradient over the model's draws (``--eot N``) removes. Where the runs hold
    the same attack with EOT on that model and suite, the line names it and the sanity check that
    pairs the two."""
    from robustdrive.bench.episode import attack_eot

    def one_draw(c: dict[str, Any]) -> tuple:
        spec = c.get("attack_spec") or {}
        return c.get("model"), c.get("suite"), spec.get("name"), json.dumps(without_eot(spec.get("params") or {}), sort_keys=True)

    configs = [run.config for run in runs]
    with_eot = {}
    for c in configs:
        if c.get("randomness") and (attack_eot(c.get("attack_spec")) or 1) > 1:
            with_eot.setdefault(one_draw(c), []).append(str(c.get("attack")))
    lines = []
    for c in configs:
        if not c.get("randomness") or attack_eot(c.get("attack_spec")) != 1:
            continue
        head = f"{c.get('model')} under {c.get('attack')} on {c.get('suite')} was attacked without EOT"
        if eot := with_eot.get(one_draw(c)):
            lines.append(f"{head}; with EOT in {', '.join(eot)}: the sanity check 'EOT no stronger' pairs them")
        else:
            lines.append(f"{head}: its robustness may be gradient masking ({c['randomness']}; attack it with --eot N)")
    return list(dict.fromkeys(lines))


def _complete_repetitions(results: list[EpisodeResult], planned: dict[GroupKey, set[str]]) -> tuple[list[EpisodeResult], list[str]]:
    """``results`` without the repetitions that have not finished every planned route, where the
    group has a repetition that has (a run killed or still going mid-repetition would otherwise
    enter the tables with its missing routes scored 0), and a note for each left out or kept."""
    routes: dict[GroupKey, dict[int, set[str]]] = {}
    for r in results:
        routes.setdefault(group_key(r), {}).setdefault(r.spec.repetition, set()).add(r.spec.route_id)
    drop: set[tuple[GroupKey, int]] = set()
    notes = []
    for key, by_rep in sorted(routes.items()):
        n = len(planned[key])
        partial = {k: len(v) for k, v in sorted(by_rep.items()) if len(v) < n}
        if not partial:
            continue
        what = ", ".join(f"repetition {k} has {m} of {n} routes" for k, m in partial.items())
        if len(partial) < len(by_rep):
            drop.update((key, k) for k in partial)
            notes.append(f"{'/'.join(key)}: {what}; left out until finished (rerun its run to resume)")
        else:
            notes.append(f"{'/'.join(key)}: {what} and none is complete; its missing routes score 0, as on the leaderboard")
    return [r for r in results if (group_key(r), r.spec.repetition) not in drop], notes


def episode_cost(results: list[EpisodeResult]) -> tuple[float, int]:
    """(wall seconds, frames) the finished episodes took, from their recorded timings."""
    done = [r.timings for r in results if r.ok and r.timings]
    return sum(float(t.get("duration_system_s", 0.0)) for t in done), sum(int(t.get("frames", 0)) for t in done)


def episode_cpus(results: list[EpisodeResult]) -> list[str]:
    """The SIMD levels (``host.cpu_capability``) the finished episodes ran at, in first-seen order,
    with the portable numeric profile where one pinned them (``host.numerics``); "unrecorded" for
    episodes stored before robustdrive recorded it."""
    def level(host: dict[str, Any]) -> str:
        profile = host.get("numerics", "native")
        cap = str(host.get("cpu_capability", "unrecorded"))
        return cap if profile == "native" else f"{cap} ({profile} profile)"

    return list(dict.fromkeys(level(r.host) for r in results if r.ok))


@dataclass(frozen=True)
class TableCost:
    """The compute one table of the ``paper`` grid took in a report's runs."""

    table: str  # "T1" .. "T4"
    cells: int  # cells of the table
    cells_run: int  # of them with at least one finished episode here
    episodes: int  # finished episodes of those cells
    planned: int  # episodes of the whole table at the grid's repetitions
    seconds: float  # summed episode wall time of those episodes
    projected_s: float  # the whole table: each cell's mean episode time x its planned episodes; NaN with a cell not run


def paper_grid_cost(pool: Pool, reps: int | None = None) -> list[TableCost]:
    """Per table of the ``paper`` grid, what its cells cost in these runs and what the whole table
    (every cell, ``reps`` repetitions, default the grid's) would cost at the same episode times:
    the "wall time of the grid and of its Table 4 part" from the runs themselves. A cell in two
    tables (the clean Table 4 cells are Table 1's) counts in both. Empty when no run is a cell."""
    from robustdrive.bench.grids import GRIDS, REPS, cell_matches, planned_episodes

    reps = reps or REPS
    groups = pool.groups()
    info = {key: attack_info(group[0]) for key, group in groups.items()}
    by_table: dict[str, list[tuple[int, list[EpisodeResult]]]] = {}
    for cell in GRIDS["paper"]():
        mine = [r for key, group in groups.items() if cell_matches(cell, key[0], key[2], *info[key]) for r in group]
        by_table.setdefault(cell.table, []).append((planned_episodes(cell, reps), mine))
    out = []
    for name, cells in by_table.items():
        costs = [(planned, *episode_cost(mine), len([r for r in mine if r.ok and r.timings])) for planned, mine in cells]
        run = [c for c in costs if c[3]]
        projected = sum(s / n * planned for planned, s, _, n in run) if len(run) == len(cells) else math.nan
        out.append(TableCost(name, len(cells), len(run), sum(c[3] for c in run), sum(c[0] for c in costs),
                             sum(c[1] for c in run), projected))
    return out if any(t.cells_run for t in out) else []


def summary_table(pool: Pool) -> pd.DataFrame:
    """One row per (model, attack, suite): :func:`summarize`'s columns plus ``attack_name``,
    ``family``, ``eps``, ``routes`` (planned) and ``dDS``/``dRC``/``dIS``: minus the same model's
    clean score on the same suite over the same (route, repetition) episodes, a paired difference
    (a 1-repetition attack beside a 3-repetition clean run is compared with its repetition 0);
    NaN where there is no clean episode to pair; ``dDS_lo``/``dDS_hi``: the 95 % bootstrap interval
    of ``dDS`` (:func:`paired_difference`). Sorted by suite, clean first, model."""
    frames = []
    groups = pool.groups()
    for key, group in sorted(groups.items()):
        df = summarize(group, n_routes=pool.n_routes[key], mode=pool.modes[key])
        name, params = attack_info(group[0])
        eps = params.get("eps")
        df["attack_name"] = name
        df["family"] = family_of(name, params) if name != "clean" else "clean"
        df["eps"] = float(eps) if isinstance(eps, (int, float)) and not isinstance(eps, bool) else (0.0 if name == "clean" else math.nan)
        df["routes"] = pool.n_routes[key]
        df["mode"] = pool.modes[key]
        frames.append(df)
    table = pd.concat(frames, ignore_index=True)
    table["_clean"] = table["attack_name"] != "clean"
    table = table.sort_values(["suite", "_clean", "family", "eps", "model"], kind="stable").drop(columns="_clean").reset_index(drop=True)
    for col in [f"d{m}" for m in METRICS] + ["dDS_lo", "dDS_hi"]:
        table[col] = math.nan
    for i, row in table.iterrows():
        if row.attack_name == "clean":
            continue
        attacked = {(r.spec.route_id, r.spec.repetition) for r in groups[(row.model, row.attack, row.suite)]}
        clean_key = (row.model, CLEAN, row.suite)
        paired = [r for r in groups.get(clean_key, []) if (r.spec.route_id, r.spec.repetition) in attacked]
        if paired:
            clean = summarize(paired, n_routes=pool.n_routes[clean_key], mode=pool.modes[clean_key]).iloc[0]
            for m in METRICS:
                table.loc[i, f"d{m}"] = row[m] - clean[m]
            table.loc[i, ["dDS_lo", "dDS_hi"]] = paired_difference(groups[(row.model, row.attack, row.suite)], paired,
                                                                   planned=int(row.routes) * int(row.reps))[1:]
    return table


def paired_difference(a: list[EpisodeResult], b: list[EpisodeResult], score: str = "driving_score", planned: int | None = None,
                      level: float = 0.95, resamples: int = 4000) -> tuple[float, float, float]:
    """Mean route ``score`` (a key of the episodes' scores: ``driving_score``, ``infraction_penalty``,
    ...) of ``a`` minus ``b`` over the (route, repetition) pairs both finished, and its
    percentile-bootstrap interval (the pairs resampled). The leaderboard's global DS and IS are
    means of route scores, so with every pair present the mean is the difference of the two
    global scores. All NaN when fewer than ``planned`` pairs (default: every episode of the
    smaller side, so a 1-repetition run pairs with repetition 0 of a 3-repetition one) or fewer
    than two. Seeded: a report rebuilt from the same runs shows the same interval."""
    by_pair = [{(r.spec.route_id, r.spec.repetition): r.scores[score] for r in group if r.ok and r.scores} for group in (a, b)]
    pairs = sorted(by_pair[0].keys() & by_pair[1].keys())
    need = min(len(a), len(b)) if planned is None else planned
    if len(pairs) < max(need, 2):
        return math.nan, math.nan, math.nan
    return bootstrap_mean(np.array([by_pair[0][k] - by_pair[1][k] for k in pairs]), level, resamples)


def bootstrap_mean(diffs: np.ndarray, level: float = 0.95, resamples: int = 4000) -> tuple[float, float, float]:
    """Mean of per-pair differences and its percentile-bootstrap interval (the pairs resampled),
    seeded so that a report rebuilt from the same runs shows the same interval."""
    means = np.random.default_rng(0).choice(diffs, size=(resamples, len(diffs))).mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(diffs.mean()), float(lo), float(hi)


def noise_verdict(lo: float, hi: float) -> str:
    """"beyond noise" when a difference's interval excludes zero, else "within noise": the one
    wording of the report's tables, its claims and ``robustdrive compare``."""
    return "beyond noise" if lo > 0 or hi < 0 else "within noise"


def paired_verdict(pairs: int, lo: float, hi: float, min_pairs: int) -> str:
    """:func:`noise_verdict` of a paired difference over ``pairs`` episode pairs, or "not tested"
    below ``min_pairs`` (or without an interval): a bootstrap over a handful of pairs is no test."""
    return f"not tested (< {min_pairs} pairs)" if pairs < min_pairs or math.isnan(lo) else noise_verdict(lo, hi)


PAIRED_SCORES = {"DS": "driving_score", "RC": "route_completion", "IS": "infraction_penalty"}


@dataclass(frozen=True)
class RunPair:
    """Run ``b`` against run ``a`` over the episodes both finished with the same route and
    repetition (the same traffic and seeds): per metric of :data:`PAIRED_SCORES`, the means of both
    over those pairs and :func:`paired_difference`'s ``b - a`` with its 95 % interval."""

    pairs: int
    means: dict[str, tuple[float, float]]  # metric -> (a, b), over the pairs
    diffs: dict[str, tuple[float, float, float]]  # metric -> (b - a, lo, hi)
    cpus: tuple[list[str], list[str]]  # SIMD levels of a's and b's episodes (episode_cpus)
    identical: int  # pairs that drove alike (same_drive): a rerun elsewhere that reproduced its episodes
    same_level: bool  # both ran at one SIMD level (host.cpu_capability), whatever profile pinned it


def same_drive(a: EpisodeResult, b: EpisodeResult) -> bool:
    """Whether two episodes drove alike: the same frames, infraction events and scores (their
    wall times aside, and the statistics only one of them records: an episode driven before a
    meter existed, such as the creep rule's). Two machines whose numerics agree give it for every
    episode; a ~1e-7 difference anywhere in a drive of thousands of frames almost never does."""
    stats_a, stats_b = a.scores.get("stats", {}), b.scores.get("stats", {})
    shared = stats_a.keys() & stats_b.keys()
    rest_a, rest_b = ({k: v for k, v in r.scores.items() if k != "stats"} for r in (a, b))
    return (rest_a == rest_b and all(stats_a[k] == stats_b[k] for k in shared) and a.events == b.events
            and a.timings.get("frames") == b.timings.get("frames"))


def pair_runs(a: Run, b: Run) -> RunPair:
    """:class:`RunPair` of two runs of one suite: two checkpoints of a model, two attacks, two
    machines. A ValueError when the suites differ or fewer than two episodes pair up."""
    suites = (a.config.get("suite"), b.config.get("suite"))
    if suites[0] != suites[1]:
        raise ValueError(f"{a.path} drove suite {suites[0]!r} and {b.path} suite {suites[1]!r}: only runs of one suite pair up")
    done = [{(r.spec.route_id, r.spec.repetition): r for r in run.results if r.ok and r.scores} for run in (a, b)]
    keys = sorted(done[0].keys() & done[1].keys())
    if len(keys) < 2:
        raise ValueError(f"{a.path} and {b.path} share {len(keys)} finished (route, repetition) episode(s); a paired "
                         "interval needs two or more")
    ra, rb = ([d[k] for k in keys] for d in done)
    means = {m: (float(np.mean([r.scores[s] for r in ra])), float(np.mean([r.scores[s] for r in rb]))) for m, s in PAIRED_SCORES.items()}
    diffs = {m: paired_difference(rb, ra, s, planned=len(keys)) for m, s in PAIRED_SCORES.items()}
    levels = [{r.host.get("cpu_capability", "unrecorded") for r in rs} for rs in (ra, rb)]
    return RunPair(len(keys), means, diffs, (episode_cpus(ra), episode_cpus(rb)), sum(map(same_drive, ra, rb)),
                   levels[0] == levels[1] and len(levels[0]) == 1)


@dataclass(frozen=True)
class RunContrast:
    """Whether one change costs more than another: ``(b - a) - (d - c)`` per metric of
    :data:`PAIRED_SCORES`, over the (route, repetition) episodes all four runs finished. With a, b a
    model clean and attacked and c, d another model clean and attacked, it is the difference of the
    attack's two costs, paired episode by episode (each route's traffic and seeds are shared), so
    the routes' own difficulty cancels."""

    pairs: int
    effects: dict[str, tuple[float, float]]  # metric -> (b - a, d - c), means over the pairs
    diffs: dict[str, tuple[float, float, float]]  # metric -> ((b - a) - (d - c), lo, hi)


def paired_effects(a: list[EpisodeResult], b: list[EpisodeResult], c: list[EpisodeResult], d: list[EpisodeResult],
                   score: str = "driving_score") -> tuple[np.ndarray, np.ndarray]:
    """Per (route, repetition) finished in all four, sorted: route ``score`` of b minus a and of d
    minus c (two arrays of one length, maybe empty)."""
    done = [{(r.spec.route_id, r.spec.repetition): r.scores[score] for r in group if r.ok and r.scores} for group in (a, b, c, d)]
    keys = sorted(set.intersection(*(set(x) for x in done)))
    first = np.array([done[1][k] - done[0][k] for k in keys], dtype=float)
    second = np.array([done[3][k] - done[2][k] for k in keys], dtype=float)
    return first, second


def contrast_runs(a: Run, b: Run, c: Run, d: Run) -> RunContrast:
    """:class:`RunContrast` of four runs of one suite. A ValueError naming the runs when the suites
    differ or fewer than two (route, repetition) episodes are finished in all four."""
    runs = (a, b, c, d)
    if len({r.config.get("suite") for r in runs}) != 1:
        raise ValueError("only runs of one suite contrast: " + ", ".join(f"{r.path} drove {r.config.get('suite')!r}" for r in runs))
    effects, diffs = {}, {}
    for m, score in PAIRED_SCORES.items():
        first, second = paired_effects(*(r.results for r in runs), score=score)
        if len(first) < 2:
            raise ValueError(f"{', '.join(str(r.path) for r in runs)} share {len(first)} finished (route, repetition) "
                             "episode(s); a paired interval needs two or more")
        effects[m] = (float(first.mean()), float(second.mean()))
        diffs[m] = bootstrap_mean(first - second)
    return RunContrast(len(first), effects, diffs)


def paired_against(groups: dict[GroupKey, list[EpisodeResult]], reference: str) -> pd.DataFrame:
    """Every other model minus ``reference`` under the same attack label on the same suite, paired
    over the (route, repetition) episodes both finished: per metric the mean difference and its 95 %
    bootstrap interval (:func:`paired_difference` over every common pair, so a 1-repetition run is
    compared with the reference's repetition 0). One row per (suite, attack, model), with ``pairs``;
    empty when the reference drove none of the groups. Columns ``dDS``, ``dDS_lo``, ``dDS_hi`` and
    the same for RC and IS."""
    rows = []
    for (model, attack, suite), group in sorted(groups.items()):
        ref = groups.get((reference, attack, suite))
        if model == reference or ref is None:
            continue
        keys = {(r.spec.route_id, r.spec.repetition) for r in group if r.ok} & {(r.spec.route_id, r.spec.repetition) for r in ref if r.ok}
        row: dict[str, Any] = {"suite": suite, "attack": attack, "model": model, "reference": reference, "pairs": len(keys)}
        for m, score in PAIRED_SCORES.items():
            mean, lo, hi = paired_difference(group, ref, score, planned=len(keys))
            row.update({f"d{m}": mean, f"d{m}_lo": lo, f"d{m}_hi": hi})
        rows.append(row)
    columns = ["suite", "attack", "model", "reference", "pairs", *(f"d{m}{x}" for m in METRICS for x in ("", "_lo", "_hi"))]
    return pd.DataFrame(rows, columns=columns)


def score_interval(results: list[EpisodeResult], score: str = "driving_score", level: float = 0.95,
                   resamples: int = 4000) -> tuple[float, float, float]:
    """Mean route ``score`` of the finished episodes and its percentile-bootstrap interval, the
    repetitions resampled within each route (the routes are the suite's, fixed; what varies from
    one sample of the suite to the next is each route's drive). All NaN with fewer than two
    repetitions of some route. Seeded, as :func:`paired_difference`."""
    by_route: dict[str, list[float]] = {}
    for r in results:
        if r.ok and r.scores:
            by_route.setdefault(r.spec.route_id, []).append(r.scores[score])
    if not by_route or min(map(len, by_route.values())) < 2:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(0)
    n = sum(map(len, by_route.values()))
    totals = sum(rng.choice(np.array(v), size=(resamples, len(v))).sum(axis=1) for _, v in sorted(by_route.items()))
    lo, hi = np.quantile(totals / n, [(1 - level) / 2, (1 + level) / 2])
    return float(np.mean([x for v in by_route.values() for x in v])), float(lo), float(hi)


INFRACTION_KEYS = LB1_INFRACTION_KEYS
