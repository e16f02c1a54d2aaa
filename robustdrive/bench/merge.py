"""``merge``: join the run directories of one sharded run (``--shard K/N`` on several machines)."""

from __future__ import annotations

from pathlib import Path

from robustdrive.bench.evaluate import Evaluation, write_run_outputs
from robustdrive.bench.store import ResultStore, read_run


def merge_runs(run_dirs: list[str | Path], out: str | Path) -> Evaluation:
    """Write the union of the episodes of ``run_dirs`` (runs of one config) into ``out`` with its
    leaderboard JSON and summary. Runs of different configs are refused; an episode present in
    several shards keeps its finished record over a failed one."""
    if not run_dirs:
        raise ValueError("merge needs at least one run directory")
    runs = []
    for d in run_dirs:
        if not (Path(d) / "episodes.jsonl").exists():
            raise ValueError(f"{d} is not a run directory (it has no episodes.jsonl)")
        runs.append(read_run(d))
    hashes = {r.config_hash for r in runs}
    if len(hashes) > 1:
        detail = ", ".join(f"{d}: {r.config_hash}" for d, r in zip(run_dirs, runs))
        raise ValueError(f"runs of different configs cannot be merged ({detail})")
    merged = {}
    for run in runs:
        for res in run.results:
            kept = merged.get(res.episode_id)
            if kept is None or (not kept.ok and res.ok):
                merged[res.episode_id] = res
    config = runs[0].config
    out = Path(out)
    with ResultStore(out, header=config) as store:
        for res in merged.values():
            if res.episode_id not in store.done_ids():
                store.append(res)
        results = store.results()
    n_routes = len(config.get("routes") or {r.spec.route_id for r in results})
    table = write_run_outputs(out, results, n_routes=n_routes, mode=config.get("scoring", "lb1"))
    return Evaluation(table, results, out)

