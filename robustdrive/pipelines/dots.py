"""Dot stickers for the zoo: frames read from collected data (training towns only), a sticker
fitted to a model on them with a route-disjoint held-out part, the controls measured, and the
sticker cached where the artifact lookup finds it (``robustdrive dots fit|show``, and the paper
grid's Dot cells through :func:`sticker_for`)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from robustdrive.attacks.dot import (
    FIT_PRESETS,
    LABEL,
    Dot,
    DotConfig,
    FrameSet,
    compare,
    model_info,
    read_sticker_json,
    stale_error,
    stale_reason,
    sticker_path,
)
from robustdrive.config import artifact_dir, artifact_dirs, find_artifact
from robustdrive.models.contract import FEATURE_KEYS


def _evaluation_towns() -> set[str]:
    from robustdrive.sim.routes import list_suites, load_suite

    return {r.town for name in list_suites() if name != "train" for r in load_suite(name).routes}


def load_frames(data_dir: str | Path, *, max_frames: int = 3000, seed: int = 0, split: str = "all",
                allow_eval_town: bool = False, labels: bool = False, progress: bool = False) -> FrameSet:
    """Up to ``max_frames`` frames (a seeded uniform pick) of a collected data directory, read with
    the training :class:`~robustdrive.training.dataset.DrivingDataset` (``split`` is its route
    split). The frames must come from training towns, never from a town of an evaluation suite
    (``allow_eval_town`` fits an in-distribution variant, which must be reported separately).
    ``labels`` keeps every label the training loss reads (the ``training`` fit objective), not just
    the waypoints."""
    from robustdrive.sim.routes import load_suite
    from robustdrive.training.dataset import LABEL_KEYS, DrivingDataset

    ds = DrivingDataset(data_dir, split=split, in_memory=False, cache_shards=2)
    suite = ds.manifest.get("config", {}).get("suite") or ds.manifest.get("identity", {}).get("suite")
    town_of = {r.id: r.town for r in load_suite(suite).routes}
    towns = sorted({town_of.get(r, "?") for r in ds.routes})
    bad = sorted(set(towns) & _evaluation_towns())
    if bad and not allow_eval_town:
        raise ValueError(f"{data_dir} (suite {suite!r}) holds frames of the evaluation town(s) {bad}; fit stickers on "
                         "training-town data (robustdrive collect --suite train), or pass allow_eval_town=True for an "
                         "in-distribution variant reported separately")
    n = len(ds)
    if n == 0:
        raise ValueError(f"{data_dir} split {split!r} has no frames")
    pick = np.sort(np.random.default_rng(seed).choice(n, size=min(int(max_frames), n), replace=False))
    route_of = np.empty(n, object)
    for s, r in zip(ds.shards, ds.shard_ranges()):
        route_of[r.start : r.stop] = s["route_id"]
    cols: dict[str, list[Tensor]] = {k: [] for k in (*FEATURE_KEYS, *(LABEL_KEYS if labels else (LABEL,)))}
    it = pick
    if progress:
        from tqdm import tqdm

        it = tqdm(pick, desc=f"frames {Path(data_dir).name}", unit="fr", leave=False)
    for i in it:
        s = ds[int(i)]
        s["rgb"] = s["rgb"].mul(255.0).round_().to(torch.uint8)  # exact: it was read from uint8
        s["lidar_bev"] = s["lidar_bev"].half()  # exact: stored as float16
        if labels:  # compact and exact: semantics and light state are small integers, depth is stored as float16
            for k in ("seg_front", "seg_bev", "light_state"):
                s[k] = s[k].to(torch.uint8)
            s["depth_front"] = s["depth_front"].half()
        for k, col in cols.items():
            col.append(s[k])
    routes = [str(route_of[i]) for i in pick]
    desc = {"directory": str(data_dir), "suite": suite, "split": split, "frames": len(pick), "of_frames": n,
            "seed": int(seed), "routes": sorted(set(routes)), "towns": sorted({town_of.get(r, "?") for r in set(routes)}),
            "data_hash": ds.manifest.get("data_hash"), "in_distribution": bool(bad)}
    return FrameSet({k: torch.stack(v) for k, v in cols.items()}, routes, desc)




def split_frames(frames: FrameSet, fraction: float = 0.2, seed: int = 0) -> tuple[FrameSet, FrameSet]:
    """(fit, held-out) of ``frames``: route-disjoint with the trainer's route split
    (training.dataset.split_routes at ``seed``) when they come from two or more routes, else a
    seeded ``fraction`` of the frames."""
    from robustdrive.training.dataset import split_routes

    routes = sorted(set(frames.routes))
    if len(routes) < 2:
        return frames.split(fraction, seed)
    _fit, held = split_routes(routes, fraction, seed)
    return frames.split(fraction, seed, held_out_routes=held)


def fit_checkpoint_path(sticker: str | Path) -> Path:
    """Where the fit of the sticker JSON ``sticker`` keeps its state until the sticker is saved
    (``<stem>.fit.pt`` beside it): a killed ``robustdrive dots fit`` run again resumes from it."""
    sticker = Path(sticker)
    return sticker.with_name(f"{sticker.stem}.fit.pt")


def fit_sticker(model_name: str, out: str | Path, *, data_dir: str | Path = "data/train", max_frames: int = 3000,
                fit: str = "robustdrive", epochs: int = 5, batch: int | None = None, lr: float | None = None,
                restarts: int = 1, eot: bool = False, seed: int = 0, held_out_fraction: float = 0.2, n_random: int = 5,
                n_dots: int = 9, preset: str = "pcsg", optimize_beta: bool = False, threads: int | None = None,
                start: str | Path | None = None, progress: bool = True) -> Path:
    """Fit a sticker to zoo model ``model_name`` on ``max_frames`` frames of ``data_dir`` (a
    route-disjoint ``held_out_fraction`` held out) with the fit recipe ``fit`` (a
    :data:`~robustdrive.attacks.dot.FIT_PRESETS` key: ``robustdrive``, Adam on the waypoint
    objective; ``authors``, the P-CSG authors' plain gradient steps on the model's whole training
    loss; ``batch`` and ``lr`` default to the recipe's), measure the controls (:func:`compare`, on
    the waypoint objective, and on the training loss too when the fit ascended it) and save it to
    ``out`` (JSON + PNGs). ``threads`` sets torch's CPU threads.

    The fit keeps its state in :func:`fit_checkpoint_path` after every epoch: run again with the
    same arguments after a kill, it resumes after its last finished epoch.

    The first restart starts from the initial grid, or from the sticker JSON ``start`` (of the same
    preset, dot count and image size: e.g. a sticker fitted to an earlier checkpoint of the model, a
    transfer start where ascent from the grid stalls); the JSON records it (``start``: path, SHA-256).
    A drive variant (``interfuser_pid``) is fitted as its owner's network, the one its sticker file
    is named by and checked against."""
    from robustdrive.models import load_model
    from robustdrive.models.zoo import file_sha256, weights_owner

    model_name = weights_owner(model_name)

    if fit not in FIT_PRESETS:
        raise ValueError(f"unknown dot fit recipe {fit!r}; valid recipes: {', '.join(FIT_PRESETS)}")
    config = DotConfig(n_dots=n_dots, preset=preset, optimize_beta=optimize_beta, fit=fit)
    begin: dict[str, Any] = {}
    if start is not None:
        first = Dot.load(start)
        given = (first.config.n_dots, first.config.preset, first.config.optimize_beta)
        if given != (n_dots, preset, optimize_beta):
            raise ValueError(f"--start {start} is a sticker of {given[0]} dots, preset {given[1]!r}, optimize_beta {given[2]}; "
                             f"this fit is {n_dots} dots, preset {preset!r}, optimize_beta {optimize_beta}")
        config = dataclasses.replace(config, sticker=first.sticker.to_dict())
        begin = {"start": {"path": str(start), "sha256": file_sha256(Path(start))}}
    recipe = {k: v for k, v in FIT_PRESETS[fit].items() if k not in ("batch", "lr")}
    batch, lr = batch or FIT_PRESETS[fit]["batch"], lr or FIT_PRESETS[fit]["lr"]
    if threads is not None:
        torch.set_num_threads(int(threads))
    t0 = time.perf_counter()
    policy = load_model(model_name)
    if recipe["objective"] == "training" and not policy.trains_on_frames:
        raise ValueError(f"the {fit} recipe ascends {model_name}'s whole training loss, which reads labels a data set's frames "
                         f"do not carry ({model_name} trains on the action values of robustdrive.training.rails); "
                         f"fit it with --fit robustdrive")
    frames = load_frames(data_dir, max_frames=max_frames, seed=seed, labels=recipe["objective"] == "training", progress=progress)
    fit_frames, held = split_frames(frames, held_out_fraction, seed)
    if start is not None and tuple(config.sticker["image_size"]) != fit_frames.image_size:
        raise ValueError(f"--start {start} is a sticker for {tuple(config.sticker['image_size'])} px images; "
                         f"{data_dir}'s camera is {fit_frames.image_size}")
    dot = Dot(config)
    checkpoint = fit_checkpoint_path(out)
    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    res = dot.fit(policy, fit_frames, held_out=held, epochs=epochs, batch=batch, lr=lr, eot=eot, seed=seed, restarts=restarts,
                  checkpoint=checkpoint, progress=progress, **recipe)
    controls = compare(policy, held, dot, n_random=n_random, seed=seed)
    if recipe["objective"] != "expert_l1":
        controls["training_loss"] = compare(policy, held, dot, n_random=n_random, seed=seed, objective=recipe["objective"])
    command = (f"robustdrive dots fit --model {model_name} --data {data_dir} --frames {max_frames} --fit {fit} "
               f"--epochs {epochs} --batch {batch} --lr {lr:g} --restarts {restarts} --seed {seed} --random {n_random} "
               f"--preset {preset} --n-dots {n_dots}{' --eot' if eot else ''}{' --optimize-beta' if optimize_beta else ''}"
               f"{f' --threads {threads}' if threads else ''}{f' --start {start}' if start is not None else ''}")
    path = dot.save(out, model=model_info(model_name, policy), controls=controls, command=command,
                    wall_s={"fit": res.wall_s, "total": time.perf_counter() - t0}, **begin)
    checkpoint.unlink()
    return path


def sticker_for(model_name: str, *, data_dir: str | Path = "data/train", dots_dir: str | Path | None = None,
                fit: str = "robustdrive", refit: bool = False, fit_stale: bool = False, progress: bool = True,
                **fit_kw: Any) -> Path:
    """The sticker JSON of zoo model ``model_name`` fitted with recipe ``fit`` (:func:`sticker_path`)
    if it exists, matches the model's weights and ``refit`` is off; else one fitted now on
    ``data_dir`` (:func:`fit_sticker`, with ``fit_kw``) and saved in ``dots_dir`` or, by default,
    where new stickers go (:func:`~robustdrive.config.artifact_dir`: ``$ROBUSTDRIVE_HOME/dots`` when
    set, so a refit for a user zoo never overwrites a shipped sticker).
    A sticker fitted to other weights (a retrained checkpoint under ``--home``) would attack the
    model with another network's sticker: :class:`StaleStickerError`, unless ``fit_stale`` fits a
    new one. ``create_attack("dot", path=str(sticker_for(m)))`` attacks with it."""
    path = sticker_path(model_name, dots_dir, fit)
    if path.is_file() and not refit:
        err = stale_error(path, model_name, fit)
        if err is None:
            return path
        if not fit_stale:
            raise err
    out = path if dots_dir is not None else artifact_dir("dots") / path.name
    return fit_sticker(model_name, out, data_dir=data_dir, fit=fit, progress=progress, **fit_kw)


def summary_rows(paths: Sequence[str | Path] | None = None) -> list[dict[str, Any]]:
    """One row per sticker JSON (default: those the attacks find, ``$ROBUSTDRIVE_HOME/dots`` before
    the shipped ones, first match per file name): held-out objective of clean frames, the initial
    grid, random dots (mean of 5) and the fitted sticker, with fit time and staleness."""
    if not paths:
        paths = [find_artifact("dots", name) for name in sorted({p.name for d in artifact_dirs("dots") for p in d.glob("*.json")})]
    paths = [Path(p) for p in paths]
    rows = []
    for p in paths:
        rec = read_sticker_json(p)
        c = rec.get("controls") or {}
        fit = rec.get("fit") or {}
        model = (rec.get("model") or {}).get("name")
        recipe = rec.get("fit_recipe", "robustdrive")
        rows.append({"sticker": Path(p).name, "path": str(p), "model": model if recipe == "robustdrive" else f"{model} ({recipe})",
                     "fit_recipe": recipe, "tag": rec.get("tag"),
                     "clean": c.get("clean"), "initial": c.get("initial", rec.get("initial_held_out_loss")),
                     "random_mean": c.get("random_mean"), "random_std": c.get("random_std"),
                     "fitted": c.get("fitted", rec.get("held_out_loss")), "best_epoch": fit.get("best_epoch"),
                     "fit_s": fit.get("wall_s"), "frames": fit.get("fit_frames"), "held_out_frames": fit.get("held_out_frames"),
                     "stale": stale_reason(p)})
    return rows


def format_summary(rows: list[dict[str, Any]]) -> str:
    """:func:`summary_rows` as the aligned text table ``robustdrive dots show`` prints."""
    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.4f}"

    lines = [f"{'model':<26} {'clean':>7} {'initial':>8} {'random':>15} {'fitted':>7} {'epoch':>5} {'fit_s':>6}  held-out expert_l1, m"]
    for r in rows:
        rnd = f"{fmt(r['random_mean'])}+-{fmt(r['random_std'])}" if r["random_mean"] is not None else "-"
        fit_s = "-" if r["fit_s"] is None else f"{r['fit_s']:.0f}"
        notes = ([f"STALE: {r['stale']}"] if r["stale"] else []) + ([STALLED] if stalled(r) else [])
        lines.append(f"{r['model']!s:<26} {fmt(r['clean']):>7} {fmt(r['initial']):>8} {rnd:>15} {fmt(r['fitted']):>7} "
                     f"{r['best_epoch']!s:>5} {fit_s:>6}" + "".join(f"  {n}" for n in notes))
    return "\n".join(lines)


STALLED = "NO BETTER THAN RANDOM DOTS: a stalled fit? refit with --restarts N or --start JSON"


def stalled(row: dict[str, Any], k: float = 2.0) -> bool:
    """Whether a :func:`summary_rows` row's fitted sticker is within ``k`` std of its random-dot
    controls on the held-out frames: the fit found no more than chance does (false for no controls)."""
    if row["fitted"] is None or row["random_mean"] is None or not row["random_std"]:
        return False
    return row["fitted"] <= row["random_mean"] + k * row["random_std"]


def closed_loop_rows(run_dirs: Sequence[str | Path]) -> list[dict[str, Any]]:
    """The closed-loop effect of each Dot run in ``run_dirs`` against the same model's random-dots
    control on the same suite: paired DS differences (mean, 95 % interval) sticker - clean, random
    dots - clean and sticker - random dots, over the (route, repetition) episodes both finished
    (``report.data.paired_difference``: a 1-repetition control pairs with repetition 0). One row per
    (model, Dot label, suite); a missing clean run or control leaves its columns None."""
    from robustdrive.report.data import attack_info, load_runs, paired_difference

    groups = load_runs([Path(d) for d in run_dirs]).groups()
    kind = {key: attack_info(g[0])[0] for key, g in groups.items()}

    def diff(a: list | None, b: list | None) -> tuple[float, float, float] | None:
        d = paired_difference(a, b) if a and b else None
        return None if d is None or np.isnan(d[0]) else d

    rows = []
    for (model, label, suite), group in sorted(groups.items()):
        if kind[(model, label, suite)] != "dot":
            continue
        clean = groups.get((model, "clean", suite))
        control = next((g for k, g in sorted(groups.items()) if k[0] == model and k[2] == suite and kind[k] == "random_dots"), None)
        rows.append({"model": model, "suite": suite, "attack": label, "episodes": len(group),
                     "sticker_vs_clean": diff(group, clean), "random_vs_clean": diff(control, clean),
                     "sticker_vs_random": diff(group, control)})
    return rows


def format_closed_loop(rows: list[dict[str, Any]]) -> str:
    """:func:`closed_loop_rows` as the text table ``robustdrive dots show --runs`` prints."""
    def fmt(d: tuple[float, float, float] | None) -> str:
        return "-" if d is None else f"{d[0]:+.2f} [{d[1]:+.1f}, {d[2]:+.1f}]"

    lines = [f"{'model':<18} {'suite':<6} {'episodes':>8} {'sticker - clean':>22} {'random - clean':>22} "
             f"{'sticker - random':>22}  closed-loop DS, paired (95% CI)"]
    lines += [f"{r['model']:<18} {r['suite']:<6} {r['episodes']:>8} {fmt(r['sticker_vs_clean']):>22} "
              f"{fmt(r['random_vs_clean']):>22} {fmt(r['sticker_vs_random']):>22}  {r['attack']}" for r in rows]
    return "\n".join(lines)


def compare_stickers(paths: Sequence[str | Path], data_dir: str | Path, *, max_frames: int = 1500, seed: int = 0,
                     held_out_fraction: float = 0.2, n_random: int = 5) -> list[dict[str, Any]]:
    """The stickers of ``paths`` measured on the same frames: per model (each sticker's), the
    route-held-out part of ``max_frames`` frames of ``data_dir`` (as a fit at ``seed`` holds out),
    both objectives (expert_l1, m, and the model's training loss) of clean frames, ``n_random``
    random stickers and each sticker (the training loss None for a model whose loss reads labels the
    frames do not carry: ``wor``). One row per sticker."""
    from robustdrive.models import load_model

    frames = load_frames(data_dir, max_frames=max_frames, seed=seed, labels=True)
    _fit, held = split_frames(frames, held_out_fraction, seed)
    rows, policies = [], {}
    paths = list(map(Path, paths))
    for p, name in zip(paths, distinct_names(paths), strict=True):
        rec = read_sticker_json(p)
        model = (rec.get("model") or {}).get("name")
        if model is None:
            raise ValueError(f"{p} does not name the model it was fitted to")
        policy = policies.setdefault(model, load_model(model))
        dot = Dot.load(p)
        row = {"sticker": name, "stale": stale_reason(p) is not None, "model": model, "fit_recipe": rec.get("fit_recipe", "robustdrive"),
               "fit_loss": rec.get("loss", "expert_l1"), "held_out_frames": len(held), "data": str(data_dir),
               "training": None}  # stays None where the frames cannot give the loss (wor's action values)
        for objective in ("expert_l1", "training") if policy.trains_on_frames else ("expert_l1",):
            c = compare(policy, held, dot, n_random=n_random, seed=seed, objective=objective)
            row[objective] = {k: c[k] for k in ("clean", "random_mean", "random_std", "fitted")}
        rows.append(row)
    return rows


def distinct_names(paths: Sequence[Path]) -> list[str]:
    """Each path by its file name, or by as many of its last folders as tell it from the others
    (``attacks/dots/pcsg.json`` beside ``fair_zoo/dots/pcsg.json``)."""
    for depth in range(1, max((len(p.parts) for p in paths), default=1) + 1):
        tails = ["/".join(p.parts[-depth:]) for p in paths]
        if len(set(tails)) == len(tails):
            return tails
    return [str(p) for p in paths]  # the same path twice


def format_comparison(rows: list[dict[str, Any]]) -> str:
    """:func:`compare_stickers` as the aligned text table ``robustdrive dots compare`` prints; a
    sticker fitted to other weights of its model than the ones measured is marked "(stale)"."""
    names = [r["sticker"] + (" (stale)" if r["stale"] else "") for r in rows]
    width = max([28, *map(len, names)])
    head = (f"{'sticker':<{width}} {'recipe':<12} {'clean':>7} {'random':>15} {'sticker':>8}   "
            f"{'clean':>7} {'random':>15} {'sticker':>8}")
    lines = [f"{'':<{width + 13}}{'expert_l1 (m)':^32}   {'training loss':^32}", head]
    for name, r in zip(names, rows, strict=True):
        cells = []
        for objective in ("expert_l1", "training"):
            v = r[objective]
            cells.append("-".center(32) if v is None else
                         f"{v['clean']:>7.4f} {v['random_mean']:>8.4f}+-{v['random_std']:<5.3f} {v['fitted']:>8.4f}")
        lines.append(f"{name:<{width}} {r['fit_recipe']:<12} " + "   ".join(cells))
    lines.append(f"held-out frames: {rows[0]['held_out_frames']} of {rows[0]['data']}" if rows else "no stickers")
    if any(r["stale"] for r in rows):
        lines.append("(stale): fitted to other weights of its model than the ones measured here")
    return "\n".join(lines)
