"""`langtable generate`: oracle demonstrations in K processes, sharded, resumable.

    langtable generate --out DIR --episodes N --tasks all --blocks block8 --workers 2 --seed 0

Episode i is fully determined by (seed, i): its env reset seed, its oracle noise seed, its task
family and its relabel-policy seed are drawn from np.random.SeedSequence(seed, spawn_key=(i, j)).
Episode indices are cut into fixed shards of --shard-size, so `--shards a:b` on several machines
unions to the same dataset, and rerunning the same command after a crash (even kill -9) writes
only the shards that are missing. Each shard is written to a temporary name, fsync'd and renamed
when complete; the manifest is updated under a file lock after every shard.

--relabel-with POLICY (DAgger): POLICY ("random", "default" or a checkpoint path) drives the env
and the oracle's action for each visited state is stored as the label; a resume takes any name
of the same checkpoint folder (relative, absolute, "default"). The policy is loaded through
`eval.policies.make_policy`, imported lazily here: with `model.train`'s one-thread XLA flags for
the relabel workers, data/'s upward imports, used only on this path (no other module of data/
imports eval/ or model/). With
--relabel-beta B (DAgger's mixture policy), at each step the oracle's own label is executed
instead of the policy's action with probability B (seeded per episode), so the rollouts stay
nearer the oracle's states; the label stored is the oracle's either way.

--label-with TEACHER (with --relabel-with): a privileged-state policy (`langtable state-bc`) labels
the visited states instead of the oracle (its greedy bins): a teacher whose labels are a smooth
function of the state, where the oracle's labels switch between pushing and going round.
--relabel-beta then executes the teacher's label.

--relabel-escape T: the relabel checkpoint decodes with model.policy's loop escape at temperature
T (default: its export's own decode.escape, so `model/checkpoints/default` samples where it
loops; 0: greedy). The resolved value is part of the manifest's args when nonzero, so a resume
cannot mix two decodings.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.reduction import ForkingPickler
from pathlib import Path

import numpy as np

import langtable
from data import store
from langtable import checks, codec, provenance, render, tasks
from langtable.checks import out_dir
from langtable.env import MAX_STEPS, EnvConfig
from langtable.oracle import Oracle
from langtable.progress import progress_bar
from langtable.tasks import positions

DEFAULT_SHARD_SIZE = 100
RELABEL_SLOTS = 16  # relabel episodes stepped at once (one policy batch)


@dataclass(frozen=True)
class GenConfig:
    """The content-determining generation args (what the manifest's `args` holds)."""

    episodes: int
    tasks: tuple[str, ...]
    blocks: str = "block8"
    seed: int = 0
    keep_failed: bool = False
    noise: float = 0.0  # oracle action noise std, metres
    obs_size: tuple[int, int] = render.DEFAULT_SIZE  # (H, W) pixels
    max_steps: int = MAX_STEPS
    relabel_with: str | None = None
    shard_size: int = DEFAULT_SHARD_SIZE
    relabel_beta: float = 0.0  # probability that a relabel step executes the oracle's label
    label_with: str | None = None  # a state-BC teacher that labels relabel rollouts (None: the oracle)
    # the relabel policy's loop-escape temperature, resolved (the CLI resolves an export's own
    # decode.escape; built here directly, GenConfig decodes greedily unless told)
    relabel_escape: float = 0.0

    def __post_init__(self):
        # numpy's SeedSequence refuses a negative one later, after the manifest would have locked it in
        checks.integer("--seed", self.seed, 0)
        checks.nonneg("noise (--noise)", self.noise, "a finite std in metres >= 0")
        for family in self.tasks:  # a setting the env refuses fails here, before any file is written
            EnvConfig(**self.env_kwargs(family))
        if self.label_with and not self.relabel_with:
            raise ValueError("--label-with needs --relabel-with (it labels a policy's rollouts)")
        if not 0.0 <= self.relabel_beta <= 1.0:
            raise ValueError(f"--relabel-beta must be in [0, 1], got {self.relabel_beta}")
        if self.relabel_beta > 0 and not self.relabel_with:
            raise ValueError("--relabel-beta needs --relabel-with (a policy to mix with the oracle)")
        checks.nonneg("relabel_escape (--relabel-escape)", self.relabel_escape)
        if self.relabel_escape > 0 and not self.relabel_with:
            raise ValueError("--relabel-escape needs --relabel-with (the policy that decodes with it)")

    def to_args(self) -> dict:
        return {"episodes": self.episodes, "tasks": list(self.tasks), "blocks": self.blocks,
                "seed": self.seed, "keep_failed": self.keep_failed, "noise": float(self.noise),
                "obs_size": list(self.obs_size), "max_steps": self.max_steps,
                "relabel_with": self.relabel_with, "shard_size": self.shard_size,
                # only when set: datasets made before the option keep their manifests' args
                **({"relabel_beta": float(self.relabel_beta)} if self.relabel_beta else {}),
                **({"label_with": self.label_with} if self.label_with else {}),
                **({"relabel_escape": float(self.relabel_escape)} if self.relabel_escape else {})}

    @staticmethod
    def from_args(a: dict) -> GenConfig:
        return GenConfig(episodes=a["episodes"], tasks=tuple(a["tasks"]), blocks=a["blocks"], seed=a["seed"],
                         keep_failed=a["keep_failed"], noise=a["noise"], obs_size=tuple(a["obs_size"]),
                         max_steps=a["max_steps"], relabel_with=a["relabel_with"], shard_size=a["shard_size"],
                         relabel_beta=a.get("relabel_beta", 0.0), label_with=a.get("label_with"),
                         relabel_escape=a.get("relabel_escape", 0.0))

    def env_kwargs(self, family: str) -> dict:
        return {"task": family, "blocks": self.blocks, "obs_size": tuple(self.obs_size),
                "max_steps": self.max_steps}


def episode_seeds(seed: int, i: int) -> dict[str, int]:
    """The per-episode seeds of episode i (64-bit, independent streams)."""
    def draw(j: int) -> int:
        return int(np.random.SeedSequence(seed, spawn_key=(i, j)).generate_state(1, np.uint64)[0])
    return {"env": draw(0), "oracle": draw(1), "family": draw(2), "policy": draw(3), "beta": draw(4)}


def episode_family(cfg: GenConfig, i: int) -> str:
    seeds = episode_seeds(cfg.seed, i)
    rng = np.random.default_rng(seeds["family"])
    return cfg.tasks[int(rng.integers(len(cfg.tasks)))]


def object_poses(state: dict, names: list[str]) -> np.ndarray:
    """(len(names), 3) float32 (x, y, angle); NaN for objects no longer on the table."""
    out = np.full((len(names), 3), np.nan, np.float32)
    where = {o["name"]: o for o in state["objects"]}
    for j, n in enumerate(names):
        if n in where:
            o = where[n]
            out[j] = (o["x"], o["y"], o["angle"])
    return out


class _Trace:
    """One episode as it is stepped: reset with its seeds, then its frames, labels and poses."""

    def __init__(self, cfg: GenConfig, i: int, env):
        self.i, self.env, self.seeds = i, env, episode_seeds(cfg.seed, i)
        self.oracle = Oracle(noise=cfg.noise, seed=self.seeds["oracle"])
        self.obs, _ = env.reset(seed=self.seeds["env"])
        self.state = env.unwrapped.get_state()
        self.initial = json.loads(json.dumps(self.state))
        self.task = env.unwrapped.task
        self.names = [o["name"] for o in self.state["objects"]]
        self.frames, self.eff, self.tgt = [self.obs["rgb"]], [self.obs["effector"]], [self.obs["effector_target"]]
        self.poses = [object_poses(self.state, self.names)]
        self.flags = [bool(tasks.is_success(self.task, positions(self.state)))]
        self.labels: list = []
        self.executed: list = []
        self.done = False
        self.beta_rng = np.random.default_rng(self.seeds["beta"])  # relabel_beta's draws

    def step(self, action: np.ndarray, label: np.ndarray, keep_executed: bool) -> None:
        """Step the env with `action` (metres), storing `label` (bins) for the state it left."""
        self.labels.append(label)
        if keep_executed:  # executed != label: keep what was stepped, for replay
            self.executed.append(action)
        self.obs, _, terminated, truncated, info = self.env.step(action)
        self.state = self.env.unwrapped.get_state()
        self.frames.append(self.obs["rgb"])
        self.eff.append(self.obs["effector"])
        self.tgt.append(self.obs["effector_target"])
        self.poses.append(object_poses(self.state, self.names))
        self.flags.append(bool(info["success"]))
        self.done = terminated or truncated

    def episode(self) -> store.Episode:
        """What was recorded, as the store's Episode."""
        ex = self.executed
        return store.Episode(
            index=self.i, seed=self.seeds["env"], family=self.task.family, instruction=self.task.instruction,
            success=bool(self.flags[-1]), frames=np.stack(self.frames),
            action=np.array(self.labels, np.int8).reshape(-1, 2),
            effector=np.array(self.eff, np.float32), effector_target=np.array(self.tgt, np.float32),
            success_flags=np.array(self.flags), names=self.names, poses=np.stack(self.poses),
            initial_state=self.initial, task=self.task.to_dict(),
            executed=np.array(ex, np.float64).reshape(-1, 2) if ex else None,
        )


class Roller:
    """One worker's envs, oracle, and optional relabel policy and teacher.

    Oracle episodes run one at a time. Relabel episodes run RELABEL_SLOTS at a time with one policy
    call per step (see `relabel`); which episodes share a batch depends only on the shard's index
    range, so the data does not depend on the worker count or on which process runs the shard.
    """

    def __init__(self, cfg: GenConfig, fingerprint: str | None = None):
        """fingerprint: the dataset's, stamped on every shard (default: cfg's args'). A resume
        that names its relabel checkpoint otherwise than the manifest does has other args but
        the manifest's dataset, whose readers check each shard against its fingerprint."""
        import gymnasium as gym

        self.cfg = cfg
        self.fingerprint = fingerprint or store.fingerprint(cfg.to_args())
        self._gym = gym
        self.idle: dict[str, list] = {}  # family -> idle envs, reused across episodes (reset re-seeds)
        self.policy = None
        if cfg.relabel_with:
            # the one upward import of data/ (see module docstring)
            self.policies = importlib.import_module("eval.policies")
            decoding = ({} if cfg.relabel_with in self.policies.SPECS
                        else self.policies.decoding_kwargs(cfg.relabel_with, cfg.relabel_escape))
            self.policy = self.policies.make_policy(cfg.relabel_with, **decoding)
        self.teacher = None  # labels in place of the oracle (--label-with)
        if cfg.label_with:
            self.teacher = self.policies.make_policy(cfg.label_with)
            # needs_states alone is not enough: a cells VLA reads the states but acts from pixels
            if not getattr(self.teacher, "state_only", False):
                raise ValueError(f"--label-with {cfg.label_with!r}: a teacher must read the scene "
                                 "state alone, not the pixels (the oracle or a langtable state-bc policy)")

    def close(self) -> None:
        """Close the pooled envs (a worker process's are closed when it exits)."""
        for pool in self.idle.values():
            for env in pool:
                env.close()
        self.idle = {}

    def _trace(self, i: int) -> _Trace:
        """Episode i, reset, on an idle env of its family (made when none is idle)."""
        family = episode_family(self.cfg, i)
        pool = self.idle.setdefault(family, [])
        env = pool.pop() if pool else self._gym.make(langtable.ENV_ID, **self.cfg.env_kwargs(family))
        return _Trace(self.cfg, i, env)

    def _release(self, t: _Trace) -> store.Episode:
        """Return the ended episode's env to its family's pool; the episode, as stored."""
        self.idle[t.task.family].append(t.env)
        return t.episode()

    def rollout(self, i: int) -> store.Episode:
        """Oracle episode i: reset with its seed, step the oracle to the end."""
        t = self._trace(i)
        while not t.done:
            bins, label = t.oracle.act_and_label(t.state)
            t.step(codec.from_bins(bins), label, keep_executed=self.cfg.noise > 0)
        return self._release(t)

    def relabel(self, indices: range, tick: Callable[[], None] | None = None) -> list[store.Episode]:
        """Relabel episodes `indices`: the policy drives, the oracle (or the teacher) labels each
        visited state.

        RELABEL_SLOTS episodes run at once, one policy call per step for all of them. With a
        policy that can reset one slot (reset_slots or reset_env), a slot whose episode ends
        takes the next index (in order), so the batch stays full until the shard's last
        episodes; otherwise they run in waves of RELABEL_SLOTS. Returns the episodes in index
        order."""
        if not self.policies.can_reset_slots(self.policy):
            waves = [indices[a:a + RELABEL_SLOTS] for a in range(0, len(indices), RELABEL_SLOTS)]
            return [ep for wave in waves for ep in self._relabel_batch(wave, tick)]
        return self._relabel_batch(indices, tick)

    def _relabel_batch(self, indices: range, tick: Callable[[], None] | None) -> list[store.Episode]:
        queue = list(indices)[::-1]
        traces = [self._trace(queue.pop()) for _ in range(min(RELABEL_SLOTS, len(queue)))]
        self.policies.reset_policy(self.policy, [t.seeds["policy"] for t in traces])
        if self.teacher is not None:  # a stateless teacher: reset once for the batch's width
            self.policies.reset_policy(self.teacher, [t.seeds["policy"] for t in traces])
        done: list[store.Episode] = []
        while not all(t.done for t in traces):
            # an ended episode with no index left to take keeps its last observation in the batch
            # (a fixed batch shape) and is not stepped
            states = [None if t.done else t.state for t in traces]
            obs = self.policies.batch_obs([t.obs for t in traces])
            actions = self.policies.act(self.policy, obs, states)
            taught = None if self.teacher is None else codec.to_bins(self.policies.act(self.teacher, obs, states))
            for j, (t, action) in enumerate(zip(traces, actions, strict=True)):
                if t.done:
                    continue
                label = t.oracle.label(t.state) if taught is None else taught[j]
                if self.cfg.relabel_beta > 0 and t.beta_rng.random() < self.cfg.relabel_beta:
                    action = codec.from_bins(label)
                t.step(action, label, keep_executed=True)
                if not t.done:
                    continue
                done.append(self._release(t))
                if tick is not None:
                    tick()
                if queue:
                    traces[j] = self._trace(queue.pop())
                    self.policies.reset_slots(self.policy, [j], [traces[j].seeds["policy"]])
        return sorted(done, key=lambda ep: ep.index)

    def shard(self, root: str, k: int, tick: Callable[[], None] | None = None) -> dict:
        """Generate and write shard k; returns its manifest entry."""
        args = self.cfg.to_args()
        a, b = store.shard_range(args, k)
        if self.policy is not None:
            # relabelled episodes are kept even when they fail: those states are DAgger's point
            episodes = self.relabel(range(a, b), tick)
        else:
            episodes = []
            for i in range(a, b):
                ep = self.rollout(i)
                if ep.success or self.cfg.keep_failed:
                    episodes.append(ep)
                if tick is not None:
                    tick()
        return store.write_shard(root, k, (a, b), episodes, self.fingerprint)


# ----------------------------------------------------------------------------- worker processes

_WORKER: dict = {}  # per worker process: its Roller, progress queue and parent pid


def _init_worker(args: dict, progress, fingerprint: str | None = None) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the pool and says how to resume
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _WORKER.update(progress=progress, parent=os.getppid())
    try:
        if args.get("relabel_with") not in (None, "oracle", "random"):
            # one XLA:CPU thread per worker: K workers each threading over all the cores
            # oversubscribe them K times (16 workers on 16 cores: 256 threads). Set before JAX
            # starts its backend, unless the user set the threading; the relabel checkpoint is
            # this CLI path's upward import (module docstring).
            from model.train import ONE_THREAD_FLAGS

            flags = os.environ.get("XLA_FLAGS", "")
            if "xla_cpu_multi_thread_eigen" not in flags:
                os.environ["XLA_FLAGS"] = f"{flags} {ONE_THREAD_FLAGS}".strip()
        _WORKER["roller"] = Roller(GenConfig.from_args(args), fingerprint)
    except Exception as e:  # raised by the first job, so the parent reports it
        _WORKER["error"] = e


class WorkerDied(RuntimeError):
    """A worker process ended without finishing its shard (killed, out of memory, crashed)."""


def _worker_loop(args: dict, fingerprint: str, ticks, jobs, results) -> None:
    """A worker: shards from `jobs` (None: stop) to `results` as ("ok", k, entry) or ("error", k, e)."""
    _init_worker(args, ticks, fingerprint)
    while (job := jobs.get()) is not None:
        try:
            results.put(("ok", *_work(job)))
        except Exception as e:  # the parent re-raises it (a bad relabel policy, a full disk, ...)
            try:  # here, not in the queue's feeder thread, where a failure would be lost
                ForkingPickler.dumps(e)
            except Exception:
                e = RuntimeError(repr(e))
            results.put(("error", job[1], e))


def _run_workers(args: dict, fingerprint: str, jobs: list[tuple[str, int]], workers: int,
                 tick: Callable[[int], None]):
    """Yield (k, entry) for every shard job, made by up to `workers` spawned processes.

    Its own processes rather than multiprocessing.Pool: a Pool worker that dies (kill -9, the
    OOM killer, a segfault) is replaced and its task silently dropped, so the parent waited
    forever; here the parent sees the dead worker and raises WorkerDied. A worker's exception is
    raised in the parent; on any exit the workers are terminated (Ctrl-C included: they ignore
    SIGINT, the parent stops them). After a death the shards already sent are kept and the
    other workers stopped: one killed mid-put may hold a queue's lock and block them."""
    ctx = mp.get_context("spawn")  # clean workers: no inherited JAX/threads state
    ticks, job_q, results = ctx.Queue(), ctx.Queue(), ctx.Queue()
    # the jobs still queued when the workers are stopped are dropped: without this, exit would
    # wait for the queue's feeder thread, blocked on a full pipe nobody reads (a hang)
    job_q.cancel_join_thread()
    procs = [ctx.Process(target=_worker_loop, args=(args, fingerprint, ticks, job_q, results), daemon=True)
             for _ in range(min(workers, len(jobs)))]
    for job in jobs:
        job_q.put(job)
    for _ in procs:
        job_q.put(None)
    for proc in procs:
        proc.start()
    def drain_ticks() -> None:  # the episodes finished so far, for the progress bar
        while True:
            try:
                tick(ticks.get_nowait())
            except queue.Empty:
                return

    pending, dead, stopping = {k for _, k in jobs}, [], False
    try:
        while pending:
            drain_ticks()
            try:
                kind, k, payload = results.get(timeout=1.0 if stopping else 0.2)
            except queue.Empty:
                if stopping:  # the results already sent are in: what is still pending is lost
                    lost = (f"shard {min(pending)}" if len(pending) == 1 else
                            f"{len(pending)} shards ({min(pending)}-{max(pending)})")
                    raise WorkerDied(f"a generation worker died (exit code {sorted(set(dead)) or [0]}: killed, out of "
                                     f"memory or crashed) with {lost} not made") from None
                # after a death the others are not waited for (one killed mid-put may hold a
                # queue's lock): the results already sent are taken, then the run stops
                dead = [proc.exitcode for proc in procs if proc.exitcode not in (None, 0)]
                stopping = bool(dead) or all(proc.exitcode == 0 for proc in procs)
                continue
            if kind == "error":
                if stopping:  # reported as the death it follows
                    continue
                raise payload
            pending.discard(k)
            yield k, payload
        drain_ticks()
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.terminate()
        for proc in procs:
            proc.join()


def _tick() -> None:
    if os.getppid() != _WORKER["parent"]:  # the generator was killed: stop, don't finish orphaned work
        os._exit(1)
    _WORKER["progress"].put(1)


def _work(job: tuple[str, int]) -> tuple[int, dict]:
    root, k = job
    if "error" in _WORKER:
        raise _WORKER["error"]
    return k, _WORKER["roller"].shard(root, k, _tick)


# ----------------------------------------------------------------------------- driver


def code_version() -> dict:
    """The code version, dirty when langtable/ or data/ have uncommitted changes (then the
    commit alone does not pin the code that made the data)."""
    return provenance.code_version(("langtable", "data"))


def env_config(cfg: GenConfig) -> dict:
    """The env kwargs and the env's own config dict (from one reset)."""
    import gymnasium as gym

    env = gym.make(langtable.ENV_ID, **cfg.env_kwargs(cfg.tasks[0]))
    env.reset(seed=0)
    own = env.unwrapped.get_state().get("config", {})
    env.close()
    return {"env_id": langtable.ENV_ID, "kwargs": {k: v for k, v in cfg.env_kwargs("<family>").items()},
            "config": own}


def _describe_diff(old: dict, new: dict) -> str:
    keys = sorted(set(old) | set(new))
    return ", ".join(f"{k}: manifest {old.get(k)!r} vs now {new.get(k)!r}" for k in keys if old.get(k) != new.get(k))


def _comparable(args: dict) -> dict:
    """Manifest args as a resume compares them: a checkpoint --relabel-with / --label-with by its
    resolved path (relative, absolute and "default" alike), as `langtable eval --resume` does."""
    specs = {k: args[k] for k in ("relabel_with", "label_with") if args.get(k) not in (None, "oracle", "random")}
    if not specs:
        return args
    policies = importlib.import_module("eval.policies")  # the relabel path's upward import (module docstring)
    return {**args, **{k: policies.policy_key(v) for k, v in specs.items()}}


def open_dataset(root: Path, cfg: GenConfig, weights: dict | None = None) -> dict:
    """Create DIR/manifest.json, or check that the existing one has the same args. weights:
    {"relabel_with" / "label_with": the policy's parameters' fingerprint}, recorded beside the
    args (not in them: a dataset's shards do not change with it) and checked on resume, so that
    a checkpoint trained on or re-exported between two runs does not label half the shards."""
    args = cfg.to_args()
    weights = weights or {}
    with store.manifest_lock(root):
        store.remove_stale_temps(root)
        if store.manifest_path(root).exists():
            manifest = store.load_manifest(root)
            if _comparable(manifest["args"]) != _comparable(args):
                raise store.ManifestError(
                    f"{store.manifest_path(root)} was generated with different args ({_describe_diff(manifest['args'], args)}); "
                    f"rerun with the same args to resume (`{store.generate_command(manifest['args'], root)}`) "
                    "or choose another --out")
            was = manifest.get("weights", weights)  # a manifest from before the key: unchecked
            if was != weights:
                raise store.ManifestError(
                    f"{store.manifest_path(root)}'s shards were made with other weights at the same path "
                    f"({was} vs {weights} now): the checkpoint changed since (trained on or re-exported); "
                    "generate into another --out")
            if manifest["code_version"].get("git_commit") != code_version()["git_commit"]:
                print(f"warning: {root} was started at commit {manifest['code_version'].get('git_commit')}, "
                      f"resuming at {code_version().get('git_commit')}", file=sys.stderr)
            return manifest
        manifest = store.new_manifest(args, env_config(cfg), code_version())
        if weights:
            manifest["weights"] = weights
        store.write_manifest(root, manifest)
        return manifest


def adopt_unlisted(root: Path, manifest: dict, ks: list[int]) -> dict[int, dict]:
    """Complete shard files that the manifest does not list yet (killed between rename and
    manifest update, or copied in from another machine): checked and recorded, not regenerated."""
    found = {}
    for k in ks:
        path = store.shard_path(root, k)
        if str(k) in manifest["shards"] or not path.exists():
            continue
        data = path.read_bytes()
        try:
            shard = store.read_shard(root, k)
        except (store.CorruptShardError, store.ManifestError) as e:
            print(f"warning: {e}; regenerating it", file=sys.stderr)
            path.unlink()
            continue
        if shard.meta["fingerprint"] != manifest["fingerprint"] or shard.meta["episodes"] != list(
                store.shard_range(manifest["args"], k)):
            raise store.ManifestError(f"{path} was generated with other args than {store.manifest_path(root)}: "
                                      "remove it or use another --out")
        summaries = [{"family": m["family"], "success": m["success"], "length": m["length"]}
                     for m in shard.episodes_meta]
        # the code that wrote a file not listed is not known (another machine, or a run killed
        # before listing it): say so, in code_version()'s shape, rather than claim this checkout's
        unknown = {key: None for key in code_version()}
        found[k] = {**store.shard_entry(k, tuple(shard.meta["episodes"]), data, summaries),
                    "code": {**unknown, "adopted": True}}
    return found


def missing_shards(root: Path, manifest: dict, ks: list[int]) -> list[int]:
    """Shards of `ks` without a complete, listed file: a listed file that is gone, has the wrong
    size or fails its sha256 (a few ms per shard) is regenerated, and said so on stderr."""
    todo = []
    for k in ks:
        e = manifest["shards"].get(str(k))
        p = store.shard_path(root, k)
        if e is None or not p.exists():
            todo.append(k)
        elif p.stat().st_size != e["bytes"] or hashlib.sha256(p.read_bytes()).hexdigest() != e["sha256"]:
            print(f"langtable generate: {p} does not match its manifest entry (size or sha256): "
                  "regenerating it", file=sys.stderr)
            todo.append(k)
    return todo


def parse_range(text: str | None, n: int) -> list[int]:
    if text is None:
        return list(range(n))
    try:
        a, b = (int(v) if v else d for v, d in zip(text.split(":"), (0, n), strict=True))
    except ValueError:
        raise ValueError(f"--shards must be A:B (shard indices, B exclusive), got {text!r}") from None
    if not 0 <= a < b <= n:
        raise ValueError(f"--shards {text!r} out of range: this dataset has shards 0:{n}")
    return list(range(a, b))


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--obs-size must be HxW pixels, e.g. 96x128, got {text!r}") from None
    return h, w


def generate(root: str | Path, cfg: GenConfig, workers: int = 1, shards: str | None = None,
             progress: bool = True) -> dict:
    """Generate the missing shards of `shards` (default all); returns the final manifest."""
    root = Path(root)
    store.check_dataset_folder(root)
    weights = {}
    if cfg.relabel_with:  # fail fast on a bad policy or teacher, before any manifest or worker
        roller = Roller(cfg)
        weights = {k: w for k, p in (("relabel_with", roller.policy), ("label_with", roller.teacher))
                   if (w := getattr(p, "weights", None)) is not None}
        roller.close()
    ks = parse_range(shards, store.num_shards(cfg.to_args()))  # before anything is written
    manifest = open_dataset(root, cfg, weights)
    adopted = adopt_unlisted(root, manifest, ks)
    if adopted:
        manifest = store.add_shards(root, adopted)
    todo = missing_shards(root, manifest, ks)
    args = cfg.to_args()
    code = code_version()  # recorded per shard: a resumed run may span commits
    total = sum(b - a for a, b in (store.shard_range(args, k) for k in todo))
    bar = progress_bar(total, f"generate {root.name}", progress, unit="ep", smoothing=0.1)
    t0 = time.perf_counter()
    if todo and workers <= 1:
        roller = Roller(cfg, manifest["fingerprint"])
        try:
            for k in todo:
                manifest = store.add_shards(root, {k: {**roller.shard(str(root), k, lambda: bar.update(1)), "code": code}})
        finally:
            roller.close()
    elif todo:
        for k, entry in _run_workers(args, manifest["fingerprint"], [(str(root), k) for k in todo], workers,
                                     bar.update):
            manifest = store.add_shards(root, {k: {**entry, "code": code}})
    bar.close()
    dt = time.perf_counter() - t0
    c = store.summarize(manifest)
    if progress:
        rate = f", {total / dt:.1f} episodes/s" if total and dt > 0 else ""
        print(f"{root}: {c['shards_done']}/{c['shards_total']} shards, {c['episodes_stored']} episodes stored "
              f"({c['successes']} successes), {c['frames']} frames, {c['bytes'] / 1e6:.1f} MB; "
              f"generated {total} episodes in {dt:.1f} s{rate}")
    return manifest


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="langtable generate", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=out_dir, help="dataset directory")
    p.add_argument("--episodes", type=int, required=True, help="episode indices to attempt")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of task families")
    p.add_argument("--blocks", default="block8", help="block mode (objects.MODES)")
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1), help="processes")
    p.add_argument("--seed", type=int, default=0, help="episode i is a function of (seed, i) (default %(default)s)")
    p.add_argument("--shards", default=None, help="A:B: only generate shards A..B-1 (default all)")
    p.add_argument("--keep-failed", action="store_true", help="also store episodes the oracle failed")
    p.add_argument("--noise", type=float, default=0.0, help="oracle action noise std, metres")
    p.add_argument("--obs-size", default="96x128", help="stored frame size HxW pixels")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="steps before an episode is cut off (default %(default)s)")
    p.add_argument("--shard-size", type=int, default=DEFAULT_SHARD_SIZE, help="episodes per shard")
    p.add_argument("--relabel-with", default=None,
                   help="DAgger: roll out this policy ('random' or a checkpoint) and store oracle labels")
    p.add_argument("--relabel-beta", type=float, default=0.0,
                   help="DAgger mixture: each step executes the oracle's (or teacher's) clean label with this "
                        "probability (--noise does not apply to relabel rollouts)")
    p.add_argument("--label-with", default=None,
                   help="with --relabel-with: label the rollouts with this privileged-state policy "
                        "(langtable state-bc) instead of the oracle")
    p.add_argument("--relabel-escape", type=float, default=None, metavar="T",
                   help="with a checkpoint --relabel-with: its loop-escape temperature (model.policy; 0: "
                        "greedy; default: the export's own decode.escape), recorded in the manifest")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary line (errors still print)")
    return p


def relabel_escape(policy: str | None, escape: float | None) -> float:
    """--relabel-escape resolved: the value given, else a checkpoint export's own decode.escape
    (0 for 'random', a state-BC folder or no --relabel-with), so the manifest records what ran."""
    if policy is None or policy in ("oracle", "random"):
        if escape is not None:
            raise ValueError("--relabel-escape needs --relabel-with CHECKPOINT" if policy is None else
                             f"--relabel-escape applies to a checkpoint --relabel-with, not {policy!r}")
        return 0.0
    policies = importlib.import_module("eval.policies")  # the CLI's upward import (module docstring)
    return float(policies.decoding_kwargs(policy, escape).get("escape", 0.0))


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.episodes < 1 or a.shard_size < 1 or a.workers < 1:
            raise ValueError("--episodes, --shard-size and --workers must be positive")
        if a.noise and a.relabel_with:  # a warning: datasets made so before must still resume
            print("warning: --noise applies to oracle episodes, not to --relabel-with rollouts, and does "
                  "nothing here (--relabel-beta mixes the oracle's clean labels in)", file=sys.stderr)
        cfg = GenConfig(episodes=a.episodes, tasks=tasks.parse_families(a.tasks), blocks=a.blocks, seed=a.seed,
                        keep_failed=a.keep_failed, noise=a.noise, obs_size=parse_size(a.obs_size),
                        max_steps=a.max_steps, relabel_with=a.relabel_with, shard_size=a.shard_size,
                        relabel_beta=a.relabel_beta, label_with=a.label_with,
                        relabel_escape=relabel_escape(a.relabel_with, a.relabel_escape))
        generate(a.out, cfg, workers=a.workers, shards=a.shards, progress=not a.quiet)
    except (ValueError, store.ManifestError, store.CorruptShardError) as e:
        print(f"langtable generate: error: {e}", file=sys.stderr)
        return 2
    except WorkerDied as e:
        m = store.load_manifest(a.out)
        print(f"langtable generate: error: {e}; {len(m['shards'])} of {m['num_shards']} shards are done in "
              f"{a.out}: rerun the same command to make the rest", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        try:
            m = store.load_manifest(a.out)
            done = f"{len(m['shards'])} of {m['num_shards']} shards are done in {a.out}"
        except (FileNotFoundError, store.ManifestError):
            done = "nothing was written"
        print(f"\nlangtable generate: interrupted; {done}: rerun the same command to make the rest "
              "(a shard being written when it stopped is not listed, and is made again)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
