"""`langtable bench-model`: training throughput, MFU and action latency of a preset.

    langtable bench-model [--config small --batch 128 --steps 20 --iters 200 --set FIELD=VALUE]

Prints, all measured in this run on this machine:
- the float32 matmul ceiling: a (1024 x 2048) @ (2048 x 2048) matmul through JAX, GFLOP/s
  (best of 10, measured before and after the training timing; the higher is used);
- training examples/s (batch / median step time, host-side tokenisation included) on
  synthetic action-task batches (random frames, real prompts), the
  model's train MFLOP/example (3 x the analytic forward matmul FLOPs, model.vla.train_mflop)
  and XLA's own FLOP count of the compiled step, and MFU = achieved model FLOP/s / ceiling;
- action latency at batch 1 (p50, p99 over --iters calls of the constrained greedy decoder,
  frames to "X Y") and actions/s at batch 32.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from data import prompts
from langtable import codec
from model.decode import Decoder
from model.tokenizer import Tokenizer
from model.train import make_mesh, make_step, parse_overrides, to_device
from model.vla import init_params, param_count, preset, train_mflop

INSTRUCTIONS = ("push the red moon to the blue cube", "move the green star to the top left corner",
                "slide the yellow pentagon towards the left side of the board")


def matmul_ceiling(reps: int = 10) -> float:
    """Best-of-reps float32 GFLOP/s of a 1024 x 2048 x 2048 matmul through JAX."""
    m, k, n = 1024, 2048, 2048
    a = jax.random.normal(jax.random.PRNGKey(0), (m, k), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (k, n), jnp.float32)
    f = jax.jit(jnp.matmul)
    f(a, b).block_until_ready()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2 * m * k * n / best / 1e9


def synthetic_batch(batch: int, cfg, rng: np.random.Generator) -> dict:
    h, w = cfg.image_size
    instr = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(batch)]
    eff = [np.array([0.3, 0.0]) if cfg.effector_in_prompt else None] * batch
    return {"frames": rng.integers(0, 256, (batch, cfg.frames, h, w, 3), dtype=np.uint8),
            "prompt": [prompts.action_prompt(s, e) for s, e in zip(instr, eff, strict=True)],
            "target": [codec.format_bins(rng.integers(-10, 11, (cfg.chunk, 2))) for _ in instr],
            "task": ["action"] * batch}


def bench_train(cfg, tok, batch: int, steps: int) -> dict:
    mesh = make_mesh()
    step, opt = make_step(cfg, mesh)
    lr = jnp.float32(1e-4)
    rng = np.random.default_rng(0)
    raws = [synthetic_batch(batch, cfg, rng) for _ in range(4)]
    batches = [to_device(tok, cfg, r, mesh) for r in raws]
    params = init_params(cfg)
    opt_state = jax.jit(opt.init)(params)
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    params, opt_state = jax.device_put((params, opt_state), rep)
    compiled = step.lower(params, opt_state, batches[0], lr).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    xla_flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    for i in range(3):  # warm-up
        params, opt_state, aux = step(params, opt_state, batches[i % 4], lr)
    jax.block_until_ready(aux)
    times = []
    for i in range(steps):
        t = time.perf_counter()
        # host-side encoding is part of a training step's cost, so it is inside the timing
        b = to_device(tok, cfg, raws[i % 4], mesh)
        params, opt_state, aux = step(params, opt_state, b, lr)
        jax.block_until_ready(aux)
        times.append(time.perf_counter() - t)
    # the median step: the machine is shared, and a burst of someone else's work is not ours
    dt = float(np.median(times))
    text_len = batches[0]["tokens"].shape[1]
    return {"batch": batch, "text_len": text_len, "examples_per_s": batch / dt,
            "train_mflop_per_example": train_mflop(cfg, text_len),
            "xla_mflop_per_example": xla_flops / batch / 1e6}


def bench_latency(cfg, tok, iters: int) -> dict:
    params = jax.device_put(init_params(cfg))
    dec = Decoder(params, cfg, tok, prompt_len=32)
    rng = np.random.default_rng(1)
    one = synthetic_batch(1, cfg, rng)
    dec.ids(one["frames"], one["prompt"])  # compile
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        out = dec(one["frames"], one["prompt"])
        codec.decode(prompts.action_part(out[0], cfg.plan), cfg.chunk)
        times.append(time.perf_counter() - t)
    b32 = synthetic_batch(32, cfg, rng)
    dec.ids(b32["frames"], b32["prompt"])
    n = max(iters // 10, 5)
    t = time.perf_counter()
    for _ in range(n):
        for s in dec(b32["frames"], b32["prompt"]):
            codec.decode(prompts.action_part(s, cfg.plan), cfg.chunk)
    dt = time.perf_counter() - t
    ms = np.array(times) * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "actions_per_s_b32": 32 * cfg.chunk * n / dt, "decodes_per_s_b32": 32 * n / dt}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="langtable bench-model", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=20, help="timed training steps")
    ap.add_argument("--iters", type=int, default=200, help="timed batch-1 decodes")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a model config field, as langtable train --set")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    tok = Tokenizer.build()
    try:
        cfg = preset(args.config, vocab_size=len(tok), **parse_overrides(args.set))
    except ValueError as e:
        ap.error(str(e))
    before = matmul_ceiling()
    tr = bench_train(cfg, tok, args.batch, args.steps)
    ceiling = max(before, matmul_ceiling())  # best of both: MFU is never flattered by a slow one
    lat = bench_latency(cfg, tok, args.iters)
    mfu = tr["examples_per_s"] * tr["train_mflop_per_example"] * 1e6 / (ceiling * 1e9)
    res = {"config": args.config, "overrides": args.set, "params": param_count(init_params(cfg)),
           "devices": f"{len(jax.devices())} x {jax.devices()[0].platform}",
           "matmul_ceiling_gflops": ceiling, **tr, "mfu": mfu, **lat}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"config {args.config} {' '.join(args.set)}: {res['params']:,} params on {res['devices']}")
    print(f"matmul ceiling (f32 1024x2048x2048): {ceiling:.1f} GFLOP/s")
    print(f"training: batch {tr['batch']}, text length {tr['text_len']}: "
          f"{tr['examples_per_s']:.0f} examples/s; {tr['train_mflop_per_example']:.1f} train MFLOP/example "
          f"(XLA counts {tr['xla_mflop_per_example']:.1f}); MFU {100 * mfu:.1f}% of the ceiling")
    print(f"action latency, batch 1: p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms; "
          f"batch 32: {lat['actions_per_s_b32']:.0f} actions/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
