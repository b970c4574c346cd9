"""`langtable bench-data --data DIR`: examples/s the co-training loader delivers.

Prints, measured in the same run on the same shards:
- the loader's steady-state examples/s (batches from a decoded pool, the next group decoding in
  a background thread), and its cold start (first batch: manifest, checksum, first decode);
- the reference: a naive loader that decodes both frames of every example on demand (what a
  per-frame video/image dataset does without a pool), and the ratio;
- the frame decode rate (frames/s, one core), which bounds the pool's refill rate;
- the ratio to the training step's consumption (--train-rate, examples/s; ~1,000 for the small
  model per issue 4), the goal being >= 10x.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from data import prompts, store
from data.loader import CotrainLoader
from langtable import provenance

DEFAULT_WEIGHTS = prompts.DEFAULT_WEIGHTS  # the training default mixture


def bench_loader(root: str, batch_size: int, seconds: float, **kw) -> dict:
    t0 = time.perf_counter()
    loader = CotrainLoader(root, DEFAULT_WEIGHTS, batch_size=batch_size, seed=0, **kw)
    next(loader)
    cold = time.perf_counter() - t0
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        n += len(next(loader)["prompt"])
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0  # cpu: all threads (prefetch too)
    pool, spare = loader._pool, list(loader._spare)  # the largest decoded group held
    loader.close()
    return {"examples_per_s": n / dt, "cpu_us_per_example": cpu / n * 1e6, "cold_start_s": cold, "examples": n,
            "pool_mb": max([pool.frames.nbytes if pool is not None else 0] + [b.nbytes for b in spare]) / 1e6}


def bench_naive(root: str, batch_size: int, seconds: float) -> dict:
    """Per example: pick an episode and step, decode its two frames, build the action example."""
    manifest = store.load_manifest(root)
    k = sorted(int(k) for k in manifest["shards"])[0]
    shard = store.read_shard(root, k, manifest["shards"][str(k)], manifest)
    off = shard.arrays["ep_offsets"]
    rng = np.random.default_rng(0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        frames = np.empty((batch_size, 2, *manifest["args"]["obs_size"], 3), np.uint8)
        texts = []
        for b in range(batch_size):
            e = int(rng.integers(len(off) - 1))
            f = int(rng.integers(off[e], off[e + 1] - 1))
            shard.decode(np.array([max(f - 1, off[e]), f]), out=frames[b])
            texts.append(prompts.action_prompt(shard.episodes_meta[e]["instruction"]))
        n += batch_size
    return {"examples_per_s": n / (time.perf_counter() - t0)}


def bench_decode(root: str, frames: int = 3000) -> dict:
    manifest = store.load_manifest(root)
    k = sorted(int(k) for k in manifest["shards"])[0]
    shard = store.read_shard(root, k, manifest["shards"][str(k)], manifest)
    n_all = len(shard.arrays["frame_offsets"]) - 1
    idx = np.arange(min(frames, n_all))
    out = np.ones((len(idx), *shard.meta["frame_shape"]), np.uint8)  # touched: no page faults timed
    dt = float("inf")
    for _ in range(3):  # best of 3: the machine is shared
        t0 = time.perf_counter()
        shard.decode(idx, out=out)
        dt = min(dt, time.perf_counter() - t0)
    return {"frames_per_s": len(idx) / dt, "bytes_per_frame": shard.arrays["frames_z"].size / n_all}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable bench-data", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset directory (langtable generate)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seconds", type=float, default=5.0, help="measuring time per figure")
    p.add_argument("--pool-shards", type=int, default=8)
    p.add_argument("--reuse", type=float, default=4.0, help="examples drawn per decoded frame")
    p.add_argument("--train-rate", type=float, default=1000.0, help="examples/s the training step consumes")
    a = p.parse_args(argv)
    for flag, ok in (("--seconds", a.seconds > 0), ("--batch-size", a.batch_size >= 1), ("--reuse", a.reuse > 0),
                     ("--pool-shards", a.pool_shards >= 1), ("--train-rate", a.train_rate > 0)):
        if not ok:
            p.error(f"{flag} must be positive, got {getattr(a, flag[2:].replace('-', '_'))}")
    try:
        dec = bench_decode(a.data)
        naive = bench_naive(a.data, a.batch_size, min(a.seconds, 3.0))
        fast = bench_loader(a.data, a.batch_size, a.seconds, pool_shards=a.pool_shards, reuse=a.reuse)
    except (ValueError, FileNotFoundError, store.ManifestError, store.CorruptShardError) as e:
        print(f"langtable bench-data: error: {e}", file=sys.stderr)
        return 2
    print(provenance.machine_line(provenance.machine()))
    print(f"frame decode: {dec['frames_per_s']:,.0f} frames/s (one core, best of 3), {dec['bytes_per_frame']:,.0f} B/frame stored")
    print(f"naive loader (decode 2 frames per example): {naive['examples_per_s']:,.0f} examples/s")
    print(f"CotrainLoader (pool {a.pool_shards} shards, up to {fast['pool_mb']:.0f} MB decoded, reuse {a.reuse}, "
          f"batch {a.batch_size}): {fast['examples_per_s']:,.0f} examples/s "
          f"= {fast['examples_per_s'] / naive['examples_per_s']:.1f}x naive; {fast['cpu_us_per_example']:.0f} CPU-us/example "
          f"(all threads); cold start {fast['cold_start_s']:.2f} s")
    print(f"vs training consumption {a.train_rate:,.0f} examples/s: {fast['examples_per_s'] / a.train_rate:.1f}x "
          f"(goal >= 10x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
