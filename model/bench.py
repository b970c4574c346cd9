"""`langtable bench-model`: training throughput, MFU and action latency of a preset.

    langtable bench-model [--config small --batch 128 --steps 20 --iters 200 --cpu-devices 0
                           --set FIELD=VALUE]

Prints, all measured in this run on this machine:
- the machine (langtable.provenance.machine: CPU, its AVX-512 / AMX units, library versions),
  since every figure below depends on it;
- the float32 matmul ceiling: a (1024 x 2048) @ (2048 x 2048) matmul through JAX, GFLOP/s,
  best of 10, taken as the best of three runtimes: one device threading over every core (in a
  child process), the training's devices with the rows sharded over them, and one of those
  devices alone; measured before and after the training timing. The highest is used, so MFU is
  never flattered by a runtime that happens to multiply slowly;
- training examples/s (batch / median step time, host-side tokenisation included) on
  synthetic action-task batches (random frames, real prompts), run as `langtable train` runs
  (data parallel over --cpu-devices single-threaded devices, model.train.start_cpu_devices), the
  model's train MFLOP/example (3 x the analytic forward matmul FLOPs, model.vla.train_mflop)
  and XLA's own FLOP count of the compiled step, and MFU = achieved model FLOP/s / ceiling;
  with `--set matmul_dtype=bfloat16` also the bfloat16 ceiling (the same matmul with bfloat16
  operands and float32 sums, the best of the same runtimes) and the MFU against it;
- the blocks' four dense matmuls alone and one block's attention core alone (forward and
  backward, beside its two batched matmuls without mask and softmax), at the step's shapes on
  one device: which kernels the step's time goes to;
- action latency at batch 1 (p50, p99 over --iters calls of the constrained greedy decoder,
  frames to "X Y") and actions/s at batch 32, in a child process with JAX's default runtime,
  the one `langtable eval` and the policy use.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from data import prompts
from langtable import checks, codec, provenance
from model.decode import Decoder
from model.tokenizer import Tokenizer
from model.train import (
    ONE_THREAD_FLAGS,
    cpu_devices,
    make_mesh,
    make_step,
    parse_overrides,
    start_cpu_devices,
    to_device,
)
from model.vla import (
    VLAConfig,
    attend,
    attention_mask,
    init_params,
    param_count,
    preset,
    train_mflop,
)

INSTRUCTIONS = ("push the red moon to the blue cube", "move the green star to the top left corner",
                "slide the yellow pentagon towards the left side of the board")


def _best_ms(f, args, reps: int) -> float:
    """Best-of-reps milliseconds of f(*args), compiled and warmed up first."""
    jax.block_until_ready(f(*args))  # compile and warm up outside the timing
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def matmul_gflops(m: int, k: int, n: int, reps: int = 10, mesh=None, dtype=jnp.float32) -> float:
    """Best-of-reps GFLOP/s of an (m x k) @ (k x n) matmul through JAX (mesh: with the rows
    sharded over its devices; else on the default device). dtype: the operands' (bfloat16:
    accumulated and returned in float32, as model.vla.matmul_bf16 multiplies)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (m, k), jnp.float32).astype(dtype)
    b = jax.random.normal(jax.random.PRNGKey(1), (k, n), jnp.float32).astype(dtype)
    if mesh is not None:
        spec = jax.sharding.PartitionSpec
        a = jax.device_put(a, jax.sharding.NamedSharding(mesh, spec("data")))
        b = jax.device_put(b, jax.sharding.NamedSharding(mesh, spec()))
    f = jax.jit(lambda a, b: jnp.matmul(a, b, preferred_element_type=jnp.float32))
    return 2 * m * k * n / _best_ms(f, (a, b), reps) / 1e6


def matmul_ceiling(reps: int = 10, mesh=None, dtype=jnp.float32) -> float:
    """The ceiling: GFLOP/s of a 1024 x 2048 x 2048 matmul (matmul_gflops), float32 unless
    dtype says otherwise."""
    return matmul_gflops(1024, 2048, 2048, reps, mesh, dtype)


def block_dense_shapes(cfg, rows: int) -> dict[str, tuple[int, int, int]]:
    """The (m, k, n) of a transformer block's four dense matmuls over `rows` token rows."""
    w, h = cfg.width, cfg.mlp_ratio * cfg.width
    return {"qkv": (rows, w, 3 * w), "out": (rows, w, w), "fc1": (rows, w, h), "fc2": (rows, h, w)}


def dense_gflops(cfg, rows: int, reps: int = 10) -> dict[str, float]:
    """Best-of-reps GFLOP/s of each block dense matmul alone, in the config's matmul_dtype, on
    the default device: what the matmul kernel gives at the model's shapes, to set beside the
    step's own rate."""
    dtype = jnp.bfloat16 if cfg.bf16 else jnp.float32
    return {name: matmul_gflops(*shape, reps, dtype=dtype) for name, shape in block_dense_shapes(cfg, rows).items()}


def attention_timing(cfg: VLAConfig, examples: int, tokens: int, reps: int = 10) -> dict[str, float]:
    """Forward + backward of one block's attention core (model.vla.attend) alone, on the default
    device, at the step's shapes (examples x tokens per device, with a prefix-LM mask whose last
    8 tokens are autoregressive, passed as an input as in the step, so XLA cannot fold it
    away): best-of-reps ms, beside its two batched matmuls alone (the same einsums without the
    mask and softmax), and GFLOP/s of those matmuls' 3 x 2 x 2 x examples x tokens^2 x width
    FLOPs in either."""
    hd = cfg.width // cfg.heads
    key = jax.random.split(jax.random.PRNGKey(0), 3)
    q, k, v = (jax.random.normal(kk, (examples, cfg.heads, tokens, hd), jnp.float32) for kk in key)
    mask_ar = jnp.broadcast_to(jnp.arange(tokens) >= tokens - min(8, tokens - 1), (examples, tokens))
    mask = attention_mask(mask_ar.astype(jnp.int32), jnp.ones((examples, tokens), bool))

    def matmuls(q, k, v, mask):
        return jnp.einsum("bhts,bhsd->bhtd", jnp.einsum("bhtd,bhsd->bhts", q, k), v)

    out = {}
    for name, f in (("attention", attend), ("matmuls", matmuls)):
        grad = jax.jit(jax.grad(lambda q, k, v, m, f=f: (f(q, k, v, m) ** 2).sum(), argnums=(0, 1, 2)))
        out[f"{name}_ms"] = _best_ms(grad, (q, k, v, mask), reps)
    flop = 3 * 2 * 2 * examples * tokens * tokens * cfg.width
    out["attention_gflops"] = flop / out["attention_ms"] / 1e6
    out["matmuls_gflops"] = flop / out["matmuls_ms"] / 1e6
    return out


def synthetic_batch(batch: int, cfg, rng: np.random.Generator) -> dict:
    h, w = cfg.image_size
    instr = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(batch)]
    eff = [np.array([0.3, 0.0]) if cfg.arm_in_prompt else None] * batch  # cells' object cells left out
    return {"frames": rng.integers(0, 256, (batch, cfg.frames, h, w, 3), dtype=np.uint8),
            "prompt": [prompts.action_prompt(s, e) for s, e in zip(instr, eff, strict=True)],
            "target": [codec.format_bins(rng.integers(-10, 11, (cfg.chunk, 2))) for _ in instr],
            "task": ["action"] * batch}


def op_category(op_name: str) -> str:
    """An XLA op's metadata op_name -> "forward|backward <part>": the flax modules of the VLA it
    came from, layer indices dropped ("backward ln1", "forward image/stem0"); a Block's own ops
    (attention core, GELU, residual adds) and the VLA's methods' ops (masks, embeddings) by name."""
    phase = "backward" if "transpose(jvp" in op_name else "forward"
    parts = op_name.split("/")[:-1]
    method = next((p for p in parts if p.startswith("VLA.")), None)
    if method is None:
        return f"{phase} loss and optimizer"
    mods = [re.sub(r"_\d+$", "", p) for p in parts[parts.index(method) + 1:]
            if re.fullmatch(r"[a-z_]+\d*(_\d+)?(\.[a-z_]+)?", p)]
    if mods[:1] == ["blocks"]:
        mods = mods[1:] or ["block: attention core, gelu, residuals"]
    return f"{phase} {'/'.join(dict.fromkeys(mods)) or method}"


def profile_step(step, hlo: str, params, opt_state, batch, lr, reps: int = 5) -> dict[str, float]:
    """Milliseconds per training step by op_category, from a jax.profiler trace of `reps`
    calls of the jitted `step` (hlo: its compiled text, which names each op's source). Host
    CPU ops only: on a GPU the device's ops are traced under other names."""
    names = {m.group(1): m.group(2) for m in
             re.finditer(r"%([\w.\-]+) = [^\n]*?op_name=\"([^\"]+)\"", hlo)}
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d, create_perfetto_trace=True)
        for _ in range(reps):
            params, opt_state, aux = step(params, opt_state, batch, lr)
        jax.block_until_ready(aux)
        jax.profiler.stop_trace()
        trace = next(Path(d).rglob("*.trace.json.gz"))
        events = json.loads(gzip.decompress(trace.read_bytes()))["traceEvents"]
    ms: dict[str, float] = {}
    for e in events:
        if e.get("ph") == "X" and e.get("name") in names:
            # a cross-device reduction's time includes waiting for the slowest device
            c = ("gradient all-reduce (and waiting)" if e["name"].startswith("all-reduce")
                 else op_category(names[e["name"]]))
            ms[c] = ms.get(c, 0.0) + e["dur"] / 1e3 / reps
    return dict(sorted(ms.items(), key=lambda kv: -kv[1]))


def bench_train(cfg, tok, batch: int, steps: int, profile: bool = False) -> dict:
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
    res = {"batch": batch, "text_len": text_len, "examples_per_s": batch / dt,
           "train_mflop_per_example": train_mflop(cfg, text_len),
           # cost_analysis counts one device's program: its share of the batch
           "xla_mflop_per_example": xla_flops * mesh.size / batch / 1e6}
    if profile:
        res["profile_ms"] = profile_step(step, compiled.as_text(), params, opt_state, batches[0], lr)
    return res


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
            # the env gets the `execute` first actions of each decoded chunk (model.policy)
            "actions_per_s_b32": 32 * cfg.execute * n / dt, "decodes_per_s_b32": 32 * n / dt}


def default_runtime(args: list[str]) -> dict:
    """Run `python -m model.bench ARGS` under JAX's default CPU runtime (one device, threaded
    over every core: what langtable eval uses) -> its JSON line."""
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "").replace(ONE_THREAD_FLAGS, "").strip()
    if flags:
        env["XLA_FLAGS"] = flags
    else:
        env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-m", "model.bench", *args], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="langtable bench-model", description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="small")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--steps", type=int, default=20, help="timed training steps")
    ap.add_argument("--iters", type=int, default=200, help="timed batch-1 decodes")
    ap.add_argument("--cpu-devices", type=int, default=0,
                    help="training devices, as langtable train (0: one per core; 1: one threaded device)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a model config field, as langtable train --set")
    ap.add_argument("--profile", action="store_true",
                    help="also print where a training step's time goes, per model part (jax.profiler)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--part", choices=("all", "ceiling", "latency"), default="all",
                    help=argparse.SUPPRESS)  # the child processes of default_runtime
    args = ap.parse_args(argv)
    tok = Tokenizer.build()
    try:
        for flag in ("--batch", "--steps", "--iters"):  # timed counts: none of them may be empty
            checks.integer(flag, getattr(args, flag[2:]), 1)
        cfg = preset(args.config, vocab_size=len(tok), **parse_overrides(args.set))
    except ValueError as e:
        ap.error(str(e))
    child = ["--config", args.config, "--iters", str(args.iters), *sum((["--set", x] for x in args.set), [])]
    if args.part == "ceiling":
        bf16 = {"ceiling_bf16": matmul_ceiling(dtype=jnp.bfloat16)} if cfg.bf16 else {}
        print(json.dumps({"ceiling": matmul_ceiling(), **bf16}))
        return 0
    if args.part == "latency":
        print(json.dumps(bench_latency(cfg, tok, args.iters)))
        return 0
    child_ceilings = default_runtime([*child, "--part", "ceiling"])
    threaded = child_ceilings["ceiling"]
    ndev = start_cpu_devices(cpu_devices(args.batch, args.cpu_devices))
    mesh = make_mesh()

    def here(dtype=jnp.float32) -> float:  # this process's runtime: one device alone, and all sharded
        one = matmul_ceiling(dtype=dtype)
        return max(one, matmul_ceiling(mesh=mesh, dtype=dtype)) if mesh.size > 1 else one

    before = here()
    tr = bench_train(cfg, tok, args.batch, args.steps, profile=args.profile)
    # best of every runtime and both times: MFU is never flattered by a slow ceiling
    after = here()
    ceiling = max(threaded, before, after)
    rows = args.batch // ndev * (cfg.image_tokens + tr["text_len"])  # one device's token rows
    one_device, dense = matmul_ceiling(), dense_gflops(cfg, rows)
    att = attention_timing(cfg, args.batch // ndev, cfg.image_tokens + tr["text_len"])
    lat = default_runtime([*child, "--part", "latency"])
    mfu = tr["examples_per_s"] * tr["train_mflop_per_example"] * 1e6 / (ceiling * 1e9)
    extra = {}
    if cfg.bf16:  # the ceiling of the arithmetic it runs: bfloat16 operands, float32 sums
        bf16_ceiling = max(child_ceilings["ceiling_bf16"], here(jnp.bfloat16))
        extra = {"matmul_ceiling_bf16_gflops": bf16_ceiling,
                 "mfu_bf16": mfu * ceiling / bf16_ceiling}
    res = {"config": args.config, "overrides": args.set, "params": param_count(init_params(cfg)),
           "machine": provenance.machine(), "devices": f"{ndev} x {jax.devices()[0].platform}",
           "matmul_ceiling_gflops": ceiling, "ceiling_threaded_gflops": threaded,
           "ceiling_before_after_gflops": [before, after],  # far apart: a shared or throttled machine
           **tr, "mfu": mfu, "dense_rows": rows, "dense_gflops": dense,
           "one_device_ceiling_gflops": one_device, "attention_alone": att, **extra, **lat}
    if args.json:
        print(json.dumps(res))
        return 0
    print(provenance.machine_line(res["machine"]))
    print(f"config {args.config} {' '.join(args.set)}: {res['params']:,} params; training on {res['devices']}")
    print(f"matmul ceiling (f32 1024x2048x2048): {ceiling:.1f} GFLOP/s "
          f"(one threaded device: {threaded:.1f}; the training's devices before and after the timing: "
          f"{before:.1f}, {after:.1f})")
    print(f"training: batch {tr['batch']}, text length {tr['text_len']}: "
          f"{tr['examples_per_s']:.0f} examples/s; {tr['train_mflop_per_example']:.1f} train MFLOP/example "
          f"(XLA counts {tr['xla_mflop_per_example']:.1f}); MFU {100 * mfu:.1f}% of the ceiling")
    if extra:
        print(f"bfloat16 matmuls (bf16 1024x2048x2048, f32 sums): {extra['matmul_ceiling_bf16_gflops']:.1f} "
              f"GFLOP/s; MFU {100 * extra['mfu_bf16']:.1f}% of that ceiling")
    print(f"the blocks' dense matmuls alone, one device, {rows} rows: "
          + ", ".join(f"{k} {v:.0f}" for k, v in dense.items())
          + f" GFLOP/s (that device's 1024x2048x2048 ceiling: {one_device:.0f})")
    print(f"one block's attention alone, one device, {args.batch // ndev} examples x "
          f"{cfg.image_tokens + tr['text_len']} tokens, forward + backward: {att['attention_ms']:.1f} ms; "
          f"its two batched matmuls alone {att['matmuls_ms']:.1f} ms ({att['matmuls_gflops']:.0f} GFLOP/s)")
    if args.profile:
        total = sum(tr["profile_ms"].values())
        print(f"where a step's time goes ({total:.1f} ms of op time per step, summed over the "
              f"{ndev} device(s); jax.profiler):")
        for k, v in tr["profile_ms"].items():
            if v >= 0.005 * total:
                print(f"  {100 * v / total:5.1f}%  {v:7.1f} ms  {k}")
    print(f"action latency, batch 1 (one threaded device): p50 {lat['p50_ms']:.2f} ms, "
          f"p99 {lat['p99_ms']:.2f} ms; batch 32: {lat['actions_per_s_b32']:.0f} actions/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
