"""Benchmark grids: the paper's tables as cells, narrowing, and where each cell stands (--status)."""

from __future__ import annotations

import re

import pytest

from robustdrive.bench.grids import (
    ABLATION,
    DOT,
    DOT_AUTHORS,
    EOT_DRAWS,
    FGSM,
    GRIDS,
    LONGEST6_ONLY,
    TABLE4_MODELS,
    ZOO,
    Cell,
    cell_matches,
    cell_selector,
    grid_cells,
    list_grids,
)


def test_paper_grid_has_the_four_tables():
    cells = grid_cells("paper")
    by_table = {t: [c for c in cells if c.table == t] for t in ("T1", "T2", "T3", "T4")}
    assert [c.model for c in by_table["T1"]] == list(ZOO) and {c.suite for c in by_table["T1"]} == {"long"}
    assert [c.model for c in by_table["T2"]] == [*ZOO, *LONGEST6_ONLY] and {c.suite for c in by_table["T2"]} == {"dense"}
    # T3 shares pcsg, No CSG and No Penalty with T1 (run once); the lambda rows are its own
    assert [c.model for c in by_table["T3"]] == [m for m in ABLATION if m not in ZOO]
    params = {"fgsm": ({"eps": 0.01, "loss": "authors_ref"}, {"eps": 0.01, "loss": "expert_l1"}), "noise": ({"eps": 0.01},),
              "dot": ({"fit": "authors"}, {"fit": "robustdrive"})}
    t4 = {(c.model, c.attack_name, str((c.attack or {}).get("params"))) for c in by_table["T4"]}
    # the clean cells of pcsg and transfuser_plus are Table 1's; Interfuser* (interfuser_pid) is Table 4's own;
    # FGSM twice: the authors' objective (the paper's) and the informed attacker (the expert's plan), each its own row;
    # random-sign noise of the FGSM's eps, its control; Dot twice: the sticker fitted as the authors fit theirs
    # (the paper's) and robustdrive's fit
    assert t4 == {(m, name, str(p)) for m in TABLE4_MODELS for name, ps in params.items() for p in ps} \
        | {("interfuser_pid", "clean", "None")}
    assert len(cells) == len({(c.model, c.suite, str(c.attack)) for c in cells})


def test_curve_grid_sweeps_eps_for_three_attacks():
    cells = grid_cells("curve")
    assert {(c.attack["name"], c.attack["params"]["eps"]) for c in cells} == {
        (a, e) for a in ("fgsm", "pgd", "noise") for e in (0.0, 0.002, 0.005, 0.01, 0.02, 0.05)}


def test_eot_grid_shares_the_paper_grids_fgsm_run_and_adds_the_sampled_model_with_eot(tmp_path):
    """The eot grid's FGSM cells without EOT are the paper grid's run (eot=1 is left out of the
    spec, so the same directory); the sampled model has a third cell averaging EOT_DRAWS draws."""
    from robustdrive.bench.grids import cell_run

    cells = grid_cells("eot")
    assert [(c.model, cell_selector(c, GRIDS["eot"]())) for c in cells] == [
        ("pcsg", "clean"), ("pcsg", "fgsm:eot=1"), ("pcsg_sampled", "clean"), ("pcsg_sampled", "fgsm:eot=1"),
        ("pcsg_sampled", f"fgsm:eot={EOT_DRAWS}")]
    assert EOT_DRAWS > 1 and {c.suite for c in cells} == {"long"}
    paper_fgsm = Cell("T4", "pcsg", "long", FGSM)
    no_sticker = lambda model, fit: pytest.fail("no Dot cell here")  # noqa: E731
    assert cell_run(cells[1], tmp_path, 0, None, no_sticker)[2] == cell_run(paper_fgsm, tmp_path, 0, None, no_sticker)[2]
    eot_attack, _, eot_dir, _ = cell_run(cells[4], tmp_path, 0, None, no_sticker)
    assert eot_attack.config.eot == EOT_DRAWS and eot_dir.name.startswith(f"pcsg_sampled-fgsm@0.01,loss=authors_ref,eot={EOT_DRAWS}-long-")


def test_unknown_grid_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid grids: " + ", ".join(list_grids())):
        grid_cells("table9")


def test_names_that_select_no_cell_together_name_the_cells_there_are():
    # interfuser is a model of the paper grid and dot one of its attacks, but interfuser is not a
    # Table 4 model: before, the pair gave an empty grid, "0 runs" and exit status 0
    expected = r"no cell with model interfuser and attack dot; the cells of interfuser: clean on long \(T1\), clean on dense \(T2\)$"
    with pytest.raises(ValueError, match=expected):
        grid_cells("paper", models=["interfuser"], attacks=["dot"])
    assert [c.model for c in grid_cells("attacks", models=["interfuser"], attacks=["dot"])] == ["interfuser"]


def test_a_grid_narrows_to_attacks_and_models():
    cells = grid_cells("attacks", suite="smoke", models=["pcsg"], attacks=["clean", "fgsm", "random_dots"])
    assert [(c.model, c.suite, c.attack_name) for c in cells] == [
        ("pcsg", "smoke", "clean"), ("pcsg", "smoke", "fgsm"), ("pcsg", "smoke", "fgsm"), ("pcsg", "smoke", "random_dots")]
    assert [c.attack["params"]["loss"] for c in cells if c.attack_name == "fgsm"] == ["authors_ref", "expert_l1"]


def test_an_attack_variant_is_selected_by_the_parameter_that_tells_it_apart():
    """The paper grid has two FGSM cells and two Dot cells a model: ``--attacks fgsm`` takes both,
    ``fgsm:loss=authors_ref`` the authors' alone; every cell's selector selects that cell alone."""
    every = grid_cells("paper", tables=["T4"], models=["pcsg"])
    assert [cell_selector(c, GRIDS["paper"]()) for c in every] == [
        "clean", "fgsm:loss=authors_ref", "fgsm:loss=expert_l1", "noise", "dot:fit=authors", "dot:fit=robustdrive"]
    for c in every:
        assert grid_cells("paper", tables=["T4"], models=["pcsg"], attacks=[cell_selector(c, GRIDS["paper"]())]) == [c]
    assert len(grid_cells("paper", tables=["T4"], models=["pcsg"], attacks=["fgsm"])) == 2
    curve = grid_cells("curve", attacks=["pgd:eps=0.02"])
    assert [(c.attack["name"], c.attack["params"]["eps"]) for c in curve] == [("pgd", 0.02)]
    assert cell_selector(grid_cells("attacks", models=["lav"], attacks=["pgd"])[0], GRIDS["attacks"]()) == "pgd"


def test_a_table_runs_with_the_cells_it_shares():
    t4 = grid_cells("paper", tables=["T4"])
    # pcsg and transfuser_plus clean are Table 1's cells in the whole grid, but Table 4 alone needs them
    assert [(c.table, c.model, c.attack_name) for c in t4] == [
        ("T4", m, a) for m in TABLE4_MODELS for a in ("clean", "fgsm", "fgsm", "noise", "dot", "dot")]
    assert {c.model for c in grid_cells("paper", tables=["T1", "T3"])} == set(ABLATION) | set(ZOO)


@pytest.mark.parametrize(("narrow", "message"), [
    ({"models": ["pcsg", "resnet"]}, "grid 'paper' has no model 'resnet'; its models: pcsg, transfuser,"),
    ({"attacks": ["pgd"]}, "grid 'paper' has no attack 'pgd'; its attacks: clean, fgsm (fgsm:loss=authors_ref or "
                           "fgsm:loss=expert_l1), noise, dot (dot:fit=authors or dot:fit=robustdrive)"),
    ({"attacks": ["fgsm:loss=deviation"]}, "grid 'paper' has no attack 'fgsm:loss=deviation'; its attacks: clean, fgsm ("),
    ({"tables": ["T5"]}, "grid 'paper' has no table 'T5'; its tables: T1, T2, T3, T4"),
])
def test_a_name_the_grid_lacks_is_refused_with_the_valid_ones(narrow, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        grid_cells("paper", **narrow)


def test_a_dot_cell_takes_the_runs_of_its_fit_recipe_only():
    """A run of robustdrive's sticker leaves its fit recipe out of its params (the identity of runs
    made before the recipe was recorded); the authors' fit names it."""
    shipped, authors = Cell("T4", "pcsg", "long", DOT), Cell("T4", "pcsg", "long", DOT_AUTHORS)
    plain = {"n_dots": 9, "preset": "pcsg", "optimize_beta": False, "sticker": {}}
    assert cell_matches(shipped, "pcsg", "long", "dot", plain) and not cell_matches(authors, "pcsg", "long", "dot", plain)
    fitted = {**plain, "fit": "authors"}
    assert cell_matches(authors, "pcsg", "long", "dot", fitted) and not cell_matches(shipped, "pcsg", "long", "dot", fitted)
    assert not cell_matches(shipped, "pcsg", "long", "random_dots", plain) and not cell_matches(shipped, "lav", "long", "dot", plain)


def test_grid_status_names_a_stale_sticker_without_failing(retrained_home, tmp_path):
    from robustdrive.bench.grids import grid_status
    from robustdrive.config import shipped_dirs

    status = {(s.cell.model, s.cell.attack_name): s for s in grid_status("attacks", tmp_path, models=["latefusion", "pcsg"],
                                                                          attacks=["dot"], reps=1)}
    assert status["latefusion", "dot"].run_dir is None
    assert status["latefusion", "dot"].note.startswith("stale sticker") and "--model latefusion" in status["latefusion", "dot"].note
    assert status["pcsg", "dot"].run_dir is not None
    shipped = shipped_dirs("models")[0]
    assert status["pcsg", "dot"].note == f"pcsg's checkpoint from {shipped}, none in {retrained_home / 'models'}", \
        "a cell of the home's zoo that would drive a shipped checkpoint says so"
