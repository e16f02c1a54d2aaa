"""Data pipeline speed: collection frames/s on a suite, size on disk per 10k frames, dataset RAM per
frame, and trainer samples/s (per model, one epoch on the collected frames). Prints one JSON object.

    python benchmarks/bench_training.py [--suite train] [--frames 1000] [--workers 2] [--models latefusion]
                                        [--epochs 1] [--out DIR]

Rerunning with the same --out reuses the collected data (collection resumes), so the second run
times the trainer only. On a shared machine the load (printed) moves the figures a lot.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from robustdrive.training.collect import CollectConfig, collect
from robustdrive.training.dataset import DrivingDataset, frame_nbytes
from robustdrive.training.trainer import TrainConfig, train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="train")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--models", default="latefusion", help="comma-separated registry names ('' to skip training)")
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--out", default=None, help="data directory (default: a temporary one)")
    args = ap.parse_args()
    root = Path(args.out or tempfile.mkdtemp(prefix="rd-bench-"))
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    col = collect(CollectConfig(suite=args.suite, frames=args.frames, every=args.every), root / "data",
                  executor="process" if args.workers > 1 else "serial", workers=args.workers, progress=False)
    collect_s = time.perf_counter() - t0
    st = col.manifest["stats"]
    ds = DrivingDataset(root / "data", "all")
    report = {
        "load_avg_1min": load, "cpus": os.cpu_count(), "suite": args.suite, "frames": col.frames, "workers": args.workers,
        "shards": len(col.manifest["shards"]), "collected_frames": col.collected_frames, "collect_wall_s": round(collect_s, 1),
        "collect_frames_per_s": round(col.frames_per_s, 1), "disk_mib_per_10k_frames": round(st["bytes_per_10k_frames"] / 2**20, 1),
        "ram_mib_per_10k_frames": round(frame_nbytes(ds.sensors) * 10_000 / 2**20, 1), "train": {},
    }
    for name in filter(None, args.models.split(",")):
        res = train(TrainConfig(model=name, data=str(root / "data"), epochs=args.epochs, batch=args.batch, out=str(root / "models"),
                                val_fraction=0.2, threads=args.threads), progress=False)
        report["train"][name] = {"samples_per_s": res.samples_per_s, "threads": res.card["training"]["threads"],
                                 "train_frames": res.card["data"]["train_frames"], "val": res.card["validation"]}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
