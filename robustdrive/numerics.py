"""Numeric profiles: which SIMD code paths the libraries under an episode may take.

A policy's float32 outputs differ at ~1e-7 between the kernels ATen, oneDNN and MKL pick for a
CPU (MKL even picks other paths on AMD than on Intel at the same instruction set), numpy and
glibc's libm dispatch their float64 loops by CPU too, and a closed-loop episode amplifies any of
that into another drive. A *profile* pins every one of these libraries to one instruction-set
level through the environment variables each reads when it loads, so an episode driven under the
profile is the same on every x86-64 CPU that has that level (with the same library versions):

``native``
    nothing pinned: each library takes this CPU's best path (fastest; reproducible on one kind
    of machine only).
``avx2``
    the AVX2 + FMA paths, the same on every x86-64 CPU that has them (Intel Haswell and later,
    AMD Zen and later).
``baseline``
    SSE4.2-level paths (x86-64-v2, what numpy's wheels require), the same on every x86-64 CPU.

The variables act only when set before the libraries load, so a process picks its profile when
it starts: ``robustdrive eval|attack|bench|collect ... --portable [avx2|baseline]`` re-executes
itself under the profile's environment (process-executor workers inherit it, Ray workers get it
in their runtime environment); from Python, start the interpreter with :func:`profile_env`'s
environment.
:func:`active_profile` says which profile the current process runs under.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence

PROFILES = ("native", "avx2", "baseline")
PORTABLE = ("avx2", "baseline")  # the profiles that pin something
MARKER = "ROBUSTDRIVE_NUMERICS"  # names the profile a process was started under

# glibc's libm has FMA/AVX2 variants of exp, log, pow, sin, cos, ...: hwcaps masks the features
# its dispatch may see. The AVX-512 names cover every AVX-512 subset glibc dispatches on.
_AVX512 = ("AVX512F", "AVX512CD", "AVX512DQ", "AVX512BW", "AVX512VL", "AVX512ER", "AVX512PF")
_HWCAPS_MASKED = {"avx2": _AVX512, "baseline": ("AVX", "AVX2", "FMA", "FMA4", "F16C", *_AVX512)}
_PINNED = {
    "avx2": {
        "ATEN_CPU_CAPABILITY": "avx2",  # ATen's vectorised kernels
        "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN's convolutions (and DNNL_, its older name)
        "DNNL_MAX_CPU_ISA": "AVX2",
        "MKL_CBWR": "AVX2",  # MKL's conditional numerical reproducibility: one code path for linear layers
        "OPENBLAS_CORETYPE": "HASWELL",  # numpy's OpenBLAS kernels
    },
    "baseline": {
        "ATEN_CPU_CAPABILITY": "default",
        "ONEDNN_MAX_CPU_ISA": "SSE41",  # oneDNN's lowest level
        "DNNL_MAX_CPU_ISA": "SSE41",
        "MKL_CBWR": "COMPATIBLE",
        "OPENBLAS_CORETYPE": "NEHALEM",
    },
}
_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _check(profile: str) -> str:
    if profile not in PROFILES:
        raise ValueError(f"unknown numeric profile {profile!r}; valid: {', '.join(PROFILES)}")
    return profile


def _numpy_disabled(profile: str) -> str:
    """numpy's dispatch targets above the profile's level, as NPY_DISABLE_CPU_FEATURES lists them
    (read from the installed numpy: the names differ between numpy versions)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__

    if profile == "baseline":
        return " ".join(__cpu_dispatch__)
    return " ".join(f for f in __cpu_dispatch__ if f.startswith("AVX512") or f == "X86_V4")


def _hwcaps(profile: str, current: str | None) -> str:
    """GLIBC_TUNABLES with the profile's hwcaps masks added to what is already set."""
    masks = ",".join(f"-{f}" for f in _HWCAPS_MASKED[profile])
    tunables = [t for t in (current or "").split(":") if t]
    for i, t in enumerate(tunables):
        if t.startswith("glibc.cpu.hwcaps="):
            tunables[i] = f"{t},{masks}"
            break
    else:
        tunables.append(f"glibc.cpu.hwcaps={masks}")
    return ":".join(tunables)


def profile_vars(profile: str, environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment variables that put a process under ``profile`` (empty for ``native``),
    given the environment it would otherwise start with (default: this process's)."""
    if _check(profile) == "native":
        return {}
    environ = os.environ if environ is None else environ
    return {**_PINNED[profile], **_THREADS, "NPY_DISABLE_CPU_FEATURES": _numpy_disabled(profile),
            "GLIBC_TUNABLES": _hwcaps(profile, environ.get("GLIBC_TUNABLES")), MARKER: profile}


def profile_env(profile: str, environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """A whole environment for a process under ``profile``: ``environ`` (default this process's)
    with the profile's variables set."""
    environ = dict(os.environ if environ is None else environ)
    if environ.get(MARKER):  # start from the environment before an earlier profile was applied
        environ.pop(MARKER)
    return {**environ, **profile_vars(profile, environ)}


def active_profile() -> str:
    """The profile this process runs under: the one it was started with (``MARKER``), provided its
    pinned variables still hold; else ``native``. Raises if torch loaded with another SIMD level
    than the profile pins (its variables were set after torch had loaded)."""
    name = os.environ.get(MARKER, "native")
    if name not in PORTABLE or any(os.environ.get(k) != v for k, v in _PINNED[name].items()):
        return "native"
    torch = sys.modules.get("torch")
    if torch is not None:
        want = "DEFAULT" if name == "baseline" else "AVX2"
        got = torch.backends.cpu.get_cpu_capability()
        if got != want:
            raise RuntimeError(f"this process runs numeric profile {name!r} but torch dispatches to {got}, not {want}: "
                               f"the profile's variables were set after torch loaded; start the process under "
                               f"robustdrive.numerics.profile_env({name!r}) or with `robustdrive <command> --portable {name}`")
    return name


def reexec(profile: str, argv: Sequence[str]) -> None:
    """Replace this process by ``python -m robustdrive.cli <argv>`` under ``profile`` (never returns)."""
    env = profile_env(profile)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, "-m", "robustdrive.cli", *argv], env)
