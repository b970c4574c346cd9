"""CotrainLoader: a deterministic, resumable stream of the co-training tasks (data/prompts.py).

    loader = CotrainLoader("data/default", {"action": 0.6, "instruction": 0.1, "position": 0.1,
                           "timesteps": 0.1, "success": 0.1}, batch_size=64, seed=0, split="train")
    for batch in loader: ...   # {"frames": uint8 (B, 2, H, W, 3), "prompt": [str], "target": [str],
                               #  "task": [str]}, and with scenes=True "scene": [Scene | None]
    state = loader.state()     # JSON; CotrainLoader(...same args...).restore(state) continues the
                               # same stream exactly

Every prompt and answer comes from data/prompts.py (its table documents them); per task:
- action: frames (t-1, t) (t = 0 repeats frame 0; (t, t) with history=False); target codec.format_bins of the step-t label,
  or with chunk = k the labels of steps t..t+k-1, padded past the episode end with "0 0".
  Only from episodes the oracle solved, or from any episode that stored what it executed: a
  relabelled rollout, or a noisy oracle's (`--noise`; its labels are the oracle's actions at
  the states visited, whatever was executed). With plan ("relative" or "absolute") the target
  starts with prompts.plan_answer at frame t: where the named block and the goal are.
  With cells, the prompt carries the arm's cell and the named objects' cells at frame t
  (prompts.named_objects), each made wrong as the `locate` answers are: with probability
  CELL_SWAP another on-table object's cell, else each coordinate off by one with probability
  CELL_JITTER. The draws have their own stream, as shift's offsets.
- goal: the frames of an action example + its instruction -> prompts.goal_answer at frame t
  (the grid cell the named block must reach).
- counterfactual: the frames of an action example, another task of its family posed on frame
  t's layout (tasks.sample_task, seeded per example; the episode's own task when none can be
  posed), its instruction in the action prompt -> the oracle's action for it at frame t
  (Oracle.delta_for on the stored arm, target and object centres). chunk must be 1: the oracle
  labels one state, not the steps after it.
- instruction: (first, last) frame of a solved episode -> its instruction.
- position: frames (t-1, t) of any episode -> position_answer(effector at t).
- timesteps: frames (t, t+g) of one episode, g uniform in 1..min(MAX_TIMESTEPS, T) -> "g".
- success: (first frame, frame t >= 1) + the instruction -> "yes" when the task is solved at t
  (the per-step success flag), else "no"; half yes, half no. Negatives are every not-yet-solved
  frame of any episode (solved episodes' earlier frames, and failed episodes when stored).

Split: an episode belongs to "val" when a hash of its index is 0 mod VAL_EVERY (5%), so the split
does not depend on shard size or on which shards exist.

Why a rotating pool: frame decoding is the cost (LeRobot's users report loaders bound by video
decoding). The stream visits the split's shards in a seeded order per epoch, `pool_shards` at a
time: the group's frames are decoded once into one uint8 array (a background thread decodes the
next group meanwhile), then `reuse` x (frames in the group) examples are drawn from it at random
(task by weight, then episode/step uniformly). A default 1M-frame dataset (37 GB decoded) never
sits in memory at once; a group of 8 block8 shards (~13k frames) is ~0.5 GB, twice that with the
prefetched next group. Stream position = (epoch, group, example
index); the group's draws derive from SeedSequence(seed, split, epoch, group) alone, so restoring
rebuilds the same group and skips to the same example.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data import prompts, store
from langtable import codec
from langtable.objects import ALL_OBJECTS
from langtable.oracle import Oracle
from langtable.tasks import Task, sample_task

VAL_EVERY = 20
SPLITS = ("train", "val")
STATE_VERSION = 1
# "X Y" of every bin pair, made by codec.format_bins once: (x + N) * (2N + 1) + (y + N) -> text.
# A chunk's text is its pairs' texts joined by spaces, which is format_bins of the chunk (tested).
_PAIR_TEXT = tuple(codec.format_bins(np.array([x, y])) for x in codec.VALUES for y in codec.VALUES)


def action_text(bins: np.ndarray) -> str:
    """Bins (k, 2) int -> codec.format_bins(bins), from the precomputed pair table."""
    w = 2 * codec.N + 1
    return " ".join([_PAIR_TEXT[(int(x) + codec.N) * w + int(y) + codec.N] for x, y in bins.tolist()])


def is_val(index: int) -> bool:
    """Whether episode `index` is in the validation split (a fixed 1-in-VAL_EVERY hash)."""
    h = int.from_bytes(hashlib.sha256(f"langtable-val:{index}".encode()).digest()[:8], "little")
    return h % VAL_EVERY == 0


@dataclass
class Pool:
    """The decoded frames and per-frame / per-step arrays of one group of shards (split only).

    Frame arrays are indexed by pool frame f, step arrays by pool step s, episode arrays by e.
    """

    frames: np.ndarray  # uint8 (F, H, W, 3)
    effector: np.ndarray  # float32 (F, 2) metres
    target: np.ndarray  # float32 (F, 2) metres, the arm's commanded target (env.get_state's)
    success: np.ndarray  # bool (F,)
    frame_ep: np.ndarray  # int64 (F,) episode of frame f
    frame_t: np.ndarray  # int64 (F,) time index of frame f in its episode
    action: np.ndarray  # int8 (N, 2) label bins
    step_ep: np.ndarray  # int64 (N,)
    ep_frame0: np.ndarray  # int64 (E,) first frame of episode e
    ep_step0: np.ndarray  # int64 (E,) first step of episode e
    ep_len: np.ndarray  # int64 (E,) steps T of episode e
    ep_solved: np.ndarray  # bool (E,)
    ep_actionable: np.ndarray  # bool (E,) labels usable for the action task
    instructions: list[str]  # (E,)
    obj_xy: np.ndarray  # float32 (F, K, 2) object centres, metres, NaN when fallen or absent
    phrases: list[list[str]]  # (E,) each object's full name ("red moon"), in obj_xy's order
    names: list[list[str]]  # (E,) the object names, in obj_xy's order
    tasks: list[Task]  # (E,)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])


def _empty_pool(hw: tuple[int, int]) -> Pool:
    z = np.zeros(0, np.int64)
    return Pool(np.zeros((0, *hw, 3), np.uint8), np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32),
                np.zeros(0, bool), z, z,
                np.zeros((0, 2), np.int8), z, z, z, z, np.zeros(0, bool), np.zeros(0, bool), [],
                np.zeros((0, 0, 2), np.float32), [], [], [])


def build_pool(shards: list[store.Shard], split: str, hw: tuple[int, int], alloc=None) -> Pool:
    """Decode the `split` episodes of these shards into one Pool; alloc(n) -> uint8 (n, H, W, 3)
    gives the frame buffer (a recycled one saves the page faults of fresh memory)."""
    sel = []  # (shard, local episode)
    for sh in shards:
        for e, m in enumerate(sh.episodes_meta):
            if is_val(m["index"]) == (split == "val"):
                sel.append((sh, e))
    if not sel:
        return _empty_pool(hw)
    lens = np.array([sh.episodes_meta[e]["length"] for sh, e in sel], np.int64)
    n_frames = int((lens + 1).sum())
    pool = _empty_pool(hw)
    pool.frames = alloc(n_frames) if alloc is not None else np.empty((n_frames, *hw, 3), np.uint8)
    ep_frame0 = np.concatenate([[0], np.cumsum(lens + 1)[:-1]]).astype(np.int64)
    ep_step0 = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
    names = [sh.episodes_meta[e]["names"] for sh, e in sel]
    pool.obj_xy = np.full((n_frames, max(map(len, names)), 2), np.nan, np.float32)
    eff, tgt, succ, act = [], [], [], []
    for (sh, e), f0, n in zip(sel, ep_frame0, map(len, names), strict=True):
        fa, fb = sh.frame_range(e)
        sa, sb = sh.step_range(e)
        sh.decode(np.arange(fa, fb), out=pool.frames[f0:f0 + fb - fa])
        pool.obj_xy[f0:f0 + fb - fa, :n] = sh.arrays["poses"][fa:fb, :n, :2]
        eff.append(sh.arrays["effector"][fa:fb])
        tgt.append(sh.arrays["effector_target"][fa:fb])
        succ.append(sh.arrays["success"][fa:fb])
        act.append(sh.arrays["action"][sa:sb])
    E = len(sel)
    pool.effector = np.concatenate(eff)
    pool.target = np.concatenate(tgt)
    pool.success = np.concatenate(succ)
    pool.action = np.concatenate(act).reshape(-1, 2)
    pool.frame_ep = np.repeat(np.arange(E), lens + 1)
    pool.frame_t = np.arange(n_frames) - ep_frame0[pool.frame_ep]
    pool.step_ep = np.repeat(np.arange(E), lens)
    pool.ep_frame0, pool.ep_step0, pool.ep_len = ep_frame0, ep_step0, lens
    pool.ep_solved = np.array([sh.episodes_meta[e]["success"] for sh, e in sel], bool)
    relabelled = np.array(["executed" in sh.arrays for sh, _ in sel], bool)
    pool.ep_actionable = pool.ep_solved | relabelled
    pool.instructions = [sh.episodes_meta[e]["instruction"] for sh, e in sel]
    pool.phrases = [[ALL_OBJECTS[n].phrase for n in ns] for ns in names]
    pool.names = names
    pool.tasks = [Task.from_dict(sh.episodes_meta[e]["task"]) for sh, e in sel]
    return pool


@dataclass(frozen=True)
class Scene:
    """The true state behind one action example at its frame t (a teacher's input; model.train
    --distill): what model.state_bc.features reads, as env.get_state would give it live."""

    effector: np.ndarray  # float64 (2,) metres
    target: np.ndarray  # float64 (2,) metres, the arm's commanded target
    positions: dict[str, np.ndarray]  # {name: centre (2,) float64 metres} of the on-table objects
    task: Task


def scene_at(pool: Pool, f: int) -> Scene:
    """The Scene of pool frame f."""
    ep = int(pool.frame_ep[f])
    return Scene(pool.effector[f].astype(np.float64), pool.target[f].astype(np.float64),
                 store.object_positions(pool.obj_xy[f], pool.names[ep]), pool.tasks[ep])


def counterfactual_scene(pool: Pool, f: int, seed: int) -> Scene:
    """The Scene of pool frame f with a task of its episode's family posed on the frame's layout
    (tasks.sample_task with default_rng(seed); the episode's own task when none can be posed)."""
    sc = scene_at(pool, f)
    posed = sample_task(sc.task.family, sc.positions, np.random.default_rng(seed))
    return Scene(sc.effector, sc.target, sc.positions, posed or sc.task)


def max_shift(hw: tuple[int, int]) -> int:
    """The largest --shift (pixels) for frames of size hw: a quarter of the shorter side, beyond
    which the replicated edge would fill much of the picture."""
    return min(hw) // 4


def shift_frames(frames: np.ndarray, dy: int, dx: int) -> np.ndarray:
    """frames (..., H, W, C) moved down dy and right dx pixels (|dy| < H, |dx| < W); copies of
    the frame's edge pixels fill what is uncovered (not black, which the model never sees).
    out[..., r, c, :] = frames[..., clip(r - dy), clip(c - dx), :], by slices: 40x faster than
    that fancy index (9 against 376 us per example at 96 x 128; the index alone cost 8% of a
    training step at 51 action examples per batch)."""
    h, w = frames.shape[-3:-1]
    out = np.empty_like(frames)
    r0, r1, c0, c1 = max(dy, 0), h + min(dy, 0), max(dx, 0), w + min(dx, 0)  # where the image lands
    out[..., r0:r1, c0:c1, :] = frames[..., r0 - dy:r1 - dy, c0 - dx:c1 - dx, :]
    out[..., r0:r1, :c0, :] = out[..., r0:r1, c0:c0 + 1, :]
    out[..., r0:r1, c1:, :] = out[..., r0:r1, c1 - 1:c1, :]
    out[..., :r0, :, :] = out[..., r0:r0 + 1, :, :]
    out[..., r1:, :, :] = out[..., r1 - 1:r1, :, :]
    return out


@dataclass
class Plan:
    """The examples drawn from one pool: task id, two pool frames, and what the target needs."""

    task: np.ndarray  # int64 (n,) index into prompts.TASKS
    frame_a: np.ndarray  # int64 (n,)
    frame_b: np.ndarray  # int64 (n,)
    aux: np.ndarray  # int64 (n,): action, goal: pool step; timesteps: gap; success: 1 yes / 0 no;
    #                  locate, relative: object index into the pool's obj_xy; counterfactual: the
    #                  seed of the task posed on the frame
    shift: np.ndarray | None = None  # int64 (n, 2) (rows, cols) pixels the frames move (augmentation)
    cell_seed: np.ndarray | None = None  # int64 (n,): the seed of each example's cell noise (cells)

    def __len__(self) -> int:
        return int(self.task.shape[0])


# The cells option's training noise, from stage 13's `locate` answers (research log, "Perception
# or control, at stage 13"): 5-7% of the named block's answers land on another object; most of
# the rest are exact or one cell off (59-72% exact).
CELL_SWAP = 0.06
CELL_JITTER = 0.25


def noisy_cells(names: list[str], cells: dict[str, tuple[int, int]], fallback: tuple[int, int],
                rng: np.random.Generator) -> list[tuple[int, int]]:
    """The cells option's prompt cells: for each of `names`, its cell in `cells` ({on-table
    object: (row, col)}; `fallback`, the arm's, for one that fell), swapped with probability
    CELL_SWAP for another on-table object's, else each coordinate moved by one cell with
    probability CELL_JITTER (clipped to the grid)."""
    out = []
    others = sorted(cells)
    for n in names:
        rc = cells.get(n, fallback)
        rest = [o for o in others if o != n]
        if rest and rng.random() < CELL_SWAP:
            rc = cells[rest[int(rng.integers(len(rest)))]]
        else:
            step = rng.choice((-1, 1), size=2) * (rng.random(2) < CELL_JITTER)
            rc = prompts.clip_cell(np.asarray(rc) + step)
        out.append((int(rc[0]), int(rc[1])))
    return out


def draw_plan(pool: Pool, weights: np.ndarray, n: int, rng: np.random.Generator, history: bool = True) -> Plan:
    """n random examples from a pool; tasks with no eligible data in this pool are re-weighted out."""
    T = len(prompts.TASKS)
    steps = np.flatnonzero(pool.ep_actionable[pool.step_ep]) if pool.action.size else np.zeros(0, np.int64)
    solved = np.flatnonzero(pool.ep_solved)
    multi = np.flatnonzero(pool.ep_len >= 1)
    later = pool.frame_t >= 1
    pos_frames = np.flatnonzero(pool.success & later)
    neg_frames = np.flatnonzero(~pool.success & later)
    located = np.flatnonzero(~np.isnan(pool.obj_xy[:, :, 0]).all(axis=1))  # frames with an object
    has = {"action": steps.size > 0, "instruction": solved.size > 0, "position": pool.num_frames > 0,
           "timesteps": multi.size > 0, "success": pos_frames.size + neg_frames.size > 0,
           "locate": located.size > 0, "relative": located.size > 0, "goal": steps.size > 0,
           "counterfactual": steps.size > 0}
    available = np.array([has[t] for t in prompts.TASKS])  # by name: a new task must say here
    w = np.where(available, weights, 0.0)
    if n == 0 or w.sum() == 0:
        z = np.zeros(0, np.int64)
        return Plan(z, z, z, z)
    task = rng.choice(T, size=n, p=w / w.sum())
    fa, fb, aux = (np.zeros(n, np.int64) for _ in range(3))
    idx = {name: np.flatnonzero(task == i) for i, name in enumerate(prompts.TASKS)}

    def prev_cur(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not history:  # the current frame twice: nothing to read the last action off
            return frames, frames
        return np.where(pool.frame_t[frames] > 0, frames - 1, frames), frames

    for name in ("action", "goal"):  # goal: an action example's frame, asked where the block goes
        i = idx[name]
        if i.size:
            s = steps[rng.integers(steps.size, size=i.size)]
            ep = pool.step_ep[s]
            fa[i], fb[i] = prev_cur(pool.ep_frame0[ep] + (s - pool.ep_step0[ep]))
            aux[i] = s
    i = idx["instruction"]
    ep = solved[rng.integers(solved.size, size=i.size)] if i.size else i
    fa[i], fb[i] = pool.ep_frame0[ep], pool.ep_frame0[ep] + pool.ep_len[ep]
    i = idx["position"]
    fa[i], fb[i] = prev_cur(rng.integers(pool.num_frames, size=i.size))
    i = idx["timesteps"]
    if i.size:
        ep = multi[rng.integers(multi.size, size=i.size)]
        gap = 1 + rng.integers(np.minimum(prompts.MAX_TIMESTEPS, pool.ep_len[ep]))
        t0 = rng.integers(pool.ep_len[ep] - gap + 1)
        fa[i] = pool.ep_frame0[ep] + t0
        fb[i] = fa[i] + gap
        aux[i] = gap
    i = idx["success"]
    if i.size:
        yes = rng.random(i.size) < 0.5
        yes = np.where(pos_frames.size == 0, False, np.where(neg_frames.size == 0, True, yes))
        f = np.where(yes, pos_frames[rng.integers(max(pos_frames.size, 1), size=i.size)] if pos_frames.size else 0,
                     neg_frames[rng.integers(max(neg_frames.size, 1), size=i.size)] if neg_frames.size else 0)
        fa[i] = pool.ep_frame0[pool.frame_ep[f]]
        fb[i] = f
        aux[i] = yes
    i = np.concatenate([idx["locate"], idx["relative"]])
    if i.size:
        f = located[rng.integers(located.size, size=i.size)]
        fa[i], fb[i] = prev_cur(f)
        on_table = ~np.isnan(pool.obj_xy[f, :, 0])  # (n, K), at least one True per row
        aux[i] = np.argmax(np.where(on_table, rng.random(on_table.shape), -1.0), axis=1)
    i = idx["counterfactual"]  # drawn last, so that every other task's draws stay as they were
    if i.size:
        s = steps[rng.integers(steps.size, size=i.size)]
        ep = pool.step_ep[s]
        fa[i], fb[i] = prev_cur(pool.ep_frame0[ep] + (s - pool.ep_step0[ep]))
        aux[i] = rng.integers(2**62, size=i.size)
    return Plan(task, fa, fb, aux)


class EmptySplitError(ValueError):
    """A dataset holds no episodes of the split asked for (1 in VAL_EVERY indices are val)."""


def check_weights(weights: dict[str, float]) -> np.ndarray:
    """A mixture {task: weight} -> the weights in prompts.TASKS order (len(TASKS),); raises
    ValueError naming an unknown task, or weights that are negative, not finite or all zero."""
    bad = sorted(set(weights) - set(prompts.TASKS))
    if bad:
        raise ValueError(f"unknown tasks {bad} in weights: expected keys from {prompts.TASKS}")
    w = np.array([float(weights.get(t, 0.0)) for t in prompts.TASKS])
    if np.any(w < 0) or not np.isfinite(w).all() or w.sum() <= 0:
        raise ValueError(f"task weights must be finite, non-negative and not all zero: {weights}")
    return w


class CotrainLoader:
    """Batches of the co-training tasks from a generated dataset (see module docstring).

    data_dir: one dataset directory, or a list of them streamed as one (DAgger aggregation: the
    oracle dataset plus relabelled rollouts; their frame sizes must match).
    weights: {task: weight} over data.prompts.TASKS (missing tasks weigh 0). chunk: actions per
    action target. effector_in_prompt: the action prompt carries the arm's grid cell.
    history: the one-instant tasks (action, position, locate, relative) see frames (t-1, t);
    False shows frame t twice (model.vla.VLAConfig.history says why). plan: action targets
    start with prompts.plan_answer (model.vla.VLAConfig.plan).
    pool_shards: shards decoded at a time; reuse: examples drawn per decoded frame;
    skip_corrupt: warn and skip a damaged shard instead of raising CorruptShardError.
    scenes: each batch also carries "scene", the true state (Scene) of every action and
    counterfactual example (with the posed task; None for the other tasks), for a teacher that
    labels from the state; it draws nothing, so the stream is the same with it on or off.
    shift: augmentation, in pixels (0 to max_shift(hw)): each action example's two frames move
    together by one random (rows, cols) offset of up to `shift` per axis, edges replicated (DrQ's
    random shift). Only the action task's frames move: its target is a relative push, which a
    shift of a pixel or two leaves right (at 96 x 128, 1 px is 4.8 mm), while the position and
    locate answers are grid cells of 1.9 x 2.6 px that it would make wrong. For the same reason
    it is refused with plan="absolute" or effector_in_prompt, which put absolute cells in the
    action example. The offsets come from their own random stream, so the examples are those of
    shift=0.
    """

    def __init__(self, data_dir: str | Path | list[str | Path], weights: dict[str, float], batch_size: int, seed: int,
                 split: str = "train", chunk: int = 1, effector_in_prompt: bool = False, history: bool = True,
                 plan: str = "", *,
                 pool_shards: int = 8, reuse: float = 4.0, skip_corrupt: bool = False, prefetch: bool = True,
                 scenes: bool = False, shift: int = 0, cells: bool = False):
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: expected one of {SPLITS}")
        w = check_weights(weights)
        if batch_size < 1 or chunk < 1 or pool_shards < 1 or reuse <= 0:
            raise ValueError("batch_size, chunk, pool_shards and reuse must be positive")
        dirs = list(data_dir) if isinstance(data_dir, (list, tuple)) else [data_dir]
        if not dirs:
            raise ValueError("no dataset directory given")
        self.roots = [Path(d) for d in dirs]
        self.manifests = [store.load_manifest(r) for r in self.roots]
        sizes = {tuple(m["args"]["obs_size"]) for m in self.manifests}
        if len(sizes) > 1:
            raise ValueError(f"datasets {[str(r) for r in self.roots]} have different frame sizes {sorted(sizes)}")
        self.weights, self.batch_size, self.seed, self.split = w, int(batch_size), int(seed), split
        self.chunk, self.effector_in_prompt, self.history = int(chunk), bool(effector_in_prompt), bool(history)
        self.arm_in_prompt = prompts.prompt_options(plan, bool(cells), self.effector_in_prompt)
        self.plan = plan
        self.pool_shards, self.reuse, self.skip_corrupt = int(pool_shards), float(reuse), bool(skip_corrupt)
        self.scenes, self.cells = bool(scenes), bool(cells)
        self.hw = sizes.pop()
        if isinstance(shift, bool) or not isinstance(shift, (int, np.integer)) or not 0 <= shift <= max_shift(self.hw):
            raise ValueError(f"shift={shift!r}: must be a whole number of pixels from 0 to {max_shift(self.hw)} "
                             f"for {self.hw[0]} x {self.hw[1]} frames")
        if self.weights[prompts.TASKS.index("counterfactual")] > 0 and self.chunk > 1:
            raise ValueError(f"the counterfactual task needs chunk=1 (got {chunk}): the oracle labels "
                             "the frame's state, not the steps after it")
        self._oracle = Oracle()
        if shift and (plan == "absolute" or self.arm_in_prompt):
            raise ValueError(f"shift={shift} moves the frames but not the absolute grid cells that "
                             "plan='absolute', effector_in_prompt and cells put in the action example")
        self.shift = int(shift)
        self.shards = [(d, k) for d in range(len(self.roots)) for k in self._check_shards(d)]
        if not self.shards:
            raise ValueError(f"{', '.join(map(str, self.roots))}: no usable shards")
        self._executor = cf.ThreadPoolExecutor(1) if prefetch else None
        self._pending: dict[tuple[int, int], cf.Future] = {}
        self._epoch, self._group, self._pos = 0, 0, 0
        self._pool: Pool | None = None
        self._spare: list[np.ndarray] = []  # frame buffers of retired pools, for reuse
        self._lock = threading.Lock()
        self._plan: Plan | None = None
        self._check_split_nonempty()

    # ------------------------------------------------------------------ shards and groups

    def _check_shards(self, d: int) -> list[int]:
        """Listed shards of dataset d whose files have the recorded size (cheap; sha256 is
        checked when a shard is read)."""
        root, m = self.roots[d], self.manifests[d]
        listed = sorted(int(k) for k in m["shards"])
        if len(listed) < m["num_shards"]:
            warnings.warn(f"{root}: only {len(listed)} of {m['num_shards']} shards are complete; "
                          f"finish it with `{store.generate_command(m['args'], root)}`", stacklevel=3)
        ok = []
        for k in listed:
            p, e = store.shard_path(root, k), m["shards"][str(k)]
            size = p.stat().st_size if p.exists() else None
            if size != e["bytes"]:
                why = "missing" if size is None else f"truncated or altered ({size} bytes, manifest says {e['bytes']})"
                msg = f"shard {p} is {why}; {store.regenerate_hint(root, k, m)}"
                if not self.skip_corrupt:
                    raise store.CorruptShardError(msg)
                warnings.warn(f"skipping: {msg}", stacklevel=3)
                continue
            ok.append(k)
        return ok

    def _check_split_nonempty(self) -> None:
        names = ", ".join(map(str, self.roots))
        if sum(self.manifests[d]["shards"][str(k)]["stored"] for d, k in self.shards) == 0:
            raise ValueError(f"{names}: no episodes stored")
        any_in = any(is_val(i) == (self.split == "val") for d, k in self.shards
                     for i in range(*store.shard_range(self.manifests[d]["args"], k)))
        if not any_in:
            raise EmptySplitError(f"{names}: no {self.split!r} episodes (1 in {VAL_EVERY} episode "
                             "indices go to val): generate more episodes")

    def _order(self, epoch: int) -> list[tuple[int, int]]:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, SPLITS.index(self.split), epoch]))
        return [self.shards[i] for i in rng.permutation(len(self.shards))]

    def _groups(self) -> int:
        return -(-len(self.shards) // self.pool_shards)

    def _group_shards(self, epoch: int, group: int) -> list[tuple[int, int]]:
        return self._order(epoch)[group * self.pool_shards:(group + 1) * self.pool_shards]

    def _load(self, epoch: int, group: int) -> tuple[Pool, Plan]:
        shards = []
        for d, k in self._group_shards(epoch, group):
            m = self.manifests[d]
            try:
                shards.append(store.read_shard(self.roots[d], k, m["shards"][str(k)], m))
            except store.CorruptShardError as e:
                if not self.skip_corrupt:
                    raise
                warnings.warn(f"skipping: {e}", stacklevel=2)
        pool = build_pool(shards, self.split, self.hw, self._alloc)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, SPLITS.index(self.split), epoch, group, 1]))
        plan = draw_plan(pool, self.weights, int(round(self.reuse * pool.num_frames)), rng, self.history)
        if self.shift:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, SPLITS.index(self.split), epoch, group, 2]))
            offsets = rng.integers(-self.shift, self.shift + 1, size=(len(plan), 2))
            plan.shift = np.where((plan.task == prompts.TASKS.index("action"))[:, None], offsets, 0)
        if self.cells:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, SPLITS.index(self.split), epoch, group, 3]))
            plan.cell_seed = rng.integers(2**62, size=len(plan))
        return pool, plan

    def _alloc(self, n: int) -> np.ndarray:
        """A frame buffer of n frames: a recycled one when large enough (its first n frames)."""
        with self._lock:
            for i, buf in enumerate(self._spare):
                if buf.shape[0] >= n:
                    return self._spare.pop(i)[:n]
        return np.empty((int(n * 1.2) + 1, *self.hw, 3), np.uint8)[:n]  # headroom for later groups

    def _release(self, pool: Pool | None) -> None:
        if pool is not None and pool.frames.base is not None:
            with self._lock:
                self._spare = [pool.frames.base, *self._spare][:2]

    def _next_key(self, epoch: int, group: int) -> tuple[int, int]:
        return (epoch, group + 1) if group + 1 < self._groups() else (epoch + 1, 0)

    def _get(self, key: tuple[int, int]) -> tuple[Pool, Plan]:
        fut = self._pending.pop(key, None)
        result = fut.result() if fut is not None else self._load(*key)
        for k in list(self._pending):  # stale prefetches (after a restore)
            self._pending.pop(k).cancel()
        if self._executor is not None:
            nxt = self._next_key(*key)
            self._pending[nxt] = self._executor.submit(self._load, *nxt)
        return result

    def _advance(self) -> None:
        """Make the current plan non-exhausted, moving to the next group(s) as needed."""
        empty_groups = 0
        while self._plan is None or self._pos >= len(self._plan):
            if self._plan is not None:
                self._epoch, self._group = self._next_key(self._epoch, self._group)
                self._pos = 0
            old = self._pool
            self._pool, self._plan = self._get((self._epoch, self._group))
            self._release(old)
            if len(self._plan) == 0:
                empty_groups += 1
                if empty_groups > self._groups():
                    raise ValueError(f"{', '.join(map(str, self.roots))}: no {self.split!r} examples "
                                     "for the weighted tasks")

    # ------------------------------------------------------------------ examples

    def _cells(self, pool: Pool, fb: int, instruction: str, names, seed: int) -> list[tuple[int, int]] | None:
        """The cells option's prompt cells for an action example at frame fb (None when off)."""
        if not self.cells:
            return None
        scene = store.object_positions(pool.obj_xy[fb], names)
        cells = {n: prompts.position_cell(xy) for n, xy in scene.items()}
        arm = prompts.position_cell(pool.effector[fb].astype(np.float64))
        return noisy_cells(prompts.named_objects(instruction, names), cells, arm, np.random.default_rng(seed))

    def _text(self, pool: Pool, task: int, fb: int, aux: int, cell_seed: int = 0) -> tuple[str, str]:
        name = prompts.TASKS[task]
        ep = int(pool.frame_ep[fb])
        instr = pool.instructions[ep]
        if name == "action":
            eff = pool.effector[fb].astype(np.float64) if self.arm_in_prompt else None
            end = pool.ep_step0[ep] + pool.ep_len[ep]
            take = min(self.chunk, int(end - aux))
            bins = pool.action[aux:aux + take]
            if take < self.chunk:
                bins = np.concatenate([bins, np.zeros((self.chunk - take, 2), bins.dtype)])
            answer = action_text(bins)
            if self.plan:  # the closed-loop twin is model.policy's --true-plan: one function
                scene = store.object_positions(pool.obj_xy[fb], pool.names[ep])
                answer = f"{prompts.true_plan(pool.tasks[ep], scene, pool.effector[fb], self.plan)} {answer}"
            return prompts.action_prompt(instr, eff, self._cells(pool, fb, instr, pool.names[ep], cell_seed)), answer
        if name == "instruction":
            return prompts.instruction_prompt(), instr
        if name == "position":
            return prompts.position_prompt(), prompts.position_answer(pool.effector[fb].astype(np.float64))
        if name == "timesteps":
            return prompts.timesteps_prompt(), str(int(aux))
        if name == "goal":
            scene = store.object_positions(pool.obj_xy[fb], pool.names[ep])
            return prompts.goal_prompt(instr), prompts.goal_answer(pool.tasks[ep], scene)
        if name == "counterfactual":
            return self._counterfactual(pool, fb, aux, cell_seed)
        if name in ("locate", "relative"):
            xy = pool.obj_xy[fb, aux].astype(np.float64)
            phrase = pool.phrases[ep][aux]
            if name == "locate":
                return prompts.locate_prompt(phrase), prompts.position_answer(xy)
            return prompts.relative_prompt(phrase), prompts.relative_answer(xy, pool.effector[fb])
        return prompts.success_prompt(instr), prompts.YES if aux else prompts.NO

    def _counterfactual(self, pool: Pool, fb: int, seed: int, cell_seed: int = 0) -> tuple[str, str]:
        """(action prompt, oracle action) for a task of the episode's family posed on frame fb."""
        sc = counterfactual_scene(pool, fb, seed)
        answer = action_text(codec.to_bins(self._oracle.delta_for(sc.task, sc.positions, sc.effector, sc.target))[None])
        if self.plan:
            answer = f"{prompts.true_plan(sc.task, sc.positions, pool.effector[fb], self.plan)} {answer}"
        # posed on the frame's on-table objects, so named by their naming rule, not the episode's
        cells = self._cells(pool, fb, sc.task.instruction, list(sc.positions), cell_seed)
        return prompts.action_prompt(sc.task.instruction, sc.effector if self.arm_in_prompt else None,
                                     cells), answer

    def next_batch(self) -> dict:
        B = self.batch_size
        frames = np.empty((B, 2, *self.hw, 3), np.uint8)
        prompt, target, task, scene = [], [], [], []
        filled = 0
        while filled < B:
            self._advance()
            plan, pool = self._plan, self._pool
            n = min(B - filled, len(plan) - self._pos)
            sl = slice(self._pos, self._pos + n)
            src = pool.frames
            for j, (a, b) in enumerate(zip(plan.frame_a[sl].tolist(), plan.frame_b[sl].tolist(), strict=True)):
                frames[filled + j, 0] = src[a]  # per-frame copies beat fancy indexing (no temporary)
                frames[filled + j, 1] = src[b]
            if plan.shift is not None:
                for j, (dy, dx) in enumerate(plan.shift[sl].tolist()):
                    if dy or dx:
                        frames[filled + j] = shift_frames(frames[filled + j], dy, dx)
            seeds = plan.cell_seed[sl].tolist() if plan.cell_seed is not None else [0] * n
            for t, fb, aux, cs in zip(plan.task[sl].tolist(), plan.frame_b[sl].tolist(), plan.aux[sl].tolist(), seeds,
                                      strict=True):
                p, y = self._text(pool, t, fb, aux, cs)
                prompt.append(p)
                target.append(y)
                task.append(prompts.TASKS[t])
                if self.scenes:
                    name = prompts.TASKS[t]
                    scene.append(scene_at(pool, fb) if name == "action" else
                                 counterfactual_scene(pool, fb, aux) if name == "counterfactual" else None)
            self._pos += n
            filled += n
        out = {"frames": frames, "prompt": prompt, "target": target, "task": task}
        if self.scenes:
            out["scene"] = scene
        return out

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        return self.next_batch()

    # ------------------------------------------------------------------ resume

    def _config(self) -> dict:
        return {"data": [m["fingerprint"] for m in self.manifests], "weights": self.weights.tolist(), "batch_size": self.batch_size,
                "seed": self.seed, "split": self.split, "chunk": self.chunk,
                "effector_in_prompt": self.effector_in_prompt, "history": self.history, "pool_shards": self.pool_shards,
                "reuse": self.reuse, "shards": [list(s) for s in self.shards],
                **({"plan": self.plan} if self.plan else {}),  # absent when off: older states restore
                **({"shift": self.shift} if self.shift else {}),
                **({"cells": True} if self.cells else {})}

    def state(self) -> dict:
        """The stream position as JSON-able data (taken between batches)."""
        return {"version": STATE_VERSION, "epoch": self._epoch, "group": self._group, "pos": self._pos,
                "started": self._plan is not None, "config": self._config()}

    def restore(self, state: dict) -> CotrainLoader:
        """Continue from `state` (from a loader built with the same args over the same data);
        ValueError naming the problem for a state of another version, config or shape."""
        if not isinstance(state, dict):
            raise ValueError(f"loader state is malformed: expected a JSON object, got {type(state).__name__}")
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"loader state version {state.get('version')!r}, expected {STATE_VERSION}")
        bad = [k for k, ok in (("config", isinstance(state.get("config"), dict)),
                               ("started", isinstance(state.get("started"), bool)),
                               *((k, type(state.get(k)) is int and state[k] >= 0) for k in ("epoch", "group", "pos")))
               if not ok]
        if bad:
            raise ValueError(f"loader state is malformed: {', '.join(f'{k}={state.get(k)!r}' for k in bad)} "
                             "(expected config an object, started a bool, epoch, group and pos integers >= 0)")
        if state["config"] != self._config():
            ours = self._config()
            diff = sorted(k for k in state["config"].keys() | ours.keys() if state["config"].get(k) != ours.get(k))
            raise ValueError(f"loader state is from a different loader config or dataset (differs in {diff})")
        self._epoch, self._group, self._pos = int(state["epoch"]), int(state["group"]), int(state["pos"])
        self._pool, self._plan = (None, None)
        if state["started"]:
            self._pool, self._plan = self._get((self._epoch, self._group))
        return self

    def close(self) -> None:
        if self._executor is not None:
            for f in self._pending.values():
                f.cancel()
            self._executor.shutdown(wait=True)
            self._executor = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
