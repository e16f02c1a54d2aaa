"""The ``robustdrive`` command line, called in-process through ``robustdrive.cli.main``: suites,
eval (outputs, resume, bad input, serial/process determinism) and render."""

from __future__ import annotations

import json
import re
from pathlib import Path
from xml.etree import ElementTree

import pandas as pd
import pytest
from cli_runner import cli, video_frames

from robustdrive.cli import main


def error_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if ln.startswith("robustdrive: error:")]


def episodes(path: Path) -> dict[str, dict]:
    lines = [json.loads(ln) for ln in path.read_text().splitlines()]
    assert lines[0]["kind"] == "header"
    return {d["episode_id"]: d for d in lines[1:] if d["kind"] == "episode"}


def eval_args(out: Path, *extra: str) -> list[str]:
    return ["eval", "--model", "expert", "--suite", "smoke", "--out", str(out), "--quiet", *extra]


def _command_paths(parser, prefix=()) -> list[tuple[str, ...]]:
    import argparse

    paths = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += _command_paths(sub, (*prefix, name))
    return paths


def _all_command_paths() -> list[tuple[str, ...]]:
    from robustdrive.cli import build_parser

    return _command_paths(build_parser())


@pytest.mark.parametrize("command", _all_command_paths(), ids=lambda c: " ".join(c) or "robustdrive")
def test_every_commands_help_prints(capsys, command):
    code, out, err = cli(capsys, *command, "--help")
    assert (code, err) == (0, "") and out.startswith("usage: ")


# ---------------------------------------------------------------------- suites
def test_suites_lists_the_four_suites(capsys):
    code, out, _err = cli(capsys, "suites")
    assert code == 0
    heads = [ln.split(":")[0] for ln in out.splitlines() if not ln.startswith(" ")]
    assert heads == ["dense", "long", "smoke", "train"]
    assert "  10 routes in eval;" in out
    assert "  2 routes in eval;" in out
    assert "48 routes in train00, train01, train02, train03, train04, train05, train06, train07;" in out


def test_suites_with_routes_and_a_bad_suite(capsys):
    code, out, _ = cli(capsys, "suites", "smoke", "--routes")
    assert code == 0
    assert out.splitlines()[0].startswith("smoke: ")
    assert "    smoke_00  (" in out and "    smoke_01  (" in out
    code, out, err = cli(capsys, "suites", "nope")
    assert code == 2 and out == ""
    assert error_lines(err) == ["robustdrive: error: unknown suite 'nope'; valid suites: dense, long, smoke, train"]


# ---------------------------------------------------------------------- eval: bad input
@pytest.mark.parametrize("args, message", [
    (["--model", "nope", "--suite", "smoke"], "unknown model 'nope'; valid models: expert"),
    (["--model", "expert", "--suite", "nope"], "unknown suite 'nope'; valid suites: dense, long, smoke, train"),
    (["--model", "expert", "--suite", "smoke", "--routes", "bogus"], "unknown route 'bogus' in suite 'smoke'; valid routes: smoke_00, smoke_01"),
    (["--model", "expert", "--suite", "smoke", "--routes", "smoke_00,bogus"], "valid routes: smoke_00, smoke_01"),
    (["--model", "expert", "--suite", "smoke", "--reps", "0"], "argument --reps: expected an integer >= 1, got 0"),
    (["--model", "expert", "--suite", "smoke", "--scoring", "lb7"], "valid: lb1, lb2"),
])
def test_eval_bad_input_is_exit_2_with_one_line(capsys, tmp_path, args, message):
    out_dir = tmp_path / "run"
    code, out, err = cli(capsys, "eval", *args, "--out", str(out_dir), "--quiet", "--executor", "serial")
    assert code == 2
    lines = error_lines(err)
    assert len(lines) == 1 and message in lines[0]
    assert "Traceback" not in err and "Traceback" not in out
    assert not out_dir.exists()  # nothing was run or written


def test_attack_on_an_unknown_model_is_one_line_before_the_attack_is_built(capsys, tmp_path):
    code, out, err = cli(capsys, "attack", "--model", "nope", "--method", "fgsm", "--out", str(tmp_path / "run"), "--quiet")
    assert code == 2 and out == "", "nothing printed before the error (was: the attack's repr)"
    assert error_lines(err)[0].startswith("robustdrive: error: unknown model 'nope'; valid models: expert")


def test_eval_bad_executor_is_exit_2(capsys, tmp_path):
    code, _, err = cli(capsys, *eval_args(tmp_path / "run", "--executor", "bogus"))
    assert code == 2
    assert error_lines(err) == ["robustdrive: error: unknown executor 'bogus'; choose one of: serial, process, ray"]


# ---------------------------------------------------------------------- eval: a real run
@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "serial"
    code = main(eval_args(out, "--executor", "serial"))
    return out, code


def test_eval_writes_the_results(serial_run):
    out, code = serial_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["episodes.jsonl", "simulation_results.json", "summary.csv"]
    eps = episodes(out / "episodes.jsonl")
    assert sorted(eps) == ["expert/clean/smoke/smoke_00/rep0", "expert/clean/smoke/smoke_01/rep0"]
    for e in eps.values():
        assert e["status"] == "ok" and e["error"] in (None, "")
        assert e["scores"]["driving_score"] == 100.0 and e["scores"]["status"] == "Completed"
        assert [ev["type"] for ev in e["events"]] == ["route_completion", "route_completed"]


def test_eval_writes_leaderboard_json(serial_run):
    out, _ = serial_run
    lb = json.loads((out / "simulation_results.json").read_text())
    cp = lb["_checkpoint"]
    assert cp["global_record"]["scores"]["score_composed"] == 100.0
    assert cp["global_record"]["scores"]["score_route"] == 100.0
    assert cp["global_record"]["scores"]["score_penalty"] == 1.0
    assert cp["progress"] == [2, 2]
    assert [r["route_id"] for r in cp["records"]] == ["RouteScenario_0", "RouteScenario_1"]  # the leaderboard's, as in `suites --xml`
    assert [r["robustdrive"] for r in cp["records"]] == [{"route_id": f"smoke_0{k}", "repetition": 0, "suite": "smoke"} for k in (0, 1)]
    assert all(re.fullmatch(rf"smoke_route{k}_rep0(_\d\d){{5}}", r["timestamp"]) for k, r in enumerate(cp["records"]))
    assert [r["index"] for r in cp["records"]] == [0, 1]
    for r in cp["records"]:
        assert r["status"] == "Completed"
        assert set(r["scores"]) == {"score_route", "score_penalty", "score_composed"}
        assert r["meta"]["route_length"] > 150.0
        assert all(v == [] for v in r["infractions"].values())
    assert lb["entry_status"] and "values" in lb and "labels" in lb


def test_eval_writes_the_summary_table(serial_run):
    out, _ = serial_run
    df = pd.read_csv(out / "summary.csv")
    assert len(df) == 1
    row = df.iloc[0]
    assert (row["model"], row["attack"], row["suite"]) == ("expert", "clean", "smoke")
    assert (row["episodes"], row["failed"], row["reps"]) == (2, 0, 1)
    assert (row["DS"], row["RC"], row["IS"]) == (100.0, 100.0, 1.0)
    meta = json.loads((out / "simulation_results.json").read_text())["_checkpoint"]["global_record"]["meta"]
    assert row["km_driven"] == pytest.approx(meta["total_length"] / 1000)


def test_eval_prints_the_table(tmp_path, capsys):
    out = tmp_path / "one"
    code, stdout, _err = cli(capsys, *eval_args(out, "--executor", "serial", "--routes", "1"))
    assert code == 0
    table_row = next(ln for ln in stdout.splitlines() if ln.startswith("expert"))
    assert table_row.split()[:4] == ["expert", "clean", "smoke", "1"]
    assert "100.0" in table_row
    assert f"results: {out}/episodes.jsonl" in stdout
    assert list(episodes(out / "episodes.jsonl")) == ["expert/clean/smoke/smoke_01/rep0"]


def test_rerun_resumes_without_new_episodes(serial_run, capsys):
    out, _ = serial_run
    before = (out / "episodes.jsonl").read_bytes()
    code, _, _err = cli(capsys, *eval_args(out, "--executor", "serial"))
    assert code == 0
    assert (out / "episodes.jsonl").read_bytes() == before
    assert json.loads((out / "simulation_results.json").read_text())["_checkpoint"]["global_record"]["scores"]["score_composed"] == 100.0


def test_rerun_with_another_config_is_refused(serial_run, capsys):
    out, _ = serial_run
    before = (out / "episodes.jsonl").read_bytes()
    code, _, err = cli(capsys, *eval_args(out, "--executor", "serial", "--seed", "1"))
    assert code == 2
    (line,) = error_lines(err)
    assert "differing keys: seed" in line and "choose another --out" in line
    assert (out / "episodes.jsonl").read_bytes() == before


def test_process_executor_gives_the_same_records(serial_run, tmp_path, capsys):
    serial, _ = serial_run
    out = tmp_path / "process"
    code, _, _ = cli(capsys, *eval_args(out, "--executor", "process", "--workers", "2"))
    assert code == 0
    a, b = episodes(serial / "episodes.jsonl"), episodes(out / "episodes.jsonl")
    assert a.keys() == b.keys()
    for eid in a:
        assert a[eid]["spec"] == b[eid]["spec"]
        assert a[eid]["scores"] == b[eid]["scores"], eid
        assert a[eid]["events"] == b[eid]["events"], eid
        assert a[eid]["timings"]["frames"] == b[eid]["timings"]["frames"]
        assert a[eid]["timings"]["duration_game_s"] == b[eid]["timings"]["duration_game_s"]
        ra, rb = dict(a[eid]["record"]), dict(b[eid]["record"])
        ra.pop("duration_system_s"), rb.pop("duration_system_s")
        assert ra == rb


# ---------------------------------------------------------------------- render
def test_render_writes_an_mp4(tmp_path, capsys):
    out = tmp_path / "video" / "smoke0.mp4"
    code, stdout, _ = cli(capsys, "render", "--model", "expert", "--suite", "smoke", "--route", "0", "--max-seconds", "3", "--out", str(out))
    assert code == 0
    assert f"wrote {out}: 30 frames, 3.0 s of driving" in stdout
    frames = video_frames(out)
    assert len(frames) == 30
    assert frames[0].ndim == 3 and frames[0].shape[2] == 3 and frames[0].shape[1] >= 640
    assert frames[0].std() > 5


@pytest.mark.parametrize("args, message", [
    (["--route", "9", "--out", "x.mp4"], "valid routes: smoke_00, smoke_01"),
    (["--route", "0", "--out", "x.avi"], "--out must end in .mp4 or .gif"),
])
def test_render_bad_input(capsys, tmp_path, args, message):
    code, _, err = cli(capsys, "render", "--model", "expert", "--suite", "smoke", *args)
    assert code == 2
    lines = error_lines(err)
    assert len(lines) == 1 and message in lines[0]
    assert "Traceback" not in err


def test_version(capsys):
    import robustdrive

    code, out, _ = cli(capsys, "--version")
    assert code == 0 and out.strip() == f"robustdrive {robustdrive.__version__}"


def test_suites_xml_writes_each_suite_as_a_carla_route_file(capsys, tmp_path):
    code, out, _err = cli(capsys, "suites", "smoke", "--xml", str(tmp_path / "xml"))
    assert code == 0 and out.strip() == f"wrote {tmp_path / 'xml' / 'smoke.xml'}"
    routes = ElementTree.parse(tmp_path / "xml" / "smoke.xml").getroot().findall("route")
    assert [(r.get("id"), r.get("town")) for r in routes] == [("0", "eval"), ("1", "eval")]


def test_compare_prints_b_minus_a_paired_with_intervals_and_the_cpu_note(capsys):
    runs = Path(__file__).resolve().parents[2] / "reports"
    shipped, fair = runs / "paper_t4_lockstep/runs/pcsg-clean-long-7ca88d9d", runs / "fair_zoo/runs/pcsg-clean-long-236b6700"
    code, out, _err = cli(capsys, "compare", str(shipped), str(fair))
    assert code == 0 and "B - A over 30 paired episodes of suite long" in out
    ds = next(line.split() for line in out.splitlines() if line.startswith("DS "))
    assert ds[:4] == ["DS", "59.27", "66.41", "+7.14"] and ds[-2:] == ["within", "noise"]
    assert "ran at different SIMD levels" in out, "the shipped cell ran on AVX-512, the retrained one on AVX2"
    assert "drove identically" not in out
    code, out, _err = cli(capsys, "compare", str(fair.parent / "lav-clean-long-f5706d93"), str(runs / "fair_zoo/checks/lav-clean-long-avx2-profile"))
    assert code == 0 and "5 of 5 pairs drove identically (same frames, events and scores): B reproduces A" in out
    assert "ran at different SIMD levels" not in out, "no part of an identical drive is the machines'"
    code, out, _err = cli(capsys, "compare", str(fair.parent / "lav-clean-long-f5706d93"), str(fair.parent / "lav-dot,preset=pcsg-long-d5c406b1"))
    assert code == 0 and "AVX2 (avx2 profile)" in out and "SIMD levels" not in out, "native AVX2 and the avx2 profile: one level"
    code, _out, err = cli(capsys, "compare", str(shipped), str(runs / "no_such_run"))
    assert code == 2 and "no_such_run is not a run directory" in err and err.count("\n") == 1


def test_compare_against_prints_the_difference_of_two_effects(capsys):
    fair = Path(__file__).resolve().parents[2] / "reports/fair_zoo/runs"
    cells = [fair / c for c in ("pcsg-clean-long-236b6700", "pcsg-fgsm@0.01,loss=authors_ref-long-c220729a",
                                "transfuser_plus-clean-long-83469c2c", "transfuser_plus-fgsm@0.01,loss=authors_ref-long-6dea10ad")]
    code, out, _err = cli(capsys, "compare", str(cells[0]), str(cells[1]), "--against", str(cells[2]), str(cells[3]))
    assert code == 0 and "(B - A) - (D - C) over 30 episodes all four runs finished on suite long" in out
    ds = next(line.split() for line in out.splitlines() if line.startswith("DS "))
    assert ds[:4] == ["DS", "-37.32", "-13.65", "-23.67"] and ds[-2:] == ["beyond", "noise"]
    code, _out, err = cli(capsys, "compare", str(cells[0]), str(cells[1]), "--against", str(cells[2]), str(fair / "pcsg-clean-dense-ca13691c"))
    assert code == 2 and "only runs of one suite contrast" in err and err.count("\n") == 1
