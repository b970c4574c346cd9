"""Which code made a result (the package version, the git commit, uncommitted changes) and on
which machine (the CPU, its vector and matrix units, the versions of the numeric libraries)."""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path

import langtable

REPO = Path(__file__).resolve().parents[1]


def code_version(paths: tuple[str, ...] = ()) -> dict:
    """{"langtable": version, "git_commit": sha or None, "git_dirty": bool or None}.

    git_dirty says whether tracked files under `paths` (all tracked files when empty) have
    uncommitted changes: then the commit alone does not pin the code. None outside a checkout.
    """
    out = {"langtable": langtable.__version__, "git_commit": None, "git_dirty": None}
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        if r.returncode == 0:
            out["git_commit"] = r.stdout.strip()
            r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", *paths],
                               cwd=REPO, capture_output=True, text=True, timeout=10)
            out["git_dirty"] = bool(r.stdout.strip()) if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out


# The CPU features that move our speed figures: vector width (AVX2, AVX-512) and the AMX
# matrix units (bfloat16 matmuls, model.vla.matmul_bf16).
ISA_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")
PACKAGES = ("jax", "jaxlib", "flax", "numpy", "pymunk", "opencv-python-headless", "opencv-python")


def parse_cpuinfo(text: str) -> dict:
    """/proc/cpuinfo text -> {"cpu": model name or None, "isa": [the ISA_FLAGS present]}."""
    model, flags = None, set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(value.split())
    return {"cpu": model, "isa": [f for f in ISA_FLAGS if f in flags]}


def machine(cpuinfo: str | Path = "/proc/cpuinfo") -> dict:
    """The machine a figure was measured on: {"cpu", "isa", "cpus" (usable logical CPUs, None
    if unknown), "python", "packages": {name: version or None}}. Where cpuinfo is missing or
    names no model (outside Linux; ARM Linux), "cpu" is platform.processor() or None; "isa" is
    empty without cpuinfo. Reads no package's code (versions come from its installed
    metadata), so it is cheap to call before JAX starts."""
    try:
        info = parse_cpuinfo(Path(cpuinfo).read_text())
    except OSError:
        info = {"cpu": None, "isa": []}
    info["cpu"] = info["cpu"] or platform.processor() or None
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    packages = {}
    for name in PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            packages[name] = None
    return {**info, "cpus": cpus, "python": platform.python_version(), "packages": packages}


def machine_line(m: dict) -> str:
    """machine() as one line for a benchmark's output."""
    isa = ", ".join(m["isa"]) or "none of " + "/".join(ISA_FLAGS)
    pkgs = " ".join(f"{k} {v}" for k, v in m["packages"].items() if v)
    return f"machine: {m['cpu'] or 'unknown CPU'}, {m['cpus'] or '?'} CPUs; {isa}; Python {m['python']}; {pkgs}"
