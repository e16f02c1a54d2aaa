"""Module-level episode functions for the harness tests (picklable, so process workers can run them)."""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from robustdrive.bench import EpisodeResult, EpisodeSpec

RAISE_ROUTE = "r-raise"
EXIT_ROUTE = "r-exit"
EXIT_CODE = 7

_marker: str | None = None


def make_specs(routes: list[str], reps: int, seed: int = 0, params: dict | None = None) -> list[EpisodeSpec]:
    """Specs for every (route, repetition) of a dummy model/attack/suite."""
    return [
        EpisodeSpec("dummy", "clean", "smoke", route, rep, seed, "cfg0", dict(params or {}))
        for route in routes
        for rep in range(reps)
    ]


def run_ok(spec: EpisodeSpec) -> EpisodeResult:
    """A fake episode whose scores depend only on ``spec.rng_seed``; sleeps ``params["sleep_s"]``."""
    start = time.perf_counter()
    time.sleep(spec.params.get("sleep_s", 0.0))
    rng = np.random.default_rng(spec.rng_seed)
    rc = float(rng.uniform(0.0, 100.0))
    penalty = float(rng.choice([1.0, 0.6, 0.5]))
    frame = int(rng.integers(0, 1000))
    return EpisodeResult(
        spec=spec,
        status="ok",
        record={"route_id": spec.route_id, "route_length_m": 100.0},
        scores={"driving_score": rc * penalty, "route_completion": rc, "infraction_penalty": penalty},
        events=[{"type": "COLLISION_VEHICLE", "frame": frame, "position": [1.0, 2.0]}],
        attack_stats={
            "pid": os.getpid(),
            "marker": _marker,
            "omp_threads": os.environ.get("OMP_NUM_THREADS"),
            "torch_threads": sys.modules["torch"].get_num_threads() if "torch" in sys.modules else None,
        },
        timings={"wall_s": time.perf_counter() - start},
    )


def run_raising(spec: EpisodeSpec) -> EpisodeResult:
    """Like :func:`run_ok`, but raises on :data:`RAISE_ROUTE`."""
    if spec.route_id == RAISE_ROUTE:
        raise RuntimeError(f"boom in {spec.route_id}")
    return run_ok(spec)


def run_exiting(spec: EpisodeSpec) -> EpisodeResult:
    """Like :func:`run_raising`, but the whole process exits on :data:`EXIT_ROUTE`."""
    if spec.route_id == EXIT_ROUTE:
        os._exit(EXIT_CODE)
    return run_raising(spec)


def run_bad_return(spec: EpisodeSpec) -> int:
    """Returns something that is not an EpisodeResult."""
    return 42


def set_marker(value: str) -> None:
    """Worker initializer: records that it ran in this process."""
    global _marker
    _marker = value


def failing_initializer() -> None:
    """Worker initializer that raises."""
    raise RuntimeError("cannot load the model")


def run_group_exiting(group: tuple[EpisodeSpec, ...]):
    """A group function: yields the group's episodes in order, and the process exits on :data:`EXIT_ROUTE`."""
    for spec in group:
        if spec.route_id == EXIT_ROUTE:
            os._exit(EXIT_CODE)
        yield run_ok(spec)


def run_flagged(spec: EpisodeSpec) -> EpisodeResult:
    """:func:`run_ok`, after writing the file ``params["flag"]``: the episode has begun."""
    from pathlib import Path

    Path(spec.params["flag"]).write_text("started")
    return run_ok(spec)
