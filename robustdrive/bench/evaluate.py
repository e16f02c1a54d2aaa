"""``evaluate``: the closed-loop evaluation behind ``robustdrive eval`` and ``rd.evaluate``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from robustdrive.bench.aggregate import format_table, route_records, summarize
from robustdrive.bench.episode import run_episode
from robustdrive.bench.executors import make_executor
from robustdrive.bench.runner import run_specs
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec, config_hash
from robustdrive.bench.store import ResultStore
from robustdrive.scoring import MODES, write_leaderboard_json

RUN_FORMAT = 1


@dataclass
class Evaluation:
    """What an evaluation run produced."""

    table: pd.DataFrame  # one row per (model, attack, suite): DS/RC/IS mean and std over repetitions
    results: list[EpisodeResult]
    run_dir: Path

    @property
    def failed(self) -> list[EpisodeResult]:
        return [r for r in self.results if not r.ok]

    def __str__(self) -> str:
        return format_table(self.table)


def evaluate(model: str, suite: str = "long", *, routes: list[str] | None = None, reps: int = 1, seed: int = 0,
             executor: str = "process", workers: int | None = None, address: str | None = None,
             out: str | Path | None = None, scoring: str = "lb1", progress: bool = True) -> Evaluation:
    """Drive every route of ``suite`` ``reps`` times with ``model`` and score it as the CARLA
    leaderboard does. Results go to ``out`` (default ``runs/<model>-clean-<suite>-<hash>``) as
    ``episodes.jsonl`` (resumable: rerunning skips finished episodes), ``simulation_results.json``
    (leaderboard layout) and ``summary.csv``. Bad input raises ValueError naming the valid choices.
    """
    from robustdrive.models import is_model, list_models, load_model
    from robustdrive.sim.routes import load_suite

    if not is_model(model):
        raise ValueError(f"unknown model {model!r}; valid models: {', '.join(list_models())}")
    load_model(model)  # fail here, once, on a missing or corrupt checkpoint rather than in every worker
    s = load_suite(suite)
    route_ids = [s.route(r).id for r in routes] if routes else [r.id for r in s.routes]
    if len(set(route_ids)) != len(route_ids):
        raise ValueError(f"routes listed twice: {route_ids}")
    if not isinstance(reps, int) or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps!r}")
    if scoring not in MODES:
        raise ValueError(f"unknown scoring {scoring!r}; valid: {', '.join(MODES)}")
    config = {"model": model, "attack": "clean", "suite": s.name, "routes": route_ids, "reps": reps, "seed": seed,
              "scoring": scoring, "format": RUN_FORMAT}
    run_hash = config_hash(config)
    run_dir = Path(out) if out else Path("runs") / f"{model}-clean-{s.name}-{run_hash[:8]}"
    index = {r.id: i for i, r in enumerate(s.routes)}
    specs = [EpisodeSpec(model, "clean", s.name, rid, rep, seed, run_hash, {"route_index": index[rid], "env": {"scoring": scoring}})
             for rep in range(reps) for rid in route_ids]
    pool = make_executor(executor, workers=workers, address=address)
    with ResultStore(run_dir, header=config) as store:
        results = run_specs(specs, run_episode, store, pool, progress=progress)
    table = summarize(results, n_routes=len(route_ids), mode=scoring)
    write_leaderboard_json(run_dir / "simulation_results.json", route_records(results), total_routes=len(specs), mode=scoring)
    table.to_csv(run_dir / "summary.csv", index=False)
    return Evaluation(table, results, run_dir)
