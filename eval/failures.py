"""How episodes fail: which way the policy pushed the named block, and what came of it.

A success rate says how often; this says why. During a rollout, every env step in which the
named block moves at least MIN_MOVE_M is a *push*, and its angle is the angle between the
block's displacement and the direction from the block to its goal at the start of that step
(langtable.tasks.goal_point: the target block's current centre for block2block, the fixed goal
point for the location families). Steps in which some other object moves that far are counted
too. An episode record then carries

    pushes        steps that pushed the named block (int)
    push_angle    median push angle in degrees (None: it was never pushed)
    other_pushes  steps that moved another object (int)
    lost          the named or the reference object fell off the board (bool; the env then
                  ends the episode as a failure)
    reversals     consecutive actions more than 90 degrees apart (negative dot product; int)
    action_pairs  consecutive action pairs (int): reversals / action_pairs is how often the
                  policy turns back on itself

    aimed_at      the object the named block's net move (from reset to its last position on
                  the board, if at least AIM_MIN_M) points at most nearly: the one whose direction
                  from the block's start is closest in angle to it (None: it moved less)
    aimed_angle   that angle, degrees
    aimed_elsewhere  it points within AIM_DEG at an object that is not the task's target (bool)
    aim_chance    the chance that a move in a uniformly random direction would point within
                  AIM_DEG of some object other than the task's target, on the same reset scene
                  (the baseline of "pushed at another object" below)
    first_aimed_at, first_aimed_angle, first_aimed_elsewhere
                  the same three for the named block's first AIM_MIN_M of net move: its centre
                  at the end of the first step that leaves it AIM_MIN_M or more from its reset
                  centre (None, None, False: it never got that far)
    first_aim_step  that step (1 = the episode's first env step; None: never)
    goal_start_m  the named block's distance from its goal point at reset, metres
                  (langtable.tasks.goal_point; None: off the board)
    closest_m, closest_step  its least distance from the goal point after any step (metres;
                  None: it fell at once) and that step: a failure that came halfway to its
                  goal (closest_m <= goal_start_m / 2) went the right way first

With `langtable eval --oracle-labels` the rollout also asks the oracle for its label at every
state the policy meets (the DAgger label: Oracle.label) and compares it with the executed
action, both in bins, per phase of the episode (steps [PHASES[k], PHASES[k + 1])):

    oracle_steps  steps labelled per phase (list of int)
    oracle_l1     the sum over those steps of |action - label| (bins, mean of the two axes)
    oracle_off    the steps whose action points more than 90 degrees from the label
                  (a negative dot product; a zero action or label points nowhere)

so that a failure can be dated: the phase in which the policy parts from the oracle (all three
are None without --oracle-labels).

and each failed episode falls in one of three modes:

    never_pushed  the named block never moved: the policy did not find it, or pushed others
    wrong_way     its median push angle exceeds WRONG_WAY_DEG: found, pushed the wrong way
    right_way     pushed roughly toward the goal, and still failed (overshot, stalled, fell)

How many failures lost the named or the reference object is reported beside the modes (for
records written before these fields existed, any fallen object counts). Such records have mode
"unrecorded". So is how many failures pushed the named block *at another object* (aimed_at is
not the target, within AIM_DEG), with the count that random directions would give (the sum
of aim_chance): for the families whose goal is a block, it tells a policy that brings the
block to the wrong block from one that pushes it nowhere in particular. Of those, the count
whose first AIM_MIN_M already pointed at the same object (the table's "at it from the first 3
cm") tells a wrong block chosen at the start from one drifted into later.

Where the arm starts matters to the oracle: its pre-push point is behind the block, so an arm
that starts between the block and the goal must go round it. `approach_angle` measures that at
reset (0 degrees: the arm is behind the block, on the push line; 180: in front of it), and
`python -m eval.failures EVAL_DIR...` tabulates success against it per family. The scenes are
rebuilt from each episode's env_seed and checked against its recorded scene_sha.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from langtable.tasks import Task, goal_point

MIN_MOVE_M = 0.01  # an object moved this far in one step was pushed, not jostled
WRONG_WAY_DEG = 60.0
MODES = ("never_pushed", "wrong_way", "right_way")
AIM_MIN_M = 0.03  # a net move shorter than this aims at nothing
AIM_DEG = 10.0  # a move within this of an object's direction points at it
PHASES = (0, 10, 20, 40, 80)  # env steps at which the --oracle-labels phases begin
_AIM_RAYS = np.radians(np.arange(3600) / 10.0)  # aim_chance's directions, 0.1 degree apart


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float | None:
    """Degrees between two (2,) vectors; None when either is zero."""
    nu, nv = np.hypot(*u), np.hypot(*v)
    if nu == 0 or nv == 0:
        return None
    return math.degrees(math.acos(min(1.0, max(-1.0, float(u @ v / (nu * nv))))))


def step_push(task: Task, before: dict[str, np.ndarray], after: dict[str, np.ndarray]) -> tuple[float | None, bool]:
    """One env step's (push angle in degrees or None, whether another object was pushed), from
    the on-table object centres {name: (2,) metres} before and after it. An object that fell
    during the step is missing from `after` and counts as not moved."""
    angle = None
    p0, p1 = before.get(task.block), after.get(task.block)
    if p0 is not None and p1 is not None and np.hypot(*(p1 - p0)) >= MIN_MOVE_M:
        angle = _angle_deg(p1 - p0, goal_point(task, before) - p0)
    other = any(n != task.block and n in after and np.hypot(*(after[n] - p)) >= MIN_MOVE_M
                for n, p in before.items())
    return angle, other


def aim(start: dict[str, np.ndarray], block: str, end: np.ndarray | None) -> tuple[str | None, float | None]:
    """(the object the named block's move points at, the angle in degrees) from the reset object
    centres {name: (2,) metres} and the block's last on-board centre (2,) metres: of the other
    objects, the one whose direction from the block's start is closest in angle to the move.
    (None, None) when the block moved less than AIM_MIN_M, or was not on the board at reset."""
    b = start.get(block)
    if b is None or end is None or np.hypot(*(end - b)) < AIM_MIN_M:
        return None, None
    angles = [(a, n) for n, p in start.items() if n != block and (a := _angle_deg(end - b, p - b)) is not None]
    if not angles:
        return None, None
    a, n = min(angles)
    return n, a


def aimed_elsewhere(aimed_at: str | None, aimed_angle: float | None, target: str | None) -> bool:
    """The move points, within AIM_DEG, at an object that is not the task's target."""
    return aimed_at is not None and aimed_at != target and aimed_angle <= AIM_DEG


def aim_chance(start: dict[str, np.ndarray], block: str, target: str | None) -> float | None:
    """The fraction of directions (on a 0.1 degree grid) whose most nearly aimed-at object, as
    `aim` picks it from the reset centres {name: (2,) metres}, is not `target` and lies within
    AIM_DEG: what "pushed at another object" would be for a move in a random direction."""
    b = start.get(block)
    if b is None:
        return None
    others = [(n, p - b) for n, p in start.items() if n != block and np.hypot(*(p - b)) > 0]
    if not others:
        return 0.0
    bearing = np.array([math.atan2(v[1], v[0]) for _, v in others])
    diff = np.abs((_AIM_RAYS[:, None] - bearing[None, :] + np.pi) % (2 * np.pi) - np.pi)
    nearest = diff.argmin(axis=1)
    names = [n for n, _ in others]
    hit = [aimed_elsewhere(names[k], math.degrees(d), target)
           for k, d in zip(nearest, diff[np.arange(len(_AIM_RAYS)), nearest], strict=True)]
    return float(np.mean(hit))


class PushTracker:
    """Accumulates one episode's pushes: `step(before, after)` per env step, then `record()`."""

    def __init__(self, task: Task):
        self.task = task
        self.angles: list[float] = []
        self.other = 0
        self.lost = False
        self.last: np.ndarray | None = None
        self.reversals = 0
        self.pairs = 0
        self.start: dict[str, np.ndarray] | None = None  # the centres before the first step
        self.end: np.ndarray | None = None  # the named block's last centre on the board
        self.first: np.ndarray | None = None  # its centre when first AIM_MIN_M from its start
        self.first_step: int | None = None
        self.steps = 0
        self.goal_start: float | None = None
        self.closest: float | None = None
        self.closest_step: int | None = None
        self.oracle_steps = [0] * len(PHASES)
        self.oracle_l1 = [0.0] * len(PHASES)
        self.oracle_off = [0] * len(PHASES)
        self.labelled = False

    def step(self, before: dict[str, np.ndarray], after: dict[str, np.ndarray],
             action: np.ndarray | None = None) -> None:
        """One env step: object centres {name: (2,) metres} before and after it, and the
        executed action (2,) metres (None: reversals are not counted)."""
        if action is not None:
            action = np.asarray(action, np.float64)
            if self.last is not None:
                self.pairs += 1
                self.reversals += float(action @ self.last) < 0
            self.last = action
        block = self.task.block
        if self.start is None:
            self.start = {n: np.array(p, np.float64) for n, p in before.items()}
            if block in before:
                self.goal_start = float(np.hypot(*(before[block] - goal_point(self.task, before))))
        self.steps += 1
        if block in after:
            self.end = np.array(after[block], np.float64)
            d = float(np.hypot(*(self.end - goal_point(self.task, after))))
            if self.closest is None or d < self.closest:
                self.closest, self.closest_step = d, self.steps
            b0 = self.start.get(block)
            if self.first is None and b0 is not None and np.hypot(*(self.end - b0)) >= AIM_MIN_M:
                self.first, self.first_step = self.end, self.steps
        angle, other = step_push(self.task, before, after)
        if angle is not None:
            self.angles.append(angle)
        self.other += other
        self.lost |= any(n and n in before and n not in after for n in (self.task.block, self.task.target))

    def label(self, action_bins: np.ndarray, label_bins: np.ndarray) -> None:
        """The oracle's label (2,) bins at the state the next `step` starts from, and the action
        (2,) bins executed there: call it before that step."""
        a, b = np.asarray(action_bins, np.float64), np.asarray(label_bins, np.float64)
        k = bisect.bisect_right(PHASES, self.steps) - 1
        self.labelled = True
        self.oracle_steps[k] += 1
        self.oracle_l1[k] += float(np.abs(a - b).mean())
        self.oracle_off[k] += float(a @ b) < 0

    def record(self) -> dict:
        median = float(np.median(self.angles)) if self.angles else None
        start = self.start or {}
        target = self.task.target
        aimed_at, aimed_angle = aim(start, self.task.block, self.end)
        first_at, first_angle = aim(start, self.task.block, self.first)
        return {"pushes": len(self.angles), "push_angle": median, "other_pushes": self.other, "lost": self.lost,
                "reversals": self.reversals, "action_pairs": self.pairs, "aimed_at": aimed_at,
                "aimed_angle": aimed_angle, "aimed_elsewhere": aimed_elsewhere(aimed_at, aimed_angle, target),
                "aim_chance": aim_chance(start, self.task.block, target),
                "first_aimed_at": first_at, "first_aimed_angle": first_angle,
                "first_aimed_elsewhere": aimed_elsewhere(first_at, first_angle, target),
                "first_aim_step": self.first_step, "goal_start_m": self.goal_start, "closest_m": self.closest,
                "closest_step": self.closest_step,
                "oracle_steps": self.oracle_steps if self.labelled else None,
                "oracle_l1": self.oracle_l1 if self.labelled else None,
                "oracle_off": self.oracle_off if self.labelled else None}


def failure_mode(episode: dict) -> str:
    """"success", one of MODES, or "unrecorded" for an episode record (a results.json episode)."""
    if episode["success"]:
        return "success"
    if "pushes" not in episode:
        return "unrecorded"
    if episode["pushes"] == 0:
        return "never_pushed"
    return "wrong_way" if episode["push_angle"] > WRONG_WAY_DEG else "right_way"


def _lost(episode: dict) -> bool:
    """The named or reference object fell off (older records: any object fell)."""
    return not episode["success"] and bool(episode.get("lost", episode.get("fallen")))


def _median_angle(episodes: list[dict]) -> float | None:
    a = [e["push_angle"] for e in episodes if e.get("push_angle") is not None]
    return float(np.median(a)) if a else None


def _reversal_rate(episodes: list[dict]) -> float | None:
    pairs = sum(e.get("action_pairs", 0) for e in episodes)
    return sum(e.get("reversals", 0) for e in episodes) / pairs if pairs else None


def _halfway(episode: dict) -> bool:
    """The named block came at least halfway from its reset distance to its goal point."""
    c, g = episode.get("closest_m"), episode.get("goal_start_m")
    return c is not None and g is not None and c <= g / 2


def _pool_oracle(episodes: list[dict]) -> dict | None:
    """--oracle-labels fields summed over episodes, per phase: {"episodes", "steps", "l1" (mean
    bins per axis, None for an empty phase), "off" (share of steps)}; None when none carry them."""
    eps = [e for e in episodes if e.get("oracle_steps") is not None]
    if not eps:
        return None
    steps = [sum(e["oracle_steps"][k] for e in eps) for k in range(len(PHASES))]
    l1 = [sum(e["oracle_l1"][k] for e in eps) for k in range(len(PHASES))]
    off = [sum(e["oracle_off"][k] for e in eps) for k in range(len(PHASES))]
    return {"episodes": len(eps), "steps": steps, "l1": [a / n if n else None for a, n in zip(l1, steps, strict=True)],
            "off": [a / n if n else None for a, n in zip(off, steps, strict=True)]}


def failure_summary(episodes: list[dict], families: Iterable[str]) -> dict:
    """Per family and "all": episodes, failures, the count of each mode (and "unrecorded"),
    failures that lost the named or the reference object ("fell"), the median push angle of
    successful and of failed episodes (degrees; None without pushes), their action reversal
    rates (reversals / action pairs; None without pairs, as in records made before them), the
    failures that pushed the named block at another object ("aimed_elsewhere"), the count random
    directions would give over the failures whose block moved at least AIM_MIN_M
    ("aimed_elsewhere_chance", a float), and how many failures carry the aim fields
    ("aim_recorded"; older records do not). From the first AIM_MIN_M of the named block's move:
    the failures aimed elsewhere whose first move already pointed at the same object
    ("aimed_elsewhere_from_first"), the failures and the successes whose first move pointed at
    another object ("first_aimed_elsewhere_failure", "..._success": a success that recovered),
    and how many episodes carry those fields ("first_aim_recorded"). The failures whose named
    block came halfway to its goal point ("halfway"; "closest_recorded": how many carry the field).
    With --oracle-labels, per outcome ("success", "failure"), the agreement with the oracle's
    labels per phase (_pool_oracle; None without them)."""
    fams = list(families)
    groups = [(f, [e for e in episodes if e["family"] == f]) for f in fams]
    groups.append(("all", [e for e in episodes if e["family"] in fams]))
    out = {}
    for name, eps in groups:
        fails = [e for e in eps if not e["success"]]
        modes = [failure_mode(e) for e in fails]
        out[name] = {"episodes": len(eps), "failures": len(fails),
                     **{m: modes.count(m) for m in (*MODES, "unrecorded")},
                     "fell": sum(_lost(e) for e in fails),
                     "aimed_elsewhere": sum(bool(e.get("aimed_elsewhere")) for e in fails),
                     "aimed_elsewhere_chance": sum(e["aim_chance"] for e in fails
                                                   if e.get("aimed_at") is not None and e.get("aim_chance") is not None),
                     "aim_recorded": sum("aimed_at" in e for e in fails),
                     "aimed_elsewhere_from_first": sum(bool(e.get("aimed_elsewhere") and e.get("first_aimed_elsewhere"))
                                                       and e["first_aimed_at"] == e["aimed_at"] for e in fails),
                     "first_aimed_elsewhere_failure": sum(bool(e.get("first_aimed_elsewhere")) for e in fails),
                     "first_aimed_elsewhere_success": sum(bool(e.get("first_aimed_elsewhere")) for e in eps
                                                          if e["success"]),
                     "first_aim_recorded": sum("first_aimed_at" in e for e in eps),
                     "halfway": sum(_halfway(e) for e in fails),
                     "closest_recorded": sum("closest_m" in e for e in fails),
                     "oracle": {k: _pool_oracle([e for e in eps if e["success"] == (k == "success")])
                                for k in ("success", "failure")},
                     "push_angle_success": _median_angle([e for e in eps if e["success"]]),
                     "push_angle_failure": _median_angle(fails),
                     "reversals_success": _reversal_rate([e for e in eps if e["success"]]),
                     "reversals_failure": _reversal_rate(fails)}
    return out


def markdown_failures(summary: dict) -> str:
    """family | failures | never pushed | pushed the wrong way | pushed the right way | fell |
    pushed at another object (and by chance) | median push angle (successes, failures) | action
    reversals (successes, failures)."""
    def pct(k: int, n: int) -> str:
        return f"{k} ({100 * k / n:.0f}%)" if n else "0"

    def deg(x) -> str:
        return "n/a" if x is None else f"{x:.0f}°"

    def rate(x) -> str:
        return "n/a" if x is None else f"{100 * x:.1f}%"

    def aimed(v: dict) -> str:
        if not v.get("aim_recorded"):
            return "n/a"
        cell = f"{pct(v['aimed_elsewhere'], v['failures'])} / {v['aimed_elsewhere_chance']:.1f}"
        return cell + (f" / {v['aimed_elsewhere_from_first']}" if v.get("first_aim_recorded") else "")

    def half(v: dict) -> str:
        return pct(v["halfway"], v["failures"]) if v.get("closest_recorded") else "n/a"

    rows = ["| family | failures | never pushed the named block | pushed it the wrong way "
            f"(> {WRONG_WAY_DEG:.0f}°) | pushed it the right way | the named or reference object fell off | "
            f"pushed it at another object (within {AIM_DEG:.0f}°): observed / random directions / "
            f"of the observed, at it from the first {100 * AIM_MIN_M:.0f} cm | "
            "median push angle: successes / failures | consecutive actions reversed: successes / failures | "
            "came halfway to the goal first |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for name, v in summary.items():
        n = v["failures"]
        rows.append(f"| {'**all**' if name == 'all' else name} | {n} of {v['episodes']} | {pct(v['never_pushed'], n)} "
                    f"| {pct(v['wrong_way'], n)} | {pct(v['right_way'], n)} | {pct(v['fell'], n)} "
                    f"| {aimed(v)} "
                    f"| {deg(v['push_angle_success'])} / {deg(v['push_angle_failure'])} "
                    f"| {rate(v.get('reversals_success'))} / {rate(v.get('reversals_failure'))} | {half(v)} |")
    if any(v["unrecorded"] for v in summary.values()):
        rows.append("\n(some episodes were recorded before push tracking: they count as failures "
                    "but in no mode)")
    return "\n".join(rows)


def markdown_oracle(summary: dict) -> str:
    """How far the executed actions were from the oracle's labels at the policy's own states,
    per family and outcome and per phase of the episode: "L1 / off" (mean bins per axis / share
    of steps more than 90 degrees off) with the steps labelled; "" without --oracle-labels."""
    if not any(v["oracle"][k] for v in summary.values() for k in ("success", "failure")):
        return ""
    ends = [*PHASES[1:], None]
    head = " | ".join(f"steps {a}-{b - 1}" if b else f"steps {a}+" for a, b in zip(PHASES, ends, strict=True))
    rows = [f"| family | episodes | {head} |", "|---|---|" + "---|" * len(PHASES)]
    for name, v in summary.items():
        for k in ("success", "failure"):
            o = v["oracle"][k]
            if not o:
                continue
            cells = [f"{l1:.2f} / {100 * off:.0f}% ({n})" if n else "-"
                     for l1, off, n in zip(o["l1"], o["off"], o["steps"], strict=True)]
            label = "**all**" if name == "all" else name
            rows.append(f"| {label} | {o['episodes']} {'successes' if k == 'success' else 'failures'} | "
                        + " | ".join(cells) + " |")
    return "\n".join(rows)


APPROACH_BINS = (0.0, 45.0, 90.0, 135.0, 180.0)  # degrees


def approach_angle(task: Task, effector: np.ndarray, positions: dict[str, np.ndarray]) -> float | None:
    """Degrees between (named block - arm) and (goal - block), from the arm (2,) and the object
    centres {name: (2,)} in metres: 0 when the arm starts behind the block on its push line,
    180 when it starts on the far side, on the ray from the block toward its goal. None when
    the block is off the board, or exactly on the arm or on the goal."""
    b = positions.get(task.block)
    if b is None:
        return None
    return _angle_deg(b - np.asarray(effector, np.float64), goal_point(task, positions) - b)


def episode_approach_angles(results: dict) -> list[float | None]:
    """The approach angle of every episode of a results.json (eval.run), in its order, from the
    scenes rebuilt by env_seed; ValueError when a record lacks a field or a rebuilt scene is
    not the one evaluated."""
    from eval.rollout import make_env, split_config, state_sha  # eval.rollout imports this module
    from langtable.tasks import positions

    try:
        env_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in results["env"].items() if k != "task"}
        cfg = split_config(results["split"], **env_kw)
        eps = [(e["family"], e["env_seed"], e["scene_sha"], e["episode"], e["seed"]) for e in results["episodes"]]
    except KeyError as e:
        raise ValueError(f"results.json lacks the field {e} (written by an older langtable eval?)") from None
    envs, out = {}, []
    try:
        for f, seed, sha, episode, rep in eps:
            if f not in envs:
                envs[f] = make_env(f, cfg)
            envs[f].reset(seed=seed)
            st = envs[f].unwrapped.get_state()
            if state_sha(st) != sha:
                raise ValueError(f"{f} episode {episode} (seed {rep}): the rebuilt scene "
                                 f"{state_sha(st)} is not the evaluated {sha} (another version?)")
            out.append(approach_angle(envs[f].unwrapped.task, np.array(st["effector"]), positions(st)))
    finally:
        for env in envs.values():
            env.close()
    return out


def approach_table(episodes: list[dict], angles: list[float | None], families: Iterable[str]) -> str:
    """Markdown: success % (episodes) per family and "all" (the listed families), per
    APPROACH_BINS range [lo, hi) (the last one includes 180); episodes without an angle are
    counted in a footnote."""
    fams = list(families)
    bins = list(zip(APPROACH_BINS[:-1], APPROACH_BINS[1:], strict=True))
    head = " | ".join(f"{lo:.0f}-{hi:.0f}°" for lo, hi in bins)
    rows = [f"| family | {head} |", "|---|" + "---|" * len(bins)]
    for fam in [*fams, "all"]:
        cells = []
        for lo, hi in bins:
            ok = [e["success"] for e, a in zip(episodes, angles, strict=True)
                  if a is not None and (e["family"] == fam or fam == "all" and e["family"] in fams)
                  and lo <= a and (a < hi or hi == APPROACH_BINS[-1])]
            cells.append(f"{100 * np.mean(ok):.0f}% ({len(ok)})" if ok else "-")
        rows.append(f"| {'**all**' if fam == 'all' else fam} | " + " | ".join(cells) + " |")
    missing = sum(a is None for e, a in zip(episodes, angles, strict=True) if e["family"] in fams)
    if missing:
        rows.append(f"\n({missing} episodes without an angle: the block on the arm or on its goal)")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m eval.failures",
                                 description="success against where the arm starts (the approach angle)")
    ap.add_argument("evals", nargs="+", help="langtable eval --out folders")
    args = ap.parse_args(argv)
    for d in args.evals:
        path = Path(d) / "results.json"
        try:
            res = json.loads(path.read_text())
            angles = episode_approach_angles(res)
            title = f"**{res['policy']['spec']}**, split `{res['split']}`"
            table = approach_table(res["episodes"], angles, res["families"])
        except (OSError, ValueError, KeyError) as e:
            print(f"eval.failures: {path}: {e}", file=sys.stderr)
            return 1
        print(f"{title}: success % (episodes) by the approach angle at reset, bins [lo, hi) "
              "(0° = arm behind the block, 180° = on the goal side of it)\n")
        print(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
