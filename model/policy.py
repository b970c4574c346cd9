"""The learned policy: a checkpoint behind the Policy protocol of docs/INTERFACES.md.

    policy = load_policy("runs/NAME")         # a run folder (latest step) or an export folder
    policy.reset(n)                           # n parallel envs
    actions = policy(obs, states=None)        # (n, 2) float64 metres

Each call takes the batched env observation (rgb (n, H, W, 3) uint8, effector (n, 2) m,
instruction list[str]), pairs each env's current frame with the frame it saw on the previous
call (the first call of an episode uses the current frame twice, so the two-frame input is
defined from step 0), prompts with data.prompts.action_prompt, decodes under the action
grammar (each integer by argmax, or by the median of its distribution: `pick`), drops a plan (cfg.plan: the model's own "bR bC gR gC") and converts "X Y" to metres with langtable.codec.decode. With chunks (cfg.chunk = k)
the policy executes the first cfg.execute actions of each decoded chunk before asking again.
Vector envs that autoreset one member: call `policy.reset_env(i)` for it.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import numpy as np

from data import prompts
from langtable import codec
from langtable.env import positions
from langtable.tasks import Task
from model import checkpoint as ckpt_lib
from model.decode import Decoder
from model.tokenizer import Tokenizer
from model.vla import VLAConfig

PROMPT_LEN = 40  # fixed prompt padding: one compiled decoder for every instruction
# Where the shipped policy lives (an export folder, model.checkpoint.export); issue 6 fills it.
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "default"


class PolicyOptionError(ValueError):
    """An option that this checkpoint cannot take (an execute longer than its chunk, a true plan
    for a model without plans): the checkpoint is fine, the option is not."""


class VLAPolicy:
    def __init__(self, params, cfg: VLAConfig, tok: Tokenizer, prompt_len: int = PROMPT_LEN,
                 true_plan: bool = False, pick: str = "argmax", stick: float = 0.0,
                 ensemble: tuple[str, ...] = ()):
        if true_plan and not cfg.plan:
            raise PolicyOptionError("true_plan needs a checkpoint trained with a plan (VLAConfig.plan)")
        self.cfg, self.tok = cfg, tok
        # A diagnostic: the decoder is handed the scene's true plan (from the env state) and
        # writes only the action, so success measures the action given perfect perception.
        self.true_plan = self.needs_states = bool(true_plan)
        self.pick = pick  # model.decode.PICKS: how each action integer is chosen
        # stick >= 0: the first action's integers pay stick nats per bin of distance from the
        # env's last executed decoded action (hysteresis: near-ties go the way it was going)
        if not (math.isfinite(stick) and stick >= 0):
            raise ValueError(f"stick must be finite and >= 0, got {stick}")
        self.stick = float(stick)
        # ensemble: the paths of the members after the first, and then params must be all the
        # members' stacked on a leading axis (E, ...; model.checkpoint.ensemble builds both)
        self.ensemble = tuple(str(p) for p in ensemble)
        if self.ensemble:
            lead = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree_util.tree_leaves(params)}
            if lead != {len(self.ensemble) + 1}:
                raise ValueError(f"an ensemble of {len(self.ensemble) + 1} needs params stacked on a leading axis "
                                 f"of that size (model.checkpoint.ensemble); got leading sizes {sorted(lead, key=str)}")
        self.decoder = Decoder(jax.device_put(params), cfg, tok, prompt_len=prompt_len, pick=pick,
                               ensemble=bool(self.ensemble))
        self.answer_ints = self.decoder.ints  # integers in an action answer (plan + 2k)
        self.reset(1)

    def reset(self, n: int) -> None:
        self.n = n
        self.prev: list[np.ndarray | None] = [None] * n
        self.queue: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.last_answers: list[str | None] = [None] * n  # each env's last decoded text (its plan)
        self.last_bins: list[np.ndarray | None] = [None] * n  # its last executed decoded action, bins (2,)

    def reset_env(self, i: int) -> None:
        """Forget env i's previous frame and pending actions (its episode restarted)."""
        self.prev[i], self.queue[i], self.last_answers[i], self.last_bins[i] = None, [], None, None

    def __call__(self, obs: dict, states: list[dict] | None = None) -> np.ndarray:
        rgb = np.asarray(obs["rgb"], np.uint8)
        n = rgb.shape[0]
        if n != self.n:
            raise ValueError(f"policy was reset for {self.n} envs but got {n} observations")
        if rgb.shape[1:3] != tuple(self.cfg.image_size):
            raise ValueError(f"observation rgb {rgb.shape[1:3]} differs from the model's "
                             f"image_size {self.cfg.image_size}")
        instr = list(obs["instruction"])
        eff = np.asarray(obs["effector"], np.float64)
        need = [i for i in range(n) if not self.queue[i]]
        if need:
            frames = np.stack([np.stack([rgb[i] if self.prev[i] is None else self.prev[i], rgb[i]])
                               for i in range(n)])
            texts = [prompts.action_prompt(instr[i], eff[i] if self.cfg.effector_in_prompt else None)
                     for i in range(n)]
            forced = None
            if self.true_plan:
                if states is None:
                    raise ValueError("true_plan needs the scene states (states=None given)")
                forced = [prompts.true_plan(Task.from_dict(s["task"]), positions(s), s["effector"], self.cfg.plan)
                          if s is not None else None for s in states]
            # Decode every env (one compiled batch shape); keep the answers of those that asked.
            bias = self._stick_bias(n)
            answers = (self.decoder(frames, texts, forced) if bias is None
                       else self.decoder(frames, texts, forced, bias))
            for i in need:
                self.last_answers[i] = answers[i]
                bins = codec.parse(prompts.action_part(answers[i], self.cfg.plan), self.cfg.chunk).reshape(-1, 2)
                self.last_bins[i] = bins[self.cfg.execute - 1]  # the last one it will execute
                self.queue[i] = list(codec.from_bins(bins[: self.cfg.execute]))
        if self.cfg.history:  # without history the previous frame is never shown: keep none
            for i in range(n):
                self.prev[i] = rgb[i].copy()
        return np.stack([self.queue[i].pop(0) for i in range(n)]).astype(np.float64)

    def _stick_bias(self, n: int) -> np.ndarray | None:
        """(n, answer integers, V) logit bias of `stick` on the first action's two integers (after
        a plan), or None when off or nothing to stick to."""
        if not self.stick or all(b is None for b in self.last_bins):
            return None
        first = prompts.PLAN_INTS if self.cfg.plan else 0  # the first action's X follows the plan
        bias = np.zeros((n, self.answer_ints, len(self.tok)), np.float32)
        values = np.asarray(codec.VALUES, np.float32)
        for i, b in enumerate(self.last_bins):
            if b is not None:
                for axis in range(2):
                    bias[i, first + axis, self.tok.action_ids] = -self.stick * np.abs(values - b[axis])
        return bias


def load_policy(path: str | Path, step: int | None = None, execute: int | None = None,
                true_plan: bool = False, pick: str = "argmax", stick: float = 0.0,
                ensemble: list[str | Path] | tuple = ()) -> VLAPolicy:
    """A run or export folder -> VLAPolicy; raises CheckpointError naming the path and problem
    (ValueError for a bad option).
    execute: actions of each decoded chunk to run before asking again (default: the
    checkpoint's; at most its chunk). true_plan: force the scene's true plan (a diagnostic).
    pick: "argmax" or "median", how each action integer is decoded (model.decode). stick: the
    hysteresis bias, nats per bin away from the env's previous action (VLAPolicy). ensemble:
    more runs or exports (same config and tokenizer, each at its latest step; not with step):
    each action is decoded from the mean of all the members' distributions."""
    if ensemble and step is not None:
        raise ValueError("an ensemble loads each member at its latest step: give no step")
    params, cfg, tok = (ckpt_lib.ensemble([path, *ensemble]) if ensemble else ckpt_lib.load(path, step))
    if execute is not None:
        try:
            cfg = cfg.replace(execute=int(execute))  # VLAConfig checks 1 <= execute <= chunk
        except ValueError as e:
            raise PolicyOptionError(str(e)) from e
    return VLAPolicy(params, cfg, tok, true_plan=true_plan, pick=pick, stick=stick, ensemble=tuple(ensemble))
