"""Data and training: ``robustdrive collect``, ``calibrate``, ``train`` and ``dagger``."""

from __future__ import annotations

import argparse
import json
import sys

from robustdrive.cli.common import (
    EXIT_FAILED_EPISODES,
    EXIT_OK,
    UsageError,
    add_executor_flags,
    command_line,
    executor_args,
    exit_status,
    model_named,
    non_negative_int,
    positive_int,
    positive_ints,
    writable_dir,
)
from robustdrive.pipelines.dagger import ZOO_ROUNDS


def cmd_collect(args: argparse.Namespace) -> int:
    from robustdrive.training.collect import CollectConfig, CollectLockedError, collect

    try:
        sensors = json.loads(args.sensors) if args.sensors else {}
    except ValueError as exc:
        raise UsageError(f"--sensors must be a JSON object of SensorConfig fields, got {args.sensors!r} ({exc})") from None
    if not isinstance(sensors, dict):
        raise UsageError(f"--sensors must be a JSON object of SensorConfig fields, got {args.sensors!r}")
    writable_dir(args.out, f"--out {args.out}")
    command = command_line(args, ["--suite", "--frames", "--out", "--seed", "--noise", "--every", "--shard-frames", "--sensors",
                                   "--driver", "--executor", "--workers", "--address"])
    try:
        cfg = CollectConfig(suite=args.suite, frames=args.frames, seed=args.seed, noise=args.noise, every=args.every,
                            shard_frames=args.shard_frames, sensors=sensors, driver=args.driver)
        res = collect(cfg, args.out, **executor_args(args),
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
    if "standing_share" in st:
        from robustdrive.training.collect import STANDING_MPS

        print(f"the driver stood (< {STANDING_MPS} m/s) in {100 * st['standing_share']:.0f} % of the frames; mean speed {st['mean_speed_mps']:.2f} m/s")
    return exit_status(res.failed)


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
    from robustdrive.training.trainer import TrainConfig, train

    model_named(args.model, paths=False)
    writable_dir(args.out, f"--out {args.out}")
    command = command_line(args, ["--model", "--data", "--epochs", "--batch", "--lr", "--out", "--seed", "--val-fraction",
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


def cmd_dagger(args: argparse.Namespace) -> int:
    from robustdrive.pipelines.dagger import DaggerConfig, publish, run_dagger

    model_named(args.model, paths=False)
    writable_dir(args.out, f"--out {args.out}")
    if args.publish is not None:
        writable_dir(args.publish, f"--publish {args.publish}")
    try:
        cfg = DaggerConfig(model=args.model, data=args.data, out=args.out, rounds=tuple(args.rounds), suite=args.suite,
                           epochs=args.epochs, batch=args.batch, lr=args.lr, seed=args.seed, threads=args.threads)
        res = run_dagger(cfg, **executor_args(args), progress=not args.quiet)
    except (ValueError, FileNotFoundError) as exc:
        raise UsageError(str(exc)) from None
    print(f"{args.model} after {len(res.rounds)} DAgger round(s) it drove: {res.weights} (card beside it); "
          f"drive it with --model {res.weights}")
    if args.publish is not None:
        publish(res, args.publish)
        print(f"published into {args.publish}: models/{args.model}.* and dagger/{args.model}/ (each round's driver card and manifest); "
              f"drive it with robustdrive --home {args.publish} ...")
    return EXIT_OK


def add_commands(sub: argparse._SubParsersAction) -> None:
    """The data and training commands."""
    s = sub.add_parser("collect", help="drive the expert (with recovery noise), or a learner it labels (DAgger), and write a training data set")
    s.add_argument("--suite", required=True, help="route suite, e.g. train")
    s.add_argument("--frames", type=positive_int, required=True, help="total frames to keep (a rerun with more extends)")
    s.add_argument("--out", required=True, help="data directory; rerunning resumes")
    s.add_argument("--seed", type=non_negative_int, default=0, help="base seed (default 0)")
    s.add_argument("--noise", type=float, default=0.2, help="steering-noise burst amplitude in [0, 1] (default 0.2; labels stay clean)")
    s.add_argument("--every", type=positive_int, default=2, help="keep every n-th policy frame (default 2: 5 Hz)")
    s.add_argument("--shard-frames", type=positive_int, default=None, help="most frames per (route, repetition) (default: whole episodes)")
    s.add_argument("--sensors", default=None, help="SensorConfig overrides as JSON, e.g. '{\"camera_width_px\": 128}'")
    s.add_argument("--driver", default=None, help="zoo model that drives while the expert labels its states (DAgger; no steering noise)")
    add_executor_flags(s, ray_note=" (needs an --out every worker shares)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=cmd_collect)

    s = sub.add_parser("calibrate", help="choose InterFuser's density-map decode thresholds on its held-out validation routes")
    s.add_argument("--model", default="interfuser", help="zoo model with a density map (default interfuser)")
    s.add_argument("--frames", type=positive_int, default=2000, help="validation frames used, evenly spaced (default 2000)")
    s.add_argument("--write", action="store_true", help="store the F1-best thresholds in the model's card")
    s.set_defaults(fn=cmd_calibrate)

    s = sub.add_parser("train", help="train a policy on a collected data set; writes <out>/<model>.safetensors and .json")
    s.add_argument("--model", required=True)
    s.add_argument("--data", required=True, nargs="+", help="data directory from robustdrive collect; more directories "
                   "(e.g. DAgger rounds from collect --driver) are aggregated with it")
    s.add_argument("--epochs", type=positive_int, default=10, help="total epochs (default 10; a rerun continues)")
    s.add_argument("--batch", type=positive_int, default=32, help="batch size (default 32)")
    s.add_argument("--lr", type=float, default=1e-3, help="AdamW learning rate (default 1e-3)")
    s.add_argument("--out", default="models", help="output directory (default models/, the zoo)")
    s.add_argument("--seed", type=non_negative_int, default=0, help="seed (default 0)")
    s.add_argument("--val-fraction", type=float, default=0.2, help="share of routes held out for validation (default 0.2)")
    s.add_argument("--augment", action="store_true", help="photometric camera augmentation")
    s.add_argument("--threads", type=non_negative_int, default=0, help="torch threads (default 0: half the CPUs, at most 4)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=cmd_train)
    s = sub.add_parser("dagger", help="train a model on DAgger rounds it drives itself, the expert labelling: round 0 on "
                                      "--data, then one retraining per round; rerunning resumes")
    s.add_argument("--model", required=True)
    s.add_argument("--data", default="data/train", help="round 0: the expert's drives (robustdrive collect --suite train)")
    s.add_argument("--out", required=True, help="rounds' data (round<k>/) and checkpoints (r<k>/); rerunning resumes")
    s.add_argument("--rounds", type=positive_ints, default=ZOO_ROUNDS,
                   help=f"frames per DAgger round, comma-separated (default {','.join(map(str, ZOO_ROUNDS))}: the zoo's two rounds)")
    s.add_argument("--suite", default="train", help="where the learner drives (default train)")
    s.add_argument("--epochs", type=positive_int, default=None,
                   help="epochs of every training, each from scratch (default: the model's shipped card's, e.g. 6 for pcsg, 4 for transfuser_plus)")
    s.add_argument("--batch", type=positive_int, default=32)
    s.add_argument("--lr", type=float, default=1e-3)
    s.add_argument("--seed", type=non_negative_int, default=0, help="training seed; round k collects with seed k")
    s.add_argument("--threads", type=positive_int, default=1, help="torch threads of the trainings (default 1)")
    s.add_argument("--publish", default=None, metavar="ZOO",
                   help="when finished, copy the model into ZOO/models and each round's driver card and data manifest into "
                        "ZOO/dagger/<model>/ (a zoo for robustdrive --home ZOO; the round data stays in --out)")
    add_executor_flags(s, ray_note=" (needs an --out every worker shares)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_dagger)
