"""`langtable bench-sim`: simulator throughput and memory, side by side with gym-pusht.

    langtable bench-sim                      # ~1 minute (+ a one-off venv for gym-pusht)
    langtable bench-sim --peer-python PATH   # a Python that has gym-pusht installed

Prints, in one run on one core: env steps/s with pixel observations (8 blocks, 96 x 128), the
physics-only and render-only rates, memory per env, and gym-pusht's steps/s with its 96 x 96
pixel observations, both under random actions (`action_space.sample()`, resets included). The
two envs alternate for --rounds rounds so that load from other processes hits both alike; the
ratio is of the medians. gym-pusht pins pymunk < 7 and opencv-python < 5, so it runs in a
virtual environment of its own (created under runs/peer-venv on first use) as a subprocess.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import tracemalloc
import venv
from pathlib import Path

import numpy as np

from langtable import provenance

PEER_PACKAGE = "gym-pusht"
PEER_SCRIPT = r"""
import json, os, sys, time
import numpy as np
seconds, seed, n_mem, cpu = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
try:
    import cv2; cv2.setNumThreads(1)
except ImportError:
    pass
import gymnasium as gym
import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

env = gym.make("gym_pusht/PushT-v0", obs_type="pixels", render_mode="rgb_array")
env.action_space.seed(seed)
obs, _ = env.reset(seed=seed)
assert obs.shape == (96, 96, 3), obs.shape
for _ in range(20):  # warm up
    env.step(env.action_space.sample())
n, t0 = 0, time.perf_counter()
while time.perf_counter() - t0 < seconds:
    for _ in range(50):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    n += 50
rate = n / (time.perf_counter() - t0)
mem = None
if n_mem:
    before = rss()
    envs = [gym.make("gym_pusht/PushT-v0", obs_type="pixels", render_mode="rgb_array") for _ in range(n_mem)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    mem = (rss() - before) / n_mem
print(json.dumps({"steps_per_s": rate, "rss_per_env": mem}))
"""


def _rss() -> int:
    """Resident set size of this process in bytes (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _imports_peer(python: Path) -> bool:
    """Whether `python` runs and imports gym_pusht."""
    try:
        return subprocess.run([str(python), "-c", "import gym_pusht"], capture_output=True).returncode == 0
    except OSError:  # missing, or not executable
        return False


def check_peer(python: Path) -> Path:
    """--peer-python, checked: ValueError unless it runs and imports gym-pusht."""
    if not _imports_peer(python):
        raise ValueError(f"--peer-python {str(python)!r} does not run, or cannot import gym_pusht: give a "
                         f"Python with {PEER_PACKAGE} installed, or leave it out (bench-sim makes one)")
    return python


PEER_MARK = ".langtable-peer-venv"  # in a venv ensure_peer made: the one kind it may clear


def ensure_peer(venv_dir: Path) -> Path:
    """A Python with gym-pusht: `venv_dir`'s, created and installed on first use. Only a missing
    or empty folder, or one this function made before (its PEER_MARK), is (re)made: gym-pusht
    pins pymunk < 7, and a venv made afresh clears what the folder held (another folder named
    by mistake, the project's own venv), so any other folder is refused (ValueError)."""
    python = venv_dir / "bin" / "python"
    if not _imports_peer(python):
        if venv_dir.exists() and (not venv_dir.is_dir() or (any(venv_dir.iterdir())
                                                             and not (venv_dir / PEER_MARK).exists())):
            raise ValueError(f"--peer-venv {str(venv_dir)!r} exists and has no gym-pusht, and it was not made "
                             "by bench-sim: name a new folder (it is created), or give --peer-python")
        print(f"creating {venv_dir} with {PEER_PACKAGE} (one-off, a few minutes) ...", flush=True)
        venv.create(venv_dir, with_pip=True, clear=True)
        (venv_dir / PEER_MARK).write_text("made by langtable bench-sim for gym-pusht; it may clear this folder\n")
        subprocess.run([str(python), "-m", "pip", "install", "-q", PEER_PACKAGE], check=True)
    return python


def peer_round(python: Path, seconds: float, seed: int, n_mem: int, cpu: int) -> dict:
    out = subprocess.run([str(python), "-c", PEER_SCRIPT, str(seconds), str(seed), str(n_mem), str(cpu)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"gym-pusht benchmark failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def ours_round(seconds: float, seed: int, blocks: str) -> float:
    """Env steps/s: gym.make'd env, pixel observations, random actions, resets included."""
    import gymnasium as gym

    import langtable

    env = gym.make(langtable.ENV_ID, task="block2block", blocks=blocks)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in range(20):
        env.step(env.action_space.sample())
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(50):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        n += 50
    return n / (time.perf_counter() - t0)


def physics_rate(seconds: float, seed: int, blocks: str) -> float:
    """Control steps/s of the pymunk scene alone (random targets, no rendering)."""
    from langtable import board, codec
    from langtable.env import LanguageTableEnv

    env = LanguageTableEnv(task="block2block", blocks=blocks)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    deltas = rng.uniform(-codec.ACTION_MAX, codec.ACTION_MAX, (1000, 2))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        scene = env._scene
        for d in deltas[:50]:
            fallen = scene.step(board.clip(scene.target + d))
            if fallen:
                scene = scene.without(fallen)
        env._scene = scene
        deltas = np.roll(deltas, 50, axis=0)
        n += 50
    return n / (time.perf_counter() - t0)


def render_rate(seconds: float, seed: int, blocks: str, size: tuple[int, int]) -> float:
    """Frames/s of the renderer alone for one scene at `size` (H, W)."""
    from langtable import render
    from langtable.env import LanguageTableEnv

    env = LanguageTableEnv(task="block2block", blocks=blocks)
    env.reset(seed=seed)
    s, r = env._scene, render.Renderer(size)
    names, poses, eff = s.names, s.poses(), s.effector
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            r.draw(names, poses, eff)
        n += 100
    return n / (time.perf_counter() - t0)


def memory_per_env(k: int, blocks: str) -> tuple[float, float]:
    """(RSS bytes, Python-heap bytes) per env over creating and resetting k envs."""
    from langtable.env import LanguageTableEnv

    LanguageTableEnv(blocks=blocks).reset(seed=0)  # import and cache everything first
    before = _rss()
    envs = [LanguageTableEnv(blocks=blocks) for _ in range(k)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    rss = (_rss() - before) / k
    del envs
    tracemalloc.start()
    envs = [LanguageTableEnv(blocks=blocks) for _ in range(k)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    heap = tracemalloc.get_traced_memory()[0] / k
    tracemalloc.stop()
    return rss, heap


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable bench-sim", description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=4.0, help="seconds per measurement (default 4)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds of ours vs gym-pusht (default 3)")
    p.add_argument("--blocks", default="block8", help="block mode of our scene (default block8)")
    p.add_argument("--envs", type=int, default=16, help="envs created for the memory figure (default 16)")
    p.add_argument("--peer-python", type=Path, default=None, help="a Python with gym-pusht installed")
    p.add_argument("--peer-venv", type=Path, default=Path("runs/peer-venv"),
                   help="where to create gym-pusht's venv when --peer-python is not given")
    p.add_argument("--no-peer", action="store_true", help="skip gym-pusht")
    p.add_argument("--cpu", type=int, default=-1,
                   help="pin both benchmarks to this CPU (default -1: not pinned; both are single-threaded)")
    args = p.parse_args(argv)
    if args.seconds <= 0 or args.rounds < 1 or args.envs < 1:
        p.error("--seconds must be > 0, --rounds and --envs >= 1")

    machine = provenance.machine()  # before pinning: the machine, not the one CPU left to us
    cpu = args.cpu
    if cpu >= 0:
        os.sched_setaffinity(0, {cpu})
    import cv2

    cv2.setNumThreads(1)
    print(provenance.machine_line(machine))  # first, also above a one-off peer venv's creation
    peer = None
    if not args.no_peer:
        try:
            peer = check_peer(args.peer_python) if args.peer_python else ensure_peer(args.peer_venv)
        except ValueError as e:
            p.error(str(e))

    pin = f"pinned to CPU {cpu}" if cpu >= 0 else "not pinned"
    print(f"langtable bench-sim: random actions, {args.rounds} alternating rounds of {args.seconds:g} s, {pin}")
    ours, theirs, peer_mem = [], [], None
    for r in range(args.rounds):
        ours.append(ours_round(args.seconds, seed=r, blocks=args.blocks))
        line = f"  round {r + 1}: ours {ours[-1]:8.0f} steps/s"
        if peer is not None:
            res = peer_round(peer, args.seconds, seed=r, n_mem=8 if r == 0 else 0, cpu=cpu)
            theirs.append(res["steps_per_s"])
            peer_mem = res["rss_per_env"] if r == 0 else peer_mem
            line += f"   gym-pusht {theirs[-1]:8.0f} steps/s"
        print(line, flush=True)

    from langtable import physics, render

    phys = physics_rate(args.seconds, 0, args.blocks)
    h, w = render.DEFAULT_SIZE
    fps = render_rate(args.seconds / 2, 0, args.blocks, (h, w))
    fps_big = render_rate(args.seconds / 2, 0, args.blocks, render.MAX_SIZE)
    rss, heap = memory_per_env(args.envs, args.blocks)

    med = statistics.median(ours)
    print()
    print(f"ours      env steps/s, {args.blocks}, {h}x{w} rgb obs : {med:9.0f}  (median; rounds "
          + ", ".join(f"{v:.0f}" for v in ours) + ")")
    if theirs:
        med_t = statistics.median(theirs)
        print(f"gym-pusht env steps/s, one T, 96x96 rgb obs  : {med_t:9.0f}  (median; rounds "
              + ", ".join(f"{v:.0f}" for v in theirs) + ")")
        print(f"ratio ours / gym-pusht                      : {med / med_t:9.1f}x  (goal >= 4x)")
    print(f"physics only: control steps/s ({physics.SUBSTEPS} substeps) : {phys:9.0f}  "
          f"({phys * physics.SUBSTEPS:.0f} pymunk steps/s)")
    print(f"render only: frames/s at {h}x{w}               : {fps:9.0f}")
    print(f"render only: frames/s at {render.MAX_SIZE[0]}x{render.MAX_SIZE[1]}              : {fps_big:9.0f}")
    print(f"memory per env ({args.envs} envs)                 : {rss / 2**20:9.2f} MiB RSS, "
          f"{heap / 2**20:.2f} MiB Python heap (tracemalloc)")
    if peer_mem is not None:
        print(f"gym-pusht memory per env (8 envs)          : {peer_mem / 2**20:9.2f} MiB RSS")
    return 0


if __name__ == "__main__":
    sys.exit(main())
