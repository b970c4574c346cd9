"""A stand-in for data.loader.CotrainLoader in model tests: the same batch format, a tiny pool.

The pool is 11 examples (every task) with random frames, repeated in a fixed shuffled order, so
a few training steps can fit it; .state()/.restore() count batches, as the real loader's do.
"""

from __future__ import annotations

import jax
import numpy as np

from data import prompts
from langtable import codec
from model.vla import VLAConfig, param_shapes

INSTR = ("push the red moon to the blue cube", "move the green star to the top left corner")


def examples(chunk: int = 1, effector: bool = False, h: int = 96, w: int = 128, plan: str = ""):
    rng = np.random.default_rng(0)
    eff = np.array([0.3, 0.1]) if effector else None
    acts = [codec.format_bins(rng.integers(-10, 11, size=(chunk, 2))) for _ in range(3)]
    if plan:  # any "bR bC gR gC" of the plan's integers
        vals = np.array(prompts.plan_values(plan))
        acts = [" ".join(map(str, rng.choice(vals, 4))) + f" {a}" for a in acts]
    rows = [
        ("action", prompts.action_prompt(INSTR[0], eff), acts[0]),
        ("action", prompts.action_prompt(INSTR[1], eff), acts[1]),
        ("action", prompts.action_prompt(INSTR[0], eff), acts[2]),
        ("instruction", prompts.instruction_prompt(), INSTR[1]),
        ("position", prompts.position_prompt(), prompts.position_answer(np.array([0.4, -0.1]))),
        ("timesteps", prompts.timesteps_prompt(), "7"),
        ("success", prompts.success_prompt(INSTR[0]), prompts.YES),
        ("success", prompts.success_prompt(INSTR[1]), prompts.NO),
        ("locate", prompts.locate_prompt("red moon"), prompts.position_answer(np.array([0.3, 0.2]))),
        ("relative", prompts.relative_prompt("blue cube"),
         prompts.relative_answer(np.array([0.3, 0.2]), np.array([0.4, -0.1]))),
        ("goal", prompts.goal_prompt(INSTR[0]), prompts.position_answer(np.array([0.35, 0.25]))),
    ]
    if chunk == 1:  # the loader poses counterfactual tasks only for single actions
        rows.append(("counterfactual", prompts.action_prompt(INSTR[1], eff), acts[0]))
    frames = rng.integers(0, 256, size=(len(rows), 2, h, w, 3), dtype=np.uint8)
    return rows, frames


class FakeLoader:
    def __init__(self, batch_size: int = 8, seed: int = 0, chunk: int = 1, effector: bool = False,
                 plan: str = ""):
        self.rows, self.frames = examples(chunk, effector, plan=plan)
        self.batch_size, self.seed, self.n = batch_size, seed, 0

    def state(self) -> dict:
        return {"n": self.n, "seed": self.seed}

    def restore(self, state: dict) -> None:
        self.n = int(state["n"])

    def __iter__(self):
        while True:
            rng = np.random.default_rng([self.seed, self.n])
            idx = rng.integers(0, len(self.rows), size=self.batch_size)
            self.n += 1
            yield {"frames": self.frames[idx], "prompt": [self.rows[i][1] for i in idx],
                   "target": [self.rows[i][2] for i in idx], "task": [self.rows[i][0] for i in idx]}


def noisy_params(cfg: VLAConfig, seed: int = 0):
    """Random parameters far from init (std 0.5): logits are varied, so greedy has real choices,
    and biases and LayerNorm scales are not their zero / one init."""
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: (0.5 * rng.standard_normal(s.shape)).astype(np.float32),
                                  param_shapes(cfg))
