"""The ``robustdrive`` command line: parse, call the library, print.

Exit status: 0 done; 1 the run finished but some episodes failed (they are in the results with
their error); 2 bad usage or input, with one line that names the valid choices; 130 interrupted
(Ctrl-C), with one line saying whether a rerun resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

from robustdrive import __version__
from robustdrive.bench import grids
from robustdrive.config import HOME_ENV
from robustdrive.pipelines.grids import run_grid

EXIT_OK, EXIT_FAILED_EPISODES, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
RESUMABLE = ("eval", "attack", "bench", "collect", "train")  # commands whose rerun picks up where an interrupt left them


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        """One line, as every other error (argparse's default adds the usage lines before it)."""
        print(f"robustdrive: error: {message} (see: {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _int_at_least(minimum: int):
    """An argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected an integer >= {minimum}, got {value}")
        return value

    return parse


_positive_int, _non_negative_int = _int_at_least(1), _int_at_least(0)


def _positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


# ---------------------------------------------------------------------- commands
def cmd_suites(args: argparse.Namespace) -> int:
    from robustdrive.sim.routes import list_suites, suite_statistics

    names = [args.suite] if args.suite else list_suites()
    if args.xml:
        return _write_route_xml(names, Path(args.xml))
    for name in names:
        suite = _suite(name)
        st = suite_statistics(suite)
        ln = st["length_m"]
        print(f"{name}: {suite.description}")
        print(f"  {st['routes']} routes in {', '.join(st['towns'])}; length {ln['min']:.0f}-{ln['max']:.0f} m "
              f"(mean {ln['mean']:.0f} m, total {ln['total'] / 1000:.1f} km)")
        print(f"  per route: {st['signalised_per_route']:.1f} signalised junctions, {st['stop_signs_per_route']:.1f} stop signs, "
              f"{st['turns_per_route']:.1f} turns, {st['scenarios_per_route']:.1f} scenarios; "
              f"traffic {st['traffic']['n_vehicles']} vehicles, {st['traffic']['n_walkers']} pedestrians")
        if args.routes:
            for r in suite.routes:
                kinds = ", ".join(sc.type for sc in r.scenarios) or "-"
                print(f"    {r.id}  ({len(r.lanes)} lanes; scenarios: {kinds})")
    return EXIT_OK


def _write_route_xml(names: list[str], out: Path) -> int:
    """``<out>/<suite>.xml``: each suite as a CARLA route file (robustdrive.sim.routes.route_xml)."""
    from robustdrive.sim.routes import route_xml

    for suite in [_suite(name) for name in names]:
        path = out / f"{suite.name}.xml"
        try:
            out.mkdir(parents=True, exist_ok=True)
            path.write_text(route_xml(suite))
        except OSError as exc:
            raise UsageError(f"--xml {out}: cannot write {path} ({exc.strerror})") from None
        print(f"wrote {path}")
    return EXIT_OK


def _zoo_lookup() -> str:
    """Where the zoo's checkpoints are read from, for ``robustdrive zoo``."""
    from robustdrive.config import artifact_dirs

    dirs = ", ".join(map(str, artifact_dirs("models"))) or "nowhere (no zoo shipped with this install)"
    return f"checkpoints from: {dirs} (first match wins; --home DIR or ${HOME_ENV}=DIR looks in DIR/models and DIR/dots first)"


def cmd_zoo(args: argparse.Namespace) -> int:
    from robustdrive.models.zoo_table import format_zoo, zoo_rows

    if args.markdown:
        _writable_file(args.markdown, "--markdown")
    rows = zoo_rows()
    print(format_zoo(rows))
    print(_zoo_lookup())
    if args.markdown:
        Path(args.markdown).write_text(format_zoo(rows, markdown=True) + "\n")
        print(f"wrote {args.markdown}")
    return EXIT_OK


def cmd_eval(args: argparse.Namespace) -> int:
    ev = _evaluate(args, None, args.out)
    print(ev)
    if args.record:
        from robustdrive.models.zoo_table import record_closed_loop

        record_closed_loop(args.model, ev.table.iloc[0].to_dict(), " ".join(["robustdrive", *sys.argv[1:]]))
        print(f"recorded the clean closed-loop result in the {args.model} model card")
    _print_run_files(ev.run_dir)
    return _exit_status(ev.failed)


def cmd_attack(args: argparse.Namespace) -> int:
    """Drive the attacked run, then (unless --no-clean) the clean baseline of the same model,
    routes, reps, seed, scoring and lockstep width in its default run directory (reused when it
    exists), and print the attacked row under the clean one with ΔDS."""
    _check_run_out(args.out)  # before a Dot sticker may be fitted
    if not args.no_clean:
        _check_run_out(None)
    attack = _attack_from_args(args)
    print(f"attack: {attack!r}")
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
    return _exit_status(failed)


def _attack_from_args(args: argparse.Namespace):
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
    """The Dot sticker for ``--model``: ``--sticker FILE``, the committed one, or a fresh fit."""
    from robustdrive.pipelines.dots import sticker_for

    if args.path:
        if not Path(args.path).is_file():
            raise UsageError(f"--sticker {args.path} does not exist")
        return Path(args.path)
    try:
        return sticker_for(args.model, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None


def cmd_merge(args: argparse.Namespace) -> int:
    from robustdrive.bench.merge import merge_runs
    from robustdrive.bench.store import StoreLockedError

    _writable_dir(args.out, f"--out {args.out}")
    try:
        ev = merge_runs(args.runs, args.out)
    except (ValueError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from None
    print(ev)
    print(f"merged {len(args.runs)} runs into {ev.run_dir}: {len(ev.results)} episodes")
    return _exit_status(ev.failed)


def cmd_bench(args: argparse.Namespace) -> int:
    from robustdrive.bench.store import StoreLockedError

    out = Path(args.out or Path("runs") / args.grid)
    models = [m.strip() for m in args.models.split(",")] if args.models else None
    attacks = [a.strip() for a in args.attacks.split(",")] if args.attacks else None
    tables = [t.strip() for t in args.tables.split(",")] if args.tables else None
    if args.status:
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out} is not a directory")
        return _print_grid_status(args, out, models, attacks, tables)
    _writable_dir(out, f"--out {out}")
    try:
        res = run_grid(args.grid, out, reps=args.reps, seed=args.seed, max_routes=args.max_routes, suite=args.suite,
                       models=models, attacks=attacks, tables=tables, **_executor_args(args),
                       train_missing=not args.no_train, data=args.data, progress=not args.quiet)
    except (ValueError, ImportError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from None
    for cell, why in res.skipped:
        print(f"skipped {cell.table} {cell.model} {cell.attack_name}: {why}", file=sys.stderr)
    if res.runs and not args.no_report:
        notes = [f"grid {args.grid}: {len(res.cells)} cells, {args.reps} repetition(s)"
                 + (f", tables {args.tables}" if args.tables else "")
                 + (f", models {args.models}" if args.models else "") + (f", attacks {args.attacks}" if args.attacks else "")
                 + (f", the first {args.max_routes} routes of each suite" if args.max_routes else ", every route")
                 + (f", every cell on suite {args.suite}" if args.suite else "")]
        notes += [f"not run: {c.table} {c.model} {c.attack_name} ({why})" for c, why in res.skipped]
        files = _write_report(res.run_dirs, out / "report", title=f"robustdrive bench --grid {args.grid}", notes=notes)
        print(f"report: {files.markdown}, {files.html}, {files.latex}")
    print(f"{len(res.runs)} runs in {out}; {res.failed} failed episodes, {len(res.skipped)} cells skipped")
    return EXIT_FAILED_EPISODES if res.failed else EXIT_OK


def _print_grid_status(args: argparse.Namespace, out: Path, models: list[str] | None, attacks: list[str] | None,
                       tables: list[str] | None) -> int:
    try:
        status = grids.grid_status(args.grid, out, reps=args.reps, seed=args.seed, max_routes=args.max_routes,
                                   suite=args.suite, models=models, attacks=attacks, tables=tables)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    for st in status:
        c = st.cell
        where = st.run_dir if st.run_dir is not None else st.note
        print(f"{c.table:<7} {c.model:<18} {c.attack_name:<12} {c.suite:<6} "
              f"{st.done:>4}/{st.planned:<4} {where}")
    done, planned = sum(st.done for st in status), sum(st.planned for st in status)
    complete = sum(st.done == st.planned for st in status)
    print(f"{complete} of {len(status)} cells complete; {done} of {planned} episodes in {out} ({args.reps} repetition(s))")
    return EXIT_OK


def _run_dirs_in(d: Path) -> list[Path]:
    """``d`` if it is a run directory (episodes.jsonl), the runs directly under it if it holds some, else []."""
    if (d / "episodes.jsonl").exists():
        return [d]
    return [p.parent for p in sorted(d.glob("*/episodes.jsonl"))] if d.is_dir() else []


def cmd_report(args: argparse.Namespace) -> int:
    run_dirs = []
    for d in map(Path, args.runs):
        found = _run_dirs_in(d)
        if not found:
            raise UsageError(f"{d} is neither a run directory (episodes.jsonl) nor a directory of runs")
        run_dirs += found
    out = Path(args.out) if args.out else (Path(args.runs[0]) / "report")
    _writable_dir(out, f"--out {out}")
    files = _write_report(run_dirs, out, title=args.title, frames=not args.no_frames, notes=args.note)
    for note in files.notes:
        print(f"note: {note}")
    print(f"wrote {files.markdown}, {files.html}, {files.latex} and {len(files.figures)} figures from {len(run_dirs)} runs")
    return EXIT_OK


def cmd_leaderboard(args: argparse.Namespace) -> int:
    """Robustness cards from run directories (written to ``--cards``) and card files, ranked."""
    from robustdrive.report.cards import CardError, leaderboard, read_card, robustness_cards, write_cards
    from robustdrive.report.data import load_runs

    cards, run_dirs = [], []
    try:
        for p in map(Path, args.inputs):
            found = _run_dirs_in(p)
            files = [p] if p.is_file() else sorted(p.glob("*.json")) if p.is_dir() and not found else []
            if not found and not files:
                raise UsageError(f"{p} is neither a run directory, a directory of runs, a robustness card nor a directory of cards")
            run_dirs += found
            cards += [read_card(f) for f in files]
    except CardError as exc:
        raise UsageError(str(exc)) from None
    if args.cards:
        _writable_dir(Path(args.cards), f"--cards {args.cards}")
    if args.out:
        _writable_file(args.out, "--out")
    if run_dirs:
        try:
            made = robustness_cards(load_runs(run_dirs), __version__)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        cards += made
        if args.cards:
            print(f"wrote {len(write_cards(made, Path(args.cards)))} robustness cards into {args.cards}", file=sys.stderr)
    if not cards:
        raise UsageError("no attacked model with its clean run beside it in the inputs: nothing to rank")
    text = leaderboard(cards)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return EXIT_OK


def _write_report(run_dirs: list[Path], out: Path, title: str | None = None, frames: bool = True,
                  notes: list[str] | None = None):
    from robustdrive.pipelines.report import write_report

    try:
        return write_report(run_dirs, out, title=title, command=" ".join(["robustdrive", *map(shlex.quote, sys.argv[1:])]),
                            frames=frames, notes=notes)
    except (ValueError, OSError) as exc:
        raise UsageError(str(exc)) from None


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
                      **_executor_args(args), out=out,
                      scoring=args.scoring, shard=args.shard, lockstep=args.lockstep, progress=not args.quiet)
    except (ValueError, ImportError, StoreLockedError) as exc:
        raise UsageError(str(exc)) from exc
    return ev


def _check_run_out(out: str | None) -> None:
    """A run's ``--out`` (None: its default directory under runs/) must be a writable directory."""
    _writable_dir(out or "runs", f"--out {out}" if out else "the default run directory runs")


def _print_run_files(d: Path) -> None:
    print(f"results: {d}/episodes.jsonl, {d}/simulation_results.json, {d}/summary.csv")


def cmd_dots(args: argparse.Namespace) -> int:
    """``robustdrive dots fit|show|compare``: fit (and cache) the zoo's Dot stickers; their held-out objectives."""
    from robustdrive.attacks.dot import sticker_path
    from robustdrive.pipelines.dots import format_summary, sticker_for, summary_rows

    if args.dots_command == "compare":
        from robustdrive.pipelines.dots import compare_stickers, format_comparison

        try:
            print(format_comparison(compare_stickers(args.paths, args.data, max_frames=args.frames, seed=args.seed,
                                                     n_random=args.random)))
        except (ValueError, FileNotFoundError) as exc:
            raise UsageError(str(exc)) from None
        return EXIT_OK
    paths = args.paths if args.dots_command == "show" else []
    if args.dots_command == "fit":
        if args.out:
            _writable_dir(Path(args.out), f"--out {args.out}")
        for m in args.model:
            t0 = time.perf_counter()
            try:
                path = sticker_for(m, data_dir=args.data, dots_dir=args.out, fit=args.fit, refit=args.refit,
                                   max_frames=args.frames, epochs=args.epochs, batch=args.batch, lr=args.lr,
                                   restarts=args.restarts, seed=args.seed, n_random=args.random,
                                   preset=args.preset, n_dots=args.n_dots, eot=args.eot, optimize_beta=args.optimize_beta,
                                   threads=args.threads, progress=not args.quiet)
            except (ValueError, FileNotFoundError) as exc:
                raise UsageError(str(exc)) from None
            print(f"{m}: {path} ({time.perf_counter() - t0:.0f} s)", flush=True)
        paths = [sticker_path(m, args.out, args.fit) for m in args.model]
    try:
        print(format_summary(summary_rows(paths)))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return EXIT_OK


def cmd_render(args: argparse.Namespace) -> int:
    from robustdrive.bench.rollout import Rollout
    from robustdrive.models import is_model, list_models, load_model
    from robustdrive.sim.env import TownEnv
    from robustdrive.sim.video import compose_frame, write_video

    if not is_model(args.model):
        raise UsageError(f"unknown model {args.model!r}; valid models: {', '.join(list_models())}")
    suite = _suite(args.suite)
    route = _route(suite, args.route)
    out = _writable_file(args.out, "--out", suffixes=(".mp4", ".gif"))
    try:
        policy = load_model(args.model)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    attack = _attack_from_args(args) if args.method else None
    if attack is not None and not policy.attackable:
        raise UsageError(f"model {args.model!r} is privileged and cannot be attacked")
    rollout = Rollout(policy, 1, attack)
    env = TownEnv(config={"suite": suite.name, "route": route.id, **rollout.env_config(), "render_sensors": True, "expert_labels": True})
    slot = rollout.start(0, env, seed=args.seed, attack_seed=args.seed)
    frames = []
    max_frames = int(args.max_seconds * env.config["policy_hz"]) if args.max_seconds else None
    label = f"{args.model} {attack.tag if attack else 'clean'} {route.id}"
    while rollout.live and not (max_frames and len(frames) >= max_frames):
        obs, p = slot.obs, slot.info["privileged"]
        plan = rollout.step()
        seen = plan.seen_rgb
        rgb = obs["rgb"] if attack is None else (seen[0].permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).round().astype("uint8")
        predicted = plan.out["waypoints"][0].cpu().numpy() if "waypoints" in plan.out else None
        frames.append(compose_frame(env, rgb, obs["lidar_bev"], p["seg_bev"], p["expert_waypoints"], title=label, predicted=predicted))
    if slot.error is not None:
        print(slot.error, file=sys.stderr)
        print(f"robustdrive: the episode crashed ({slot.error.strip().splitlines()[-1]}); no video written", file=sys.stderr)
        return EXIT_FAILED_EPISODES
    out.parent.mkdir(parents=True, exist_ok=True)
    write_video(str(out), frames, fps=env.config["policy_hz"])
    print(f"wrote {args.out}: {len(frames)} frames, {env.world.time:.1f} s of driving, {len(env.events)} infraction events")
    return EXIT_OK


def cmd_collect(args: argparse.Namespace) -> int:
    from robustdrive.training.collect import CollectConfig, CollectLockedError, collect

    try:
        sensors = json.loads(args.sensors) if args.sensors else {}
    except ValueError as exc:
        raise UsageError(f"--sensors must be a JSON object of SensorConfig fields, got {args.sensors!r} ({exc})") from None
    if not isinstance(sensors, dict):
        raise UsageError(f"--sensors must be a JSON object of SensorConfig fields, got {args.sensors!r}")
    _writable_dir(args.out, f"--out {args.out}")
    command = _command_line(args, ["--suite", "--frames", "--out", "--seed", "--noise", "--every", "--shard-frames", "--sensors",
                                   "--driver", "--executor", "--workers", "--address"])
    try:
        cfg = CollectConfig(suite=args.suite, frames=args.frames, seed=args.seed, noise=args.noise, every=args.every,
                            shard_frames=args.shard_frames, sensors=sensors, driver=args.driver)
        res = collect(cfg, args.out, **_executor_args(args),
                      progress=not args.quiet, command=command)
    except (ValueError, ImportError, CollectLockedError) as exc:
        raise UsageError(str(exc)) from None
    except RuntimeError as exc:
        print(f"robustdrive: collect failed: {exc}", file=sys.stderr)
        return EXIT_FAILED_EPISODES
    m = res.manifest
    st = m["stats"]
    print(f"{res.frames} frames from {len(m['shards'])} shards of {len(m['routes'])} routes in {res.root}; manifest {res.root}/manifest.json")
    print(f"this run: {res.collected_frames} new frames in {res.wall_s:.1f} s ({res.frames_per_s:.1f} frames/s); "
          f"{st['bytes'] / 2**20:.1f} MiB on disk, {st['bytes_per_10k_frames'] / 2**20:.0f} MiB per 10k frames")
    return _exit_status(res.failed)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from robustdrive.training.calibrate import calibrate_density_threshold

    try:
        points, best = calibrate_density_threshold(args.model, frames=args.frames, write=args.write)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print(f"{args.model}: decoded object cells on {args.frames} or fewer held-out frames "
          f"({points[0].true_per_frame:.2f} labelled objects per frame)")
    print("peak_p  local_p  precision  recall  F1     objects/frame")
    for p in points:
        print(f"{p.peak_p:<6.2f}  {p.local_p:<7.2f}  {p.precision:<9.3f}  {p.recall:<6.3f}  {p.f1:<5.3f}  {p.objects_per_frame:.2f}"
              + ("  <- best F1" if p is best else ""))
    print(f"wrote peak_p {best.peak_p}, local_p {best.local_p} into the card of {args.model}" if args.write
          else "(--write stores the best pair in the card)")
    return EXIT_OK


def cmd_train(args: argparse.Namespace) -> int:
    from robustdrive.models import is_model, list_models
    from robustdrive.training.trainer import TrainConfig, train

    if not is_model(args.model):
        raise UsageError(f"unknown model {args.model!r}; valid models: {', '.join(list_models())}")
    _writable_dir(args.out, f"--out {args.out}")
    command = _command_line(args, ["--model", "--data", "--epochs", "--batch", "--lr", "--out", "--seed", "--val-fraction",
                                   "--augment", "--threads"])
    try:
        cfg = TrainConfig(model=args.model, data=args.data[0], extra_data=tuple(args.data[1:]), epochs=args.epochs, batch=args.batch, lr=args.lr, out=args.out,
                          seed=args.seed, val_fraction=args.val_fraction, augment=args.augment, threads=args.threads)
        res = train(cfg, progress=not args.quiet, command=command)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    card = res.card
    tr = card["training"]
    resumed = f", resumed after epoch {res.start_epoch}" if res.start_epoch else ""
    print(f"trained {card['name']} for {tr['epochs']} epochs{resumed} on {card['data']['train_frames']} frames "
          f"({tr['samples_per_s']:.0f} samples/s, {tr['time_s']:.0f} s)")
    val = card["validation"] or {}
    if val:
        extras = "".join(f", {k} {val[k]:.3f}" for k in ("light_accuracy", "stop_sign_accuracy", "seg_front_miou", "seg_bev_miou") if k in val)
        print(f"validation on {card['data']['val_frames']} frames: loss {val['loss']:.4f}, ADE {val['ade_m']:.3f} m, FDE {val['fde_m']:.3f} m{extras}")
    print(f"wrote {res.weights}, {res.card_path}; checkpoint {res.checkpoint}")
    return EXIT_OK


# ---------------------------------------------------------------------- helpers
def _exit_status(failed: list) -> int:
    """Name each failed episode with the last line of its error; exit 1 when there is one."""
    for r in failed:
        last = r.error.strip().splitlines()[-1] if r.error else "unknown error"
        print(f"failed: {r.episode_id}: {last}", file=sys.stderr)
    return EXIT_FAILED_EPISODES if failed else EXIT_OK


def _writable_dir(path: str | Path, what: str) -> Path:
    """``path`` as a directory this process can create or write into, checked before any work
    starts (a file there or above it, or a directory that refuses a file, is a UsageError naming
    ``what``). The probe is an unnamed temporary file: nothing is left behind."""
    p = Path(path)
    nearest = next(a for a in (p, *p.parents) if a.exists())
    if not nearest.is_dir():
        raise UsageError(f"{what}: {nearest} is not a directory")
    try:
        tempfile.TemporaryFile(dir=nearest).close()
    except OSError as exc:
        raise UsageError(f"{what}: cannot write into {nearest} ({exc.strerror})") from None
    return p


def _writable_file(path: str, flag: str, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` as a file this process can write (its directory as :func:`_writable_dir`), with one
    of ``suffixes`` when given; checked before the work that makes it."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise UsageError(f"{flag} must end in {' or '.join(suffixes)}, got {path!r}")
    if p.is_dir():
        raise UsageError(f"{flag} {path} is a directory; name a file")
    _writable_dir(p.parent, f"{flag} {path}")
    return p


def _suite(name: str):
    from robustdrive.sim.routes import load_suite

    try:
        return load_suite(name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _route(suite, route_id: str):
    try:
        return suite.route(route_id.strip())
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _command_line(args: argparse.Namespace, flags: list[str]) -> str:
    """The command with every given flag spelled out (defaults included), for manifests and cards."""
    tokens = ["robustdrive", args.command]
    for flag in flags:
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is None or value is False:
            continue
        if isinstance(value, list):
            tokens += [flag, *map(str, value)]
        else:
            tokens += [flag] if value is True else [flag, str(value)]
    return shlex.join(tokens)


def _shard(text: str) -> tuple[int, int]:
    """An argparse type: ``K/N`` with 0 <= K < N."""
    try:
        k, n = (int(t) for t in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (e.g. 0/2), got {text!r}") from None
    if not 0 <= k < n:
        raise argparse.ArgumentTypeError(f"expected K/N with 0 <= K < N, got {text!r}")
    return k, n


def _add_attack_flags(s: argparse.ArgumentParser, required: bool) -> None:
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
            kind = _positive_int if param.type is int else param.type
            s.add_argument(flag, dest=name, type=kind, default=None, metavar=flag[2:].replace("-", "_").upper(), help=text)


def _add_executor_flags(s: argparse.ArgumentParser, ray_note: str = "") -> None:
    """--executor, --workers and --address: how a command's episodes or shards run in parallel (eval, attack, bench, collect)."""
    s.add_argument("--executor", default="process", help=f"serial, process (default) or ray{ray_note}")
    s.add_argument("--workers", type=_positive_int, default=None, help="parallel workers (default: CPU count)")
    s.add_argument("--address", default=None, help="Ray cluster address (with --executor ray), e.g. auto")


def _executor_args(args: argparse.Namespace) -> dict:
    """The keyword arguments of :func:`_add_executor_flags`' flags, as the library's runners take them."""
    return {"executor": args.executor, "workers": args.workers, "address": args.address}


def _add_run_flags(s: argparse.ArgumentParser) -> None:
    """The flags every closed-loop run (eval, attack) takes."""
    s.add_argument("--routes", help="comma-separated route ids or indices (default: all)")
    s.add_argument("--reps", type=_positive_int, default=1, help="repetitions per route (default 1)")
    s.add_argument("--seed", type=_non_negative_int, default=0, help="base seed (default 0)")
    _add_executor_flags(s)
    s.add_argument("--scoring", default="lb1", help="leaderboard arithmetic: lb1 (default), lb2 or lb21")
    s.add_argument("--shard", type=_shard, default=None, help="run every N-th episode from the K-th (K/N, 0-based); join with merge")
    s.add_argument("--lockstep", type=_positive_int, default=None,
                   help="episodes driven together in one batch (default: half the run's routes, at most 5); part of the run's identity")
    s.add_argument("--out", help="run directory (default runs/<model>-<attack>-<suite>-<hash>); rerunning resumes")
    s.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="robustdrive", description="Adversarial-robustness benchmarking of end-to-end driving policies.")
    p.add_argument("--version", action="version", version=f"robustdrive {__version__}")
    p.add_argument("--home", metavar="DIR", help="your own artifacts, looked up before the shipped ones: DIR/models "
                                                 "(checkpoints and cards), DIR/dots (stickers); default $ROBUSTDRIVE_HOME")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("suites", help="list the route suites and their statistics")
    s.add_argument("suite", nargs="?", help="one suite only")
    s.add_argument("--routes", action="store_true", help="also list every route")
    s.add_argument("--xml", metavar="DIR", help="write each suite as a CARLA route file DIR/<suite>.xml (route ids = "
                                                "the RouteScenario_<n> of simulation_results.json) instead of listing")
    s.set_defaults(fn=cmd_suites)

    s = sub.add_parser("zoo", help="list the models with their cards (params, training, clean DS)")
    s.add_argument("--markdown", metavar="FILE", help="also write the table as Markdown (e.g. models/README.md)")
    s.set_defaults(fn=cmd_zoo)

    s = sub.add_parser("eval", help="drive a suite closed-loop and print the DS/RC/IS table")
    s.add_argument("--model", required=True, help="zoo model name or a .safetensors path")
    s.add_argument("--suite", required=True)
    _add_run_flags(s)
    s.add_argument("--record", action="store_true", help="write the result into the model's zoo card (closed_loop)")
    s.set_defaults(fn=cmd_eval)

    s = sub.add_parser("attack", help="drive a suite with the camera attacked, and its clean baseline, and print both with ΔDS")
    _add_attack_flags(s, required=True)
    s.add_argument("--model", default="pcsg", help="zoo model name or a .safetensors path (default pcsg)")
    s.add_argument("--suite", default="smoke", help="route suite (default smoke)")
    s.add_argument("--no-clean", action="store_true",
                   help="do not drive the clean baseline (by default it is driven, or reused, in its run directory under runs/)")
    _add_run_flags(s)
    s.set_defaults(fn=cmd_attack)

    s = sub.add_parser("merge", help="join the run directories of a sharded run (--shard K/N)")
    s.add_argument("runs", nargs="+", help="run directories of one config")
    s.add_argument("--out", required=True, help="merged run directory")
    s.set_defaults(fn=cmd_merge)

    s = sub.add_parser("bench", help="run a named grid (paper, curve, attacks, ablation) and write its report")
    s.add_argument("--grid", required=True, help="paper, curve, attacks or ablation")
    s.add_argument("--reps", type=_positive_int, default=grids.REPS, help=f"repetitions per route (default {grids.REPS})")
    s.add_argument("--seed", type=_non_negative_int, default=0, help="base seed (default 0)")
    s.add_argument("--max-routes", type=_positive_int, default=None, help="only the first N routes of each suite")
    s.add_argument("--suite", default=None, help="run every cell on this suite instead of the grid's")
    s.add_argument("--models", default=None, help="comma-separated subset of the grid's models")
    s.add_argument("--attacks", default=None, help="comma-separated subset of the grid's attacks (names; clean for the clean cells)")
    s.add_argument("--tables", default=None, help="comma-separated subset of the grid's tables, e.g. T4 (with the cells it shares)")
    s.add_argument("--no-train", action="store_true", help="skip models without a checkpoint instead of training them")
    s.add_argument("--data", default="data/train", help="training data for missing checkpoints (default data/train)")
    _add_executor_flags(s)
    s.add_argument("--no-report", action="store_true", help="do not write <out>/report")
    s.add_argument("--status", action="store_true", help="print each cell's finished episodes in --out and exit (runs nothing)")
    s.add_argument("--out", default=None, help="grid directory (default runs/<grid>); rerunning resumes")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_bench)

    s = sub.add_parser("dots", help="fit the zoo's Dot stickers (robustdrive dots fit) or show their held-out objectives")
    dots = s.add_subparsers(dest="dots_command", required=True, parser_class=_Parser)
    f = dots.add_parser("fit", help="fit (and cache) the sticker of zoo models on collected training-town data")
    f.add_argument("--model", nargs="+", required=True)
    f.add_argument("--data", default="data/train", help="a collected data set (robustdrive collect --suite train)")
    f.add_argument("--out", default=None, help="sticker directory (default: $ROBUSTDRIVE_HOME/dots when set, else the shipped one)")
    f.add_argument("--frames", type=_positive_int, default=3000, help="frames read from --data (20%% of its routes held out)")
    f.add_argument("--fit", default="robustdrive", choices=("robustdrive", "authors"),
                   help="recipe: robustdrive (Adam on the waypoint objective, lr 1e-2, batch 32) or authors (the P-CSG "
                        "authors': plain gradient steps on the model's whole training loss, lr 0.008 halved every 5 "
                        "epochs, the gradient accumulated over an epoch, batch 8; saved as <model>-authors.json)")
    f.add_argument("--epochs", type=_positive_int, default=5)
    f.add_argument("--batch", type=_positive_int, default=None, help="default: the recipe's")
    f.add_argument("--lr", type=float, default=None, help="default: the recipe's")
    f.add_argument("--restarts", type=_positive_int, default=1, help="stickers fitted from random starts; the best is kept")
    f.add_argument("--seed", type=_non_negative_int, default=0)
    f.add_argument("--random", type=_non_negative_int, default=5, help="random-dot control stickers measured on the held-out frames")
    f.add_argument("--preset", default="pcsg", choices=("pcsg", "li2019"))
    f.add_argument("--n-dots", type=_positive_int, default=9)
    f.add_argument("--eot", action="store_true", help="fit with expectation over jitter, blur, opacity and brightness")
    f.add_argument("--optimize-beta", action="store_true")
    f.add_argument("--threads", type=_positive_int, default=1)
    f.add_argument("--refit", action="store_true", help="fit even where a sticker exists")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    f.set_defaults(fn=cmd_dots)
    sh = dots.add_parser("show", help="held-out objective of stickers: clean, initial grid, random dots, fitted")
    sh.add_argument("paths", nargs="*", help="sticker JSON files (default: the shipped ones)")
    sh.set_defaults(fn=cmd_dots)
    cm = dots.add_parser("compare", help="stickers measured on the same held-out frames: both objectives, against random dots")
    cm.add_argument("paths", nargs="+", help="sticker JSON files")
    cm.add_argument("--data", default="data/train", help="a collected data set (robustdrive collect --suite train)")
    cm.add_argument("--frames", type=_positive_int, default=1500, help="frames read from --data (20%% of its routes held out)")
    cm.add_argument("--seed", type=_non_negative_int, default=0)
    cm.add_argument("--random", type=_positive_int, default=5, help="random-dot control stickers")
    cm.set_defaults(fn=cmd_dots)

    s = sub.add_parser("report", help="write report.md, report.html, tables.tex and figures from run directories")
    s.add_argument("runs", nargs="+", help="run directories, or directories of runs (a bench grid)")
    s.add_argument("--out", default=None, help="report directory (default <first run>/report)")
    s.add_argument("--title", default=None, help="report title")
    s.add_argument("--no-frames", action="store_true", help="no example-frame figure (it loads a model and drives the simulator)")
    s.add_argument("--note", action="append", default=None, help="a line for the report's notes (e.g. the command that made the runs); repeatable")
    s.set_defaults(fn=cmd_report)

    s = sub.add_parser("leaderboard", help="robustness cards (one JSON per model, threat model and suite) and their ranked table")
    s.add_argument("inputs", nargs="+", help="run directories, directories of runs, robustness cards or directories of cards")
    s.add_argument("--cards", default=None, help="write the cards made from run directories into this directory")
    s.add_argument("--out", default=None, help="write the Markdown table here (default: print it)")
    s.set_defaults(fn=cmd_leaderboard)

    s = sub.add_parser("render", help="write a video of one episode (camera, BEV, map)")
    s.add_argument("--model", required=True)
    s.add_argument("--suite", required=True)
    s.add_argument("--route", required=True)
    s.add_argument("--seed", type=_non_negative_int, default=0)
    s.add_argument("--max-seconds", type=_positive_float, default=None, help="stop after this much driving (seconds > 0)")
    s.add_argument("--out", required=True, help="output .mp4 or .gif")
    s.add_argument("--quiet", action="store_true", help="no progress bar (while a Dot sticker is fitted)")
    _add_attack_flags(s, required=False)
    s.set_defaults(fn=cmd_render)

    s = sub.add_parser("collect", help="drive the expert (with recovery noise), or a learner it labels (DAgger), and write a training data set")
    s.add_argument("--suite", required=True, help="route suite, e.g. train")
    s.add_argument("--frames", type=_positive_int, required=True, help="total frames to keep (a rerun with more extends)")
    s.add_argument("--out", required=True, help="data directory; rerunning resumes")
    s.add_argument("--seed", type=_non_negative_int, default=0, help="base seed (default 0)")
    s.add_argument("--noise", type=float, default=0.2, help="steering-noise burst amplitude in [0, 1] (default 0.2; labels stay clean)")
    s.add_argument("--every", type=_positive_int, default=2, help="keep every n-th policy frame (default 2: 5 Hz)")
    s.add_argument("--shard-frames", type=_positive_int, default=None, help="most frames per (route, repetition) (default: whole episodes)")
    s.add_argument("--sensors", default=None, help="SensorConfig overrides as JSON, e.g. '{\"camera_width_px\": 128}'")
    s.add_argument("--driver", default=None, help="zoo model that drives while the expert labels its states (DAgger; no steering noise)")
    _add_executor_flags(s, ray_note=" (needs an --out every worker shares)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=cmd_collect)

    s = sub.add_parser("calibrate", help="choose InterFuser's density-map decode thresholds on its held-out validation routes")
    s.add_argument("--model", default="interfuser", help="zoo model with a density map (default interfuser)")
    s.add_argument("--frames", type=_positive_int, default=2000, help="validation frames used, evenly spaced (default 2000)")
    s.add_argument("--write", action="store_true", help="store the F1-best thresholds in the model's card")
    s.set_defaults(fn=cmd_calibrate)

    s = sub.add_parser("train", help="train a policy on a collected data set; writes <out>/<model>.safetensors and .json")
    s.add_argument("--model", required=True)
    s.add_argument("--data", required=True, nargs="+", help="data directory from robustdrive collect; more directories "
                   "(e.g. DAgger rounds from collect --driver) are aggregated with it")
    s.add_argument("--epochs", type=_positive_int, default=10, help="total epochs (default 10; a rerun continues)")
    s.add_argument("--batch", type=_positive_int, default=32, help="batch size (default 32)")
    s.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    s.add_argument("--out", default="models", help="output directory (default models/, the zoo)")
    s.add_argument("--seed", type=_non_negative_int, default=0, help="seed (default 0)")
    s.add_argument("--val-fraction", type=float, default=0.2, help="share of routes held out for validation (default 0.2)")
    s.add_argument("--augment", action="store_true", help="photometric camera augmentation")
    s.add_argument("--threads", type=_non_negative_int, default=0, help="torch threads (default 0: half the CPUs, at most 4)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run one command; its errors and Ctrl-C end in one line on stderr (no traceback)."""
    args = argparse.Namespace(command=None)
    try:
        args = build_parser().parse_args(argv)
        if args.home:
            os.environ[HOME_ENV] = str(Path(args.home).resolve())  # worker processes inherit it
        return args.fn(args)
    except UsageError as exc:
        print(f"robustdrive: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a path or the disk refused mid-run (removed, read-only, full)
        print(f"robustdrive: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        resume = "; rerun the same command to resume" if args.command in RESUMABLE else ""
        print(f"robustdrive: interrupted{resume}", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
