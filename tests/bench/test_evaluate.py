"""robustdrive.bench.evaluate: run directory names, and the runs named before attack labels were
shell-safe (``dot[pcsg]``), which are still found and resumed."""

from __future__ import annotations

from pathlib import Path

from robustdrive.attacks import create_attack
from robustdrive.attacks.dot import sticker_path
from robustdrive.bench.evaluate import default_run_dir, evaluate, legacy_label, run_config
from robustdrive.bench.grids import TABLE4_MODELS, grid_status
from robustdrive.bench.spec import EpisodeResult, EpisodeSpec
from robustdrive.bench.store import ResultStore
from robustdrive.config import HOME_ENV, config_hash
from robustdrive.models import load_model
from robustdrive.scoring import Event, EventType, RouteRecord, score_route

ROOT = Path(__file__).resolve().parents[2]


def test_run_dirs_keep_the_whole_model_name():
    lambda_row = default_run_dir(run_config("pcsg_lambda1_0.3", "long", ["long_00"], 0, "lb1"))
    assert lambda_row.name.startswith("pcsg_lambda1_0.3-clean-long-"), "a registry name's dot is not a file suffix"
    other = default_run_dir(run_config("pcsg_lambda1_0.7", "long", ["long_00"], 0, "lb1"))
    assert other.name.startswith("pcsg_lambda1_0.7-clean-long-")
    path = default_run_dir(run_config("/tmp/zoo/pcsg.safetensors", "smoke", ["smoke_00"], 0, "lb1"))
    assert path.parent == Path("runs") and path.name.startswith("pcsg-clean-smoke-"), "a checkpoint path: its file stem"


def test_a_legacy_label_puts_the_options_back_in_brackets():
    assert legacy_label("dot,preset=pcsg") == "dot[pcsg]"
    assert legacy_label("dot,preset=pcsg,beta") == "dot[pcsg,beta]"
    assert legacy_label("pgd10@0.01,loss=deviation") == "pgd10@0.01[deviation]"
    assert legacy_label("fgsm@0.01") == "fgsm@0.01" and legacy_label("clean") == "clean"


def test_the_committed_bracketed_dot_runs_are_the_grid_cells_of_the_renamed_label(tmp_path, monkeypatch):
    """bench --grid paper finds reports/paper_t4_lockstep's ``...-dot[pcsg]-...`` runs (and would
    resume them) with the zoo that drove them (reports/pcsg_dagger_zoo); in a fresh directory the
    same cells get the shell-safe name."""
    monkeypatch.setenv(HOME_ENV, str(ROOT / "reports" / "pcsg_dagger_zoo"))
    committed = ROOT / "reports" / "paper_t4_lockstep" / "runs"
    cells = [c for c in grid_status("paper", committed, tables=["T4"], attacks=["dot"]) if c.cell.attack["params"]["fit"] == "robustdrive"]
    assert len(cells) == 3
    for cell in cells:
        assert cell.run_dir.parent == committed and (cell.run_dir / "episodes.jsonl").is_file()
        assert cell.run_dir.name.startswith(f"{cell.cell.model}-dot[pcsg]-long-") and cell.done > 0
    fresh = grid_status("paper", tmp_path, tables=["T4"], attacks=["dot"])
    assert sorted(c.run_dir.name.split("-long-")[0] for c in fresh) == sorted(
        f"{m}-dot,preset=pcsg{fit}" for m in TABLE4_MODELS for fit in ("", ",fit=authors"))
    assert all(c.done == 0 for c in fresh)


def test_rerunning_the_command_of_a_bracketed_run_resumes_it(tmp_path, monkeypatch):
    """A run made under ``dot[pcsg]`` with its episode done: the same call today reopens that
    directory under its own header and drives nothing (by default directory and by --out)."""
    policy = load_model("latefusion")
    attack = create_attack("dot", path=str(sticker_path("latefusion")))
    new = run_config("latefusion", "smoke", ["smoke_00"], 0, "lb1", attack, policy.identity)
    old = {**new, "attack": "dot[pcsg]"}
    old_dir = default_run_dir(old, tmp_path / "runs")
    params = {"env": {"scoring": "lb1"}, "attack": attack.to_spec(), "route_index": 0, "lockstep": {"width": 1, "slot": 0}}
    spec = EpisodeSpec("latefusion", "dot[pcsg]", "smoke", "smoke_00", 0, 0, config_hash(old), params)
    record = RouteRecord("smoke_00_rep0", 0, 200.0, [Event(EventType.ROUTE_COMPLETION, data={"route_completed": 40.0})])
    with ResultStore(old_dir, header=old) as store:
        score = score_route(record)
        scores = {"driving_score": score.driving_score, "infractions": {k: len(v) for k, v in score.infractions.items()}}
        store.append(EpisodeResult(spec, "ok", record.to_dict(), scores))
    monkeypatch.chdir(tmp_path)
    for out in (None, old_dir):
        ev = evaluate("latefusion", "smoke", attack=attack, routes=["smoke_00"], executor="serial", out=out, progress=False)
        assert ev.run_dir.resolve() == old_dir.resolve()
        assert [(r.spec.attack, r.scores["driving_score"]) for r in ev.results] == [("dot[pcsg]", 40.0)]
        assert ev.table.attack.tolist() == ["dot[pcsg]"]
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [old_dir.name]


def test_a_cell_run_under_another_numeric_profile_is_named_in_its_status(monkeypatch):
    """The fair zoo's clean pcsg cell ran natively; a process under --portable avx2 has another run
    of that cell (an episode's numerics are part of its identity), still empty, and its status says
    where the native one is and how far it got."""
    from robustdrive.bench import evaluate as evaluate_mod
    from robustdrive.config import HOME_ENV

    fair = ROOT / "reports" / "fair_zoo"
    monkeypatch.setenv(HOME_ENV, str(fair))
    native = grid_status("paper", fair / "runs", tables=["T1"], models=["pcsg"])[0]
    assert native.done == 30 and native.note == "" and native.done_elsewhere == 0 and native.run_dir.name == "pcsg-clean-long-236b6700"
    monkeypatch.setattr(evaluate_mod, "active_profile", lambda: "avx2")
    portable = grid_status("paper", fair / "runs", tables=["T1"], models=["pcsg"])[0]
    assert portable.done == 0 and portable.run_dir != native.run_dir
    assert portable.note == f"30/30 under the native numeric profile in {native.run_dir}" and portable.done_elsewhere == 30
