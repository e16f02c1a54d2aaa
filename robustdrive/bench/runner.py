"""Resumable run loop: specs -> executor -> result store (DESIGN §8)."""

from __future__ import annotations

import traceback
from collections.abc import Iterable

from tqdm import tqdm

from robustdrive.bench.executors import Executor, RunFn
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import ResultStore, RunConfigMismatch


def _store(store: ResultStore, result: EpisodeResult) -> EpisodeResult:
    """Append ``result``; a result that is not JSON-able is stored as failed instead of ending the run."""
    try:
        store.append(result)
        return result
    except (TypeError, ValueError):
        timings = {k: v for k, v in result.timings.items() if isinstance(v, (int, float))}
        reason = f"the episode result could not be stored as JSON:\n{traceback.format_exc()}"
        failed = EpisodeResult.failed(result.spec, reason, timings)
        store.append(failed)
        return failed


def run_specs(
    specs: Iterable[EpisodeSpec],
    run_fn: RunFn,
    store: ResultStore,
    executor: Executor,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Run every spec not yet finished in ``store`` and return all results in spec order.

    Episodes already stored with status "ok" are skipped (resume); failed ones are run again.
    Each result is appended to the store as soon as it arrives, so an interrupted run loses at
    most the episodes in flight. A stored episode whose spec differs from the requested one raises
    :class:`RunConfigMismatch` rather than mixing two configurations.
    """
    specs = list(specs)
    by_id: dict[str, EpisodeSpec] = {}
    for spec in specs:
        if spec.episode_id in by_id:
            raise ValueError(f"duplicate episode id in specs: {spec.episode_id}")
        by_id[spec.episode_id] = spec

    stored = {r.episode_id: r for r in store.results()}
    results: dict[str, EpisodeResult] = {}
    for eid in store.done_ids() & by_id.keys():
        if stored[eid].spec != by_id[eid]:
            raise RunConfigMismatch(
                f"{store.path}: episode {eid} was stored with spec {stored[eid].spec.to_dict()}, but this run asks "
                f"for {by_id[eid].to_dict()}; choose another --out to start a new run"
            )
        results[eid] = stored[eid]
    todo = [spec for spec in specs if spec.episode_id not in results]

    n_failed = 0
    with tqdm(total=len(specs), initial=len(results), disable=not progress, unit="ep", desc="episodes") as bar:
        for result in executor.map_unordered(run_fn, todo):
            eid = result.episode_id
            if eid not in by_id or eid in results:
                raise RuntimeError(f"{executor!r} returned an unexpected or repeated result for {eid}")
            results[eid] = _store(store, result)
            if not results[eid].ok:
                n_failed += 1
                bar.set_postfix(failed=n_failed)
            bar.update()

    missing = [spec.episode_id for spec in specs if spec.episode_id not in results]
    if missing:
        raise RuntimeError(f"{executor!r} returned no result for {len(missing)} episodes, e.g. {missing[0]}")
    return [results[spec.episode_id] for spec in specs]
