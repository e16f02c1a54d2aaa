"""Subprocess for the SIGKILL test: run slow dummy episodes into a store (argv: run_dir sleep_s)."""

from __future__ import annotations

import sys

from _dummy import make_specs, run_ok

from robustdrive.bench import ResultStore, run_specs
from robustdrive.parallel import Each, SerialExecutor

ROUTES = [f"r{i}" for i in range(10)]
REPS = 3
HEADER = {"suite": "smoke", "model": "dummy", "reps": REPS}


def specs(sleep_s: float):
    return make_specs(ROUTES, REPS, params={"sleep_s": sleep_s})


if __name__ == "__main__":
    run_dir, sleep_s = sys.argv[1], float(sys.argv[2])
    with ResultStore(run_dir, HEADER) as store:
        run_specs(specs(sleep_s), Each(run_ok), store, SerialExecutor(), progress=False)
