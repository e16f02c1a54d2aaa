"""What machine ran an episode: its CPU, the SIMD level torch dispatches to, torch's version and
threads.

A policy's float outputs differ at the 1e-7 level between SIMD levels (oneDNN, MKL and ATen pick
their kernels by the CPU's instruction set), and a closed-loop episode of thousands of frames
amplifies that into a different drive. Natively, episodes are reproducible on one kind of machine,
not across kinds, so every episode records the machine that drove it, and the numeric profile it
ran under (:mod:`robustdrive.numerics`: a portable profile pins the libraries' SIMD paths), and the
report shows both.
"""

from __future__ import annotations

import platform
from functools import cache
from pathlib import Path
from typing import Any

from robustdrive.numerics import active_profile


@cache
def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo; else what ``platform`` knows)."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine() or "unknown"


def host_info() -> dict[str, Any]:
    """This process's machine as stored with an episode: cpu, cpu_capability, torch, threads and
    the numeric profile."""
    import torch

    return {
        "cpu": cpu_name(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "numerics": active_profile(),
    }
