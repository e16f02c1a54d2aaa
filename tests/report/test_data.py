"""robustdrive.report.data: what the report reads out of the pooled episodes."""

from __future__ import annotations

import math

import pytest

from robustdrive.bench.grids import TABLE4_MODELS, ZOO
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.report.data import Pool, episode_cpus, noise_verdict, paired_verdict, paper_grid_cost

FGSM = {"name": "fgsm", "params": {"eps": 0.01, "loss": "authors_ref", "target": "left"}}  # as the run records it
FGSM_INFORMED = {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1", "target": "left"}}
NOISE = {"name": "noise", "params": {"eps": 0.01}}
DOT = {"name": "dot", "params": {"path": "robustdrive/attacks/dots/pcsg.safetensors"}}
DOT_AUTHORS = {"name": "dot", "params": {"path": "robustdrive/attacks/dots/pcsg-authors.safetensors", "fit": "authors"}}


def _episode(model: str, label: str, attack: dict | None, route: int, seconds: float, suite: str = "long") -> EpisodeResult:
    params = {"attack": attack} if attack else {}
    spec = EpisodeSpec(model, label, suite, f"{suite}_{route:02d}", 0, route, "h", params)
    return EpisodeResult(spec, "ok", {}, {"driving_score": 50.0}, [], {}, {"duration_system_s": seconds, "frames": 100})


def _pool(results: list[EpisodeResult]) -> Pool:
    keys = {(r.spec.model, r.spec.attack, r.spec.suite) for r in results}
    return Pool([], results, {k: 10 for k in keys}, {k: "lb1" for k in keys})


def test_paper_grid_cost_sums_each_table_and_projects_the_whole_one():
    part = [_episode("pcsg", "clean", None, i, 60.0) for i in range(2)] + [_episode("pcsg", "fgsm@0.01,loss=authors_ref", FGSM, 0, 120.0)]
    part.append(_episode("pcsg", "fgsm@0.03", {"name": "fgsm", "params": {"eps": 0.03}}, 0, 999.0))  # no cell's
    cost = {t.table: t for t in paper_grid_cost(_pool(part))}
    assert set(cost) == {"T1", "T2", "T3", "T4"}
    t4 = cost["T4"]
    assert (t4.cells, t4.cells_run, t4.episodes, t4.planned) == (18, 2, 3, 540)
    assert t4.seconds == 240.0 and math.isnan(t4.projected_s), "eps 0.03 is not Table 4's FGSM; 16 cells not run"
    assert (cost["T1"].cells, cost["T1"].cells_run, cost["T1"].seconds) == (len(ZOO), 1, 120.0), "the clean pcsg cell is T1's too"
    assert cost["T2"].cells_run == 0 and cost["T2"].seconds == 0.0

    every = [_episode(m, label, atk, 0, 10.0 * (k + 1)) for m in TABLE4_MODELS
             for k, (label, atk) in enumerate((("clean", None), ("fgsm@0.01,loss=authors_ref", FGSM),
                                               ("fgsm@0.01", FGSM_INFORMED), ("noise@0.01", NOISE), ("dot[pcsg]", DOT),
                                               ("dot,preset=pcsg,fit=authors", DOT_AUTHORS)))]
    t4 = {t.table: t for t in paper_grid_cost(_pool(every))}["T4"]
    assert t4.cells_run == 18 and t4.projected_s == pytest.approx(3 * (10 + 20 + 30 + 40 + 50 + 60) * 30), "mean episode x 30 planned, per cell"


def test_episode_cpus_lists_each_simd_level_once_and_marks_older_records():
    avx512, avx2, old = (_episode("pcsg", "clean", None, i, 1.0) for i in range(3))
    avx512.host["cpu_capability"] = "AVX512"
    avx2.host["cpu_capability"] = "AVX2"
    failed = EpisodeResult.failed(avx2.spec, "Traceback ...")
    assert episode_cpus([avx512, avx2, failed, avx512]) == ["AVX512", "AVX2"]
    assert episode_cpus([old]) == ["unrecorded"]


def test_paper_grid_cost_is_empty_without_a_paper_cell():
    assert paper_grid_cost(_pool([_episode(m, "clean", None, 0, 5.0, suite="smoke") for m in ZOO])) == []


def test_an_unfinished_repetition_is_left_out_while_a_finished_one_exists(expert_run, tmp_path):
    """A run killed mid-repetition: its finished repetition makes the table, the partial one is
    noted instead of entering it with its missing route scored 0."""
    from dataclasses import replace

    from robustdrive.bench.store import ResultStore, read_run
    from robustdrive.report.data import load_runs, summary_table

    run = read_run(expert_run)
    rep0, rep1 = sorted(run.results, key=lambda r: r.spec.repetition)
    other = replace(rep0, spec=replace(rep0.spec, route_id="smoke_01"))  # the same record filed as a second route
    header = {**run.config, "routes": ["smoke_00", "smoke_01"]}
    with ResultStore(tmp_path / "killed", header=header) as store:
        for r in (rep0, other, rep1):
            store.append(r)
    pool = load_runs([tmp_path / "killed"])
    assert sorted((r.spec.route_id, r.spec.repetition) for r in pool.results) == [("smoke_00", 0), ("smoke_01", 0)]
    assert pool.notes == ["expert/clean/smoke: repetition 1 has 1 of 2 routes; left out until finished (rerun its run to resume)"]
    row = summary_table(pool).iloc[0]
    assert (row.reps, row.episodes, row.DS) == (1, 2, pytest.approx(rep0.scores["driving_score"]))

    with ResultStore(tmp_path / "first", header=header) as store:
        store.append(rep0)
    pool = load_runs([tmp_path / "first"])
    assert len(pool.results) == 1 and "none is complete; its missing routes score 0" in pool.notes[0]
    assert summary_table(pool).iloc[0].DS == pytest.approx(rep0.scores["driving_score"] / 2), "the leaderboard's rule"


def test_one_model_name_over_two_checkpoints_is_refused_naming_both(expert_run, tmp_path):
    """Runs of a retrained model beside the shipped one's: pooling them under one name would make a
    row (and pairs) of two checkpoints, so the report refuses and names where each one is."""
    from robustdrive.bench.store import ResultStore, read_run
    from robustdrive.report.data import load_runs

    run = read_run(expert_run)
    for name, sha in (("old", "a" * 64), ("same", "a" * 64), ("new", "b" * 64)):
        with ResultStore(tmp_path / name, header={**run.config, "weights_sha256": sha}) as store:
            store.append(run.results[0])
    assert len(load_runs([tmp_path / "old", tmp_path / "same"]).results) == 1, "one checkpoint in two runs pools"
    with pytest.raises(ValueError, match="'expert' is 2 checkpoints") as info:
        load_runs([tmp_path / "old", tmp_path / "new"])
    assert f"aaaaaaaaaaaa in {tmp_path / 'old'}" in str(info.value) and f"bbbbbbbbbbbb in {tmp_path / 'new'}" in str(info.value)


def test_a_randomised_model_attacked_by_a_gradient_attack_without_eot_is_noted(expert_run, tmp_path):
    from robustdrive.bench.store import ResultStore, read_run
    from robustdrive.config import config_hash
    from robustdrive.report.data import load_runs

    from .conftest import relabel

    base = read_run(expert_run).results[0]
    sampled = "Gaussian latents sampled on every forward pass"
    runs = [("pcsg_sampled", "fgsm@0.01", {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1", "target": "left"}}, sampled),
            ("pcsg_sampled", "fgsm@0.01,eot=8", {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1", "target": "left", "eot": 8}}, sampled),
            ("pcsg_sampled", "noise@0.01", {"name": "noise", "params": {"eps": 0.01}}, sampled),  # no gradient to mask
            ("pcsg_sampled", "clean", None, sampled),
            ("pcsg", "fgsm@0.01", {"name": "fgsm", "params": {"eps": 0.01, "loss": "expert_l1", "target": "left"}}, None)]
    dirs = []
    for model, label, spec, randomness in runs:
        config = {"model": model, "attack": label, "suite": "smoke", "routes": [base.spec.route_id], "seed": 0, "scoring": "lb1",
                  **({"randomness": randomness} if randomness else {}), **({"attack_spec": spec} if spec else {})}
        dirs.append(tmp_path / f"{model}-{label}")
        with ResultStore(dirs[-1], header=config) as store:
            store.append(relabel(base, model, label, spec, [], config_hash(config)))
    without_eot_run = [d for d in dirs if d.name != "pcsg_sampled-fgsm@0.01,eot=8"]
    assert load_runs(without_eot_run).notes == [f"pcsg_sampled under fgsm@0.01 on smoke was attacked without EOT: its robustness may be "
                                                f"gradient masking ({sampled}; attack it with --eot N)"]
    # beside the same attack with EOT on the same model and suite, the note names it and the check that pairs them
    assert load_runs(dirs).notes == ["pcsg_sampled under fgsm@0.01 on smoke was attacked without EOT; with EOT in fgsm@0.01,eot=8: "
                                     "the sanity check 'EOT no stronger' pairs them"]


def _scored(model: str, attack: str, route: int, rep: int, ds: float, rc: float, is_: float, status: str = "ok") -> EpisodeResult:
    spec = EpisodeSpec(model, attack, "long", f"long_{route:02d}", rep, route, "h", {})
    scores = {"driving_score": ds, "route_completion": rc, "infraction_penalty": is_}
    return EpisodeResult(spec, status, {}, scores if status == "ok" else {}, [], {}, {})


def test_paired_against_subtracts_the_reference_on_the_episodes_both_finished():
    from robustdrive.report.data import paired_against

    ref = [_scored("pcsg", "clean", k, rep, 60.0 + k, 90.0, 0.7) for k in range(3) for rep in range(2)]
    lav = [_scored("lav", "clean", k, rep, 40.0 + 2 * k, 95.0, 0.4) for k in range(3) for rep in range(2)]
    lav[-1] = EpisodeResult.failed(lav[-1].spec, "Traceback ...")  # (long_02, rep 1) has no partner
    one_rep = [_scored("wor", "clean", k, 0, 10.0, 80.0, 0.1) for k in range(3)]
    attacked = [_scored("lav", "fgsm@0.01", k, 0, 5.0, 50.0, 0.1) for k in range(3)]  # pcsg was not attacked: no row
    groups = {("pcsg", "clean", "long"): ref, ("lav", "clean", "long"): lav, ("wor", "clean", "long"): one_rep,
              ("lav", "fgsm@0.01", "long"): attacked}
    table = paired_against(groups, "pcsg").set_index("model")
    assert list(table.index) == ["lav", "wor"]
    diffs = [(40.0 + 2 * k) - (60.0 + k) for k in range(3) for _ in range(2)][:-1]
    assert table.loc["lav", "pairs"] == 5 and table.loc["lav", "dDS"] == pytest.approx(sum(diffs) / 5)
    assert table.loc["lav", "dRC"] == pytest.approx(5.0) and table.loc["lav", "dIS"] == pytest.approx(-0.3)
    assert table.loc["lav", "dDS_lo"] <= table.loc["lav", "dDS"] <= table.loc["lav", "dDS_hi"] < 0
    assert table.loc["wor", "pairs"] == 3, "a 1-repetition run pairs with the reference's repetition 0"
    assert table.loc["wor", "dDS"] == pytest.approx(10.0 - 61.0)
    assert paired_against(groups, "interfuser").empty


def test_old_bracketed_labels_read_as_todays_so_one_threat_model_is_one_row(tmp_path):
    from robustdrive.bench.store import ResultStore
    from robustdrive.report.data import current_label, load_runs

    assert current_label("dot[pcsg]") == "dot,preset=pcsg" and current_label("random_dots[pcsg]") == "random_dots,preset=pcsg"
    assert current_label("fgsm@0.01,loss=authors_ref") == "fgsm@0.01,loss=authors_ref" and current_label("clean") == "clean"
    assert current_label("pgd10@0.01[deviation]") == "pgd10@0.01[deviation]", "the old form dropped the option's name"
    dot = {"name": "dot", "params": {"preset": "pcsg"}}
    dirs = []
    for model, label in (("pcsg", "dot[pcsg]"), ("lav", "dot,preset=pcsg")):
        config = {"model": model, "attack": label, "suite": "long", "routes": ["long_00"], "seed": 0, "scoring": "lb1", "attack_spec": dot}
        dirs.append(tmp_path / f"{model}-{label}")
        with ResultStore(dirs[-1], header=config) as store:
            store.append(_scored(model, label, 0, 0, 30.0, 90.0, 0.3))
    pool = load_runs(dirs)
    assert {r.spec.attack for r in pool.results} == {"dot,preset=pcsg"} and pool.runs[0].config["attack"] == "dot,preset=pcsg"
    assert sorted(pool.groups()) == [("lav", "dot,preset=pcsg", "long"), ("pcsg", "dot,preset=pcsg", "long")]


def _committed_run(path: str):
    from pathlib import Path

    from robustdrive.bench.store import read_run
    from robustdrive.report.data import Run

    d = Path(__file__).resolve().parents[2] / "reports" / path
    c = read_run(d)
    return Run(d, c.config, c.config_hash, c.results)


def test_pair_runs_of_two_checkpoints_on_the_same_episodes():
    from robustdrive.report.data import pair_runs

    shipped = _committed_run("zoo_lav_wor/runs/pcsg-clean-dense-6cc1e348")
    fair = _committed_run("fair_zoo/runs/pcsg-clean-dense-ca13691c")
    pair = pair_runs(shipped, fair)
    assert pair.pairs == 30 and pair.cpus == (["AVX2"], ["AVX2"])
    (a, b), (diff, lo, hi) = pair.means["DS"], pair.diffs["DS"]
    assert (round(a, 2), round(b, 2)) == (35.91, 63.64) and diff == pytest.approx(b - a), "every episode pairs: the difference of the means"
    assert 0 < lo < diff < hi, "the retrained pcsg is ahead on dense beyond noise"
    assert pair.identical == 0, "another checkpoint drives otherwise"
    same = pair_runs(fair, fair)
    assert all(d == (0.0, 0.0, 0.0) for d in same.diffs.values()) and same.identical == 30


def test_the_avx2_profile_on_an_avx512_cpu_reproduces_native_avx2_drives():
    """Five episodes of the fair lav's clean long cell (driven natively on an AVX2 AMD EPYC) driven
    again under ``--portable avx2`` on an AVX-512 AMD EPYC: the same drives, wall time aside."""
    from robustdrive.report.data import pair_runs, same_drive

    native = _committed_run("fair_zoo/runs/lav-clean-long-f5706d93")
    rerun = _committed_run("fair_zoo/checks/lav-clean-long-avx2-profile")
    assert {r.host["numerics"] for r in rerun.results} == {"avx2"} and {r.host["numerics"] for r in native.results} == {"native"}
    pair = pair_runs(native, rerun)
    assert pair.pairs == 5 and pair.identical == 5 and pair.cpus == (["AVX2"], ["AVX2 (avx2 profile)"]) and pair.same_level
    a = next(r for r in native.results if r.spec.route_id == "long_01" and r.spec.repetition == 0)
    b = next(r for r in native.results if r.spec.route_id == "long_01" and r.spec.repetition == 1)
    assert not same_drive(a, b), "another repetition of the route is another drive"


@pytest.mark.parametrize("cell", ["pcsg-dot,preset=pcsg-long-89008845", "pcsg-dot,preset=pcsg,fit=authors-long-ea90b2d0"])
def test_a_rerun_that_records_a_new_meter_is_still_the_same_drive(cell):
    """reports/pcsg_red_lights drove repetition 0 of two fair-zoo cells again with the creep meter:
    the same drives as the committed ones, whose records lack the meter's counts."""
    from robustdrive.report.data import pair_runs

    committed, rerun = _committed_run(f"fair_zoo/runs/{cell}"), _committed_run(f"pcsg_red_lights/runs/{cell}")
    assert all("creep_starts" in r.scores["stats"] and "creep_starts" not in c.scores["stats"]
               for r, c in zip(rerun.results, committed.results, strict=False))
    pair = pair_runs(committed, rerun)
    assert pair.pairs == 10 and pair.identical == 10


def test_pair_runs_refuses_two_suites_naming_both():
    from robustdrive.report.data import pair_runs

    with pytest.raises(ValueError, match="drove suite 'dense' and .*pcsg-clean-long-236b6700 suite 'long'"):
        pair_runs(_committed_run("fair_zoo/runs/pcsg-clean-dense-ca13691c"), _committed_run("fair_zoo/runs/pcsg-clean-long-236b6700"))


def test_contrast_runs_is_the_difference_of_two_paired_effects():
    """(B - A) - (D - C) on the committed fair-zoo cells: pcsg and transfuser_plus clean and under
    the authors' FGSM on long (every episode of the four pairs up)."""
    from robustdrive.report.data import contrast_runs, pair_runs

    runs = "fair_zoo/runs/"
    a, b = _committed_run(runs + "pcsg-clean-long-236b6700"), _committed_run(runs + "pcsg-fgsm@0.01,loss=authors_ref-long-c220729a")
    c, d = (_committed_run(runs + "transfuser_plus-clean-long-83469c2c"),
            _committed_run(runs + "transfuser_plus-fgsm@0.01,loss=authors_ref-long-6dea10ad"))
    con = contrast_runs(a, b, c, d)
    assert con.pairs == 30
    for m in ("DS", "RC", "IS"):
        first, second = con.effects[m]
        assert first == pytest.approx(pair_runs(a, b).diffs[m][0]) and second == pytest.approx(pair_runs(c, d).diffs[m][0])
        assert con.diffs[m][0] == pytest.approx(first - second)
    mean, lo, hi = con.diffs["DS"]
    assert lo < mean < hi < 0, "the attack costs pcsg more DS than transfuser_plus, beyond noise"
    assert contrast_runs(a, b, a, b).diffs["DS"] == (0.0, 0.0, 0.0), "one effect against itself"
    assert contrast_runs(a, b, c, c).diffs["DS"] == pytest.approx(pair_runs(a, b).diffs["DS"]), "against no change: B - A"
    assert noise_verdict(lo, hi) == "beyond noise" and noise_verdict(*contrast_runs(a, b, a, b).diffs["DS"][1:]) == "within noise"
    # the one wording of the report's against-table and compare: a handful of pairs is not a test, whatever its interval
    assert paired_verdict(con.pairs, lo, hi, 10) == "beyond noise"
    assert paired_verdict(9, lo, hi, 10) == paired_verdict(30, math.nan, math.nan, 10) == "not tested (< 10 pairs)"


def test_contrast_runs_refuses_mixed_suites_naming_each_run():
    from robustdrive.report.data import contrast_runs

    long, dense = _committed_run("fair_zoo/runs/pcsg-clean-long-236b6700"), _committed_run("fair_zoo/runs/pcsg-clean-dense-ca13691c")
    with pytest.raises(ValueError, match="only runs of one suite contrast: .*pcsg-clean-long-236b6700 drove 'long', .*dense-ca13691c drove 'dense'"):
        contrast_runs(long, long, dense, dense)
