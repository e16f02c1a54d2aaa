"""Closed-loop runs: ``robustdrive eval``, ``attack`` (the attack built from the attack catalog's
flags), ``merge`` (the shards of a run) and ``render`` (a video of one episode)."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from robustdrive.cli.common import (
    EXIT_FAILED_EPISODES,
    EXIT_OK,
    UsageError,
    add_executor_flags,
    executor_args,
    exit_status,
    model_named,
    non_negative_int,
    positive_float,
    positive_int,
    route_named,
    shard,
    suite_named,
    writable_dir,
    writable_file,
)


def cmd_eval(args: argparse.Namespace) -> int:
    if args.ci_width is not None:
        if args.record:
            raise UsageError("--record takes a fixed --reps, not --ci-width")
        ev, _ = _until_tight(args, None)
    else:
        ev = _evaluate(args, None, args.out)
    print(ev)
    if args.record:
        from robustdrive.models.zoo_table import record_closed_loop

        record_closed_loop(args.model, ev.table.iloc[0].to_dict(), " ".join(["robustdrive", *sys.argv[1:]]))
        print(f"recorded the clean closed-loop result in the {args.model} model card")
    _print_run_files(ev.run_dir)
    return exit_status(ev.failed)


def cmd_attack(args: argparse.Namespace) -> int:
    """Drive the attacked run, then (unless --no-clean) the clean baseline of the same model,
    routes, reps, seed, scoring and lockstep width in its default run directory (reused when it
    exists), and print the attacked row under the clean one with ΔDS."""
    model_named(args.model)
    _check_run_out(args.out)  # before a Dot sticker may be fitted
    if not args.no_clean:
        _check_run_out(None)
    attack = attack_from_args(args)
    print(f"attack: {attack!r}")
    if args.ci_width is not None:
        if args.no_clean:
            raise UsageError("--ci-width pairs the attacked run with its clean baseline; drop --no-clean")
        ev, clean = _until_tight(args, attack)
        print(dataclasses.replace(ev, clean=clean.table, clean_dir=clean.run_dir))
        _print_run_files(ev.run_dir)
        return exit_status([*ev.failed, *clean.failed])
    ev = _evaluate(args, attack, args.out)
    failed = list(ev.failed)
    if not args.no_clean:
        from robustdrive.bench.store import StoreLockedError

        print("clean baseline (the same model, routes, reps and seed; --no-clean skips it):")
        try:
            clean = _evaluate(args, None, None)
        except UsageError as exc:
            if not isinstance(exc.__cause__, StoreLockedError):
                raise
            print(f"no clean baseline: {exc}")
        else:
            ev = dataclasses.replace(ev, clean=clean.table, clean_dir=clean.run_dir)
            failed += clean.failed
    print(ev)
    _print_run_files(ev.run_dir)
    return exit_status(failed)


def attack_from_args(args: argparse.Namespace):
    """The attack of ``--method`` and its flags (only the flags given; the rest are its defaults)."""
    from robustdrive.attacks.catalog import attack_names, flag_of, flags

    if args.method not in attack_names():
        raise UsageError(f"unknown attack method {args.method!r}; valid methods: {', '.join(attack_names())}")
    from robustdrive.attacks import attack_params, create_attack

    valid = attack_params(args.method)
    given = {name: takers[0][1] for name, takers in flags().items() if getattr(args, name) is not None}
    wrong = [name for name in given if name not in valid]
    if wrong:
        raise UsageError(f"{', '.join(flag_of(k, given[k]) for k in wrong)} does not apply to --method {args.method}; "
                         f"its parameters: {', '.join(valid)}")
    params = {name: getattr(args, name) for name in given}
    if args.method == "dot":
        params["path"] = str(_sticker(args))
    try:
        return create_attack(args.method, **params)
    except (ValueError, TypeError) as exc:
        raise UsageError(str(exc)) from None


def _sticker(args: argparse.Namespace) -> Path:
    """The Dot sticker for ``--model``: ``--sticker FILE``, the committed one of the ``--fit`` recipe,
    or a fresh fit."""
    from robustdrive.pipelines.dots import sticker_for

    if args.path:
        if not Path(args.path).is_file():
            raise UsageError(f"--sticker {args.path} does not exist")
        return Path(args.path)
    try:
        return sticker_for(args.model, fit=args.fit or "robustdrive", progress=not args.quiet)
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None


def cmd_merge(args: argparse.Namespace) -> int:
    from robustdrive.bench.merge import merge_runs
    from robustdrive.bench.store import StoreLockedError

    writable_dir(args.out, f"--out {args.out}")
    try:
        ev = merge_runs(args.runs, args.out)
    except (ValueError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from None
    print(ev)
    print(f"merged {len(args.runs)} runs into {ev.run_dir}: {len(ev.results)} episodes")
    return exit_status(ev.failed)


def cmd_render(args: argparse.Namespace) -> int:
    from robustdrive.models import load_model
    from robustdrive.pipelines.video import render_episode
    from robustdrive.sim.video import write_video

    model_named(args.model)
    suite = suite_named(args.suite)
    route = route_named(suite, args.route)
    out = writable_file(args.out, "--out", suffixes=(".mp4", ".gif"))
    try:
        policy = load_model(args.model)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    attack = attack_from_args(args) if args.method else None
    if attack is not None and not policy.attackable:
        raise UsageError(f"model {args.model!r} is privileged and cannot be attacked")
    video = render_episode(policy, suite.name, route.id, attack=attack, seed=args.seed, max_seconds=args.max_seconds,
                           label=f"{args.model} {attack.tag if attack else 'clean'} {route.id}")
    if video.error is not None:
        print(video.error, file=sys.stderr)
        print(f"robustdrive: the episode crashed ({video.error.strip().splitlines()[-1]}); no video written", file=sys.stderr)
        return EXIT_FAILED_EPISODES
    out.parent.mkdir(parents=True, exist_ok=True)
    write_video(str(out), video.frames, fps=video.fps)
    print(f"wrote {args.out}: {len(video.frames)} frames, {video.driven_s:.1f} s of driving, {video.events} infraction events")
    return EXIT_OK


def _evaluate(args: argparse.Namespace, attack, out: str | None):
    """The Evaluation of eval/attack's ``args`` under ``attack`` in ``out`` (None: the default run
    directory under runs/); bad input, checked before anything drives, is a UsageError."""
    from robustdrive.bench.evaluate import evaluate
    from robustdrive.bench.store import StoreLockedError
    from robustdrive.models.zoo import require_own_checkpoint

    _check_run_out(out)
    routes = [r.strip() for r in args.routes.split(",") if r.strip()] if args.routes else None
    record = getattr(args, "record", False)
    if record and (routes or args.shard):
        raise UsageError("--record needs the whole suite (no --routes or --shard)")
    if record:
        try:
            require_own_checkpoint(args.model, "--record")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
    try:
        ev = evaluate(args.model, args.suite, attack=attack, routes=routes, reps=args.reps, seed=args.seed,
                      **executor_args(args), out=out,
                      scoring=args.scoring, shard=args.shard, lockstep=args.lockstep, progress=not args.quiet)
    except (ValueError, ImportError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from exc
    return ev


def _until_tight(args: argparse.Namespace, attack):
    """``--ci-width``: drive (or resume) the run, and for an attack its clean baseline, one repetition
    more at a time from ``--reps`` (at least 2) until the 95% interval of ΔDS (paired) or of DS is
    narrower than the width, or ``--max-reps``; the looks go to the run's stopping.json. Returns the
    last (run, clean baseline or None) evaluations."""
    from robustdrive.pipelines.sequential import StoppingRule, drive_until

    try:
        rule = StoppingRule(args.ci_width, min_reps=max(2, args.reps), max_reps=args.max_reps)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    last: dict = {}

    def drive(reps: int):
        at = argparse.Namespace(**{**vars(args), "reps": reps})
        last["run"] = _evaluate(at, attack, args.out)
        last["clean"] = _evaluate(at, None, None) if attack is not None else None
        return last["run"].results, last["clean"].results if attack is not None else None

    def show(look) -> None:
        stat = "ΔDS" if attack is not None else "DS"
        print(f"{look.reps} reps ({look.pairs} pairs): {stat} {look.estimate:+.2f} [{look.lo:+.2f}, {look.hi:+.2f}], "
              f"width {look.width:.2f} (target < {rule.width:g} over >= {rule.min_pairs} pairs)")

    stopped = drive_until(rule, drive, report=show)
    path = stopped.write(last["run"].run_dir)
    why = "the interval is narrow enough" if stopped.reason == "width" else f"the cap, --max-reps {rule.max_reps}"
    print(f"stopped at {stopped.reps} repetitions: {why} (every look in {path})")
    return last["run"], last["clean"]


def _check_run_out(out: str | None) -> None:
    """A run's ``--out`` (None: its default directory under runs/) must be a writable directory."""
    writable_dir(out or "runs", f"--out {out}" if out else "the default run directory runs")


def _print_run_files(d: Path) -> None:
    print(f"results: {d}/episodes.jsonl, {d}/simulation_results.json, {d}/summary.csv")


def add_attack_flags(s: argparse.ArgumentParser, required: bool) -> None:
    """The flags that build an attack (attack, render), generated from the attack catalog: --method,
    and one flag per parameter name, whose help says which methods take it and their defaults."""
    from robustdrive.attacks.catalog import ATTACKS, flag_of, flags

    s.add_argument("--method", required=required, default=None, metavar="METHOD",
                   help="; ".join(f"{a.name}: {a.help}" for a in ATTACKS))
    for name, takers in flags().items():
        param = takers[0][1]
        by_help: dict[str, list[str]] = {}
        for method, p in takers:
            default = ("on by default; this turns it off" if p.default else "off by default") if p.type is bool else f"default {p.default_text}"
            by_help.setdefault(f"{p.help} ({default})", []).append(method)
        text = "; ".join(f"{', '.join(methods)}: {h}" for h, methods in by_help.items())
        flag = flag_of(name, param)
        if param.type is bool:
            s.add_argument(flag, dest=name, action="store_const", const=not param.default, default=None, help=text)
        else:
            kind = positive_int if param.type is int else param.type
            s.add_argument(flag, dest=name, type=kind, default=None, metavar=flag[2:].replace("-", "_").upper(), help=text)


def add_run_flags(s: argparse.ArgumentParser) -> None:
    """The flags every closed-loop run (eval, attack) takes."""
    s.add_argument("--routes", help="comma-separated route ids or indices (default: all)")
    s.add_argument("--reps", type=positive_int, default=1, help="repetitions per route (default 1; with --ci-width the first look, at least 2)")
    s.add_argument("--ci-width", type=positive_float, default=None, metavar="W",
                   help="add repetitions until the 95%% interval of ΔDS (attack: paired with the clean run) or DS (eval) is "
                        "narrower than W DS points over at least 10 (route, repetition) pairs, up to --max-reps; every look "
                        "goes to the run's stopping.json and the report")
    s.add_argument("--max-reps", type=positive_int, default=10, help="the cap of --ci-width (default 10)")
    s.add_argument("--seed", type=non_negative_int, default=0, help="base seed (default 0)")
    add_executor_flags(s)
    s.add_argument("--scoring", default="lb1", help="leaderboard arithmetic: lb1 (default), lb2 or lb21")
    s.add_argument("--shard", type=shard, default=None, help="run every N-th episode from the K-th (K/N, 0-based); join with merge")
    s.add_argument("--lockstep", type=positive_int, default=None,
                   help="episodes driven together in one batch (default: half the run's routes, at most 5); part of the run's identity")
    s.add_argument("--out", help="run directory (default runs/<model>-<attack>-<suite>-<hash>); rerunning resumes")
    s.add_argument("--quiet", action="store_true", help="no progress bar")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The closed-loop run commands."""
    s = sub.add_parser("eval", help="drive a suite closed-loop and print the DS/RC/IS table")
    s.add_argument("--model", required=True, help="zoo model name or a .safetensors path")
    s.add_argument("--suite", required=True)
    add_run_flags(s)
    s.add_argument("--record", action="store_true", help="write the result into the model's zoo card (closed_loop)")
    s.set_defaults(fn=cmd_eval)

    s = sub.add_parser("attack", help="drive a suite with the camera attacked, and its clean baseline, and print both with ΔDS")
    add_attack_flags(s, required=True)
    s.add_argument("--model", default="pcsg", help="zoo model name or a .safetensors path (default pcsg)")
    s.add_argument("--suite", default="smoke", help="route suite (default smoke)")
    s.add_argument("--no-clean", action="store_true",
                   help="do not drive the clean baseline (by default it is driven, or reused, in its run directory under runs/)")
    add_run_flags(s)
    s.set_defaults(fn=cmd_attack)

    s = sub.add_parser("merge", help="join the run directories of a sharded run (--shard K/N)")
    s.add_argument("runs", nargs="+", help="run directories of one config")
    s.add_argument("--out", required=True, help="merged run directory")
    s.set_defaults(fn=cmd_merge)

    s = sub.add_parser("render", help="write a video of one episode (camera, BEV, map)")
    s.add_argument("--model", required=True)
    s.add_argument("--suite", required=True)
    s.add_argument("--route", required=True)
    s.add_argument("--seed", type=non_negative_int, default=0)
    s.add_argument("--max-seconds", type=positive_float, default=None, help="stop after this much driving (seconds > 0)")
    s.add_argument("--out", required=True, help="output .mp4 or .gif")
    s.add_argument("--quiet", action="store_true", help="no progress bar (while a Dot sticker is fitted)")
    add_attack_flags(s, required=False)
    s.set_defaults(fn=cmd_render)
