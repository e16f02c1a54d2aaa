"""Resumable run loop: specs -> executor -> result store (DESIGN §8)."""

from __future__ import annotations

import time
import traceback
from collections.abc import Iterable

from tqdm import tqdm

from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import ResultStore, RunConfigMismatch
from robustdrive.parallel import Executor, Group, GroupFn, Progress


def lockstep_layout(spec: EpisodeSpec) -> tuple[int, int]:
    """(width, slot) of ``spec`` in its lockstep group: ``params["lockstep"]``, or (1, 0) alone."""
    layout = spec.params.get("lockstep") or {}
    return int(layout.get("width", 1)), int(layout.get("slot", 0))


def pack_groups(specs: list[EpisodeSpec], workers: int = 1) -> list[Group]:
    """The specs packed into lockstep groups, each of one run (config hash) and width, ``workers``
    of them where there is work for that many. A group may hold several episodes of one slot: the rollout drives them one
    after another in that slot (a slot is refilled when its episode ends), so a worker keeps its
    batch full. Each slot's episodes (in spec order) are shared out over the groups in contiguous
    runs, the longer runs on alternating groups; while there are fewer groups than ``workers``, the
    largest is split by slots (its halves keep their width and slots: the idle worker drives a
    padded batch rather than nothing). Every record is unchanged by the packing: it depends on an
    episode's (width, slot) only."""
    queues: dict[tuple[str, int], dict[int, list[EpisodeSpec]]] = {}
    for spec in specs:
        width, slot = lockstep_layout(spec)
        if not 0 <= slot < width:
            raise ValueError(f"episode {spec.episode_id} has slot {slot} outside its lockstep width {width}")
        queues.setdefault((spec.config_hash, width), {}).setdefault(slot, []).append(spec)
    groups: list[Group] = []
    for by_slot in queues.values():
        n = max(1, min(workers, max(len(q) for q in by_slot.values())))
        parts: list[list[EpisodeSpec]] = [[] for _ in range(n)]
        for k, slot in enumerate(sorted(by_slot)):
            q = by_slot[slot]
            size, extra = divmod(len(q), n)
            at = 0
            for j in range(n):
                take = size + (1 if (j - k) % n < extra else 0)
                parts[j] += q[at : at + take]
                at += take
        groups += [tuple(p) for p in parts if p]
    while 0 < len(groups) < workers:
        largest = max(range(len(groups)), key=lambda i: len({lockstep_layout(s)[1] for s in groups[i]}))
        slots = sorted({lockstep_layout(s)[1] for s in groups[largest]})
        if len(slots) < 2:
            break
        g, low = groups.pop(largest), set(slots[: (len(slots) + 1) // 2])
        groups[largest:largest] = [tuple(s for s in g if lockstep_layout(s)[1] in low), tuple(s for s in g if lockstep_layout(s)[1] not in low)]
    return groups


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
    run_fn: GroupFn,
    store: ResultStore,
    executor: Executor,
    progress: bool = True,
) -> list[EpisodeResult]:
    """Run every spec not yet finished in ``store`` and return all results in spec order.

    ``run_fn`` drives a group of specs (see :func:`pack_groups`). Episodes already stored with status
    "ok" are skipped (resume); failed ones are run again.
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
    groups = pack_groups(todo, executor.workers or 1)
    frames, started = 0, time.perf_counter()
    with tqdm(total=len(specs), initial=len(results), disable=not progress, unit="ep", desc="episodes") as bar:
        for result in executor.map_unordered(run_fn, groups):
            if isinstance(result, Progress):  # frames move the bar's postfix between episodes
                frames += result.frames
                bar.set_postfix(frames=frames, fps=f"{frames / max(time.perf_counter() - started, 1e-9):.0f}",
                                **({"failed": n_failed} if n_failed else {}))
                continue
            eid = result.episode_id
            if eid not in by_id or eid in results:
                raise RuntimeError(f"{executor!r} returned an unexpected or repeated result for {eid}")
            results[eid] = _store(store, result)
            if not results[eid].ok:
                n_failed += 1
                bar.set_postfix(frames=frames, failed=n_failed)
            bar.update()

    missing = [spec.episode_id for spec in specs if spec.episode_id not in results]
    if missing:
        raise RuntimeError(f"{executor!r} returned no result for {len(missing)} episodes, e.g. {missing[0]}")
    return [results[spec.episode_id] for spec in specs]
