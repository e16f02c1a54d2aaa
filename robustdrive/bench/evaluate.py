"""``evaluate``: the closed-loop evaluation behind ``robustdrive eval``/``attack`` and ``rd.evaluate``."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import pandas as pd

from robustdrive.bench.aggregate import format_table, route_records, summarize
from robustdrive.bench.episode import run_group
from robustdrive.bench.runner import run_specs
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import EPISODES_FILE, ResultStore, read_header, read_run
from robustdrive.config import config_hash
from robustdrive.numerics import active_profile
from robustdrive.parallel import make_executor
from robustdrive.scoring import MODES, RouteRecord, leaderboard_route_id, write_leaderboard_json

RUN_FORMAT = 3  # 2: the repetition count left the run identity; 3: episodes drive in lockstep groups
CLEAN = "clean"  # the attack label of unattacked episodes
LOCKSTEP_WIDTH = 5  # most episodes batched together by default: most of the batching gain (a policy's
# per-sample cost at 5 is within ~15 % of 10) while a suite's 10 routes still give two workers full batches
TORCH_THREADS = 1  # every executor drives with one torch thread (part of an episode's numerics)


def default_lockstep(route_ids: list[str]) -> int:
    """The default batch width of a run: half its routes (so a repetition fills two workers), at
    least 1 and at most :data:`LOCKSTEP_WIDTH`. It depends on the run's routes only, not on the
    executor or the repetition count, so both can change on resume; a two-route run (the smoke
    suite) drives one episode per batch, as a single worker would."""
    return max(1, min(LOCKSTEP_WIDTH, len(route_ids) // 2))


@dataclass
class Evaluation:
    """What an evaluation run produced."""

    table: pd.DataFrame  # one row per (model, attack, suite): DS/RC/IS mean and std over repetitions
    results: list[EpisodeResult]
    run_dir: Path
    clean: pd.DataFrame | None = None  # the matching clean run's row, when that run exists (attacked runs)
    clean_dir: Path | None = None

    @property
    def failed(self) -> list[EpisodeResult]:
        return [r for r in self.results if not r.ok]

    def __str__(self) -> str:
        """The result table; an attacked run's row under its clean row, with ΔDS against it."""
        if self.clean is None or self.clean.empty:
            return format_table(self.table)
        delta = self.table.assign(dDS=self.table.DS - float(self.clean.iloc[0].DS))
        return f"{format_table(pd.concat([self.clean, delta], ignore_index=True))}\nΔDS: against the clean run {self.clean_dir}"


def run_config(model: str, suite: str, route_ids: list[str], seed: int, scoring: str,
               attack: Any = None, model_identity: Mapping[str, str] | None = None, lockstep: int | None = None) -> dict[str, Any]:
    """The run header whose hash names and guards a run directory; a clean run's has no attack
    spec. A learned model's identity (weights checksum and card build hash) is part of it, so a
    retrained or reconfigured model gets a new run directory instead of resuming (and reporting)
    the old model's episodes. The repetition count is not: an episode's seed depends on its route
    and repetition index only, so asking for more repetitions extends a run instead of starting
    a new one. The lockstep width (default :func:`default_lockstep`) and the torch thread count
    are, since an episode's numerics depend on its batch width and slot, and so is the numeric
    profile a portable process runs under (:mod:`robustdrive.numerics`; absent when native)."""
    config = {"model": model, "attack": attack.tag if attack is not None else CLEAN, "suite": suite, "routes": route_ids,
              "seed": seed, "scoring": scoring, "format": RUN_FORMAT,
              "lockstep": lockstep or default_lockstep(route_ids), "threads": TORCH_THREADS}
    config = under_profile(config, active_profile())
    if model_identity is not None:
        config.update(model_identity)
    if attack is not None:
        config["attack_spec"] = attack.to_spec()
    return config


def under_profile(config: Mapping[str, Any], profile: str) -> dict[str, Any]:
    """``config`` as a process under the numeric ``profile`` writes it: the same cell's run
    header on another profile (``numerics`` absent when native)."""
    out = {k: v for k, v in config.items() if k != "numerics"}
    return out if profile == "native" else {**out, "numerics": profile}


def default_run_dir(config: Mapping[str, Any], root: str | Path = "runs") -> Path:
    """``<root>/<model>-<attack>-<suite>-<hash8>`` (a checkpoint path's model is its file stem)."""
    from robustdrive.models.zoo import is_checkpoint_path

    model = str(config["model"])
    if is_checkpoint_path(model):
        model = Path(model).stem
    return Path(root) / f"{model}-{config['attack']}-{config['suite']}-{config_hash(config)[:8]}"


def legacy_label(label: str) -> str:
    """The attack label ``label`` had before labels were shell-safe: options in brackets
    (``dot,preset=pcsg`` was ``dot[pcsg]``, ``pgd10@0.01,loss=deviation`` was ``pgd10@0.01[deviation]``)."""
    head, *options = label.split(",")
    return f"{head}[{','.join(o.split('=', 1)[-1] for o in options)}]" if options else label


PRESET_LABELLED = ("dot", "random_dots")  # attacks whose only bracketed option was the sticker preset


def current_label(label: str) -> str:
    """The label runs write today for a bracketed old one where that is known: ``dot[pcsg]`` (and
    ``random_dots[pcsg]``) is ``dot,preset=pcsg``; any other label is returned as it is (the old
    form dropped option names, ``pgd10@0.01[deviation]``, so it cannot be read back in general).
    Reports read old runs under it, so one threat model is one row whichever run made it."""
    head, bracket, rest = label.partition("[")
    if not bracket or not rest.endswith("]") or head.split("@")[0] not in PRESET_LABELLED or "," in rest:
        return label
    return f"{head},preset={rest[:-1]}"


def locate_run(config: dict[str, Any], out: str | Path | None = None, root: str | Path = "runs") -> tuple[Path, dict[str, Any]]:
    """The run directory of ``config`` and the header it is opened with: ``out``, else
    :func:`default_run_dir` under ``root``. A run of the same config made under the attack's
    bracketed label (:func:`legacy_label`: ``runs/pcsg-dot[pcsg]-long-a2710843``) is that run: its
    directory is found there (or read from ``out``'s header) and resumed under its own header, so its
    name, hash and records stay as they are."""
    old = {**config, "attack": legacy_label(config["attack"])}
    candidates = [config] if old["attack"] == config["attack"] else [config, old]
    if out is not None:
        header = read_header(out)
        stored = header["config_hash"] if header else None
        return Path(out), next((c for c in candidates if config_hash(c) == stored), config)
    for c in candidates:
        if (default_run_dir(c, root) / EPISODES_FILE).is_file():
            return default_run_dir(c, root), c
    return default_run_dir(config, root), config


def evaluate(model: str, suite: str = "long", *, attack: Any = None, routes: list[str] | None = None, reps: int = 1,
             seed: int = 0, executor: str = "process", workers: int | None = None, address: str | None = None,
             out: str | Path | None = None, scoring: str = "lb1", shard: tuple[int, int] | None = None,
             lockstep: int | None = None, progress: bool = True) -> Evaluation:
    """Drive every route of ``suite`` ``reps`` times with ``model`` (under ``attack``: an Attack,
    its ``to_spec()`` dict or None) and score it as the CARLA leaderboard does.

    Results go to ``out`` (default ``runs/<model>-<attack>-<suite>-<hash>``) as ``episodes.jsonl``
    (resumable: rerunning skips finished episodes), ``simulation_results.json`` (leaderboard
    layout) and ``summary.csv``. ``shard=(k, n)`` runs every n-th episode from the k-th (0-based),
    for ``robustdrive merge``. ``lockstep`` is the batch width episodes are driven at (default
    :func:`default_lockstep`): route ``k`` of repetition ``r`` takes slot ``(r * routes + k) % width``,
    and its record depends on that layout, not on which episodes share its batch.
    Bad input raises ValueError naming the valid choices.
    """
    from robustdrive.attacks import Attack, create_attack
    from robustdrive.models import list_models, load_model, require_model
    from robustdrive.sim.routes import load_suite

    require_model(model)
    policy = load_model(model)  # fail here, once, on a missing or corrupt checkpoint rather than in every worker
    if isinstance(attack, Mapping):
        attack = create_attack(attack["name"], attack.get("params") or {})
    if attack is not None and not isinstance(attack, Attack):
        raise ValueError(f"attack must be an Attack (robustdrive.create_attack), its to_spec() dict or None, got {attack!r}")
    if attack is not None and not policy.attackable:
        raise ValueError(f"model {model!r} is privileged (it drives on the simulator's state, not the camera) and cannot be "
                         f"attacked; attack a learned model: {', '.join(m for m in list_models() if m != model)}")
    s = load_suite(suite)
    route_ids = [s.route(r).id for r in routes] if routes else [r.id for r in s.routes]
    if len(set(route_ids)) != len(route_ids):
        raise ValueError(f"routes listed twice: {route_ids}")
    if not isinstance(reps, int) or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps!r}")
    if scoring not in MODES:
        raise ValueError(f"unknown scoring {scoring!r}; valid: {', '.join(MODES)}")
    if shard is not None and not (len(shard) == 2 and 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard must be K/N with 0 <= K < N, got {shard!r}")
    if lockstep is not None and (isinstance(lockstep, bool) or not isinstance(lockstep, int) or lockstep < 1):
        raise ValueError(f"lockstep must be a positive integer (episodes batched together), got {lockstep!r}")
    identity = getattr(policy, "identity", None)
    run_dir, config = locate_run(run_config(model, s.name, route_ids, seed, scoring, attack, identity, lockstep), out)
    width = config["lockstep"]
    run_hash = config_hash(config)
    index = {r.id: i for i, r in enumerate(s.routes)}
    params: dict[str, Any] = {"env": {"scoring": scoring}}
    if attack is not None:
        params["attack"] = attack.to_spec()
    specs = [EpisodeSpec(model, config["attack"], s.name, rid, rep, seed, run_hash,
                         {**params, "route_index": index[rid], "lockstep": {"width": width, "slot": (rep * len(route_ids) + k) % width}})
             for rep in range(reps) for k, rid in enumerate(route_ids)]
    if shard is not None:
        specs = specs[shard[0]::shard[1]]
    pool = make_executor(executor, workers=workers, address=address)
    with ResultStore(run_dir, header=config) as store:
        results = run_specs(specs, run_group, store, pool, progress=progress)
        stored = sorted(store.results(), key=lambda r: (r.spec.repetition, index[r.spec.route_id]))
    # the directory's files describe every episode in it (a --reps 1 call on a 3-rep run keeps all
    # three in summary.csv); the returned table describes what this call asked for
    write_run_outputs(run_dir, stored, n_routes=len(route_ids), mode=scoring)
    table = summarize(results, n_routes=len(route_ids), mode=scoring)
    clean, clean_dir = None, None
    if attack is not None:
        clean_dir = default_run_dir(run_config(model, s.name, route_ids, seed, scoring, model_identity=identity, lockstep=width))
        clean = clean_table(clean_dir, n_routes=len(route_ids), mode=scoring, reps=reps)
    return Evaluation(table, results, run_dir, clean, clean_dir if clean is not None else None)


def leaderboard_rows(results: list[EpisodeResult]) -> tuple[list[RouteRecord], list[dict[str, Any]]]:
    """The route records of the finished episodes under their leaderboard ids
    (:func:`~robustdrive.scoring.leaderboard_route_id`: ``RouteScenario_<suite index>``, what
    transfuser's and carla_garage's ``result_parser.py`` match against the route XML), and beside
    each the keys the leaderboard tools and our own readers add: ``timestamp`` (carla_garage's
    ``<suite>_route<index>_rep<k>_<MM>_<DD>_<hh>_<mm>_<ss>``, the finishing time in UTC; episodes
    recorded before it was kept have none in theirs) and ``robustdrive`` (our route id, repetition
    and suite)."""
    done = [r for r in results if r.ok and r.record]
    recs = [replace(rec, route_id=leaderboard_route_id(rec.index)) for rec in route_records(done)]
    extra = []
    for r, rec in zip(done, recs):
        finished = r.timings.get("finished_utc")
        when = datetime.fromisoformat(finished).strftime("_%m_%d_%H_%M_%S") if finished else ""
        extra.append({"timestamp": f"{r.spec.suite}_route{rec.index}_rep{r.spec.repetition}{when}",
                      "robustdrive": {"route_id": r.spec.route_id, "repetition": r.spec.repetition, "suite": r.spec.suite}})
    return recs, extra


def write_run_outputs(run_dir: Path, results: list[EpisodeResult], n_routes: int, mode: str) -> pd.DataFrame:
    """``simulation_results.json`` (:func:`leaderboard_rows`) and ``summary.csv`` of a run's
    results; returns the summary."""
    table = summarize(results, n_routes=n_routes, mode=mode)
    recs, extra = leaderboard_rows(results)
    write_leaderboard_json(run_dir / "simulation_results.json", recs, total_routes=len(results), mode=mode, extra=extra)
    table.to_csv(run_dir / "summary.csv", index=False)
    return table


def clean_table(run_dir: Path, n_routes: int, mode: str, reps: int) -> pd.DataFrame | None:
    """The summary of the first ``reps`` repetitions of the clean run in ``run_dir`` (the ones the
    attacked run has) when it exists and has results."""
    if not (run_dir / "episodes.jsonl").exists():
        return None
    results = [r for r in read_run(run_dir).results if r.spec.repetition < reps]
    return summarize(results, n_routes=n_routes, mode=mode) if results else None
