"""`langtable bench-oracle`: the scripted oracle's success per task family, in parallel.

    langtable bench-oracle --episodes 200 --blocks block8 --workers 2

Episode i of family f uses env seed i (so runs are comparable); prints a markdown table with
success rate, a Wilson 95% interval and the median episode length (steps), and the env
steps/s with the oracle in the loop.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from eval.metrics import wilson
from eval.run import families_from
from langtable import codec, provenance
from langtable.env import MAX_STEPS, EnvConfig


def run_episodes(family: str, blocks: str, seeds: list[int], max_steps: int) -> list[tuple[bool, int]]:
    """Roll the oracle out on env seeds; returns (success, steps) per episode."""
    import gymnasium as gym

    import langtable
    from langtable.oracle import Oracle

    env = gym.make(langtable.ENV_ID, task=family, blocks=blocks, max_steps=max_steps)
    oracle = Oracle()
    out = []
    for seed in seeds:
        env.reset(seed=seed)
        info, steps, done = {"success": False}, 0, False
        while not done and steps < max_steps:
            action = codec.from_bins(oracle.act(env.unwrapped.get_state()))
            _, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        out.append((bool(info["success"]), steps))
    env.close()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="langtable bench-oracle", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=200, help="episodes per family")
    ap.add_argument("--blocks", default="block8")
    ap.add_argument("--tasks", default="all", help="comma-separated families or 'all'")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    try:
        families = families_from(args.tasks)
    except ValueError as e:
        ap.error(str(e))
    if args.episodes < 1:
        ap.error("--episodes must be at least 1")
    if args.workers < 1:
        ap.error("--workers must be at least 1")
    if args.max_steps < 1:  # before the pool, whose workers would raise it inside a traceback
        ap.error(f"--max-steps must be at least 1, got {args.max_steps}")
    try:  # the env settings too (a block mode, a family one block cannot pose), for the same reason
        EnvConfig(blocks=args.blocks, max_steps=args.max_steps).require_families(families)
    except ValueError as e:
        ap.error(str(e))

    print(provenance.machine_line(provenance.machine()))
    chunk = max(1, math.ceil(args.episodes / (4 * args.workers)))
    jobs = [(f, list(range(s, min(s + chunk, args.episodes)))) for f in families for s in range(0, args.episodes, chunk)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        futures = [(f, pool.submit(run_episodes, f, args.blocks, seeds, args.max_steps)) for f, seeds in jobs]
        results: dict[str, list[tuple[bool, int]]] = {f: [] for f in families}
        for f, fut in futures:
            results[f] += fut.result()
    elapsed = time.perf_counter() - t0

    print(f"oracle, {args.blocks}, {args.episodes} episodes per family, at most {args.max_steps} steps\n")
    print("| family | success | 95% CI (Wilson) | median steps |")
    print("|---|---|---|---|")
    total_steps = 0
    for f in families:
        ok = [s for s, _ in results[f]]
        steps = [n for _, n in results[f]]
        total_steps += sum(steps)
        lo, hi = wilson(sum(ok), len(ok))
        print(f"| {f} | {100 * np.mean(ok):.1f}% ({sum(ok)}/{len(ok)}) | {100 * lo:.1f}-{100 * hi:.1f}% | {np.median(steps):.0f} |")
    all_ok = [s for f in families for s, _ in results[f]]
    print(f"| **mean** | {100 * np.mean(all_ok):.1f}% | | |")
    print(f"\n{total_steps} env steps in {elapsed:.1f} s with {args.workers} worker(s): {total_steps / elapsed:.0f} steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
