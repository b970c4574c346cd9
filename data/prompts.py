"""The five co-training tasks of RT-2's Language-Table model: their prompts and answers.

The one home of every prompt string. The loader builds training examples with these functions
and the policy builds its action prompt with `action_prompt`, so training and rollout cannot
disagree. Each example is (two frames, prompt, target):

| task        | frames                         | prompt                                                        | target            |
|-------------|--------------------------------|---------------------------------------------------------------|-------------------|
| action      | previous, current              | `Q: what action should the robot take to <instr>? A:`          | `X Y` (a chunk; a plan first) |
| instruction | first, last of an episode      | `Q: what instruction is the robot following? A:`              | `<instr>`         |
| position    | previous, current              | `Q: where is the arm? A:`                                     | `R C` (grid cell) |
| timesteps   | earlier, later (same episode)  | `Q: how many steps are between the frames? A:`                | `N`               |
| success     | first, later                   | `Q: did the robot <instr>? A:`                                | `yes` / `no`      |
| locate      | previous, current              | `Q: where is the <object>? A:`                                | `R C` (grid cell) |
| relative    | previous, current              | `Q: where is the <object> from the arm? A:`                   | `dR dC`           |
| goal        | previous, current              | `Q: where should the robot take the block to <instr>? A:`     | `R C` (grid cell) |
| counterfactual | previous, current           | the action prompt, for another task posed on the frame        | `X Y` (the oracle's) |

The first five are RT-2's Language-Table co-training tasks. `locate` is ours and off by default
(weight 0): a referring-expression question, the kind of grounding data RT-2 gets from web VQA,
asked of a uniformly chosen on-table object with its full name ("red moon"), answered on the same
grid as the arm. `relative` (ours, off by default) asks the same of the object's offset from
the arm, in REL_UNIT steps clipped to [-10, 10] (the action's integer tokens): the
subtraction that turns "where is the block" and "where is the arm" into an action.
`goal` (ours, off by default) asks, for an action example's frame and its full instruction,
where the named block must go: the grid cell of tasks.goal_point (the reference block's centre
for block2block, plus the offset for block2blockrelativelocation, the fixed goal otherwise).
`locate` names one object; `goal` makes the model pick the reference object out of a
two-object instruction, the binding a policy that pushes the block at the wrong block lacks
(eval/failures.py's "pushed it at another object").
`counterfactual` (ours, off by default) is an action example whose instruction is not its
episode's: a fresh task of the same family is posed on the frame's layout (tasks.sample_task)
and the oracle labels it from the stored state (Oracle.delta_for), as DAgger labels a state the
data never planned. The pixels are those of the episode, so only the words tell the model which
block to push and where: the same frame answers differently under different instructions.

With the plan option (model.vla.VLAConfig.plan), the action target starts with a chain of thought
in RT-2's plan-then-act form (its section 4.4), four integers, then the action:
`bR bC gR gC X Y`. plan="relative": the named block's offset from the arm, then the goal's
offset from the block (tasks.goal_point), as relative_answer integers; these are what a policy on
the true state acts on (model/state_bc.py). plan="absolute": the block's and the goal's grid
cells, as position_answer (the locate task's answers). The model writes them first, so that the
action is conditioned on which block and which goal it found. `action_part` keeps the action.

With the effector option, the action prompt carries the arm's grid cell as integers:
`Q: the arm is at R C. what action should the robot take to <instr>? A:`.

With the cells option (model.vla.VLAConfig.cells), the action prompt carries the arm's cell and
the cells of the objects the instruction names, in the order it names them (`named_objects`:
the block to push, then the reference object or the first one to separate it from):
`Q: arm at R C, block at R C, other at R C. what action should the robot take to <instr>? A:`.
The model acts on where things are written to be, RT-2's plan as input rather than output: the
answer stays the action alone, at the position every other checkpoint writes it. At training
time the cells are the stored state's with noise like the `locate` answers' errors (the
loader's CELL_SWAP, CELL_JITTER); at rollout they are the model's own `locate` answers
(model.policy), so perception and control stay in one network and one prompt.
Positions are written as a row and column on a POS_GRID x POS_GRID grid over the board
(row along x, column along y, 0-based; board.py's image convention).
"""

from __future__ import annotations

import re

import numpy as np

from langtable import board, codec, objects
from langtable.tasks import Task, goal_point

TASKS = ("action", "instruction", "position", "timesteps", "success", "locate", "relative", "goal",
         "counterfactual")
ACTION_TASKS = ("action", "counterfactual")  # tasks whose prompt is action_prompt and answer an action
# RT-2 weights robot data at about half of each batch; the four other RT-2 tasks share the rest.
DEFAULT_WEIGHTS = {"action": 0.5, "instruction": 0.125, "position": 0.125, "timesteps": 0.125,
                   "success": 0.125}
POS_GRID = 50  # cells per board axis for the arm-position answer: 9 mm x 12 mm cells
MAX_TIMESTEPS = 40  # the timesteps task draws gaps of 1..MAX_TIMESTEPS steps
YES, NO = "yes", "no"
REL_UNIT = 0.03  # metres per step of the relative task's offsets: +-10 steps span +-30 cm
PLAN_INTS = 4  # integers the plan option writes before the action: the block, then the goal
PLANS = ("", "relative", "absolute")  # the plan option's values; "" is off


def prompt_options(plan: str, cells: bool, effector_in_prompt: bool) -> bool:
    """Check the action prompt's options (the model config's and the loader's, which must agree)
    -> whether the prompt carries the arm's grid cell (effector_in_prompt, or cells with it)."""
    if plan not in PLANS:
        raise ValueError(f"unknown plan {plan!r}: expected one of {PLANS}")
    if cells and effector_in_prompt:
        raise ValueError("cells already writes the arm's cell: give cells or effector_in_prompt, not both")
    return bool(effector_in_prompt or cells)
CELL_WORDS = ("block", "other")  # the cells option's names for the first and second named object


def position_cell(xy: np.ndarray) -> tuple[int, int]:
    """Effector position (2,) metres -> (row, col) integers in [0, POS_GRID); ValueError on a
    NaN or infinite coordinate (which would become a huge integer in the prompt)."""
    if not np.all(np.isfinite(xy)):
        raise ValueError(f"position must be finite metres, got {np.asarray(xy).tolist()}")
    uv = np.clip(board.to_unit(xy), 0.0, 1.0 - 1e-9)
    r, c = (uv * POS_GRID).astype(np.int64)
    return int(r), int(c)


def clip_cell(rc) -> tuple[int, int]:
    """A (row, col) of integers, each clipped into [0, POS_GRID)."""
    r, c = (min(max(int(v), 0), POS_GRID - 1) for v in rc)
    return r, c


def cell_centre(rc) -> np.ndarray:
    """A position_cell (row, col) -> its centre, metres (2,); out-of-grid cells are clipped."""
    return board.from_unit((np.array(clip_cell(rc), np.float64) + 0.5) / POS_GRID)


def action_prompt(instruction: str, effector: np.ndarray | None = None,
                  cells: list[tuple[int, int]] | None = None) -> str:
    """The action task's prompt (RT-2's VQA form); `effector` (2,) metres adds the arm cell.
    cells (the cells option; needs effector): the (row, col) of each object named_objects
    finds in the instruction, at most len(CELL_WORDS), written after the arm's."""
    arm = ""
    if cells is not None:
        if effector is None:
            raise ValueError("an action prompt with object cells needs the effector position")
        if len(cells) > len(CELL_WORDS):
            raise ValueError(f"at most {len(CELL_WORDS)} object cells, got {len(cells)}")
        r, c = position_cell(effector)
        parts = [f"arm at {r} {c}"] + [f"{w} at {int(cr)} {int(cc)}" for w, (cr, cc) in zip(CELL_WORDS, cells, strict=False)]
        arm = ", ".join(parts) + ". "
    elif effector is not None:
        r, c = position_cell(effector)
        arm = f"the arm is at {r} {c}. "
    return f"Q: {arm}what action should the robot take to {instruction}? A:"


def named_objects(instruction: str, names: list[str] | tuple[str, ...]) -> list[str]:
    """The objects of a scene (`names`, every object it started with) that an instruction names,
    in the order it first names them, at most len(CELL_WORDS): the block to push comes first in
    every template. Phrases are objects.display_names's (the scene's naming rule), matched on
    whole words, longest first, so "red moon" is not also read as "moon"."""
    found = []  # (start, end, name)
    for name, phrases in objects.display_names(tuple(names)).items():
        for phrase in phrases:
            found += [(m.start(), m.end(), name) for m in re.finditer(rf"\b{re.escape(phrase)}\b", instruction)]
    out, covered = [], -1
    for start, end, name in sorted(found, key=lambda f: (f[0], -f[1])):
        if start >= covered:
            covered = end
            if name not in out:
                out.append(name)
    return out[: len(CELL_WORDS)]


def true_cells(instruction: str, names, positions: dict[str, np.ndarray], effector: np.ndarray) -> list[tuple[int, int]]:
    """The cells option's cells without noise: position_cell of each object named_objects finds
    (positions: {on-table name: (2,) metres}; one that fell stands at the arm, (2,) metres)."""
    return [position_cell(np.asarray(positions.get(n, effector), np.float64)) for n in named_objects(instruction, names)]


def parse_cell(answer: str) -> tuple[int, int] | None:
    """An answer "r c ..." -> (row, col); None when it does not start with two integers."""
    parts = answer.split()
    try:
        return int(parts[0]), int(parts[1])
    except (IndexError, ValueError):
        return None


def instruction_prompt() -> str:
    return "Q: what instruction is the robot following? A:"


def position_prompt() -> str:
    return "Q: where is the arm? A:"


def locate_prompt(phrase: str) -> str:
    return f"Q: where is the {phrase}? A:"


def relative_prompt(phrase: str) -> str:
    return f"Q: where is the {phrase} from the arm? A:"


def goal_prompt(instruction: str) -> str:
    return f"Q: where should the robot take the block to {instruction}? A:"


def goal_answer(task: Task, positions: dict[str, np.ndarray]) -> str:
    """The goal task's answer: the grid cell of tasks.goal_point for the object centres
    {name: (2,) metres} of the example's frame."""
    return position_answer(np.asarray(goal_point(task, positions), np.float64))


def relative_answer(xy: np.ndarray, effector: np.ndarray) -> str:
    """Object (2,) and arm (2,) metres -> "dR dC": the offset in REL_UNIT steps, rounded, clipped
    to the action range [-10, 10] (row along x, column along y, as position_answer)."""
    d = np.clip(np.rint((np.asarray(xy) - np.asarray(effector)) / REL_UNIT), -codec.N, codec.N)
    return f"{int(d[0])} {int(d[1])}"


def plan_answer(block: np.ndarray, goal: np.ndarray, effector: np.ndarray, plan: str = "relative") -> str:
    """The plan option's chain of thought: block (2,), goal (2,), arm (2,) metres -> "bR bC gR gC".
    relative: relative_answer(block, arm) then relative_answer(goal, block); absolute:
    position_answer(block) then position_answer(goal)."""
    if plan == "relative":
        return f"{relative_answer(block, effector)} {relative_answer(goal, block)}"
    if plan == "absolute":
        return f"{position_answer(block)} {position_answer(goal)}"
    raise ValueError(f"unknown plan {plan!r}: expected 'relative' or 'absolute'")


def true_plan(task: Task, positions: dict[str, np.ndarray], effector: np.ndarray, plan: str) -> str:
    """plan_answer of a scene: the task's named block (the arm when it fell) and its goal
    (tasks.goal_point), as the loader writes it for a stored frame."""
    block = np.asarray(positions.get(task.block, effector), np.float64)
    return plan_answer(block, np.asarray(goal_point(task, positions), np.float64), np.asarray(effector, np.float64), plan)


def plan_values(plan: str) -> tuple[int, ...]:
    """The integers a plan may contain: the action range (relative) or the grid (absolute)."""
    return tuple(codec.VALUES) if plan == "relative" else tuple(range(POS_GRID))


def action_part(answer: str, plan: str) -> str:
    """An action-task answer -> its "X Y ..." actions: drops the plan's PLAN_INTS leading integers."""
    if not plan:
        return answer
    words = answer.split(" ")  # single spaces, so that codec.parse still sees a malformed answer
    if len(words) < PLAN_INTS:
        raise ValueError(f"plan answer {answer!r} has fewer than the {PLAN_INTS} plan integers")
    return " ".join(words[PLAN_INTS:])


def position_answer(xy: np.ndarray) -> str:
    r, c = position_cell(xy)
    return f"{r} {c}"


def timesteps_prompt() -> str:
    return "Q: how many steps are between the frames? A:"


def success_prompt(instruction: str) -> str:
    return f"Q: did the robot {instruction}? A:"


def is_action_prompt(prompt: str) -> bool:
    """Whether decoding must obey the action grammar (integers -10..10 only)."""
    return "what action should the robot take to" in prompt


def answer_integers() -> tuple[int, ...]:
    """Every integer any task's answer may contain: actions, grid cells and step counts."""
    return tuple(sorted(set(codec.VALUES) | set(range(POS_GRID)) | set(range(MAX_TIMESTEPS + 1))))
