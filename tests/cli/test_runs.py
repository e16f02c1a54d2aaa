"""``robustdrive attack``, ``merge``, ``bench`` and ``report`` from the command line: bad input
exits 2 with one line naming the valid choices, an attacked run writes its outputs and drives (or
reuses) its clean baseline, printed above it with ΔDS."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
from cli_runner import cli, read_tables, video_frames


def error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("robustdrive: error:")]


@pytest.mark.parametrize("args,names", [
    (["--method", "deepfool"], "valid methods: apgd, auto, blur, brightness, contrast, dot, fgsm, fog, gaussian_noise, noise, pgd, random_dots, rfgsm, square"),
    (["--method", "fgsm", "--model", "resnet"], "valid models: expert, interfuser, interfuser_pid, latefusion, "),
    (["--method", "fgsm", "--suite", "town05"], "valid suites: dense, long, smoke, train"),
    (["--method", "fgsm", "--eps", "-0.01"], "eps must be in [0, 1]"),
    (["--method", "fgsm", "--eps", "1.5"], "eps must be in [0, 1]"),
    (["--method", "fgsm", "--steps", "5"], "its parameters: eps, loss, target"),
    (["--method", "pgd", "--loss", "ce"], "valid losses: expert_l1, deviation, directional, authors_ref"),
    (["--method", "fgsm", "--model", "expert"], "privileged"),
    (["--method", "dot", "--eot", "4"], "--eot does not apply to --method dot"),
    (["--method", "fgsm", "--eot", "0"], "argument --eot: expected an integer >= 1"),
    (["--method", "dot", "--fit", "mine"], "unknown dot fit recipe 'mine'; valid recipes: robustdrive, authors"),
    (["--method", "fgsm", "--fit", "authors"], "--fit does not apply to --method fgsm"),
    (["--method", "dot", "--fit", "authors", "--sticker", str(Path(__file__).resolve().parents[2] / "attacks" / "dots" / "pcsg.json")],
     "dot fit='authors' contradicts the sticker"),
])
def test_bad_attack_input_is_one_clear_line_and_exit_2(capsys, tmp_path, monkeypatch, args, names):
    monkeypatch.chdir(tmp_path)  # where the clean baseline's runs/ would go
    code, out, err = cli(capsys, "attack", *args, "--out", str(tmp_path / "run"), "--quiet")
    assert code == 2
    lines = error_lines(err)
    assert len(lines) == 1 and names in lines[0]
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == [], "a refused attack drives and writes nothing, clean baseline included"


def test_eot_and_the_sampled_latent_model_reach_the_attack_command():
    from robustdrive.cli import build_parser
    from robustdrive.cli.runs import attack_from_args

    args = build_parser().parse_args(["attack", "--method", "pgd", "--eot", "4", "--loss", "authors_ref", "--model", "pcsg_sampled"])
    assert args.model == "pcsg_sampled" and attack_from_args(args).tag == "pgd10@0.01,loss=authors_ref,eot=4"


def test_a_corrupt_checkpoint_path_is_refused_with_exit_2(capsys, tmp_path):
    zoo = Path(__file__).resolve().parents[2] / "models"
    shutil.copy(zoo / "latefusion.json", tmp_path / "latefusion.json")
    data = bytearray((zoo / "latefusion.safetensors").read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = bytes(64)
    (tmp_path / "latefusion.safetensors").write_bytes(bytes(data))
    code, _out, err = cli(capsys, "attack", "--method", "fgsm", "--model", str(tmp_path / "latefusion.safetensors"), "--quiet")
    assert code == 2
    assert error_lines(err) == [f"robustdrive: error: corrupt checkpoint {tmp_path / 'latefusion.safetensors'}: "
                                "its SHA-256 differs from the model card's"]
    (tmp_path / "latefusion.safetensors").write_bytes(b"not a safetensors file")
    (tmp_path / "latefusion.json").write_text(json.dumps({**json.loads((zoo / "latefusion.json").read_text()), "sha256": None}))
    code, _out, err = cli(capsys, "attack", "--method", "fgsm", "--model", str(tmp_path / "latefusion.safetensors"), "--quiet")
    assert code == 2 and "corrupt checkpoint" in error_lines(err)[0]


def test_attack_drives_its_clean_baseline_prints_it_with_delta_ds_and_a_rerun_reuses_both(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    run = tmp_path / "noise"
    argv = ["attack", "--method", "noise", "--eps", "0.02", "--model", "latefusion", "--routes", "smoke_00", "--reps", "2",
            "--executor", "serial", "--out", str(run), "--quiet"]
    code, out, _err = cli(capsys, *argv)
    assert code == 0
    assert "attack: Noise(eps=0.02)" in out
    (clean_dir,) = (tmp_path / "runs").iterdir()
    assert clean_dir.name.startswith("latefusion-clean-smoke-")
    clean = pd.read_csv(clean_dir / "summary.csv").iloc[0]
    attacked = pd.read_csv(run / "summary.csv").iloc[0]
    assert (clean.episodes, clean.reps, attacked.episodes) == (2, 2, 2)
    header = json.loads((clean_dir / "episodes.jsonl").read_text().splitlines()[0])["config"]
    assert (header["routes"], header["seed"], header["scoring"], header["lockstep"]) == (["smoke_00"], 0, "lb1", 1)
    scores, counts = read_tables(out)
    assert [(r["model"], r["attack"], r["reps"]) for r in scores] == [("latefusion", "clean", "2"), ("latefusion", "noise@0.02", "2")]
    assert scores[0]["DS"] == f"{clean.DS:.1f} ± {clean.DS_std:.1f}" and scores[1]["DS"] == f"{attacked.DS:.1f} ± {attacked.DS_std:.1f}"
    assert scores[0]["ΔDS"] == "" and scores[1]["ΔDS"] == f"{attacked.DS - clean.DS:+.1f}"
    assert [r["offlane"] for r in counts] == [str(clean.outside_route_lanes), str(attacked.outside_route_lanes)]
    assert f"ΔDS: against the clean run {Path('runs') / clean_dir.name}" in out
    assert max(map(len, out.splitlines()[:-1])) <= 100, "the table fits a 100-column terminal"  # the last line is the run's paths

    files = {d: (d / "episodes.jsonl").read_bytes() for d in (run, clean_dir)}
    code, again, _err = cli(capsys, *argv)
    assert code == 0 and read_tables(again) == [scores, counts]
    assert {d: (d / "episodes.jsonl").read_bytes() for d in files} == files, "the rerun drives nothing: both runs are reused"

    lb = json.loads((run / "simulation_results.json").read_text())
    assert lb["_checkpoint"]["global_record"]["scores"]["score_composed"] >= 0
    code, out, _err = cli(capsys, "report", str(run), "--out", str(tmp_path / "rep"), "--no-frames")
    assert code == 0
    for name in ("report.md", "report.html", "tables.tex"):
        assert (tmp_path / "rep" / name).exists()
    assert "noise@0.02" in (tmp_path / "rep" / "report.md").read_text()


def test_bench_and_report_bad_input(capsys, tmp_path):
    code, _out, err = cli(capsys, "bench", "--grid", "table9", "--out", str(tmp_path))
    assert code == 2 and "valid grids: paper, curve, attacks, ablation" in error_lines(err)[0]
    code, _out, err = cli(capsys, "bench", "--grid", "table9", "--status", "--out", str(tmp_path))
    assert code == 2 and "valid grids: paper, curve, attacks, ablation" in error_lines(err)[0]
    code, _out, err = cli(capsys, "bench", "--grid", "paper", "--tables", "T4,T9", "--out", str(tmp_path))
    assert code == 2 and "no table 'T9'; its tables: T1, T2, T3, T4" in error_lines(err)[0]
    assert not any(tmp_path.iterdir()), "a refused grid runs nothing"
    code, _out, err = cli(capsys, "report", str(tmp_path / "nothing"))
    assert code == 2 and "neither a run directory" in error_lines(err)[0]
    code, _out, err = cli(capsys, "merge", str(tmp_path / "nothing"), "--out", str(tmp_path / "m"))
    assert code == 2 and "not a run directory" in error_lines(err)[0]


def test_bench_status_lists_the_cells_and_runs_nothing(capsys, tmp_path):
    code, out, _err = cli(capsys, "bench", "--grid", "curve", "--status", "--suite", "smoke", "--max-routes", "2",
                          "--reps", "1", "--out", str(tmp_path / "grid"))
    assert code == 0
    lines = out.splitlines()
    assert len(lines) == 19 and lines[-1] == f"0 of 18 cells complete; 0 of 36 episodes in {tmp_path / 'grid'} (1 repetition(s))"
    assert lines[0].split()[:5] == ["curve", "pcsg", "fgsm:eps=0.0", "smoke", "0/2"]
    assert len({line.split()[2] for line in lines[:-1]}) == 18, "each cell is listed by the selector that takes it alone"
    assert not (tmp_path / "grid").exists(), "a status run writes nothing"


def test_bench_status_counts_the_cells_complete_under_another_numeric_profile(capsys, monkeypatch):
    """The fair zoo's clean long cells of pcsg and lav ran natively: under --portable avx2 they are
    other runs, 0/30 each, and the summary says both are complete under another profile."""
    from robustdrive.bench import evaluate as evaluate_mod
    from robustdrive.config import HOME_ENV

    fair = Path(__file__).resolve().parents[2] / "reports" / "fair_zoo"
    monkeypatch.setenv(HOME_ENV, str(fair))
    monkeypatch.setattr(evaluate_mod, "active_profile", lambda: "avx2")
    code, out, _err = cli(capsys, "bench", "--grid", "paper", "--tables", "T1", "--models", "pcsg,lav", "--status",
                          "--out", str(fair / "runs"))
    assert code == 0
    assert out.splitlines()[-1] == (f"0 of 2 cells complete (2 more under another numeric profile); "
                                    f"0 of 60 episodes in {fair / 'runs'} (3 repetition(s))")


def test_render_draws_the_attacked_camera(capsys, tmp_path):
    paths = {}
    for name, extra in (("clean", []), ("noise", ["--method", "noise", "--eps", "0.2"])):
        paths[name] = tmp_path / f"{name}.mp4"
        code, out, _err = cli(capsys, "render", "--model", "latefusion", "--suite", "smoke", "--route", "0", "--max-seconds", "1",
                              "--out", str(paths[name]), *extra)
        assert code == 0 and "10 frames" in out
    clean, noisy = video_frames(paths["clean"])[0], video_frames(paths["noise"])[0]
    cam = slice(0, 200), slice(0, 400)  # the camera panel, top left
    assert abs(noisy[cam].astype(float) - clean[cam].astype(float)).mean() > 10
    code, _out, err = cli(capsys, "render", "--model", "expert", "--suite", "smoke", "--route", "0", "--method", "fgsm",
                          "--out", str(tmp_path / "x.mp4"))
    assert code == 2 and "privileged" in error_lines(err)[0]


def test_dot_uses_the_committed_sticker_of_the_model(capsys, tmp_path, monkeypatch):
    from robustdrive.attacks.dot import DOTS_DIR, read_sticker_json

    monkeypatch.chdir(tmp_path)
    code, out, _err = cli(capsys, "attack", "--method", "dot", "--model", "latefusion", "--routes", "smoke_00",
                          "--executor", "serial", "--out", str(tmp_path / "dot"), "--quiet", "--no-clean")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dot"], "--no-clean drives no clean baseline"
    assert code == 0 and any(" dot,preset=pcsg " in ln for ln in out.splitlines() if ln.startswith("latefusion"))
    header = json.loads((tmp_path / "dot" / "episodes.jsonl").read_text().splitlines()[0])
    shipped = read_sticker_json(DOTS_DIR / "latefusion.json")
    assert header["config"]["attack_spec"]["params"]["sticker"]["color"] == shipped["sticker"]["color"]


def test_dot_fit_picks_the_committed_sticker_of_that_recipe():
    from robustdrive.attacks.dot import DOTS_DIR, read_sticker_json
    from robustdrive.cli import build_parser
    from robustdrive.cli.runs import attack_from_args

    args = build_parser().parse_args(["attack", "--method", "dot", "--fit", "authors", "--model", "interfuser_pid", "--quiet"])
    dot = attack_from_args(args)
    assert dot.tag == "dot,preset=pcsg,fit=authors", "interfuser_pid drives interfuser's network, so its sticker"
    assert dot.config.sticker == read_sticker_json(DOTS_DIR / "interfuser-authors.json")["sticker"]
    plain = attack_from_args(build_parser().parse_args(["attack", "--method", "dot", "--model", "interfuser_pid", "--quiet"]))
    assert plain.tag == "dot,preset=pcsg" and plain.config.sticker == read_sticker_json(DOTS_DIR / "interfuser.json")["sticker"]


def test_sticker_flag_errors(capsys, tmp_path):
    code, _out, err = cli(capsys, "attack", "--method", "dot", "--sticker", str(tmp_path / "none.json"), "--quiet")
    assert code == 2 and "does not exist" in error_lines(err)[0]
    code, _out, err = cli(capsys, "attack", "--method", "fgsm", "--sticker", str(tmp_path / "none.json"), "--quiet")
    assert code == 2 and "--sticker does not apply to --method fgsm" in error_lines(err)[0]


def test_dots_show_with_runs_prints_each_dot_run_against_clean(capsys, tmp_path):
    runs = Path(__file__).resolve().parents[2] / "reports" / "paper_t4_lockstep" / "runs"
    code, out, _err = cli(capsys, "dots", "show", "--runs", str(runs))
    assert code == 0
    table = out[out.index("sticker - clean"):].splitlines()
    shipped = [line.split() for line in table[1:] if line.endswith(" dot,preset=pcsg")]
    assert [row[0] for row in shipped] == ["interfuser_pid", "pcsg", "transfuser_plus"]
    assert all(row[1:3] == ["long", "30"] for row in shipped), "robustdrive's Dot cells at 3 repetitions"
    authors = [line.split() for line in table[1:] if line.endswith(" dot,preset=pcsg,fit=authors")]
    assert {row[0] for row in authors} <= {"interfuser_pid", "pcsg", "transfuser_plus"} and len(shipped) + len(authors) == len(table) - 1
    code, _out, err = cli(capsys, "dots", "show", "--runs", str(tmp_path / "nothing"))
    assert code == 2 and "neither a run directory" in error_lines(err)[0]


def test_a_dot_attack_with_a_sticker_fitted_to_other_weights_is_exit_2(capsys, tmp_path, retrained_home):
    code, _out, err = cli(capsys, "--home", str(retrained_home), "attack", "--method", "dot", "--model", "latefusion",
                          "--suite", "smoke", "--out", str(tmp_path / "run"), "--quiet")
    (line,) = error_lines(err)
    assert code == 2 and "was fitted to latefusion weights" in line and line.endswith("dots fit --model latefusion --fit robustdrive")
    assert not (tmp_path / "run").exists()
