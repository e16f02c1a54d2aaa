"""The result table eval and attack print (``format_table`` through ``Evaluation``), on the
committed runs of reports/paper_t4: each value under its header, numbers right-aligned, narrow
enough for a 100-column terminal, the infraction counts in a second table."""

from __future__ import annotations

from pathlib import Path

from cli_runner import read_tables

from robustdrive.bench.aggregate import INFRACTION_HEADERS, summarize
from robustdrive.bench.evaluate import Evaluation
from robustdrive.bench.store import read_run

RUNS = Path(__file__).resolve().parents[2] / "reports" / "paper_t4" / "runs"


def summary(pattern: str):
    (run,) = RUNS.glob(pattern)
    return run, summarize(read_run(run).results, n_routes=10)


def test_an_attacked_row_sits_under_its_clean_row_with_delta_ds_and_every_value_under_its_header():
    clean_dir, clean = summary("pcsg-clean-long-*")
    attacked_dir, attacked = summary("pcsg-fgsm*-long-*")
    text = str(Evaluation(attacked, [], attacked_dir, clean, clean_dir))
    scores, counts = read_tables(text)
    c, a = clean.iloc[0], attacked.iloc[0]
    assert scores == [
        {"model": "pcsg", "attack": "clean", "suite": "long", "reps": "1", "DS": f"{c.DS:.1f}", "RC": f"{c.RC:.1f}", "IS": f"{c.IS:.3f}", "ΔDS": ""},
        {"model": "pcsg", "attack": a.attack, "suite": "long", "reps": "1", "DS": f"{a.DS:.1f}", "RC": f"{a.RC:.1f}", "IS": f"{a.IS:.3f}",
         "ΔDS": f"{a.DS - c.DS:+.1f}"},
    ]
    assert counts == [{"model": "pcsg", "attack": r.attack, **{short: str(int(r[k])) for k, short in INFRACTION_HEADERS.items()}}
                      for r in (c, a)]
    assert sum(int(v) for v in counts[1].values() if v.isdigit()) > 0, "a real run with infractions"
    assert max(len(ln) for ln in text.splitlines()[:-1]) <= 100  # the last line names the clean run's path
    assert text.splitlines()[-1] == f"ΔDS: against the clean run {clean_dir}"


def test_a_table_of_several_runs_without_a_clean_one_has_no_delta_column():
    runs = [next(RUNS.glob(f"{m}-clean-long-*")) for m in ("pcsg", "transfuser_plus")]
    table = summarize([r for run in runs for r in read_run(run).results], n_routes=10)
    scores, counts = read_tables(str(Evaluation(table, [], RUNS)))
    assert [list(r) for r in scores] == [["model", "attack", "suite", "reps", "DS", "RC", "IS"]] * 2
    assert [r["model"] for r in scores] == [r["model"] for r in counts] == ["pcsg", "transfuser_plus"]
    assert [r["DS"] for r in scores] == [f"{ds:.1f}" for ds in table.DS]


def test_halts_are_summed_from_the_episodes_stats_and_rated_per_km():
    from robustdrive.bench.aggregate import HALT_KEYS

    run, table = summary("pcsg-clean-long-*")
    results = read_run(run).results
    row = table.iloc[0]
    for key in HALT_KEYS:
        assert row[key] == sum(r.scores["stats"][key] for r in results if r.ok)
        assert row[f"{key}_per_km"] == row[key] / row.km_driven
    assert row.red_light_stops > 0, "a real long run halts at red lights"
    for r in results:
        r.scores.pop("stats")
    unrecorded = summarize(results, n_routes=10).iloc[0]
    assert all(unrecorded[[k, f"{k}_per_km"]].isna().all() for k in HALT_KEYS), "unrecorded, not zero"


def test_the_halt_counters_are_the_ones_the_criteria_keep():
    from robustdrive.bench.aggregate import HALT_KEYS
    from robustdrive.sim.criteria import Criteria
    from robustdrive.sim.routes import load_suite
    from robustdrive.sim.town import make_town
    from robustdrive.sim.traffic import TrafficConfig
    from robustdrive.sim.world import World

    route = load_suite("smoke").route(0)
    world = World(make_town(route.town), route, TrafficConfig(n_vehicles=0, n_walkers=0), seed=0)
    assert tuple(Criteria(world).stats) == HALT_KEYS


def test_the_creep_meter_is_summed_where_recorded_and_nan_where_not():
    from robustdrive.bench.aggregate import CREEP_KEYS

    run, _table = summary("pcsg-clean-long-*")
    results = read_run(run).results
    assert all(k not in r.scores["stats"] for r in results if r.ok for k in CREEP_KEYS), "runs made before the meter"
    assert summarize(results, n_routes=10)[list(CREEP_KEYS)].isna().all().all(), "unrecorded, not zero"
    for k, r in enumerate(r for r in results if r.ok):
        if k % 2 == 0:
            r.scores["stats"].update(creep_starts=2, red_lights_creeping=1)
    row = summarize(results, n_routes=10).iloc[0]
    recorded = -(-sum(r.ok for r in results) // 2)
    assert (row.creep_starts, row.red_lights_creeping) == (2 * recorded, recorded)
