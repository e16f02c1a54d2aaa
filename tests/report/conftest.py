"""Run directories for the report tests, built once per session.

``expert_run``: a real run, the expert on one smoke route, 2 repetitions (about 20 s).
``grid_runs``: run directories fabricated from those real episodes: the same route records
relabelled as other models and attacks (clean, fgsm@0.01, fgsm@0.03), some with extra positioned
infraction events, and rescored with ``score_route`` exactly as the harness scores an episode.
They give the report attack rows, an eps curve, deltas and every paper claim to decide.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from robustdrive.bench.evaluate import evaluate
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import ResultStore, read_run
from robustdrive.config import config_hash
from robustdrive.scoring import Event, EventType, RouteRecord, score_route

ROUTE = "smoke_00"


@pytest.fixture(scope="session")
def expert_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "expert-smoke"
    evaluate("expert", suite="smoke", routes=[ROUTE], reps=2, executor="serial", out=out, progress=False)
    return out


def relabel(r: EpisodeResult, model: str, attack: str, attack_params: dict | None, extra: list[tuple[EventType, float]],
            run_hash: str) -> EpisodeResult:
    """``r`` as if ``model`` had driven it under ``attack``, with ``extra`` events (type, route
    fraction where it happened) added to its record; rescored as bench.episode does."""
    from robustdrive.sim.routes import RoutePath, load_suite
    from robustdrive.sim.town import make_town

    route = load_suite(r.spec.suite).route(r.spec.route_id)
    path = RoutePath(make_town(route.town), route)
    rec = RouteRecord.from_dict(r.record)
    events = list(rec.events)
    for etype, frac in extra:
        (x, y), _ = path.pose_at(frac * path.length)
        events.append(Event(etype, f"fabricated {etype.value}", {"x": float(x), "y": float(y)}, 100))
    rec = RouteRecord(rec.route_id, rec.index, rec.route_length_m, events, timed_out=rec.timed_out,
                      duration_game_s=rec.duration_game_s, duration_system_s=rec.duration_system_s)
    score = score_route(rec)
    scores = {**r.scores, "driving_score": score.driving_score, "route_completion": score.route_completion,
              "infraction_penalty": score.infraction_penalty, "status": score.status,
              "infractions": {k: len(v) for k, v in score.infractions.items()}}
    params = dict(r.spec.params)
    if attack_params is not None:
        params["attack"] = attack_params
    spec = EpisodeSpec(model, attack, r.spec.suite, r.spec.route_id, r.spec.repetition, r.spec.seed, run_hash, params)
    return EpisodeResult(spec, "ok", rec.to_dict(), scores, [e.to_dict() for e in rec.events], {}, r.timings)


RED, VEH, STOP, PED = (EventType.TRAFFIC_LIGHT_INFRACTION, EventType.COLLISION_VEHICLE, EventType.STOP_INFRACTION,
                       EventType.COLLISION_PEDESTRIAN)

# (model, attack label, attack dict or None, extra events per repetition)
GRID = [
    ("pcsg", "clean", None, [[], [(VEH, 0.5)]]),
    ("pcsg_no_penalty", "clean", None, [[(RED, 0.3)], [(RED, 0.3), (STOP, 0.6)]]),
    ("transfuser", "clean", None, [[(VEH, 0.4), (PED, 0.7)], [(VEH, 0.4)]]),
    ("pcsg", "fgsm@0.01", {"name": "fgsm", "params": {"eps": 0.01}}, [[(VEH, 0.2)], [(VEH, 0.2), (RED, 0.5)]]),
    ("transfuser", "fgsm@0.01", {"name": "fgsm", "params": {"eps": 0.01}}, [[(VEH, 0.2), (VEH, 0.5), (PED, 0.8)], [(PED, 0.3)]]),
    ("pcsg", "fgsm@0.03", {"name": "fgsm", "params": {"eps": 0.03}}, [[(VEH, 0.2), (VEH, 0.6)], [(PED, 0.2)]]),
    ("transfuser", "fgsm@0.03", {"name": "fgsm", "params": {"eps": 0.03}}, [[(PED, 0.2), (PED, 0.6)], [(PED, 0.2), (VEH, 0.9)]]),
]


@pytest.fixture(scope="session")
def grid_runs(expert_run, tmp_path_factory) -> list[Path]:
    base = read_run(expert_run).results
    assert len(base) == 2 and all(r.ok for r in base)
    root = tmp_path_factory.mktemp("grid")
    dirs = []
    for model, label, atk, extras in GRID:
        config = {"model": model, "attack": label, "suite": "smoke", "routes": [ROUTE], "reps": 2, "seed": 0,
                  "scoring": "lb1", "format": 1, "fabricated_from": str(expert_run)}
        run_dir = root / f"{model}-{label}"
        with ResultStore(run_dir, header=config) as store:
            for r in base:
                store.append(relabel(r, model, label, atk, extras[r.spec.repetition], config_hash(config)))
        dirs.append(run_dir)
    return dirs
