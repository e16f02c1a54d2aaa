"""write_report end to end on real (and fabricated-from-real) run directories."""

from __future__ import annotations

import base64
import math
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest
import torch

from robustdrive.bench.aggregate import summarize
from robustdrive.bench.store import read_run
from robustdrive.pipelines.scenes import SimScenes
from robustdrive.report import write_report
from robustdrive.report.claims import NOT_MEASURED, WITHIN_NOISE

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="session")
def report(grid_runs, expert_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    files = write_report([expert_run, *grid_runs], out, title="test report", command="robustdrive report RUNS --out X",
                         frames=False, scenes=SimScenes())
    return files


@pytest.fixture(scope="session")
def pooled(grid_runs, expert_run):
    return [r for d in [expert_run, *grid_runs] for r in read_run(d).results]


def test_every_file_and_figure_is_written(report, grid_runs):
    for p in [report.markdown, report.html, report.latex, report.csv]:
        assert p.is_file() and p.stat().st_size > 0
    names = {p.name for p in report.figures}
    assert {"scores-smoke.png", "infractions-smoke.png", "curve-smoke-fgsm.png"} <= names
    # one route map per (model, attack, suite) group: 7 fabricated + the expert
    assert len([n for n in names if n.startswith("map-")]) == 8
    for p in report.figures:
        assert p.parent == report.out / "figures"
        assert p.read_bytes()[:8] == PNG_MAGIC
    assert sorted(report.figures) == sorted((report.out / "figures").glob("*.png"))


def test_header_names_the_command_and_every_run_dir(report, grid_runs, expert_run):
    md = report.markdown.read_text()
    assert md.startswith("# test report")
    assert "robustdrive report RUNS --out X" in md
    for d in [expert_run, *grid_runs]:
        assert str(d) in md
    assert "Example frames" in md and "Not drawn (frames=False)" in md


def _md_rows(md: str, first_header: str) -> list[list[str]]:
    """Body rows of the first Markdown table whose header starts with ``first_header``."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {first_header}"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip().strip("*") for c in line.strip("|").split(" | ")])
    return rows


def _pm(cell: str) -> tuple[float, float]:
    parts = cell.replace("$", "").replace("\\textbf{", "").replace("}", "").replace("\\pm", "±").split("±")
    return float(parts[0]), (float(parts[1]) if len(parts) > 1 else math.nan)


def _close(text_value: float, value: float, digits: int) -> bool:
    if math.isnan(value):
        return math.isnan(text_value)
    return abs(text_value - value) <= 0.5 * 10 ** -digits + 1e-12


def test_score_table_numbers_are_summarize_of_the_same_results(report, pooled):
    expected = summarize(pooled, n_routes=1).set_index(["model", "attack"])
    rows = _md_rows(report.markdown.read_text(), "model | attack | reps")
    assert len(rows) == len(expected) == 8
    for row in rows:
        e = expected.loc[(row[0], row[1])]
        assert int(row[2]) == e.reps == 2
        for col, metric, digits in ((4, "DS", 2), (5, "RC", 2), (6, "IS", 3)):
            mean, std = _pm(row[col])
            assert _close(mean, e[metric], digits), (row, metric)
            assert _close(std, e[f"{metric}_std"], digits), (row, metric)
    csv = pd.read_csv(report.csv).set_index(["model", "attack"])
    for key, e in expected.iterrows():
        for col in ("DS", "DS_std", "RC", "IS", "IS_std", "red_light", "red_light_per_km", "km_driven"):
            assert csv.loc[key, col] == pytest.approx(e[col], nan_ok=True), (key, col)


def test_deltas_are_attacked_minus_clean(report, pooled):
    expected = summarize(pooled, n_routes=1).set_index(["model", "attack"])
    rows = {(r[0], r[1]): r for r in _md_rows(report.markdown.read_text(), "model | attack | reps")}
    for model in ("pcsg", "transfuser"):
        for atk in ("fgsm@0.01", "fgsm@0.03"):
            d = expected.loc[(model, atk), "DS"] - expected.loc[(model, "clean"), "DS"]
            assert d < 0
            assert float(rows[(model, atk)][7]) == pytest.approx(d, abs=0.006)
    assert rows[("pcsg", "clean")][7] == ""  # no delta for a clean row
    assert rows[("expert", "clean")][7] == ""


def test_a_delta_pairs_the_attack_with_the_clean_episodes_of_its_repetitions(grid_runs, tmp_path):
    """An attack run of repetition 0 only, beside a 2-repetition clean run: its delta is against
    the clean repetition 0, not the clean mean over both."""
    from robustdrive.bench.store import ResultStore
    from robustdrive.report.data import load_runs, summary_table

    clean_dir = next(d for d in grid_runs if d.name == "pcsg-clean")
    fgsm = read_run(next(d for d in grid_runs if d.name == "pcsg-fgsm@0.01"))
    with ResultStore(tmp_path / "pcsg-fgsm-rep0", header={**fgsm.config, "reps": 1}) as store:
        store.append(next(r for r in fgsm.results if r.spec.repetition == 0))
    table = summary_table(load_runs([clean_dir, tmp_path / "pcsg-fgsm-rep0"])).set_index("attack")
    clean = summarize(read_run(clean_dir).results, n_routes=1)
    clean0 = summarize([r for r in read_run(clean_dir).results if r.spec.repetition == 0], n_routes=1)
    assert clean.DS[0] != clean0.DS[0], "the fixture's two clean repetitions must differ for this test to mean anything"
    assert table.loc["fgsm@0.01", "dDS"] == pytest.approx(table.loc["fgsm@0.01", "DS"] - clean0.DS[0])


def test_the_delta_interval_brackets_the_paired_delta_and_needs_every_pair(grid_runs, tmp_path):
    from robustdrive.bench.store import ResultStore
    from robustdrive.report.data import load_runs, paired_difference, summary_table

    table = summary_table(load_runs(grid_runs)).set_index(["model", "attack"])
    row = table.loc[("transfuser", "fgsm@0.03")]
    assert row.dDS_lo <= row.dDS <= row.dDS_hi and row.dDS_lo < row.dDS_hi
    episodes = {d.name: read_run(d).results for d in grid_runs}
    mean, lo, hi = paired_difference(episodes["transfuser-fgsm@0.03"], episodes["transfuser-clean"])
    assert (mean, lo, hi) == pytest.approx((row.dDS, row.dDS_lo, row.dDS_hi)), "every pair present: the mean difference is ΔDS"
    clean = read_run(next(d for d in grid_runs if d.name == "pcsg-clean")).results
    assert paired_difference(clean, clean) == (0.0, 0.0, 0.0), "an attack that changes nothing has a zero interval"
    assert all(math.isnan(v) for v in paired_difference(clean[:1], clean, planned=2)), "a missing pair: no interval"
    assert all(math.isnan(v) for v in paired_difference(clean[:1], clean)), "one pair has no spread to resample"
    more = clean + [replace(r, spec=replace(r.spec, repetition=r.spec.repetition + 2)) for r in clean]
    assert paired_difference(clean, more) == (0.0, 0.0, 0.0), "a 2-repetition run pairs with the first 2 of a 4-repetition one"
    fgsm = read_run(next(d for d in grid_runs if d.name == "pcsg-fgsm@0.01"))
    with ResultStore(tmp_path / "one-episode", header={**fgsm.config, "reps": 1}) as store:
        store.append(fgsm.results[0])
    one = summary_table(load_runs([next(d for d in grid_runs if d.name == "pcsg-clean"), tmp_path / "one-episode"]))
    assert one.dDS_lo.isna().all(), "one pair has no spread to resample"


def test_best_learned_model_is_bold_per_attack_and_expert_never(report):
    md = report.markdown.read_text()
    lines = [line for line in md.splitlines() if line.startswith("| ")]
    pcsg_fgsm = next(line for line in lines if line.startswith("| pcsg | fgsm@0.01 |"))
    tf_fgsm = next(line for line in lines if line.startswith("| transfuser | fgsm@0.01 |"))
    expert = next(line for line in lines if line.startswith("| expert | clean | 2"))
    assert pcsg_fgsm.count("**") == 4  # DS and IS bold; RC (every model 100) is a tie: not bold
    assert "**" not in tf_fgsm
    assert "**" not in expert


def test_latex_tables_are_well_formed_and_carry_the_numbers(report, pooled):
    tex = report.latex.read_text()
    assert tex.count(r"\begin{tabular}") == tex.count(r"\end{tabular}") == 3  # clean, attacks, infractions
    assert tex.count(r"\begin{table}") == tex.count(r"\end{table}") == 3
    body = re.sub(r"\\[{}&_%$#]", "", tex)
    assert body.count("{") == body.count("}")
    assert "_" not in re.sub(r"(?m)^%.*$", "", tex.replace(r"\_", "")), "unescaped underscore"
    assert r"pcsg\_no\_penalty" in tex
    for block in re.findall(r"\\begin\{tabular\}\{([^}]*)\}(.*?)\\end\{tabular\}", tex, re.S):
        ncols = len(block[0].split())
        rows = [line for line in block[1].splitlines() if line.rstrip().endswith(r"\\")]
        assert rows
        for line in rows:
            assert len(re.findall(r"(?<!\\)&", line)) == ncols - 1, line
    expected = summarize(pooled, n_routes=1).set_index(["model", "attack"])
    clean_rows = re.search(r"\\begin\{tabular\}\{l c c c\}(.*?)\\end\{tabular\}", tex, re.S).group(1)
    line = next(x for x in clean_rows.splitlines() if x.startswith("pcsg &"))
    ds, rc, is_ = (c.strip() for c in line.rstrip(" \\").split(" & ")[1:])
    assert ds.startswith(r"$\textbf{")  # pcsg has the best clean DS among learned models
    for cell, metric, digits in ((ds, "DS", 2), (rc, "RC", 2), (is_, "IS", 3)):
        mean, std = _pm(cell)
        assert _close(mean, expected.loc[("pcsg", "clean"), metric], digits)
        assert _close(std, expected.loc[("pcsg", "clean"), f"{metric}_std"], digits)
    assert r"$\pm$" in tex and r" \pm " in tex


@pytest.mark.skipif(shutil.which("pdflatex") is None, reason="no pdflatex (apt-get install texlive-latex-base)")
def test_latex_tables_compile(report, tmp_path):
    doc = tmp_path / "doc.tex"
    doc.write_text("\\documentclass{article}\n\\begin{document}\n\\input{" + report.latex.as_posix() + "}\n\\end{document}\n")
    run = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout[-2000:]
    assert (tmp_path / "doc.pdf").stat().st_size > 0


def test_html_is_self_contained_and_embeds_every_figure(report):
    html = report.html.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", html)
    assert "http://" not in html and "https://" not in html
    assert "<script" not in html.lower() and "<link" not in html.lower()
    srcs = re.findall(r'<img src="([^"]+)"', html)
    assert len(srcs) == len(report.figures)
    embedded = {base64.b64decode(s.split(",", 1)[1]) for s in srcs if s.startswith("data:image/png;base64,")}
    assert len(embedded) == len(srcs)
    assert embedded == {p.read_bytes() for p in report.figures}
    assert "<style>" in html and "test report" in html


def test_markdown_links_every_figure_relatively(report):
    md = report.markdown.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert sorted(links) == sorted(p.relative_to(report.out).as_posix() for p in report.figures)


def test_paper_section_states_each_claim_with_numbers(report):
    md = report.markdown.read_text()
    claims = {r[0]: r for r in _md_rows(md, "# | claim")}
    assert set(claims) == {"1", "2", "3", "4", "5"}
    assert claims["1"][4] == WITHIN_NOISE and "pcsg 80.00" in claims["1"][3]  # ahead, but 2 pairs: CI [+0, +70]
    assert "pcsg_no_penalty" not in claims["1"][3], "an ablation is Table 3's row (claim 4), not a Table 1 rival"
    too_few = "over 2 paired episodes (too few to test: fewer than 10)"  # smoke has two routes
    assert re.search(r"pcsg - transfuser: DS \+\d+\.\d\d " + re.escape(too_few), claims["1"][3])
    assert claims["2"][4] == WITHIN_NOISE and "red light 0.000 vs" in claims["2"][3]  # 0 vs 2 red, 0 vs 1 stop
    assert claims["3"][4] == WITHIN_NOISE and "dot not measured" in claims["3"][3]
    assert f"pcsg - transfuser: IS +0.155 {too_few}" in claims["3"][3]  # a bootstrap CI of [+0.110, +0.200] over 2 pairs
    assert re.search(r"fgsm@0.01 on smoke: .*; pcsg - transfuser: DS [-+]\d+\.\d\d " + re.escape(too_few), claims["3"][3])
    assert "59.10" in claims["1"][2]  # the paper's Town05 Long P-CSG DS
    assert claims["5"][4] == NOT_MEASURED and "lambda1 = 0.3 56.80" in claims["5"][2]
    assert claims["4"][4] == WITHIN_NOISE and "pcsg - pcsg_no_penalty: DS +" in claims["4"][3] and "pcsg_no_csg not measured" in claims["4"][3]
    assert "CARLA (paper)" in md and "this simulator" in md
    assert "FGSM attack (eps = 0.01), an informed attacker (the expert's plan as its target), not the paper's: `fgsm@0.01` on suite `smoke`" in md


def test_without_paper_claims_the_section_is_left_out(expert_run, tmp_path):
    files = write_report([expert_run], tmp_path, paper_claims=False, frames=False, route_maps=False)
    md = files.markdown.read_text()
    assert "Paper vs this simulator" not in md and "CARLA (paper)" not in md
    assert [p.name for p in files.figures] == ["scores-smoke.png", "infractions-smoke.png"]
    assert "no attack was run at two or more eps" in md


def test_report_without_attacks_module_says_why_there_are_no_frames(grid_runs, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "robustdrive.attacks", None)  # import robustdrive.attacks -> ImportError
    files = write_report(grid_runs[:1], tmp_path, route_maps=False, scenes=SimScenes())
    md = files.markdown.read_text()
    assert "robustdrive.attacks is not available" in md
    assert not any(p.name.startswith("frames-") for p in files.figures)
    assert any("example frames not drawn" in n for n in files.notes)


def test_pooling_the_same_run_twice_is_noted_not_double_counted(expert_run, tmp_path):
    files = write_report([expert_run, expert_run], tmp_path, frames=False, route_maps=False, paper_claims=False)
    csv = pd.read_csv(files.csv)
    assert len(csv) == 1 and csv.episodes[0] == 2
    assert not any("is in both" in n for n in files.notes)  # the same directory twice is read once
    rows = _md_rows(files.markdown.read_text(), "run directory")
    assert len(rows) == 1


def test_the_run_table_states_the_compute_each_run_took(expert_run, tmp_path):
    files = write_report([expert_run], tmp_path, frames=False, route_maps=False, paper_claims=False)
    (row,) = _md_rows(files.markdown.read_text(), "run directory")
    timings = [r.timings for r in read_run(expert_run).results]
    frames, seconds = sum(t["frames"] for t in timings), sum(t["duration_system_s"] for t in timings)
    assert frames > 0 and int(row[7]) == frames
    assert float(row[8]) == pytest.approx(seconds / 60, abs=0.051)
    assert float(row[9]) == pytest.approx(1000 * seconds / frames, abs=0.051)
    assert row[10] == torch.backends.cpu.get_cpu_capability()


def test_an_episode_in_two_run_dirs_is_counted_once_and_noted(expert_run, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(expert_run, copy)
    files = write_report([expert_run, copy], tmp_path / "out", frames=False, route_maps=False, paper_claims=False)
    assert pd.read_csv(files.csv).episodes.tolist() == [2]
    assert sum("is in both" in n for n in files.notes) == 2
    assert "the report uses the one in" in files.markdown.read_text()


def test_a_directory_without_episodes_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a run directory"):
        write_report([tmp_path], tmp_path / "out")


def test_run_dirs_under_the_working_directory_are_named_relative(tmp_path, monkeypatch):
    from robustdrive.report.build import _shown

    (tmp_path / "runs" / "x").mkdir(parents=True)
    monkeypatch.chdir(tmp_path)
    assert _shown((tmp_path / "runs" / "x").resolve()) == "runs/x"
    assert _shown(Path("/elsewhere/y")) == "/elsewhere/y"


def test_a_report_without_scenes_reads_files_only_and_says_what_it_did_not_draw(grid_runs, tmp_path, monkeypatch):
    for part in ("robustdrive.sim.town", "robustdrive.sim.env", "robustdrive.models.pcsg"):
        monkeypatch.setitem(sys.modules, part, None)  # importing any of them now fails
    files = write_report(grid_runs[:1], tmp_path, paper_claims=False)
    md = files.markdown.read_text()
    route_maps, frames = md.split("## Route maps")[1].split("## Example frames")
    assert "they need the towns and the simulator" in route_maps and "they need the towns and the simulator" in frames
    assert not any(p.name.startswith(("map-", "frames-")) for p in files.figures)



def test_a_report_of_another_zoos_runs_draws_no_frames_of_the_shipped_checkpoint(tmp_path):
    """reports/paper_t4_lockstep's pcsg ran the previous zoo's weights: rebuilt without the --home
    that holds them, the report says so instead of showing the shipped pcsg as its model."""
    run = Path(__file__).resolve().parents[2] / "reports" / "paper_t4_lockstep" / "runs" / "pcsg-clean-long-7ca88d9d"
    files = write_report([run], tmp_path, route_maps=False, paper_claims=False, scenes=SimScenes())
    assert not any(p.name.startswith("frames-") for p in files.figures)
    assert any(n.startswith("example frames not drawn: the runs drove pcsg weights ") for n in files.notes)
