"""The shipped policy's last stage as one resumable command: the model card's steps 0-4.

    python -m model.recipe --out runs/recipe             # 97 minutes on the 2-core CPU
    python -m model.recipe --out runs/recipe --dry-run   # print the commands; run nothing

Each step is a documented command (`langtable generate`, `langtable train`, `python -m
model.checkpoint`, ...) run as a subprocess, so the recipe is exactly what the model card lists
and every step can also be run by hand:

0. the default dataset (20,000 oracle episodes);
1. the weak policy: stage 11 plus 3,000 steps on that data alone, exported at step 3,000;
2. its rollouts relabelled by the oracle (DAgger data, 8,000 episodes);
3. the runs: from `--init` (stage 11) on both datasets, one per `--runs` entry SEED:STEPS,
   `--parallel` at a time (the card: two data orders, each at 3,000 and at 12,000 steps);
4. the soup: the mean of the runs' last (EMA) parameters, exported as float16 to
   OUT/exp/policy (a single run is exported alone), with the loop-escape decoding (`--escape`,
   model.policy) written into its config.json;
5. with `--eval-seeds K > 0`, the README's seen-split evaluation of that policy.

Killed and rerun with the same flags, it resumes: generation and training resume themselves,
and an export whose manifest.json exists is kept. A rerun with other flags (bar --workers,
--parallel and --eval-seeds) is refused: OUT/recipe.json holds the flags it started with.

Scale (issue 6's GPU run): `--widen F` and `--layers L` first grow `--init` with
`python -m model.widen` (the same function, F times wider, L blocks), and a run written
SEED:auto trains for `--minutes` of wall-clock: a 60-step probe run measures its examples/s
and the run gets that many steps. Generation workers run JAX on the CPU (JAX_PLATFORMS=cpu), so
on a GPU machine they leave the accelerator to the training runs. The research log's
"The GPU run, prepared" gives the device command.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from data.store import write_json
from langtable import checks
from langtable.checks import out_dir

WEIGHTS = "action=0.8,locate=0.1,position=0.1"
WEAK_INIT = "model/checkpoints/stage11"  # the card's weak policy always starts here, unwidened
PROBE_STEPS = 60


@dataclass(frozen=True)
class RecipeConfig:
    """What the recipe runs. The defaults are the model card's (stage 13)."""

    out: str = "runs/recipe"
    init: str = "model/checkpoints/stage11"
    episodes: int = 20000  # step 0
    weak_steps: int = 3000  # step 1
    dagger_episodes: int = 8000  # step 2
    # the soup's order is the card's: float sums depend on it
    runs: tuple[tuple[int, int | None], ...] = ((1, 12000), (2, 12000), (1, 3000), (2, 3000))
    batch: int = 64
    lr: float = 3e-4
    warmup: int = 100
    widen: int = 1  # width multiple of --init (1: as it is)
    layers: int = 0  # text blocks after growing (0: as --init)
    minutes: float = 0.0  # wall-clock per SEED:auto run
    workers: int = 2  # generation and evaluation processes
    parallel: int = 2  # step-3 runs at a time
    cpu_devices: int = 1  # each run's --cpu-devices (the card: one threaded device per run)
    eval_seeds: int = 0  # step 5 (0: skip)
    escape: float = 1.0  # the export's decoding (config.json's decode.escape; the card's: 1.0)

    def __post_init__(self):
        for name in ("out", "init"):  # "runs/r/" and "runs/r" name one folder: one spelling in the commands
            object.__setattr__(self, name, str(Path(getattr(self, name))))
        if not self.runs:
            raise ValueError("--runs: give at least one SEED:STEPS entry")
        if any(steps is None for _, steps in self.runs) and self.minutes <= 0:
            raise ValueError("a SEED:auto run needs --minutes > 0")
        if self.minutes and all(steps is not None for _, steps in self.runs):
            raise ValueError(f"--minutes {self.minutes} sizes SEED:auto runs only, and --runs names none: "
                             "give e.g. --runs 1:auto,2:auto, or leave --minutes out")
        if len({r for r in self.runs}) != len(self.runs):
            raise ValueError(f"--runs {self.runs}: an entry is repeated")
        for name, v in (("episodes", self.episodes), ("weak_steps", self.weak_steps),
                        ("dagger_episodes", self.dagger_episodes), ("batch", self.batch),
                        ("widen", self.widen), ("workers", self.workers), ("parallel", self.parallel)):
            if v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
        for name, v in (("eval_seeds", self.eval_seeds), ("layers", self.layers), ("warmup", self.warmup)):
            checks.integer(f"--{name.replace('_', '-')}", v, 0)
        checks.nonneg("--escape", self.escape)
        checks.nonneg("--lr", self.lr)
        # the weak run (step 1) evaluates on step 0's validation episodes: there must be one
        from data.loader import is_val

        first = next(i for i in range(10**6) if is_val(i))
        if self.episodes <= first:
            raise ValueError(f"--episodes {self.episodes}: step 0 would hold no validation episode (the first "
                             f"is index {first}), which step 1's held-out evaluation needs; give more than {first}")


@dataclass(frozen=True)
class Step:
    """One command of the recipe; `done` is a file whose existence means it need not run."""

    name: str
    argv: tuple[str, ...]
    done: str | None = None
    env: tuple[tuple[str, str], ...] = ()


def parse_runs(s: str) -> tuple[tuple[int, int | None], ...]:
    """'1:3000,2:auto' -> ((1, 3000), (2, None))."""
    out = []
    for part in s.split(","):
        seed, _, steps = part.partition(":")
        try:
            out.append((int(seed), None if steps == "auto" else int(steps)))
        except ValueError:
            raise ValueError(f"bad --runs entry {part!r}: expected SEED:STEPS or SEED:auto") from None
        if out[-1][1] is not None and out[-1][1] < 1:
            raise ValueError(f"bad --runs entry {part!r}: STEPS must be >= 1")
    return tuple(out)


def run_name(seed: int, steps: int | None) -> str:
    return f"run_s{seed}_{'auto' if steps is None else steps}"


def grown(cfg: RecipeConfig) -> bool:
    return cfg.widen != 1 or cfg.layers > 0


def model_sets(cfg: RecipeConfig) -> list[str]:
    """--set flags that make `langtable train --config small` build the runs' model: --init's
    own (grown by --widen/--layers), whatever preset it was made with. Empty for stage 11,
    which is `small`."""
    # here, not at the top: model.train and model.vla import JAX, which the rest of the recipe does without
    from model.train import format_override
    from model.vla import PRESETS, VLAConfig

    src = json.loads((Path(cfg.init) / "config.json").read_text())["model"]
    grown_fields = {"width": src["width"] * cfg.widen, "heads": src["heads"] * cfg.widen,
                    "layers": cfg.layers or src["layers"]}
    want = VLAConfig.from_dict({**src, **grown_fields}).to_dict()
    small = PRESETS["small"].to_dict()
    order = [*grown_fields, *(k for k in want if k not in grown_fields)]
    differ = [k for k in order if k != "vocab_size" and want[k] != small[k]]  # the tokenizer sets vocab_size
    empty = [k for k in differ if want[k] in ((), [])]
    if empty:
        raise ValueError(f"--init {cfg.init}: its {empty} is empty, which `langtable train --set` cannot "
                         "express; train from it by hand")
    return [a for k in differ for a in ("--set", f"{k}={format_override(want[k])}")]


def num(x: float) -> str:
    """A flag's number as the card writes it: 3e-4, not 0.0003; exactly x (repr's digits where
    six significant ones would round it)."""
    mant, exp = f"{x:e}".split("e")
    short = f"{x:g}" if abs(int(exp)) < 3 else f"{mant.rstrip('0').rstrip('.')}e{int(exp)}"
    return short if float(short) == x else repr(float(x))


def train_argv(cfg: RecipeConfig, out: str, seed: int, steps: int | str, init: str, data: str,
               sets: list[str], keep: bool = True) -> list[str]:
    return ["langtable", "train", "--config", "small", *sets, "--seed", str(seed), "--init-from", init,
            "--data", data, "--out", out, "--weights", WEIGHTS, "--steps", str(steps),
            "--batch", str(cfg.batch), "--warmup", str(cfg.warmup), "--lr", num(cfg.lr),
            "--ckpt-every", "500", *(["--keep-every", "3000"] if keep else []),
            "--eval-every", "3000", "--cpu-devices", str(cfg.cpu_devices), "--ema", "0.999"]


def steps_before_runs(cfg: RecipeConfig) -> list[Step]:
    """Steps 0-2 and the growing of --init: what every run needs."""
    o = cfg.out
    cpu = (("JAX_PLATFORMS", "cpu"),)
    # the card's weak policy: its own batch, warm-up and learning rate, whatever the runs use
    card = dataclasses.replace(cfg, batch=64, lr=3e-4, warmup=100)
    weak = train_argv(card, f"{o}/train/weak", 1, cfg.weak_steps, WEAK_INIT, f"{o}/data/default", [],
                      keep=False)
    steps = [
        Step("data", ("langtable", "generate", "--out", f"{o}/data/default", "--episodes", str(cfg.episodes),
                      "--tasks", "all", "--blocks", "block8", "--workers", str(cfg.workers), "--seed", "0",
                      "--keep-failed"), env=cpu),
        Step("weak", tuple(weak)),
        Step("weak-export", ("python", "-m", "model.checkpoint", f"{o}/train/weak", f"{o}/exp/weak",
                             "--step", str(cfg.weak_steps)), done=f"{o}/exp/weak/manifest.json"),
        Step("dagger", ("langtable", "generate", "--out", f"{o}/data/dagger", "--episodes",
                        str(cfg.dagger_episodes), "--tasks", "all", "--blocks", "block8", "--workers",
                        str(cfg.workers), "--seed", "111", "--relabel-with", f"{o}/exp/weak",
                        "--max-steps", "200", "--shard-size", "50"), env=cpu),
    ]
    if grown(cfg):
        steps.append(Step("grow", ("python", "-m", "model.widen", cfg.init, f"{o}/exp/init",
                                   "--factor", str(cfg.widen),
                                   *(["--layers", str(cfg.layers)] if cfg.layers else [])),
                          done=f"{o}/exp/init/manifest.json"))
    return steps


def run_init(cfg: RecipeConfig) -> str:
    return f"{cfg.out}/exp/init" if grown(cfg) else cfg.init


def run_step(cfg: RecipeConfig, seed: int, steps: int | None, auto_steps: int | None = None) -> Step:
    o, name = cfg.out, run_name(seed, steps)
    n = steps if steps is not None else (auto_steps if auto_steps is not None else "AUTO")
    argv = train_argv(cfg, f"{o}/train/{name}", seed, n, run_init(cfg),
                      f"{o}/data/default,{o}/data/dagger", model_sets(cfg))
    return Step(name, tuple(argv))


def probe_step(cfg: RecipeConfig) -> Step:
    argv = train_argv(cfg, f"{cfg.out}/train/probe", 0, PROBE_STEPS, run_init(cfg),
                      f"{cfg.out}/data/default,{cfg.out}/data/dagger", model_sets(cfg), keep=False)
    argv[argv.index("--ckpt-every") + 1] = str(PROBE_STEPS)
    return Step("probe", (*argv, "--log-every", "10", "--eval-batches", "0"))


def steps_after_runs(cfg: RecipeConfig) -> list[Step]:
    o = cfg.out
    runs = [f"{o}/train/{run_name(s, n)}" for s, n in cfg.runs]
    soup = ["--soup", *runs[1:]] if len(runs) > 1 else []
    escape = ("--escape", str(cfg.escape)) if cfg.escape else ()
    steps = [Step("export", ("python", "-m", "model.checkpoint", runs[0], f"{o}/exp/policy", *soup, *escape),
                  done=f"{o}/exp/policy/manifest.json")]
    if cfg.eval_seeds:
        steps.append(Step("eval", ("langtable", "eval", "--policy", f"{o}/exp/policy", "--tasks", "all",
                                   "--blocks", "block8", "--episodes", "50", "--seeds", str(cfg.eval_seeds),
                                   "--split", "seen", "--workers", str(cfg.workers), "--num-envs", "25",
                                   "--resume", "--out", f"{o}/eval/policy")))
    return steps


def plan(cfg: RecipeConfig) -> list[Step]:
    """Every command in order, SEED:auto runs with --steps AUTO (set by the probe when run)."""
    needs_probe = any(n is None for _, n in cfg.runs)
    return [*steps_before_runs(cfg), *([probe_step(cfg)] if needs_probe else []),
            *(run_step(cfg, s, n) for s, n in cfg.runs), *steps_after_runs(cfg)]


def dry_run(cfg: RecipeConfig) -> list[str]:
    """plan()'s commands as `--dry-run` prints them: step 3's runs with the `taskset -c` they
    would get here when they run side by side. The first `--parallel` get a share each; each
    later one takes the share of whichever run ends first, shown here in turn (which share
    does not change the bits, its size does)."""
    runs = {run_name(s, n) for s, n in cfg.runs}
    groups = pinnable_cores(min(cfg.parallel, len(runs)))
    lines, i = [], 0
    for step in plan(cfg):
        cores = None
        if groups and step.name in runs:
            cores, i = groups[i % len(groups)], i + 1
        elif step.name == "probe":
            cores = run_share(cfg)
        lines.append(pinned_line(step, cores))
    return lines


def shell_line(step: Step) -> str:
    env = " ".join(f"{k}={v}" for k, v in step.env)
    return (env + " " if env else "") + shlex.join(step.argv)


def pinned_line(step: Step, cores: tuple[int, ...] | None) -> str:
    return ("" if cores is None else f"taskset -c {cpu_list(cores)} ") + shell_line(step)


def _popen(step: Step, log: Path, cores: tuple[int, ...] | None = None) -> subprocess.Popen:
    """Run a step's command with this interpreter (no PATH lookup), its output to `log`; on
    Linux, pinned to `cores` when given (as `taskset -c cores`)."""
    head = {"langtable": [sys.executable, "-m", "langtable.cli"], "python": [sys.executable]}
    argv = [*head[step.argv[0]], *step.argv[1:]]
    log.parent.mkdir(parents=True, exist_ok=True)
    pin = None if cores is None else (lambda: os.sched_setaffinity(0, set(cores)))
    with log.open("a") as f:
        f.write(f"$ {pinned_line(step, cores)}\n")
        f.flush()
        return subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, preexec_fn=pin,
                                env={**os.environ, **dict(step.env)})


def pinnable_cores(parallel: int) -> list[tuple[int, ...]] | None:
    """`parallel` disjoint sets of this process's cores, one per concurrent step, each an equal
    share (2 cores, 2 steps: one each; 16 cores: eight each), or None (one step at a time, fewer
    cores than steps, or no sched_setaffinity).

    Why pin: a training run's float32 bits depend on how many threads XLA:CPU splits its ops
    over. The shipped runs were made one per core (`taskset -c`); two unpinned runs each thread
    over all the cores, which gives other bits from the first step and overcommits the cores.
    A share rather than one core each, so that on a many-core machine a run keeps cores for its
    data loader and its ops."""
    if parallel < 2 or not hasattr(os, "sched_setaffinity"):
        return None
    cores = sorted(os.sched_getaffinity(0))
    share = len(cores) // parallel
    if share < 1:
        return None
    return [tuple(cores[i * share:(i + 1) * share]) for i in range(parallel)]


def cpu_list(cores: tuple[int, ...]) -> str:
    """(0,) -> '0'; (0, 1, 2, 3) -> '0-3'; (1, 3) -> '1,3': taskset -c's form."""
    if len(cores) > 1 and cores == tuple(range(cores[0], cores[-1] + 1)):
        return f"{cores[0]}-{cores[-1]}"
    return ",".join(map(str, cores))


def run_share(cfg: RecipeConfig) -> tuple[int, ...] | None:
    """The cores one step-3 run gets when the runs go side by side (None: every core)."""
    return (pinnable_cores(min(cfg.parallel, len(cfg.runs))) or [None])[0]


def execute(steps: list[Step], logs: Path, parallel: int = 1, cores: tuple[int, ...] | None = None) -> None:
    """Run steps in order, up to `parallel` at a time (the next starts when one ends), each on its
    own share of the cores where there are enough (pinnable_cores); a failure stops the recipe with the
    step's name and its log's tail. cores: where steps run one at a time, pin them there."""
    queue, running = [], []
    for s in steps:
        if s.done and Path(s.done).exists():
            print(f"recipe: {s.name}: done ({s.done} exists)", flush=True)
        else:
            queue.append(s)
    free = [cores] if cores is not None and parallel == 1 else (
        pinnable_cores(min(parallel, len(queue))) or [])  # a lone step keeps every core
    pinned = bool(free)
    if parallel > 1 and len(queue) > 1 and not pinned:
        print(f"recipe: warning: fewer cores than --parallel {parallel}: side-by-side steps run unpinned, "
              "so their float bits will not match runs made one per core", flush=True)
    try:
        _drain(queue, running, free, pinned, logs, parallel)
    finally:  # a failure, Ctrl-C or SIGTERM leaves no step running (a rerun would race it)
        for _, p, _, _ in running:
            if p.poll() is None:
                p.terminate()
                p.wait()


def _drain(queue: list[Step], running: list, free: list[tuple[int, ...]], pinned: bool, logs: Path, parallel: int) -> None:
    while queue or running:
        while queue and len(running) < parallel:
            s = queue.pop(0)
            cores = free.pop(0) if pinned else None
            print(f"recipe: {s.name}: {pinned_line(s, cores)}", flush=True)
            running.append((s, _popen(s, logs / f"{s.name}.log", cores), time.perf_counter(), cores))
        for item in list(running):
            s, p, t0, cores = item
            if p.poll() is None:
                continue
            running.remove(item)
            if cores is not None:
                free.append(cores)
            if p.returncode != 0:
                tail = (logs / f"{s.name}.log").read_text().splitlines()[-5:]
                raise RuntimeError(f"step {s.name!r} failed (exit {p.returncode}); the end of "
                                   f"{logs / (s.name + '.log')}:\n" + "\n".join(tail))
            print(f"recipe: {s.name}: finished after {time.perf_counter() - t0:.1f} s", flush=True)
        if running:
            time.sleep(0.2)


def probe_rate(run_dir: Path) -> float:
    """Training examples/s of a probe run: the rate logged at its last step (the first logged
    step holds compilation). Each step logs one row per task, all with the same rate."""
    from model.train import train_rates  # here, not at the top: model.train imports JAX

    rates = train_rates(run_dir / "metrics.jsonl")
    if len(rates) < 2:
        raise RuntimeError(f"{run_dir}/metrics.jsonl: training rates logged at {len(rates)} step(s); "
                           "the probe needs two (the first holds compilation)")
    return rates[max(rates)]


def auto_steps(cfg: RecipeConfig, rate: float) -> int:
    """Steps of cfg.batch that fill cfg.minutes at `rate` examples/s (90%: evaluations, saves and
    curves.png, which the run redraws at most every model.train.PLOT_EVERY_S)."""
    return max(1, int(0.9 * cfg.minutes * 60 * rate / cfg.batch))


# Fields that change how the recipe runs, not what it makes: a rerun may change them. Except
# for the float bits: --parallel sets how many cores each side-by-side run threads over
# (pinnable_cores), so a run resumed under another --parallel on a machine with more cores than
# runs continues in another thread layout (the same training, other last bits).
RUN_ONLY = ("workers", "parallel", "eval_seeds")
PATHS = ("out", "init")  # compared as folders, not as strings
RECIPE_BEFORE = {"escape": 0.0}  # what a recipe.json written before a flag existed meant by its absence


def check_same_recipe(cfg: RecipeConfig) -> None:
    """A rerun into OUT must use the flags OUT was started with (bar RUN_ONLY): run folders are
    named by seed and steps alone, and a resumed run or a kept export would mix two recipes."""
    path = Path(cfg.out) / "recipe.json"
    mine = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_ONLY}
    mine["runs"] = [list(r) for r in cfg.runs]
    if path.exists():
        theirs = {**RECIPE_BEFORE, **json.loads(path.read_text())}

        def same(k: str) -> bool:  # a folder named otherwise ("runs/r/", an absolute path) is the same
            if k in PATHS and isinstance(theirs.get(k), str):
                return Path(theirs[k]).resolve() == Path(mine[k]).resolve()
            return theirs.get(k) == mine[k]

        diff = {k: (theirs.get(k), v) for k, v in mine.items() if not same(k)}
        if diff:
            raise ValueError(f"{cfg.out} holds a recipe started with other flags (theirs, now): {diff}; "
                             "rerun with those flags or use a new --out")
        return
    write_json(path, mine)


def run(cfg: RecipeConfig) -> dict:
    check_same_recipe(cfg)
    logs = Path(cfg.out) / "logs"
    grown_dir = Path(cfg.out) / "exp" / "init"
    if grown_dir.exists() and not (grown_dir / "manifest.json").exists():
        shutil.rmtree(grown_dir)  # a killed grow step; model.widen refuses a non-empty folder
    execute(steps_before_runs(cfg), logs)
    auto = None
    if any(n is None for _, n in cfg.runs):
        fixed = Path(cfg.out) / "train" / "auto_steps.json"
        if fixed.exists():  # a resumed recipe keeps the step count its runs started with
            auto = json.loads(fixed.read_text())["steps"]
        else:  # timed on the share of the cores each run will get, so its rate is theirs
            execute([probe_step(cfg)], logs, cores=run_share(cfg))
            rate = probe_rate(Path(cfg.out) / "train" / "probe")
            auto = auto_steps(cfg, rate)
            write_json(fixed, {"steps": auto, "probe_examples_per_s": rate,
                               "minutes": cfg.minutes, "batch": cfg.batch})
        print(f"recipe: SEED:auto runs train {auto} steps of {cfg.batch}", flush=True)
    execute([run_step(cfg, s, n, auto) for s, n in cfg.runs], logs, cfg.parallel)
    execute(steps_after_runs(cfg), logs)
    return {"policy": f"{cfg.out}/exp/policy", "auto_steps": auto}


def main(argv: list[str] | None = None) -> int:
    d = RecipeConfig()
    ap = argparse.ArgumentParser(prog="python -m model.recipe", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", default=d.out, type=out_dir, help="folder for the data, runs, exports and logs")
    ap.add_argument("--init", default=d.init, help="what step 3's runs start from (run or export folder); "
                    f"step 1's weak policy starts from {WEAK_INIT} whatever this says")
    ap.add_argument("--episodes", type=int, default=d.episodes, help="oracle episodes (step 0)")
    ap.add_argument("--weak-steps", type=int, default=d.weak_steps, help="the weak policy's steps (step 1)")
    ap.add_argument("--dagger-episodes", type=int, default=d.dagger_episodes, help="relabelled rollouts (step 2)")
    ap.add_argument("--runs", default="1:12000,2:12000,1:3000,2:3000",
                    help="step 3's runs, SEED:STEPS (or SEED:auto with --minutes), comma separated")
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--warmup", type=int, default=d.warmup)
    ap.add_argument("--widen", type=int, default=d.widen, help="grow --init F times wider first (model.widen)")
    ap.add_argument("--layers", type=int, default=d.layers, help="grow --init to L text blocks first")
    ap.add_argument("--minutes", type=float, default=d.minutes, help="wall-clock of each SEED:auto run")
    ap.add_argument("--workers", type=int, default=d.workers, help="generation and eval processes")
    ap.add_argument("--parallel", type=int, default=d.parallel,
                    help="step-3 runs at a time, each pinned to its share of the cores (1: one run at a "
                         "time on every core, whose float bits differ from the card's one-core runs)")
    ap.add_argument("--cpu-devices", type=int, default=d.cpu_devices, help="each run's --cpu-devices")
    ap.add_argument("--eval-seeds", type=int, default=d.eval_seeds,
                    help="evaluate the policy on the seen split, 50 episodes x this many seeds (0: skip)")
    ap.add_argument("--escape", type=float, default=d.escape,
                    help="the export's loop-escape temperature (model.policy; 0: greedy decoding)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands and run nothing")
    args = ap.parse_args(argv)
    try:
        cfg = RecipeConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(RecipeConfig)
                              if f.name != "runs"}, runs=parse_runs(args.runs))
        if not (Path(WEAK_INIT) / "config.json").exists():  # the card's paths are the repository's
            raise ValueError(f"{WEAK_INIT} is not under {Path.cwd()}: run the recipe from the repository's "
                             "root (the folder that holds model/)")
        if not (Path(cfg.init) / "config.json").exists():
            raise ValueError(f"--init {cfg.init}: no config.json there (a run or export folder)")
        if cfg.layers:  # model.widen's own bound, checked now rather than after the data steps
            src = json.loads((Path(cfg.init) / "config.json").read_text())["model"]["layers"]
            if not src < cfg.layers <= 2 * src:
                raise ValueError(f"--layers {cfg.layers}: must be in ({src}, {2 * src}] for --init "
                                 f"{cfg.init}'s {src} text blocks (model.widen deepens up to twice)")
        if args.dry_run:
            print("\n".join(dry_run(cfg)))
            return 0
        signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so execute's cleanup runs on `kill`
        print(json.dumps(run(cfg)))
    except (ValueError, RuntimeError) as e:
        print(f"recipe: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
