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

and each failed episode falls in one of three modes:

    never_pushed  the named block never moved: the policy did not find it, or pushed others
    wrong_way     its median push angle exceeds WRONG_WAY_DEG: found, pushed the wrong way
    right_way     pushed roughly toward the goal, and still failed (overshot, stalled, fell)

How many failures lost the named or the reference object is reported beside the modes (for
records written before these fields existed, any fallen object counts). Such records have mode
"unrecorded".
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from langtable.tasks import Task, goal_point

MIN_MOVE_M = 0.01  # an object moved this far in one step was pushed, not jostled
WRONG_WAY_DEG = 60.0
MODES = ("never_pushed", "wrong_way", "right_way")


def step_push(task: Task, before: dict[str, np.ndarray], after: dict[str, np.ndarray]) -> tuple[float | None, bool]:
    """One env step's (push angle in degrees or None, whether another object was pushed), from
    the on-table object centres {name: (2,) metres} before and after it. An object that fell
    during the step is missing from `after` and counts as not moved."""
    angle = None
    p0, p1 = before.get(task.block), after.get(task.block)
    if p0 is not None and p1 is not None:
        d = p1 - p0
        g = goal_point(task, before) - p0
        if np.hypot(*d) >= MIN_MOVE_M and np.hypot(*g) > 0:
            cos = float(d @ g / (np.hypot(*d) * np.hypot(*g)))
            angle = math.degrees(math.acos(min(1.0, max(-1.0, cos))))
    other = any(n != task.block and n in after and np.hypot(*(after[n] - p)) >= MIN_MOVE_M
                for n, p in before.items())
    return angle, other


class PushTracker:
    """Accumulates one episode's pushes: `step(before, after)` per env step, then `record()`."""

    def __init__(self, task: Task):
        self.task = task
        self.angles: list[float] = []
        self.other = 0
        self.lost = False

    def step(self, before: dict[str, np.ndarray], after: dict[str, np.ndarray]) -> None:
        angle, other = step_push(self.task, before, after)
        if angle is not None:
            self.angles.append(angle)
        self.other += other
        self.lost |= any(n and n in before and n not in after for n in (self.task.block, self.task.target))

    def record(self) -> dict:
        median = float(np.median(self.angles)) if self.angles else None
        return {"pushes": len(self.angles), "push_angle": median, "other_pushes": self.other, "lost": self.lost}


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


def failure_summary(episodes: list[dict], families: Iterable[str]) -> dict:
    """Per family and "all": episodes, failures, the count of each mode (and "unrecorded"),
    failures that lost the named or the reference object ("fell"), and the median push angle of
    successful and of failed episodes (degrees; None without pushes)."""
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
                     "push_angle_success": _median_angle([e for e in eps if e["success"]]),
                     "push_angle_failure": _median_angle(fails)}
    return out


def markdown_failures(summary: dict) -> str:
    """family | failures | never pushed | pushed the wrong way | pushed the right way | fell |
    median push angle (successes, failures)."""
    def pct(k: int, n: int) -> str:
        return f"{k} ({100 * k / n:.0f}%)" if n else "0"

    def deg(x) -> str:
        return "n/a" if x is None else f"{x:.0f}°"

    rows = ["| family | failures | never pushed the named block | pushed it the wrong way "
            f"(> {WRONG_WAY_DEG:.0f}°) | pushed it the right way | the named or reference object fell off | "
            "median push angle: successes / failures |",
            "|---|---|---|---|---|---|---|"]
    for name, v in summary.items():
        n = v["failures"]
        rows.append(f"| {'**all**' if name == 'all' else name} | {n} of {v['episodes']} | {pct(v['never_pushed'], n)} "
                    f"| {pct(v['wrong_way'], n)} | {pct(v['right_way'], n)} | {pct(v['fell'], n)} "
                    f"| {deg(v['push_angle_success'])} / {deg(v['push_angle_failure'])} |")
    if any(v["unrecorded"] for v in summary.values()):
        rows.append("\n(some episodes were recorded before push tracking: they count as failures "
                    "but in no mode)")
    return "\n".join(rows)
