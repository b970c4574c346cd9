"""How precise must perception be, and how precise is the VLA's? Two measurements that split the
gap between the privileged-state policy and the VLA into perception and control.

    python -m eval.perception misplace POLICY --data DIR [--shards 40] [--every 2]
    python -m eval.perception noise STATE_BC [--objects-mm 4] [--arm-mm 0.7] [--swap 0.07] [--per episode]
    python -m eval.perception modular VLA STATE_BC

`misplace` asks a VLA checkpoint where things are at the states of a dataset's validation
episodes (every `--every`-th frame of the first `--shards` shards, contact states included): the
`locate` task about the named block and the goal-setting block (role "target"), the `position`
task about the arm. Each answer is scored against the true cell (data.prompts.position_cell: 50 x
50 cells of 9.0 x 12.2 mm) as the L1 distance in cells, its exact rate per axis, and the Gaussian
misplacement (mm, per axis) that would give that exact rate on a truth placed uniformly in its
cell (`sigma_for_exact`). Answers more than GROSS_CELLS off are counted apart, with how many of
them land within GROSS_CELLS of another object's cell (the model took one object for another).

`noise` rolls out a privileged-state policy (`langtable state-bc`) with the state it reads
misplaced (`Misplacement`): Gaussian offsets on every object's centre and on the arm (its
commanded target moves with it, so the arm's motion stays true), and with probability `swap`
the named block trading places with another object. `--per episode` draws once per episode
(a systematic misplacement, as a pixel model's may be); `--per step` draws afresh every step
(jitter). Draws are hashed from the episode's seed (its task where no seed is given), the
object and (per step) the step, so a run reproduces in any process. Given the `misplace`
figures it answers: what would a policy with perfect control score with this VLA's perception?

`modular` asks the same with the VLA's real errors, which come and go with the scene rather than
by a chosen law: at every step the VLA answers `locate` for every object on the board (their
names are the block set's, which the robot knows), and the state-BC policy acts on those cells'
centres. The arm's position and its commanded target come from proprioception, the task from
the instruction's template, as the state-BC policy reads them. It is a diagnostic, not the
benchmark's VLA: its controller was trained on true states.

Both keep the task's goal as the simulator fixed it at reset. Where that goal was computed from
the reset layout (block2relativelocation: the block's start plus the named offset; separate:
away from its neighbours' centroid) the misplaced or perceived block moves and its goal does not:
`modular` then does not pay for misperceiving the reset layout (optimistic for those two
families), and `noise --per episode` charges a standing offset that a pixel policy, misplacing
the block and its goal alike, would not pay (pessimistic). block2block and
block2blockrelativelocation read their goal from the target's (misplaced) position, and
block2absolutelocation's goal is a board location, so neither is affected.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from data import prompts, store
from data.loader import VAL_EVERY, build_pool
from eval.metrics import markdown_table, summarize
from eval.offline import decode_batched
from eval.rollout import SPLITS, episode_specs, rollout, split_config
from langtable import board, checks
from langtable.objects import ALL_OBJECTS
from langtable.tasks import parse_families

ROLES = ("named", "target", "arm")
GROSS_CELLS = 3  # an answer further off than this (L1 cells, about 3 cm) is a gross error
CELL_MM = tuple(float(v) for v in board.SIZE / prompts.POS_GRID * 1000)  # (row, col) cell sides, mm
PERS = ("episode", "step")


# ---------------------------------------------------------------------------------- misplace

def exact_rate(sigma: float, cell: float, grid: int = 4000) -> float:
    """P(a truth uniform in a cell of side `cell`, moved by N(0, sigma^2), stays in it); same units."""
    if sigma <= 0:
        return 1.0
    u = (np.arange(grid) + 0.5) / grid * cell  # the truth's place in its cell
    z = np.sqrt(2.0) * sigma
    return float(np.mean([0.5 * (math.erf((cell - x) / z) + math.erf(x / z)) for x in u]))


def sigma_for_exact(rate: float, cell: float) -> float:
    """The Gaussian sigma whose exact_rate on a cell of side `cell` is `rate` (bisection; same
    units as cell); 0 for rate 1, inf for rate at or below 0."""
    if rate >= 1.0:
        return 0.0
    if rate <= 0.0:
        return math.inf
    lo, hi = 0.0, 100.0 * cell
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if exact_rate(mid, cell, grid=800) > rate else (lo, mid)
    return 0.5 * (lo + hi)


def misplacement(decoder, pool, history: bool, every: int = 2) -> dict[str, dict]:
    """{role: scores} over every `every`-th frame of a data.loader.Pool whose named block is on
    the board (ROLES; "target" only where the task has one). decoder(frames, texts, forced) ->
    answers, as model.decode.Decoder; `history`: the model's locate and position prompts see
    frames (t-1, t), else (t, t) (model.vla.VLAConfig.history).

    Scores (fractions of the role's n answers unless named otherwise): l1_cells {"0".."3"}: the
    share at each L1 distance; gross: more than GROSS_CELLS off (unparsed answers included);
    gross_n, gross_at_other (counts: those within GROSS_CELLS of another object's cell; for the
    arm that is no confusion, the arm sits beside what it pushes); unparsed (count); exact
    [row, col]: the exact rate per axis over the answers that are not gross; sigma_mm [row (x),
    col (y)]: the Gaussian misplacement (mm) with that exact rate (sigma_for_exact), so the gross
    errors are counted once, apart, not also in the sigma; episodes, episodes_gross (counts) and
    gross_share_in_those: the mean share of gross answers in the episodes that have one."""
    frames, texts, truth, roles, others, eps = [], [], [], [], [], []
    for f in range(0, pool.num_frames, every):
        e = int(pool.frame_ep[f])
        task, names = pool.tasks[e], pool.names[e]
        on = {n: pool.obj_xy[f, i] for i, n in enumerate(names) if not np.isnan(pool.obj_xy[f, i]).any()}
        if task.block not in on:
            continue
        pair = np.stack([pool.frames[f - 1 if history and pool.frame_t[f] > 0 else f], pool.frames[f]])
        cell = {n: prompts.position_cell(v) for n, v in on.items()}
        asks = [("named", prompts.locate_prompt(ALL_OBJECTS[task.block].phrase), cell[task.block], task.block)]
        if task.target is not None and task.target in on:
            asks.append(("target", prompts.locate_prompt(ALL_OBJECTS[task.target].phrase), cell[task.target],
                         task.target))
        asks.append(("arm", prompts.position_prompt(), prompts.position_cell(pool.effector[f]), None))
        for role, text, true_cell, name in asks:
            frames.append(pair)
            texts.append(text)
            truth.append(true_cell)
            roles.append(role)
            eps.append(e)
            others.append([c for n, c in cell.items() if n != name])
    answers = decode_batched(decoder, np.asarray(frames), texts) if texts else []
    out = {}
    for role in ROLES:
        idx = [i for i, r in enumerate(roles) if r == role]
        if not idx:
            continue
        cells = [prompts.parse_cell(answers[i]) for i in idx]
        # an unparsed answer counts as off by more than any cell distance on the board
        err = np.array([(c[0] - truth[i][0], c[1] - truth[i][1]) if c else (2 * prompts.POS_GRID,) * 2
                        for i, c in zip(idx, cells, strict=True)])
        l1 = np.abs(err).sum(1)
        gross = [(i, c) for i, c, d in zip(idx, cells, l1, strict=True) if d > GROSS_CELLS]
        at_other = sum(any(abs(c[0] - o[0]) + abs(c[1] - o[1]) <= GROSS_CELLS for o in others[i])
                       for i, c in gross if c)
        near = err[l1 <= GROSS_CELLS]
        exact = [float(np.mean(near[:, ax] == 0)) if len(near) else 0.0 for ax in (0, 1)]
        # persistence: do the gross errors fill a few episodes (a standing confusion) or spread thin?
        ep_of = np.array([eps[i] for i in idx])
        hit = sorted(set(ep_of[l1 > GROSS_CELLS].tolist()))
        share = [float(np.mean(l1[ep_of == e] > GROSS_CELLS)) for e in hit]
        out[role] = {"n": len(idx), "l1_cells": {str(d): float(np.mean(l1 == d)) for d in range(GROSS_CELLS + 1)},
                     "gross": float(np.mean(l1 > GROSS_CELLS)), "gross_at_other": int(at_other),
                     "gross_n": len(gross), "unparsed": sum(c is None for c in cells), "exact": exact,
                     "episodes": len(set(ep_of.tolist())),
                     "episodes_gross": len(hit), "gross_share_in_those": float(np.mean(share)) if share else 0.0,
                     "sigma_mm": [sigma_for_exact(r, c) for r, c in zip(exact, CELL_MM, strict=True)]}
    return out


def misplacement_markdown(scores: dict[str, dict]) -> str:
    """misplacement's scores as one table row per role."""
    rows = ["| role | answers | exact cell | within 1 cell (L1) | sigma of the rest, mm (row, col axis) "
            f"| more than {GROSS_CELLS} cells off (unparsed) | of those, at another object | episodes with one "
            "| their frames off, mean |", "|---|---|---|---|---|---|---|---|---|"]
    for role, v in scores.items():
        other = "" if role == "arm" else f"{v['gross_at_other']} of {v['gross_n']}"
        rows.append(f"| {role} | {v['n']} | {100 * v['l1_cells']['0']:.0f}% "
                    f"| {100 * (v['l1_cells']['0'] + v['l1_cells']['1']):.0f}% "
                    f"| {v['sigma_mm'][0]:.1f}, {v['sigma_mm'][1]:.1f} | {100 * v['gross']:.1f}% ({v['unparsed']}) "
                    f"| {other} | {v['episodes_gross']} of {v['episodes']} "
                    f"| {100 * v['gross_share_in_those']:.0f}% |")
    return "\n".join(rows)


# ---------------------------------------------------------------------------------- noise

@dataclass(frozen=True)
class Misplacement:
    """What a privileged-state policy is shown instead of the true state (see module docstring).
    objects_mm / arm_mm: Gaussian std per axis, mm; swap: probability in [0, 1]; per: PERS."""

    objects_mm: float = 0.0
    arm_mm: float = 0.0
    swap: float = 0.0
    per: str = "episode"

    def __post_init__(self):
        if self.per not in PERS:
            raise ValueError(f"per must be one of {PERS}, got {self.per!r}")
        for name in ("objects_mm", "arm_mm"):
            checks.nonneg(name, getattr(self, name))
        if not 0.0 <= self.swap <= 1.0:
            raise ValueError(f"swap must be a probability in [0, 1], got {self.swap}")


def _rng(*key) -> np.random.Generator:
    """A generator seeded by a JSON-able key through sha256: the same in every process (Python's
    hash() of a string is salted per process)."""
    h = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).digest()[:8]
    return np.random.default_rng(int.from_bytes(h, "little"))


def misplace_state(state: dict, m: Misplacement, episode: int | None = None) -> dict:
    """A copy of an env.get_state() dict with m's misplacements (the input is left alone). The
    draws follow `episode` (its seed) with the object and, per step, the step; without it they
    follow the task, which two episodes may share."""
    s = copy.deepcopy(state)
    ep, step = (s["task"] if episode is None else int(episode)), (s["step"] if m.per == "step" else -1)
    for o in s["objects"]:
        d = _rng(ep, o["name"], step).normal(0.0, m.objects_mm / 1000.0, 2)
        o["x"], o["y"] = o["x"] + float(d[0]), o["y"] + float(d[1])
    d = _rng(ep, "arm", step).normal(0.0, m.arm_mm / 1000.0, 2)
    s["effector"] = [s["effector"][0] + float(d[0]), s["effector"][1] + float(d[1])]
    s["effector_target"] = [s["effector_target"][0] + float(d[0]), s["effector_target"][1] + float(d[1])]
    objs = {o["name"]: o for o in s["objects"]}
    block = s["task"]["block"]
    others = sorted(n for n in objs if n != block)
    u = _rng(ep, "swap", step)
    if block in objs and others and u.uniform() < m.swap:
        a, b = objs[block], objs[others[int(u.integers(len(others)))]]
        a["x"], b["x"], a["y"], b["y"] = b["x"], a["x"], b["y"], a["y"]
    return s


def _state_reader(policy):
    """`policy`, checked to read scene states (needs_states), as the wrappers below need."""
    if not getattr(policy, "needs_states", False):
        raise ValueError("the policy does not read scene states (a state-BC policy does)")
    return policy


class MisplacedStatePolicy:
    """Wraps a policy that reads scene states (needs_states) and shows it misplaced ones."""

    needs_states = True

    def __init__(self, policy, m: Misplacement):
        self.policy, self.m = _state_reader(policy), m
        self.config = {**getattr(policy, "config", {}), "misplacement": dataclasses.asdict(m)}
        self.episodes: list[int | None] = []

    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        """n envs' episodes, with their seeds (eval.rollout passes them) for the draws."""
        self.policy.reset(n)
        self.episodes = list(seeds) if seeds is not None else [None] * n

    def reset_slots(self, slots: list[int], seeds: list[int]) -> None:
        """New episodes in some slots (eval.rollout's continuous batching)."""
        for i, seed in zip(slots, seeds, strict=True):
            self.episodes[i] = seed

    def __call__(self, obs: dict, states: list[dict] | None) -> np.ndarray:
        if states is None:
            raise ValueError("a misplaced-state policy needs the scene states (states=None given)")
        eps = self.episodes if len(self.episodes) == len(states) else [None] * len(states)
        return self.policy(obs, [None if s is None else misplace_state(s, self.m, e)
                                 for s, e in zip(states, eps, strict=True)])


class PerceivedStatePolicy:
    """A state-reading policy (needs_states) shown the scene as a VLA perceives it: every object
    at the centre of the cell the VLA's `locate` answer names (an unparsed answer leaves the
    object at the board's centre). vla: a model.policy.VLAPolicy (its .cfg.history must be False:
    the frame is shown twice, and its .decoder answers); policy: one with needs_states."""

    needs_states = True

    def __init__(self, vla, policy):
        if vla.cfg.history:
            raise ValueError("modular perception needs a checkpoint without history (history=False)")
        self.vla, self.policy = vla, _state_reader(policy)
        self.config = {"kind": "modular", "controller": getattr(policy, "config", {})}
        self.unparsed = self.asked = 0

    def reset(self, n: int) -> None:
        self.policy.reset(n)

    def perceive(self, rgb: np.ndarray, states: list[dict | None]) -> list[dict | None]:
        """rgb (n, H, W, 3) uint8 and the true states -> copies whose object centres are the VLA's."""
        frames, texts, where = [], [], []
        for i, st in enumerate(states):
            for j, o in enumerate(st["objects"] if st is not None else []):
                frames.append(np.stack([rgb[i], rgb[i]]))
                texts.append(prompts.locate_prompt(ALL_OBJECTS[o["name"]].phrase))
                where.append((i, j))
        answers = decode_batched(self.vla.decoder, np.asarray(frames), texts) if texts else []
        out = [copy.deepcopy(st) for st in states]
        for (i, j), a in zip(where, answers, strict=True):
            rc = prompts.parse_cell(a)
            self.asked += 1
            self.unparsed += rc is None
            xy = board.CENTER if rc is None else prompts.cell_centre(rc)
            out[i]["objects"][j]["x"], out[i]["objects"][j]["y"] = float(xy[0]), float(xy[1])
        return out

    def __call__(self, obs: dict, states: list[dict] | None) -> np.ndarray:
        if states is None:
            raise ValueError("modular perception needs the scene states (states=None given)")
        return self.policy(obs, self.perceive(np.asarray(obs["rgb"], np.uint8), states))


# ---------------------------------------------------------------------------------- CLI

def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.perception", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("misplace", help="how precisely a VLA checkpoint places the named block, the target and the arm")
    a.add_argument("policy", help="a VLA run or export folder")
    a.add_argument("--data", required=True, help="dataset folder (its validation episodes are used)")
    a.add_argument("--shards", type=int, default=40, help="the first N shards (default %(default)s)")
    a.add_argument("--every", type=int, default=2, help="every N-th frame (default %(default)s)")
    a.add_argument("--json", action="store_true", help="print the scores as JSON")
    b = sub.add_parser("noise", help="a state-BC policy's success with its state misplaced")
    b.add_argument("policy", help="a state-BC folder (langtable state-bc)")
    b.add_argument("--objects-mm", type=float, default=0.0, help="std per axis of every object's centre, mm")
    b.add_argument("--arm-mm", type=float, default=0.0, help="std per axis of the arm, mm")
    b.add_argument("--swap", type=float, default=0.0, help="probability that the named block trades places")
    b.add_argument("--per", choices=PERS, default="episode", help="one draw per episode or per step")
    c = sub.add_parser("modular", help="the VLA's perception with a state-BC policy's control")
    c.add_argument("vla", help="a VLA run or export folder")
    c.add_argument("policy", help="a state-BC folder (langtable state-bc)")
    for q in (b, c):
        q.add_argument("--tasks", default="all")
        q.add_argument("--episodes", type=int, default=50)
        q.add_argument("--seeds", type=int, default=3)
        q.add_argument("--split", default="seen", choices=tuple(SPLITS))
        q.add_argument("--blocks", default="block8")
        q.add_argument("--num-envs", type=int, default=25)
    args = p.parse_args(argv)
    if args.cmd == "misplace":
        if args.shards < 1 or args.every < 1:
            p.error("--shards and --every must be >= 1")
        from model.policy import load_policy

        try:
            man = store.load_manifest(args.data)
            policy = load_policy(args.policy, escape=0.0)  # its decoder is used directly
            hw = tuple(policy.cfg.image_size)
            if tuple(man["args"]["obs_size"]) != hw:
                raise ValueError(f"{args.data} holds {tuple(man['args']['obs_size'])} frames; the model sees {hw}")
            keys = sorted(int(k) for k in man["shards"])[:args.shards]
            pool = build_pool([store.read_shard(args.data, k, man["shards"][str(k)], manifest=man) for k in keys], "val", hw)
        except (ValueError, OSError, RuntimeError, store.ManifestError, store.CorruptShardError) as e:
            p.error(str(e))
        if pool.num_frames == 0:
            more = ("give more --shards" if len(man["shards"]) > len(keys)
                    else "generate more episodes")  # --shards already reads every shard there is
            p.error(f"{args.data}: no validation episodes in the {len(keys)} shard(s) read (one in "
                    f"{VAL_EVERY} episodes is one); {more}")
        scores = misplacement(policy.decoder, pool, policy.cfg.history, args.every)
        # an exact rate of 0 gives an infinite sigma, which JSON cannot hold: null
        clean = {r: {**v, "sigma_mm": [x if math.isfinite(x) else None for x in v["sigma_mm"]]}
                 for r, v in scores.items()}
        print(json.dumps(clean, indent=1) if args.json else misplacement_markdown(scores))
        return 0
    from model.state_bc import StateBCPolicy, is_state_bc

    if not is_state_bc(args.policy):
        p.error(f"{args.policy}: not a state-BC policy folder (langtable state-bc)")
    if args.episodes < 1 or args.seeds < 1 or args.num_envs < 1:
        p.error("--episodes, --seeds and --num-envs must be >= 1")
    try:
        fams = parse_families(args.tasks)
        cfg = split_config(args.split, blocks=args.blocks)
        cfg.require_families(fams)  # a family the block mode cannot pose: named now, not inside the rollout
        controller = StateBCPolicy(Path(args.policy))
        if args.cmd == "noise":
            policy, what = MisplacedStatePolicy(controller, Misplacement(args.objects_mm, args.arm_mm, args.swap,
                                                                         args.per)), "misplaced"
        else:
            from model.policy import load_policy

            vla = load_policy(args.vla, escape=0.0)
            policy, what = PerceivedStatePolicy(vla, controller), f"perceived by {args.vla}"
            cfg = split_config(args.split, blocks=args.blocks, obs_size=tuple(vla.cfg.image_size))
    except (ValueError, OSError, RuntimeError) as e:  # bad tasks or blocks, a missing checkpoint
        p.error(str(e))
    res = rollout(policy, episode_specs(fams, args.seeds, args.episodes), cfg, num_envs=args.num_envs)
    summary = summarize([r.to_dict() for r in res], fams, range(args.seeds))
    detail = f": {policy.m}" if args.cmd == "noise" else ""
    print(markdown_table(summary, f"{args.policy}, {what}{detail}"))
    lost = sum(r.lost for r in res)
    print(f"\nfailures: {sum(not r.success for r in res)} ({lost} lost the named or reference object)")
    if args.cmd == "modular":
        print(f"locate answers: {policy.asked}, unparsed {policy.unparsed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
