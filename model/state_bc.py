"""Privileged-state behaviour cloning: an MLP from the true scene state to the oracle's action.

    langtable state-bc --data runs/data/default --out runs/state_bc [--steps 20000]
    langtable eval --policy runs/state_bc --tasks all --blocks block8 --episodes 50 --seeds 3

Not a vision-language model: it reads positions off the simulator (the eval loop hands it
env.get_state()), and the task spec instead of the instruction text. It is the ceiling of
imitation on our data. It uses the same demonstrations and labels as the VLA, and the same
21-bin output per axis. If it succeeds, the oracle's behaviour can be cloned, and what a pixel
policy lacks is perception and grounding, not data or closed-loop robustness.

Features (`features`, 8 + 2 * NEIGHBOURS floats, metres x FEATURE_SCALE): the arm's position
(centred on the board), its target minus its position, the named block minus the arm, the goal
point (tasks.goal_point) minus the block, and the NEIGHBOURS objects nearest the block, relative
to it (zeros past the last). Output: logits (2, 21) over codec bins; greedy.

`--features plan_relative` / `plan_absolute` instead feed only the four integers of the VLA's
plan option (data.prompts.plan_answer), / 10; plan_absolute adds the arm's grid cell (the VLA
sees the arm). They measure whether a plan carries enough to act on: if the MLP succeeds from
those integers, a plan model that fails knew where things were and still did not act on them.
Saved as params.npz (arrays only, no pickle) + state_bc.json (config, data, held-out figures).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from data import prompts, store
from data.loader import Scene, is_val
from langtable import board, codec
from langtable.checks import out_dir
from langtable.tasks import Task, goal_point, positions

NEIGHBOURS = 7
FEATURE_KINDS = ("full", "plan_relative", "plan_absolute")
FEATURE_SCALE = 10.0  # metres -> about unit scale
CONFIG_FILE, PARAMS_FILE = "state_bc.json", "params.npz"


@dataclass(frozen=True)
class StateBCConfig:
    hidden: tuple[int, ...] = (256, 256, 256)
    steps: int = 20000
    batch: int = 512
    lr: float = 2e-3  # peak, cosine-decayed to 0 over `steps`
    weight_decay: float = 1e-4
    seed: int = 0
    features: str = "full"  # FEATURE_KINDS


def features(effector: np.ndarray, target: np.ndarray, pos: dict[str, np.ndarray], task: Task,
             kind: str = "full") -> np.ndarray:
    """float32 (8 + 2 * NEIGHBOURS,) from the arm (2,), its target (2,), the on-table object
    centres {name: (2,)} (metres) and the task; (4,) for plan_relative, (6,) for plan_absolute."""
    if kind != "full":
        if kind not in FEATURE_KINDS:
            raise ValueError(f"unknown state-BC features {kind!r}: expected one of {FEATURE_KINDS}")
        plan = kind.removeprefix("plan_")
        v = [int(x) for x in prompts.true_plan(task, pos, effector, plan).split(" ")]
        if plan == "absolute":
            v += list(prompts.position_cell(effector))
        return np.asarray(v, np.float32) / 10.0
    p = pos.get(task.block, effector)  # the block fell: the episode is over anyway
    g = np.asarray(goal_point(task, pos), np.float64)
    near = sorted((n for n in pos if n != task.block), key=lambda n: float(np.linalg.norm(pos[n] - p)))
    rel = [pos[n] - p for n in near[:NEIGHBOURS]] + [np.zeros(2)] * max(NEIGHBOURS - len(near), 0)
    f = np.concatenate([effector - board.CENTER, target - effector, p - effector, g - p, *rel])
    return (f * FEATURE_SCALE).astype(np.float32)


def state_features(state: dict, kind: str = "full") -> np.ndarray:
    """features() of an env.get_state() dict."""
    return features(np.asarray(state["effector"], np.float64), np.asarray(state["effector_target"], np.float64),
                    positions(state), Task.from_dict(state["task"]), kind)


def dataset_features(root: str | Path, kind: str = "full") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every step of the solved episodes of a dataset -> (X (N, D) float32, bins (N, 2) int64,
    is_val (N,) bool). Poses, arm and target come from the stored per-frame arrays."""
    man = store.load_manifest(root)
    xs, ys, vs = [], [], []
    skipped = 0
    for k in sorted(int(k) for k in man["shards"]):
        sh = store.read_shard(root, k, man["shards"][str(k)], manifest=man)
        a = sh.arrays
        for e, m in enumerate(sh.episodes_meta):
            if not m["success"]:  # solved episodes only (a relabelled set's failed rollouts too)
                skipped += 1
                continue
            (fa, _), (sa, sb) = sh.frame_range(e), sh.step_range(e)
            task, names = Task.from_dict(m["task"]), m["names"]
            for t in range(sb - sa):
                xs.append(features(a["effector"][fa + t].astype(np.float64),
                                   a["effector_target"][fa + t].astype(np.float64),
                                   store.object_positions(a["poses"][fa + t], names), task, kind))
            ys.append(a["action"][sa:sb].astype(np.int64))
            vs.append(np.full(sb - sa, is_val(m["index"])))
    if not xs:
        raise ValueError(f"{root}: no solved episodes to learn from")
    if skipped:
        print(f"{root}: {skipped} failed episodes skipped (the baseline learns from solved ones)", file=sys.stderr)
    return np.stack(xs), np.concatenate(ys), np.concatenate(vs)


def init(cfg: StateBCConfig, dim: int) -> list[tuple[jnp.ndarray, jnp.ndarray]]:
    sizes = [dim, *cfg.hidden, 2 * len(codec.VALUES)]
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), len(sizes) - 1)
    return [(jax.random.normal(k, (a, b)) * np.sqrt(2.0 / a), jnp.zeros(b))
            for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=True)]


def logits(params, x: jnp.ndarray) -> jnp.ndarray:
    """x (B, D) -> (B, 2, NUM_BINS)."""
    for w, b in params[:-1]:
        x = jax.nn.gelu(x @ w + b)
    w, b = params[-1]
    return (x @ w + b).reshape(x.shape[0], 2, len(codec.VALUES))


def greedy_bins(lg) -> np.ndarray:
    """Logits (B, 2, NUM_BINS) -> their argmax bins (B, 2) int64 in -N..N."""
    return np.asarray(jnp.argmax(lg, -1), np.int64) - codec.N


def predict(params, x: np.ndarray) -> np.ndarray:
    """Greedy bins (B, 2) int64."""
    return greedy_bins(logits(params, jnp.asarray(x)))


def train(cfg: StateBCConfig, x: np.ndarray, bins: np.ndarray, log=print) -> list:
    """Cross-entropy on both axes, AdamW with cosine decay, uniform minibatches."""
    params = init(cfg, x.shape[1])
    opt = optax.adamw(optax.cosine_decay_schedule(cfg.lr, cfg.steps), weight_decay=cfg.weight_decay)
    state = opt.init(params)
    y = bins + codec.N

    @jax.jit
    def step(params, state, xb, yb):
        def loss(p):
            lp = jax.nn.log_softmax(logits(p, xb))
            return -jnp.mean(jnp.take_along_axis(lp, yb[..., None], -1))
        val, grads = jax.value_and_grad(loss)(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, val

    rng = np.random.default_rng(cfg.seed)
    for i in range(cfg.steps):
        idx = rng.integers(len(x), size=cfg.batch)
        params, state, val = step(params, state, jnp.asarray(x[idx]), jnp.asarray(y[idx]))
        if log and (i % 5000 == 0 or i == cfg.steps - 1):
            log(f"step {i}: loss {float(val):.3f}")
    return params


def save(out: str | Path, params, meta: dict) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {f"{kind}{i}": np.asarray(a) for i, (w, b) in enumerate(params) for kind, a in (("w", w), ("b", b))}
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    # a save over an older one: its config goes first, so a kill between the two writes leaves
    # no complete-looking folder that pairs the old config with the new parameters
    (out / CONFIG_FILE).unlink(missing_ok=True)
    store.atomic_write(out / PARAMS_FILE, buf.getvalue())
    # the config is written last: its presence marks a complete save
    store.atomic_write(out / CONFIG_FILE, json.dumps(meta, indent=1).encode())


def is_state_bc(path: str | Path) -> bool:
    return (Path(path) / CONFIG_FILE).is_file()


def load(path: str | Path) -> tuple[list, dict]:
    """A saved state-BC policy -> (params, meta); a clear ValueError naming the path if unreadable."""
    path = Path(path)
    try:
        meta = json.loads((path / CONFIG_FILE).read_text())
        with np.load(path / PARAMS_FILE, allow_pickle=False) as z:
            n = len(z.files) // 2
            params = [(jnp.asarray(z[f"w{i}"]), jnp.asarray(z[f"b{i}"])) for i in range(n)]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{path}: not a readable state-BC policy ({type(e).__name__}: {e})") from e
    return params, meta


class Teacher:
    """Soft action labels from a state-BC policy (`langtable train --distill PATH`): its whole
    distribution over the 21 bins of each axis at an action example's true state.

    Why: a hard label says only which bin the oracle chose; the teacher's distribution also says
    which neighbouring pushes are nearly as good, so each example carries more of the mapping
    from state to push, the part the VLA learns slowest (docs/research_log.md, "How many examples does acting
    on the state take?").
    """

    def __init__(self, path: str | Path):
        self.params, self.meta = load(path)
        self.kind = self.meta.get("config", {}).get("features", "full")
        self.fingerprint = hashlib.sha256((Path(path) / PARAMS_FILE).read_bytes()).hexdigest()[:16]
        self._probs = jax.jit(lambda p, x: jax.nn.softmax(logits(p, x), axis=-1))

    def __call__(self, scenes: list[Scene | None]) -> tuple[np.ndarray, np.ndarray]:
        """scenes (B,) of data.loader.Scene or None -> (probs float32 (B, 2, NUM_BINS), each row
        summing to 1 per axis; has bool (B,), False where the scene is None and probs are
        meaningless)."""
        dim = self.params[0][0].shape[0]
        has = np.array([s is not None for s in scenes], bool)
        x = np.stack([features(s.effector, s.target, s.positions, s.task, self.kind) if s is not None
                      else np.zeros(dim, np.float32) for s in scenes])  # one shape: one compile
        return np.asarray(self._probs(self.params, jnp.asarray(x)), np.float32), has


class StateBCPolicy:
    """The eval Policy protocol; needs the scene states (eval.rollout passes them)."""

    needs_states = True
    state_only = True  # never reads the pixels: a --label-with teacher (data.generate)

    def __init__(self, path: str | Path):
        self.params, self.meta = load(path)
        from model.checkpoint import fingerprint

        self.weights = fingerprint(self.params)  # what an eval or a relabelling records of them
        self.config = {"kind": "state_bc", **self.meta.get("config", {})}
        self.kind = self.config.get("features", "full")  # saves before the option: full

    def reset(self, n: int) -> None:
        pass

    def __call__(self, obs: dict, states: list[dict] | None) -> np.ndarray:
        if states is None:
            raise ValueError("the state-BC policy needs the scene states (states=None given)")
        dim = self.params[0][0].shape[0]
        x = np.stack([state_features(s, self.kind) if s is not None else np.zeros(dim, np.float32)
                      for s in states])
        return codec.from_bins(predict(self.params, x))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="langtable state-bc", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="dataset folder (langtable generate)")
    p.add_argument("--out", required=True, type=out_dir, help="output folder (params.npz + state_bc.json)")
    p.add_argument("--steps", type=int, default=StateBCConfig.steps)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--features", default="full", choices=FEATURE_KINDS,
                   help="full: the true state; plan_*: only the VLA plan option's integers")
    p.add_argument("--hidden", default=",".join(map(str, StateBCConfig.hidden)),
                   help="hidden widths, comma-separated (a capacity probe)")
    a = p.parse_args(argv)
    if a.steps < 1:
        p.error(f"--steps {a.steps}: must be at least 1")
    try:
        hidden = tuple(int(h) for h in a.hidden.split(","))
        if not hidden or min(hidden) < 1:
            raise ValueError
    except ValueError:
        p.error(f"--hidden must be positive integers separated by commas, got {a.hidden!r}")
    cfg = StateBCConfig(steps=a.steps, seed=a.seed, features=a.features, hidden=hidden)
    t0 = time.perf_counter()
    try:
        x, bins, val = dataset_features(a.data, a.features)
    except (ValueError, OSError, RuntimeError) as e:
        p.error(str(e))
    print(f"{len(x)} steps ({val.sum()} held out) in {time.perf_counter() - t0:.0f} s")
    if val.all():
        p.error(f"{a.data}: all {len(x)} steps are in held-out (validation) episodes, none to train on: "
                "generate more episodes")
    t1 = time.perf_counter()
    params = train(cfg, x[~val], bins[~val])
    minutes = (time.perf_counter() - t1) / 60
    held = {}
    if val.any():
        lg = logits(params, jnp.asarray(x[val]))  # (N, 2, 21): one forward for both figures
        pred = greedy_bins(lg)
        probs = np.asarray(jax.nn.softmax(lg, -1))
        held = {"l1_bins": float(np.abs(pred - bins[val]).mean()),
                "exact": float((pred == bins[val]).all(1).mean()), "steps": int(val.sum()),
                # how soft the teacher's distributions are (--distill), mean over steps and axes
                "p_argmax": float(probs.max(-1).mean()),
                "entropy_nats": float(-(probs * np.log(np.maximum(probs, 1e-12))).sum(-1).mean())}
    meta = {"config": dataclasses.asdict(cfg), "data": str(a.data),
            "data_fingerprint": store.load_manifest(a.data)["fingerprint"], "train_minutes": minutes,
            "held_out": held}
    save(a.out, params, meta)
    print(f"trained {cfg.steps} steps in {minutes:.1f} min; held out: {held}; wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
