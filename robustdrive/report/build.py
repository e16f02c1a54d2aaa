"""``write_report``: run directories -> report.md, report.html, tables.tex, summary.csv and
figures/*.png (DESIGN §9)."""

from __future__ import annotations

import math
import os
import re
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd

from robustdrive.bench.grids import REPS
from robustdrive.report import claims as claims_mod
from robustdrive.report import figures, tables
from robustdrive.report.checks import FLAGGED, sanity_checks
from robustdrive.report.data import (
    Pool,
    attack_info,
    episode_cost,
    episode_cpus,
    load_runs,
    paired_against,
    paper_grid_cost,
    summary_table,
)
from robustdrive.report.document import (
    Block,
    Bullets,
    Code,
    Heading,
    Image,
    Para,
    Table,
    to_html,
    to_markdown,
)
from robustdrive.report.scenes import DEFAULT_ATTACKS, ExampleFramesUnavailable, Scenes

NO_SCENES = ("Not drawn: they need the towns and the simulator, which this report was not given "
             "(robustdrive report and robustdrive.pipelines.report.write_report draw them).")


@dataclass(frozen=True)
class ReportFiles:
    """What :func:`write_report` wrote (absolute paths)."""

    out: Path
    markdown: Path
    html: Path
    latex: Path
    csv: Path
    figures: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # what the report could not show, and why

    @property
    def all(self) -> list[Path]:
        return [self.markdown, self.html, self.latex, self.csv, *self.figures]


def _slug(*parts: str) -> str:
    return "-".join(re.sub(r"[^A-Za-z0-9.]+", "_", p).strip("_") for p in parts)


def _shown(path: Path) -> str:
    """``path`` relative to the working directory when it is under it (a committed report then
    names the run directories of its checkout, not of the machine that made it), else absolute."""
    cwd = Path.cwd().resolve()
    return path.relative_to(cwd).as_posix() if path.is_relative_to(cwd) else os.fspath(path)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("robustdrive")
    except Exception:
        return "unknown"


def _frames_choice(pool: Pool, table: pd.DataFrame) -> tuple[str, str, str, list[dict], str | None] | None:
    """(model, suite, route, attacks, the weights' SHA-256 the model's runs drove) for the example
    frames, or None when no learned model ran."""
    learned = [m for m in dict.fromkeys(table.model) if m != "expert"]
    if not learned:
        return None
    model = "pcsg" if "pcsg" in learned else learned[0]
    mine = [r for r in pool.results if r.spec.model == model]
    suite = "long" if any(r.spec.suite == "long" for r in mine) else mine[0].spec.suite
    route = sorted(r.spec.route_id for r in mine if r.spec.suite == suite)[0]
    attacks: dict[str, dict] = {}
    for r in pool.results:
        name, params = attack_info(r)
        if name in ("fgsm", "dot") and name not in attacks:
            attacks[name] = {"name": name, "params": params}
    chosen = [attacks.get(d["name"], d) for d in DEFAULT_ATTACKS]
    weights = next((r.config["weights_sha256"] for r in pool.runs
                    if r.config.get("model") == model and r.config.get("weights_sha256")), None)
    return model, suite, route, chosen, weights


def write_report(run_dirs: list[Path], out: Path, *, title: str | None = None, command: str | None = None,
                 paper_claims: bool = True, frames: bool = True, route_maps: bool = True,
                 notes: list[str] | None = None, scenes: Scenes | None = None) -> ReportFiles:
    """Read ``run_dirs`` (each with an ``episodes.jsonl``), pool their episodes and write the
    report into ``out``: ``report.md``, ``report.html`` (self-contained), ``tables.tex``,
    ``summary.csv`` and ``figures/*.png``.

    ``command`` is printed in the header (the command line that made the report);
    ``paper_claims`` adds the "paper vs this simulator" section; ``frames`` the example frames
    and ``route_maps`` the town maps with infraction markers, both drawn by ``scenes`` (the
    pipelines layer's :class:`~robustdrive.pipelines.scenes.SimScenes`: they need the towns and
    the simulator, which the report does not read; without ``scenes`` the sections say so; an
    example frame that cannot be made is skipped with a note); ``notes`` (e.g. a grid's skipped
    cells) are listed under the header.
    """
    out = Path(out).resolve()
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for old in fig_dir.glob("*.png"):  # a rerun into the same directory must not keep stale figures
        old.unlink()
    pool = load_runs([Path(d) for d in run_dirs])
    table = summary_table(pool)
    run_notes = list(notes or [])
    notes = list(pool.notes)
    title = title or "robustdrive report: " + ", ".join(dict.fromkeys(table.model)) + " on " + ", ".join(dict.fromkeys(table.suite))
    written: list[Path] = []
    rel = lambda p: p.relative_to(out).as_posix()  # noqa: E731

    doc: list[Block] = [Heading(1, title)]
    doc.append(Para(f"Generated {datetime.now(timezone.utc).isoformat(timespec='seconds')} by robustdrive {_version()}, "
                    f"from {len(pool.results)} episodes in {len(pool.runs)} run directories."))
    doc.append(Code(command or "(command not recorded)"))
    cost = [episode_cost(r.results) for r in pool.runs]
    total_s, total_frames = sum(c[0] for c in cost), sum(c[1] for c in cost)
    doc.append(Table(["run directory", "config hash", "model", "attack", "suite", "episodes", "scoring", "frames", "episode time (min)", "ms/frame", "CPU"],
                     [[_shown(r.path), r.config_hash, str(r.config.get("model", "")), str(r.config.get("attack", "")),
                       str(r.config.get("suite", "")), str(len(r.results)), str(r.config.get("scoring", "lb1")),
                       str(frames), f"{seconds / 60:.1f}", f"{1000 * seconds / frames:.1f}" if frames else "n/a",
                       ", ".join(episode_cpus(r.results))]
                      for r, (seconds, frames) in zip(pool.runs, cost)],
                     set(), f"The run directories pooled into this report. Episode time is the sum of the episodes' own wall "
                            f"times ({total_s / 60:.1f} min over {total_frames} frames in all); episodes run side by side "
                            f"share it, so a grid's wall time is about this sum divided by the processes it ran. CPU is the "
                            f"SIMD level torch ran the episodes at: a policy's outputs differ at ~1e-7 between levels and a "
                            f"closed-loop drive amplifies that, so an episode rerun on another kind of CPU is another sample "
                            f"of the route, not the same drive."))
    grid_cost = paper_grid_cost(pool)
    if grid_cost:
        doc.append(Table(["paper-grid table", "cells run", "episodes", "episode time (min)", "whole table (min, projected)"],
                         [[t.table, f"{t.cells_run} of {t.cells}", f"{t.episodes} of {t.planned}", f"{t.seconds / 60:.1f}",
                           "n/a (a cell not run)" if math.isnan(t.projected_s) else f"{t.projected_s / 60:.1f}"]
                          for t in grid_cost],
                         set(), "The `paper` grid's tables (T1 clean on long, T2 clean on dense, T3 the ablations, T4 the "
                                "attack table) in these runs: their summed episode time, and the whole table (every cell, "
                                f"{REPS} repetitions of every route) projected at each cell's mean episode time. A clean cell of "
                                "T4 is T1's too. Divide by the processes that run side by side for wall time."))
    if run_notes:
        doc.append(Heading(2, "Notes on these runs"))
        doc.append(Bullets(run_notes))

    # ---------------------------------------------------------------- scores
    doc.append(Heading(2, "Driving, route completion and infraction scores"))
    suites = list(dict.fromkeys(table.suite))
    for suite in suites:
        doc.append(Heading(3, f"Suite `{suite}`"))
        doc.append(tables.scores_table(table, suite))
        p = figures.score_bars(table, suite, fig_dir / f"scores-{_slug(suite)}.png")
        written.append(p)
        doc.append(Image(rel(p), f"DS, RC and IS per model and attack on suite {suite}; error bars: std over repetitions "
                                  "(none with one repetition)."))

    against = paired_against(pool.groups(), claims_mod.REFERENCE)
    if len(against):
        doc.append(Heading(2, f"Against {claims_mod.REFERENCE}, paired"))
        for suite in dict.fromkeys(against.suite):
            doc.append(Heading(3, f"Suite `{suite}`"))
            doc.append(tables.against_table(against, suite, claims_mod.MIN_PAIRS))

    doc.append(Heading(2, "Infractions"))
    for suite in suites:
        doc.append(Heading(3, f"Suite `{suite}`"))
        doc.append(tables.infractions_table(table, suite))
        p = figures.infraction_bars(table, suite, fig_dir / f"infractions-{_slug(suite)}.png")
        written.append(p)
        doc.append(Image(rel(p), f"Infractions per km driven by type, suite {suite}."))

    # ---------------------------------------------------------------- curves
    doc.append(Heading(2, "Robustness curves"))
    curves = figures.curve_data(table)
    if curves:
        for (suite, family), rows in curves.items():
            p = figures.robustness_curve(rows, suite, family, fig_dir / f"curve-{_slug(suite, family)}.png")
            written.append(p)
            doc.append(Image(rel(p), f"DS, RC and IS against eps for {family} on suite {suite} (eps 0: the clean run)."))
    else:
        doc.append(Para("Not measured: no attack was run at two or more eps values on one suite."))

    # ---------------------------------------------------------------- sanity checks
    doc.append(Heading(2, "Sanity checks of the attacks"))
    checks = sanity_checks(table, pool.groups())
    if checks:
        rows = [[c.name, c.model, c.suite, c.verdict, c.evidence] for c in checks]
        flagged = sum(c.verdict == FLAGGED for c in checks)
        doc.append(Table(["check", "model", "suite", "verdict", "evidence"], rows,
                         {(i, 3) for i, c in enumerate(checks) if c.verdict == FLAGGED},
                         f"Symptoms of a weak, broken or masked attack, decided from the runs (robustdrive.report.checks): "
                         f"{flagged} of {len(checks)} flagged. ΔDS: paired mean [95% bootstrap interval] over (route, "
                         "repetition) pairs; objective gain: the attack's objective after minus before, per attacked frame."))
        if flagged:
            notes.append(f"{flagged} sanity check(s) of the attacks flagged: see 'Sanity checks of the attacks'")
    else:
        doc.append(Para("Not measured: no learned model was attacked in these runs."))

    # ---------------------------------------------------------------- stopping rules
    sequential = [r for r in pool.runs if r.stopping]
    if sequential:
        doc.append(Heading(2, "Repetitions until the interval is tight"))
        rows = []
        for r in sequential:
            st, rule = r.stopping, r.stopping["rule"]
            looks = "; ".join(f"{k['reps']} ({k['pairs']}): {k['estimate']:+.2f} [{k['lo']:+.2f}, {k['hi']:+.2f}]" for k in st["looks"])
            ended = (f"width {st['looks'][-1]['width']:.2f} < {rule['width']:g} at {st['reps']} reps" if st["reason"] == "width"
                     else f"cap of {rule['max_reps']} reps (width {st['looks'][-1]['width']:.2f})")
            rows.append([_shown(r.path), str(r.config.get("model", "")), str(r.config.get("attack", "")), st["statistic"],
                         f"{rule['width']:g} ({rule['min_reps']}-{rule['max_reps']} reps, >= {rule['min_pairs']} pairs)", looks, ended])
        doc.append(Table(["run directory", "model", "attack", "statistic", "target width", "looks (reps (pairs): estimate [95% interval])", "stopped"],
                         rows, set(), "Cells driven one repetition at a time until the 95% interval of their statistic (ΔDS "
                         "paired with the clean run, or DS) was narrower than the target over enough (route, repetition) "
                         "pairs (a bootstrap over a handful is too narrow), or the cap was reached "
                         "(`--ci-width`, robustdrive.pipelines.sequential). The rule reads only the interval's width, never "
                         "the estimate, so it cannot stop on a large or small effect; but the width and the mean of "
                         "non-normal scores are not independent, so the final interval's coverage is close to, not exactly, "
                         "95% (every look is listed, so the reader sees how the interval moved)."))

    # ---------------------------------------------------------------- route maps
    doc.append(Heading(2, "Route maps"))
    if not route_maps:
        doc.append(Para("Not drawn (route_maps=False)."))
    elif scenes is None:
        doc.append(Para(NO_SCENES))
    else:
        for key, group in sorted(pool.groups().items()):
            model, attack, suite = key
            try:
                town = scenes.town_map(suite, sorted({r.spec.route_id for r in group}))
                p = figures.route_map(group, town, f"{model} / {attack} / {suite}", fig_dir / f"map-{_slug(model, attack, suite)}.png")
            except Exception as exc:
                notes.append(f"route map of {model}/{attack}/{suite} failed: {type(exc).__name__}: {exc}")
                continue
            written.append(p)
            doc.append(Image(rel(p), f"{model}, attack {attack}, suite {suite}: planned routes (blue), "
                                      f"{figures.count_positioned_events(group)} positioned infraction events, "
                                      "stars where an episode ended short of its goal."))

    # ---------------------------------------------------------------- example frames
    doc.append(Heading(2, "Example frames"))
    frame_notes: list[str] = []
    choice = _frames_choice(pool, table)
    if not frames:
        doc.append(Para("Not drawn (frames=False)."))
    elif choice is None:
        doc.append(Para("Not drawn: the runs hold no learned (attackable) model."))
    elif scenes is None:
        doc.append(Para(NO_SCENES))
    else:
        model, suite, route, attacks, weights = choice
        try:
            png = scenes.example_frames(model, route, attacks, suite=suite, notes=frame_notes, weights_sha256=weights)
        except ExampleFramesUnavailable as exc:
            frame_notes.append(f"example frames not drawn: {exc}")
        except Exception as exc:  # a bug in a model or an attack must not cost the whole report
            frame_notes.append(f"example frames not drawn: {type(exc).__name__}: {exc}")
            doc.append(Code(traceback.format_exc(limit=4)))
        else:
            p = fig_dir / f"frames-{_slug(model, suite, route)}.png"
            p.write_bytes(png)
            written.append(p)
            doc.append(Image(rel(p), f"{model} on {suite}/{route}: clean, then each attack; camera (top) and BEV "
                                      "(bottom) with the predicted (red) and the expert's (green) waypoints."))
        doc += [Para(n[0].upper() + n[1:]) for n in frame_notes]
    notes += frame_notes

    # ---------------------------------------------------------------- paper vs this simulator
    if paper_claims:
        doc.append(Heading(2, "Paper vs this simulator"))
        doc.append(Para("CARLA (paper): the numbers of the P-CSG paper, on CARLA's Town05 Long and Longest6 benchmarks. "
                        "This simulator: the runs above, on robustdrive's `long` (Town05 Long analogue) and `dense` "
                        "(Longest6 analogue) suites. The towns, traffic and models differ, so compare orderings and "
                        "directions, not values."))
        doc.append(Heading(3, "The paper's claims"))
        claim_rows = []
        for c in claims_mod.check_claims(table, pool.groups()):
            claim_rows.append([str(c.number), c.claim, c.paper, c.evidence, c.verdict])
        doc.append(Table(["#", "claim", "CARLA (paper)", "this simulator", "verdict"], claim_rows,
                         {(i, 4) for i in range(len(claim_rows))}))
        for heading, t in tables.paper_tables(table):
            doc.append(Heading(3, heading))
            doc.append(t)
        weights = tables.penalty_weights_table(table)
        if weights is not None:
            doc += [Heading(3, "Penalty weights and the infractions they target (Table 3's lambda rows, suite `long`)"), weights]

    if notes:
        doc.append(Heading(2, "Notes"))
        doc.append(Bullets(notes))

    md = out / "report.md"
    md.write_text(to_markdown(doc), encoding="utf-8")
    html_path = out / "report.html"
    html_path.write_text(to_html(doc, title, out), encoding="utf-8")
    tex = out / "tables.tex"
    tex.write_text(tables.latex_tables(table, command), encoding="utf-8")
    csv = out / "summary.csv"
    table.to_csv(csv, index=False)
    return ReportFiles(out, md, html_path, tex, csv, written, notes)
