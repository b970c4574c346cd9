r"""`langtable eval`: the closed-loop benchmark, with error bars, videos and resumable output.

    langtable eval --policy oracle --tasks all --blocks block8 --episodes 50 --seeds 3 \
        --split seen --out runs/eval/oracle_seen --video 4

Protocol (Language-Table's sim benchmark, as RT-2 reports it): each family x `episodes`
episodes, 8 blocks, at most 200 steps, success as the env reports it, repeated over `seeds`
seed repeats. An episode's scene comes from its env seed, a hash of (family, seed repeat,
episode index) alone, so all policies meet the same scenes.

Output directory:
    run.json        the run's config (a --resume must match it)
    episodes.jsonl  one line per finished episode, appended as it ends (--resume skips them)
    results.json    summary per family and overall, every episode, policy, version, command
    table.md        the markdown table printed at the end
    success.png     bar chart of success per family
    videos/         --video K: K episode MP4s (H.264), grid.gif, and grid.mp4 when K > 1
"""

from __future__ import annotations

import argparse
import json
import os
import queue as queue_mod
import shlex
import signal
import sys
import time
import traceback
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from data.store import remove_stale_temps, write_json
from eval import failures, metrics
from eval.policies import (
    SPECS,
    check_checkpoint,
    decoding_kwargs,
    make_policy,
    policy_config,
    policy_key,
    resolve_spec,
)
from eval.rollout import (
    SPLITS,
    BatchRollout,
    EnvConfig,
    EpisodeSpec,
    RolloutStats,
    episode_specs,
    split_config,
)
from langtable import checks, provenance
from langtable.checks import out_path
from langtable.env import MAX_STEPS
from langtable.progress import no_process_lock, progress_bar

SCHEMA = "langtable.eval/1"
CONFIG_KEYS = ("policy", "split", "env", "policy_kw", "oracle_labels", "weights")  # must match on --resume
# what a run.json written before a key existed meant by its absence
CONFIG_DEFAULTS = {"oracle_labels": False}
VLA_KW_DEFAULTS = {"escape": 0.0}  # the same, in a VLA checkpoint's policy_kw


class UsageError(ValueError):
    """Bad command-line input, found before any rollout."""


def families_from(tasks: str) -> list[str]:
    """"all" or a comma list of family names -> families (langtable.tasks.parse_families)."""
    from langtable.tasks import parse_families

    return list(parse_families(tasks))


def code_version() -> dict:
    return provenance.code_version()


_write_json = write_json  # one name for run.json and results.json (a test intercepts it)


def read_episodes(path: Path) -> list[dict]:
    """Finished episodes from an episodes.jsonl. Each line is written in one append ending in a
    newline, so bytes after the last newline are a torn append: they are cut off the file. A bad
    complete line is a ValueError naming it."""
    if not path.exists():
        return []
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(path, "r+b") as f:
            f.truncate(end)
    out = []
    for k, line in enumerate(data[:end].split(b"\n")):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError as e:
            raise ValueError(f"{path}: line {k + 1} is not valid JSON ({e})") from e
        out.append(metrics.check_episode(rec, f"{path}: line {k + 1}"))
    return out


class EpisodeLog:
    """Appends one JSON line per episode; each line is one write, flushed and fsynced."""

    def __init__(self, path: Path):
        self._f = open(path, "ab")

    def append(self, record: dict) -> None:
        self._f.write((json.dumps(record) + "\n").encode())
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def video_specs(families: list[str], episodes: int, k: int, seed: int = 0) -> list[EpisodeSpec]:
    """The K episodes to film: seed repeat `seed` (the run's first), cycling through the families."""
    out = [EpisodeSpec(families[i % len(families)], seed, i // len(families)) for i in range(k)]
    return [s for s in out if s.episode < episodes]


def video_path(out: Path, spec: EpisodeSpec) -> Path:
    return out / "videos" / f"{spec.family}_s{spec.seed}_e{spec.episode:03d}.mp4"


@dataclass(frozen=True)
class _Job:
    """What a worker needs to rebuild the rollout in its own process (all picklable)."""

    policy: str
    policy_kw: dict
    env_cfg: EnvConfig
    num_envs: int
    out: str
    filmed: tuple  # keys of the episodes to film
    oracle_labels: bool = False  # compare every executed action with the oracle's label


def _runner(job: _Job, policy, progress: bool = False, desc: str = "eval") -> BatchRollout:
    filmed, out = set(job.filmed), Path(job.out)
    recorder = None
    if filmed:
        from eval.video import EpisodeVideo

        def recorder(spec: EpisodeSpec, instruction: str):
            if spec.key not in filmed:
                return None
            return EpisodeVideo(video_path(out, spec), "", header=f"{spec.family}  ")  # render() shows the instruction

    return BatchRollout(policy, job.env_cfg, num_envs=job.num_envs, recorder=recorder,
                        progress=progress, desc=desc, oracle_labels=job.oracle_labels)


def _worker(job: _Job, specs: list[EpisodeSpec], queue) -> None:
    # Ctrl-C reaches the whole process group: the parent stops the workers and says how to
    # resume; a worker that also raised would print its own traceback
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    no_process_lock()
    try:
        runner = _runner(job, make_policy(job.policy, **job.policy_kw))
        try:
            for res in runner.run(specs):
                queue.put(("episode", res.to_dict()))
        finally:
            runner.close()
        queue.put(("done", runner.stats.to_dict()))
    except BaseException:  # report it: the parent raises it
        queue.put(("error", traceback.format_exc()))


def run_jobs(job: _Job, todo: list[EpisodeSpec], workers: int, policy, stats: RolloutStats,
             progress: bool = True, desc: str = "eval") -> Iterator[dict]:
    """Episode records of `todo` as they finish: in this process with `policy`, or spread over
    `workers` spawned processes that each rebuild the policy from its spec. `stats` is filled
    with the summed env steps and policy time and this call's wall time."""
    t0 = time.perf_counter()
    if workers == 1 or len(todo) <= 1:
        runner = _runner(job, policy, progress, desc)
        try:
            for res in runner.run(todo):
                yield res.to_dict()
        finally:
            runner.close()
            stats.env_steps, stats.episodes = runner.stats.env_steps, runner.stats.episodes
            stats.policy_calls, stats.policy_s = runner.stats.policy_calls, runner.stats.policy_s
            stats.first_call_s = runner.stats.first_call_s
            stats.wall_s = time.perf_counter() - t0
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # no fork: JAX and the env's state must not be shared
    queue = ctx.Queue()
    k = -(-len(todo) // workers)  # contiguous chunks keep a family together in a batch
    chunks = [todo[i:i + k] for i in range(0, len(todo), k)]
    procs = [ctx.Process(target=_worker, args=(job, c, queue), daemon=True) for c in chunks]
    for p in procs:
        p.start()
    bar = progress_bar(len(todo), desc, progress, leave=False)
    running = len(procs)
    try:
        while running:
            try:
                kind, payload = queue.get(timeout=5)
            except queue_mod.Empty:
                if not any(p.is_alive() for p in procs):
                    raise RuntimeError("eval workers exited without finishing their episodes") from None
                continue
            if kind == "episode":
                bar.update(1)
                yield payload
            elif kind == "done":
                running -= 1
                stats.env_steps += payload["env_steps"]
                stats.episodes += payload["episodes"]
                stats.policy_calls += payload["policy_calls"]
                stats.policy_s += payload["policy_s"]
                stats.first_call_s = max(stats.first_call_s, payload["first_call_s"])
            else:
                raise RuntimeError(f"an eval worker failed:\n{payload}")
    finally:
        stats.wall_s = time.perf_counter() - t0  # the rollouts' time, not the workers' exit
        bar.close()
        # a worker that sent "done" is still exiting: let it (within 30 s for all), or its
        # queue's semaphores are reported leaked at shutdown (tqdm's lock is a thread lock in
        # the workers: no_process_lock); on an error, or when the caller stops early, kill the
        # workers at once
        deadline = time.monotonic() + (30.0 if running == 0 else 0.0)
        for p in procs:
            p.join(timeout=max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.terminate()
            p.join()
        queue.close()
        queue.join_thread()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="langtable eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="'oracle', 'random', 'default' (the shipped policy, from any folder) or a checkpoint path")
    p.add_argument("--tasks", default="all", help="'all' or a comma list of task families")
    p.add_argument("--blocks", default="block8", help="block mode (langtable.objects.MODES)")
    p.add_argument("--episodes", type=int, default=50, help="episodes per family per seed repeat")
    p.add_argument("--seeds", type=int, default=3, help="seed repeats (error bars over them)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S",
                   help="run seed repeats S .. S + seeds - 1 (held-out scenes: e.g. --first-seed 30 --seeds 15)")
    p.add_argument("--split", default="seen", help=f"one of {tuple(SPLITS)}")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="step limit per episode")
    p.add_argument("--out", required=True, type=out_path, help="output directory")
    p.add_argument("--video", type=int, default=0, metavar="K", help="film K episodes (+ grid video and GIF)")
    p.add_argument("--resume", action="store_true", help="keep the finished episodes in --out and run the rest")
    p.add_argument("--num-envs", type=int, default=16, help="envs stepped together per policy call")
    p.add_argument("--workers", type=int, default=1, help="worker processes, each with --num-envs envs")
    p.add_argument("--policy-seed", type=int, default=0, help="seed of a stochastic policy (random, noisy oracle, a checkpoint's --escape draws)")
    p.add_argument("--oracle-noise", type=float, default=0.0, help="oracle action noise std, metres")
    p.add_argument("--execute", type=int, default=None, metavar="N",
                   help="checkpoint policies: actions of each decoded chunk to run before asking again "
                        "(default: the checkpoint's own; 1..chunk)")
    p.add_argument("--true-plan", action="store_true",
                   help="checkpoints trained with a plan: hand the decoder the scene's true plan, so "
                        "that it writes only the action (success given perfect perception); with cells: "
                        "write the true cells into the prompt instead of the model's locate answers")
    p.add_argument("--pick", default="argmax",
                   help="checkpoint policies: decode each action integer by 'argmax' (greedy), by the "
                        "'median' of the model's distribution over the integers, or the action as the "
                        "'joint' argmax of p(X) p(Y | X) (model.decode.PICKS)")
    p.add_argument("--stick", type=float, default=0.0, metavar="NATS",
                   help="checkpoint policies: subtract NATS per bin of distance from the env's last "
                        "executed action from the first action's logits (hysteresis; 0: off)")
    p.add_argument("--escape", type=float, default=None, metavar="T",
                   help="checkpoint policies: when an env's arm is back where it was on one of its last few "
                        "steps (a memoryless policy's loop), sample that step's action at temperature T "
                        "instead of the argmax (seeded by --policy-seed and the episode; 0: off; "
                        "default: the checkpoint's own, its config.json's decode.escape)")
    p.add_argument("--ensemble", nargs="+", default=None, metavar="OTHER",
                   help="checkpoint policies: more runs or exports (same config and tokenizer); each "
                        "action is decoded from the mean of all members' distributions")
    p.add_argument("--oracle-labels", action="store_true",
                   help="label every state the policy meets with the oracle and record, per episode phase, "
                        "how far its actions were from those labels (slower: the oracle plans each step)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def validate(args: argparse.Namespace) -> tuple[list[str], EnvConfig]:
    """Every check that needs no rollout; ValueError naming the problem."""
    from langtable.objects import MODES

    for name in ("episodes", "seeds", "max_steps", "num_envs", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.first_seed < 0:
        raise ValueError(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.video < 0:
        raise ValueError(f"--video must be >= 0, got {args.video}")
    if args.policy_seed < 0:
        raise ValueError(f"--policy-seed must be >= 0, got {args.policy_seed}")
    if args.split not in SPLITS:
        raise ValueError(f"unknown split {args.split!r}: expected one of {tuple(SPLITS)}")
    if args.blocks not in MODES:
        raise ValueError(f"unknown block mode {args.blocks!r}: expected one of {MODES}")
    families = families_from(args.tasks)
    args.policy = resolve_spec(args.policy)  # "default": the shipped policy's path, as the records say
    if args.ensemble:
        args.ensemble = [resolve_spec(m) for m in args.ensemble]
    if args.policy not in SPECS:
        check_checkpoint(args.policy)
        from model.decode import PICKS  # jax: only for checkpoint policies

        if args.pick not in PICKS:
            raise ValueError(f"unknown --pick {args.pick!r}: expected one of {PICKS}")
        for other in args.ensemble or []:
            check_checkpoint(other)
        members = [str(Path(m).resolve()) for m in [args.policy, *(args.ensemble or [])]]
        if len(set(members)) != len(members):
            raise ValueError(f"--ensemble: every member must be another checkpoint, got {args.policy} "
                             f"and {' '.join(args.ensemble)}")
    elif (args.pick != "argmax" or args.stick or args.ensemble or args.escape is not None
          or args.execute is not None or args.true_plan):
        raise ValueError(f"--pick, --stick, --escape, --ensemble, --execute and --true-plan apply to checkpoint "
                         f"policies, not {args.policy!r}")
    for name in ("stick", "escape"):
        value = getattr(args, name)
        if value is not None:
            checks.nonneg(f"--{name}", value)
    checks.nonneg("--oracle-noise", args.oracle_noise, "a finite std in metres >= 0")
    if args.oracle_noise and args.policy != "oracle":
        raise ValueError(f"--oracle-noise applies to --policy oracle, not {args.policy!r}")
    env_cfg = split_config(args.split, blocks=args.blocks, max_steps=args.max_steps)
    env_cfg.require_families(families)  # a family the env cannot pose with these blocks fails before any work
    return families, env_cfg


def policy_kwargs(args: argparse.Namespace) -> dict:
    if args.policy == "oracle":
        return {"noise": args.oracle_noise, "seed": args.policy_seed}
    if args.policy == "random":
        return {"seed": args.policy_seed}
    kw = {} if args.execute is None else {"execute": args.execute}
    kw = {**kw, "pick": args.pick} if args.pick != "argmax" else kw
    kw = {**kw, "stick": args.stick} if args.stick else kw
    # escape resolved here, not left to the checkpoint, so that run.json says what ran and a
    # --resume cannot mix another decoding into the folder
    kw = {**kw, **decoding_kwargs(args.policy, args.escape, args.policy_seed)}
    # members by their resolved paths, so that a resume names them however it likes (as --policy)
    kw = {**kw, "ensemble": [policy_key(m) for m in args.ensemble]} if args.ensemble else kw
    return {**kw, "true_plan": True} if args.true_plan else kw


def evaluate(args: argparse.Namespace, argv: list[str] | None = None, log=print) -> dict:
    """Run (or resume) an evaluation; returns the results dict also written to results.json."""
    families, env_cfg = validate(args)
    out: Path = args.out
    jsonl = out / "episodes.jsonl"
    if jsonl.exists() and not args.resume:
        raise UsageError(f"{out} already holds episodes: pass --resume to continue that run, or choose another --out")
    try:  # a bad checkpoint fails here, before any rollout
        kw = policy_kwargs(args)
        policy = make_policy(args.policy, **kw)
    except ValueError as e:
        raise UsageError(str(e)) from e
    image_size = getattr(getattr(policy, "cfg", None), "image_size", None)
    if image_size is not None:  # a model sees observations at the size it was trained on
        env_cfg = replace(env_cfg, obs_size=tuple(int(v) for v in image_size))
    # weights: the checkpoint's parameters' fingerprint (None for the oracle and random), so that
    # a folder trained on or re-exported since is not resumed as the same policy
    config = {"policy": args.policy, "split": args.split, "env": asdict(env_cfg), "policy_kw": kw,
              "oracle_labels": bool(args.oracle_labels), "weights": getattr(policy, "weights", None)}
    if args.resume:
        check_resume(out, config)

    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out)  # what a killed write left (its pid in the name, gone)
    _write_json(out / "run.json", config)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    specs = episode_specs(families, args.seeds, args.episodes, args.first_seed)
    try:
        done = {(e["family"], e["seed"], e["episode"]): e for e in read_episodes(jsonl)}
    except ValueError as e:
        raise UsageError(f"--resume: {e}") from e
    todo = [s for s in specs if s.key not in done]
    if done:
        wanted = {s.key for s in specs}
        log(f"resume: {sum(k in wanted for k in done)} finished episodes kept, {len(todo)} to run")

    filmed = {s.key: s for s in video_specs(families, args.episodes, args.video, args.first_seed)}
    unfilmed = [k for k, sp in filmed.items() if k in done and not video_path(out, sp).exists()]
    if unfilmed:  # finished by an earlier run without them: a resume runs only what is left
        log(f"--video {args.video}: {len(unfilmed)} of the {len(filmed)} episodes to film finished in an "
            "earlier run of this folder without a video and are not filmed now (run into a new --out "
            "to film them all)")
    job = _Job(args.policy, kw, env_cfg, args.num_envs, str(out), tuple(filmed), args.oracle_labels)
    episode_log = EpisodeLog(jsonl)
    t0 = time.perf_counter()
    stats = RolloutStats()
    try:
        for rec in run_jobs(job, todo, args.workers, policy, stats, progress=not args.no_progress,
                            desc=f"eval {args.policy} {args.split}"):
            episode_log.append(rec)
            done[rec["family"], rec["seed"], rec["episode"]] = rec
    finally:
        episode_log.close()
    wall = time.perf_counter() - t0

    episodes = [done[s.key] for s in specs]
    summary = metrics.summarize(episodes, families, seeds)
    failed = failures.failure_summary(episodes, families)
    videos = []
    if filmed:
        videos = write_videos(out, [filmed[k] for k in filmed if video_path(out, filmed[k]).exists()], log=log)
    results = {
        "schema": SCHEMA,
        "policy": policy_config(policy, args.policy),
        "split": args.split,
        "split_env": SPLITS[args.split],
        "env": asdict(env_cfg),
        "families": families,
        "episodes_per_family": args.episodes,
        "seeds": args.seeds,
        "first_seed": args.first_seed,
        "std": "sample std (ddof=1) over seed repeats of the success rate (0 with one repeat: undefined)",
        "env_seed_rule": "first 4 bytes (little-endian) of sha256('langtable-eval/{family}/{seed}/{episode}')",
        "version": code_version(),
        "command": "langtable eval " + shlex.join(argv if argv is not None else sys.argv[1:]),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "summary": summary["families"],
        "overall": summary["overall"],
        "failures": failed,
        "throughput": {**stats.to_dict(), "num_envs": args.num_envs, "workers": args.workers,
                       "episodes_run": len(todo), "total_s": wall},
        "machine": provenance.machine(),  # what the throughput was measured on
        "videos": videos,
        "episodes": episodes,
    }
    _write_json(out / "results.json", results)
    write_report(args, results, summary, stats, log)
    return results


def check_resume(out: Path, config: dict) -> None:
    """--resume: UsageError unless `out`'s run.json names the same policy (however the checkpoint
    was named), split, env settings, decoding and weights as `config` (evaluate()'s run.json dict)."""
    jsonl = out / "episodes.jsonl"
    if not (out / "run.json").exists():
        if jsonl.exists() and jsonl.stat().st_size:
            raise UsageError(f"--resume: {out} holds episodes but no run.json, so which policy and settings "
                             "ran them cannot be checked: evaluate into a new --out")
        return
    try:
        old = json.loads((out / "run.json").read_text())
        if not isinstance(old, dict):
            raise ValueError("not a JSON object")
        old.setdefault("policy_kw", {})  # a run.json from before the key: no options
        if not isinstance(old["policy_kw"], dict):
            raise ValueError(f"its policy_kw is {old['policy_kw']!r}, not an object")
    except ValueError as e:
        raise UsageError(f"--resume: {out / 'run.json'} is corrupt ({e}): evaluate into a new --out") from e
    # a run.json from before the key recorded no weights: it resumes as before, unchecked
    old = {**CONFIG_DEFAULTS, "weights": config["weights"], **old}
    if "escape" in config["policy_kw"]:  # a VLA checkpoint (not a state-BC folder)
        old["policy_kw"] = {**VLA_KW_DEFAULTS, **old.get("policy_kw", {})}
    if old["policy_kw"].get("ensemble"):  # a run.json from before members were recorded resolved
        old["policy_kw"] = {**old["policy_kw"], "ensemble": [policy_key(m) for m in old["policy_kw"]["ensemble"]]}
    # a checkpoint is the same one however it was named (relative, absolute, "default")
    old["policy"] = policy_key(old.get("policy"))
    diff = [k for k in CONFIG_KEYS
            if json.dumps(old.get(k), sort_keys=True)
            != json.dumps(policy_key(config[k]) if k == "policy" else config[k], sort_keys=True)]
    if diff:
        why = (" (the checkpoint's parameters changed since: trained on or re-exported; evaluate it "
               "into a new --out)") if "weights" in diff else ""
        raise UsageError(f"--resume: {out} was run with a different {', '.join(diff)}: "
                         f"{ {k: old.get(k) for k in diff} } vs { {k: config[k] for k in diff} }{why}")


def write_report(args: argparse.Namespace, results: dict, summary: dict, stats: RolloutStats, log=print) -> None:
    """table.md and success.png beside results.json, and the table and throughput printed."""
    out: Path = args.out
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    failed, videos = results["failures"], results["videos"]
    name = args.policy + (f" + {len(args.ensemble)} more (ensemble)" if args.ensemble else "")
    title = (f"**{name}**, split `{args.split}`, {args.blocks}, {args.episodes} episodes x "
             f"{args.seeds} seeds per family{f' (seeds {seeds[0]}-{seeds[-1]})' if args.first_seed else ''}, "
             f"max {args.max_steps} steps")
    table = (metrics.markdown_table(summary, title) + "\n\nHow the failures failed (eval/failures.py):\n\n"
             + failures.markdown_failures(failed))
    oracle = failures.markdown_oracle(failed)
    if oracle:
        table += ("\n\nThe executed actions against the oracle's labels at the same states (--oracle-labels; "
                  "L1 in bins per axis / share of steps more than 90° off, and the steps labelled), by episode "
                  "step:\n\n" + oracle)
    (out / "table.md").write_text(table + "\n")
    from eval.plot import plot_success

    plot_success([results], out / "success.png", labels=[f"{name} ({args.split})"])
    log(table)
    if stats.env_steps:
        log(f"\nthroughput: {stats.env_steps} env steps in {stats.wall_s:.1f} s = {stats.steps_per_s:.0f} "
            f"steps/s, {stats.warm_steps_per_s:.0f} after the first policy call "
            f"({stats.first_call_s:.1f} s) ({args.workers} worker(s) x {args.num_envs} envs; policy calls "
            f"{100 * stats.policy_s / max(stats.wall_s * args.workers, 1e-9):.0f}% of the time)")
    grids = [Path(v).name for v in videos if Path(v).name.startswith("grid.")]
    log(f"wrote {out / 'results.json'}, {out / 'table.md'}, {out / 'success.png'}"
        + (f", {len(videos) - len(grids)} episode videos and {', '.join(grids)} in {out / 'videos'}"
           if videos else ""))


def write_videos(out: Path, specs: list[EpisodeSpec], log=print, gif_clips: int = 4) -> list[str]:
    """The grid video and GIF, tiled from the episode videos on disk (so a resumed run has them)."""
    from eval.video import grid_frames, read_video, thumbnail, write_gif, write_video

    paths = [video_path(out, s) for s in specs]
    if not paths:
        return []
    clips = [[thumbnail(f, 240) for f in read_video(p)] for p in paths]
    names = [str(p.relative_to(out)) for p in paths]
    if len(clips) > 1:
        write_video(out / "videos" / "grid.mp4", grid_frames(clips))
        names.append("videos/grid.mp4")
    small = [c[::2] for c in clips[:gif_clips]]  # 5 fps
    gif = write_gif(out / "videos" / "grid.gif", grid_frames(small, cols=2 if len(small) > 1 else 1), fps=5)
    names.append(str(gif.relative_to(out)))
    return names


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        validate(args)
    except ValueError as e:
        parser.error(str(e))
    try:
        evaluate(args, argv)
    except UsageError as e:
        parser.error(str(e))
    except KeyboardInterrupt:
        jsonl = args.out / "episodes.jsonl"
        done = jsonl.read_bytes().count(b"\n") if jsonl.exists() else 0
        print(f"\nlangtable eval: interrupted; the {done} finished episodes in {jsonl} are kept: rerun "
              "the same command with --resume to run the rest", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
