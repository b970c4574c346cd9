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
With cfg.cells the policy first asks the model's own `locate` question for each object the
instruction names (data.prompts.named_objects, over the names of the objects the scene started
with: the one thing it reads from the scene states) and writes those cells, with the arm's, into
the action prompt.
Vector envs that autoreset one member: call `policy.reset_env(i, seed)` for it (the seed of its
new episode, which `escape`'s draws follow).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from data import prompts
from langtable import checks, codec
from langtable.objects import ALL_OBJECTS
from langtable.tasks import Task, positions
from model import checkpoint as ckpt_lib
from model.decode import Decoder
from model.tokenizer import Tokenizer
from model.vla import VLAConfig

PROMPT_LEN = 40  # fixed prompt padding: one compiled decoder for every instruction
LOCATE_LEN = 16  # the same for the cells option's `locate` prompts
CELLS_PROMPT_LEN = 48  # and its action prompts, which carry three cells (up to 48 tokens on the
# seen split, 51 with unseen objects' spelled-out names: those pad to 56, one more compile)
# `escape`: the arm is back where it was (within ESCAPE_RADIUS metres of its position on one of
# the last ESCAPE_WINDOW calls). A memoryless greedy policy that returns to a state repeats
# what it did there, so it is caught in a loop (a 2-cycle A -> B -> A, or standing still).
ESCAPE_RADIUS = 0.002  # m; one codec bin is 5 mm, so a moving arm never counts as back
ESCAPE_WINDOW = 8
DEFAULT_CHECKPOINT = ckpt_lib.DEFAULT_CHECKPOINT  # the shipped policy (an export folder); "default" names it


def _scene_names(state: dict) -> list[str]:
    """Every object a scene started with, on the table or fallen: the names named_objects reads."""
    return [o["name"] for o in state["objects"]] + list(state["fallen"])


class PolicyOptionError(ValueError):
    """An option that this checkpoint cannot take (an execute longer than its chunk, a true plan
    for a model without plans): the checkpoint is fine, the option is not."""


class VLAPolicy:
    def __init__(self, params, cfg: VLAConfig, tok: Tokenizer, prompt_len: int = PROMPT_LEN,
                 true_plan: bool = False, pick: str = "argmax", stick: float = 0.0,
                 ensemble: tuple[str, ...] = (), escape: float = 0.0, seed: int = 0):
        if true_plan and not (cfg.plan or cfg.cells):
            raise PolicyOptionError("true_plan needs a checkpoint trained with a plan or with cells "
                                    "(VLAConfig.plan, VLAConfig.cells)")
        self.cfg, self.tok = cfg, tok
        self.weights = ckpt_lib.fingerprint(params)  # what an eval or a relabelling records of them
        # A diagnostic: the decoder is handed the scene's true plan (from the env state) and
        # writes only the action, so success measures the action given perfect perception.
        # With cells, the true cells are written into the prompt instead of its `locate` answers.
        self.true_plan = bool(true_plan)
        # cells: the names of the objects on the table come from the scene states (not their places)
        self.needs_states = self.true_plan or cfg.cells
        self.pick = pick  # model.decode.PICKS: how each action integer is chosen
        # stick >= 0: the first action's integers pay stick nats per bin of distance from the
        # env's last executed decoded action (hysteresis: near-ties go the way it was going)
        self.stick = checks.nonneg("stick", stick)
        # escape > 0: an env whose arm is back where it was (ESCAPE_RADIUS, ESCAPE_WINDOW) samples
        # that call's action at temperature `escape` instead of taking the argmax (Gumbel noise
        # on the logits), from a generator seeded by (seed, its episode's seed)
        escape = checks.nonneg("escape", escape)
        if escape and self.cfg.chunk != 1:
            raise PolicyOptionError("escape needs a checkpoint without action chunks (chunk = 1)")
        # the median of noisy logits is not a draw at temperature T ("joint" keeps the sequential
        # rule on the rows that escape, model.decode)
        if escape and pick not in ("argmax", "joint"):
            raise PolicyOptionError(f"escape {escape} (a checkpoint's default comes from its config.json "
                                    f"decode.escape) samples where greedy decoding loops: it needs pick='argmax' or 'joint', "
                                    f"not {pick!r}; decode with escape 0 (`--escape 0`) for that")
        if pick == "joint" and (cfg.plan or cfg.chunk != 1 or ensemble):
            raise PolicyOptionError("pick 'joint' scores one-action answers \"X Y\": it needs a checkpoint "
                                    "without a plan or action chunks, and no ensemble")
        if pick == "joint" and stick:  # stick's bias on every row would leave the rule unused
            raise PolicyOptionError("pick 'joint' and stick do not combine: give one of them")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.escape, self.seed = escape, int(seed)
        # envs x calls that sampled, over the policy's life (a diagnostic: an idle slot, whose
        # observation no longer changes, counts on every call)
        self.escapes = 0
        # ensemble: the paths of the members after the first, and then params must be all the
        # members' stacked on a leading axis (E, ...; model.checkpoint.ensemble builds both)
        self.ensemble = tuple(str(p) for p in ensemble)
        if self.ensemble:
            lead = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree_util.tree_leaves(params)}
            if lead != {len(self.ensemble) + 1}:
                raise ValueError(f"an ensemble of {len(self.ensemble) + 1} needs params stacked on a leading axis "
                                 f"of that size (model.checkpoint.ensemble); got leading sizes {sorted(lead, key=str)}")
        if cfg.cells:
            prompt_len = max(prompt_len, CELLS_PROMPT_LEN)
        self.decoder = Decoder(jax.device_put(params), cfg, tok, prompt_len=prompt_len, pick=pick,
                               ensemble=bool(self.ensemble))
        self.answer_ints = self.decoder.ints  # integers in an action answer (plan + 2k)
        # cells: the model's `locate` answers ("R C" <eos>), two questions per env per call
        self.locator = (Decoder(self.decoder.params, cfg, tok, max_new=3, prompt_len=LOCATE_LEN, ensemble=bool(self.ensemble))
                        if cfg.cells else None)
        self._named: dict[tuple[str, tuple[str, ...]], list[str]] = {}  # _named_objects' answers
        self.unparsed = 0  # cells: `locate` answers that were not two integers (the arm's cell used)
        self.reset(1)

    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        """Start n envs' episodes; seeds: their episode seeds (for `escape`'s sampling)."""
        self.n = n
        self.prev: list[np.ndarray | None] = [None] * n
        self.queue: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.last_answers: list[str | None] = [None] * n  # each env's last decoded text (its plan)
        self.last_bins: list[np.ndarray | None] = [None] * n  # its last executed decoded action, bins (2,)
        self.arm: list[list[np.ndarray]] = [[] for _ in range(n)]  # the effector (2,) m at recent calls
        self.rngs = [self._rng(i if seeds is None else seeds[i], seeded=seeds is not None) for i in range(n)]

    def reset_env(self, i: int, seed: int | None = None) -> None:
        """Forget env i's previous frame and pending actions (its episode restarted); seed: the
        new episode's (escape's draws follow it; without one they follow the slot)."""
        self.prev[i], self.queue[i], self.last_answers[i], self.last_bins[i] = None, [], None, None
        self.arm[i], self.rngs[i] = [], self._rng(i if seed is None else seed, seeded=seed is not None)

    def reset_slots(self, slots: list[int], seeds: list[int]) -> None:
        """reset_env for each slot, with its new episode's seed."""
        for i, s in zip(slots, seeds, strict=True):
            self.reset_env(i, s)

    def _rng(self, key: int, seeded: bool) -> np.random.Generator:
        """escape's generator for an episode seed, or for a slot index when the caller gave no
        seeds (offset by 2**32, past eval's 32-bit episode seeds)."""
        return np.random.default_rng([self.seed, int(key) if seeded else 2**32 + int(key)])

    def __call__(self, obs: dict, states: list[dict] | None = None) -> np.ndarray:
        rgb = np.asarray(obs["rgb"])
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            # a float frame cast to uint8 would be black ([0, 1]) or wrap (> 255), silently
            raise ValueError(f"observation rgb must be uint8 (n, H, W, 3) in 0..255, got {rgb.dtype} "
                             f"{rgb.shape}")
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
            cells = [None] * n
            if self.cfg.cells:
                cells = self._true_cells(instr, states) if self.true_plan else self._locate(frames, instr, eff, states)
            texts = [prompts.action_prompt(instr[i], eff[i] if self.cfg.arm_in_prompt else None,
                                           cells[i]) for i in range(n)]
            forced = None
            if self.true_plan and self.cfg.plan:
                if states is None:
                    raise ValueError("true_plan needs the scene states (states=None given)")
                forced = [prompts.true_plan(Task.from_dict(s["task"]), positions(s), s["effector"], self.cfg.plan)
                          if s is not None else None for s in states]
            # Decode every env (one compiled batch shape); keep the answers of those that asked.
            bias = self._escape_bias(need, eff, self._stick_bias(n))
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

    def _true_cells(self, instr: list[str], states: list[dict] | None) -> list[list[tuple[int, int]]]:
        """The cells option with true_plan: the scene's own cells of the named objects."""
        if states is None:
            raise ValueError("true_plan needs the scene states (states=None given)")
        return [prompts.true_cells(instr[i], _scene_names(s), positions(s),
                                   np.asarray(s["effector"], np.float64)) if s is not None else []
                for i, s in enumerate(states)]

    def _named_objects(self, instruction: str, state: dict) -> list[str]:
        """prompts.named_objects for an episode, once: its instruction and names are fixed (a fall
        moves a name between the state's two lists, a new key with the same answer)."""
        key = (instruction, tuple(_scene_names(state)))
        if key not in self._named:
            self._named[key] = prompts.named_objects(instruction, list(key[1]))
        return self._named[key]

    def _locate(self, frames: np.ndarray, instr: list[str], eff: np.ndarray,
                states: list[dict] | None) -> list[list[tuple[int, int]]]:
        """The cells option: frames (n, 2, H, W, 3) -> per env, the model's `locate` cell of each
        object its instruction names (an answer that is not two integers gives the arm's cell, and
        so does an object that fell off, as in training)."""
        if states is None:
            raise ValueError("a cells checkpoint needs the scene states, for the names of the objects "
                             "on the table (states=None given)")
        k = len(prompts.CELL_WORDS)
        named = [self._named_objects(instr[i], s) if s is not None else [] for i, s in enumerate(states)]
        # k questions per env, whether or not it names k objects: one compiled batch shape (the
        # spare ones repeat its last; an env that names nothing, an idle slot, asks a placeholder)
        texts = []
        for names in named:
            asked = names or ["red_moon"]
            texts += [prompts.locate_prompt(ALL_OBJECTS[asked[min(j, len(asked) - 1)]].phrase) for j in range(k)]
        answers = self.locator(np.repeat(frames, k, axis=0), texts)
        out = []
        for i, names in enumerate(named):
            arm = prompts.position_cell(eff[i])
            got = []
            for j in range(len(names)):
                if names[j] in states[i]["fallen"]:  # only a separate task's neighbour: the others end the episode
                    got.append(arm)
                    continue
                rc = prompts.parse_cell(answers[i * k + j])
                self.unparsed += rc is None
                got.append(arm if rc is None else prompts.clip_cell(rc))
            out.append(got)
        return out

    def _escape_bias(self, need: list[int], eff: np.ndarray, bias: np.ndarray | None) -> np.ndarray | None:
        """`bias` plus, for each env in `need` whose arm is back where it was, `escape` times
        Gumbel noise on every logit: the argmax of logits + T * Gumbel samples softmax(logits / T),
        and each integer is then drawn given those before it (a plan's integers too, when the
        model writes one). Records the arm positions."""
        if not self.escape:
            return bias
        back = []
        for i in need:
            seen = self.arm[i]
            if seen and np.hypot(*(np.asarray(seen) - eff[i]).T).min() < ESCAPE_RADIUS:
                back.append(i)
            self.arm[i] = (seen + [eff[i].copy()])[-ESCAPE_WINDOW:]
        if not back:
            return bias
        if bias is None:
            bias = np.zeros((self.n, self.answer_ints, len(self.tok)), np.float32)
        for i in back:
            bias[i] += self.escape * self.rngs[i].gumbel(size=bias.shape[1:]).astype(np.float32)
        self.escapes += len(back)
        return bias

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
                ensemble: list[str | Path] | tuple = (), escape: float | None = None, seed: int = 0) -> VLAPolicy:
    """A run or export folder -> VLAPolicy; raises CheckpointError naming the path and problem
    (ValueError for a bad option).
    execute: actions of each decoded chunk to run before asking again (default: the
    checkpoint's; at most its chunk). true_plan: force the scene's true plan (a diagnostic).
    pick: "argmax", "median" or "joint", how each action integer is decoded (model.decode). stick: the
    hysteresis bias, nats per bin away from the env's previous action (VLAPolicy). ensemble:
    more runs or exports (same config and tokenizer, each at its latest step; not with step):
    each action is decoded from the mean of all the members' distributions. escape: the
    loop-escape temperature (VLAPolicy; 0: greedy everywhere); None: the checkpoint's own
    (`decode_defaults`). seed: escape's sampling seed, with each episode's."""
    path = ckpt_lib.resolve(path)  # "default": the shipped policy
    ensemble = tuple(ckpt_lib.resolve(m) for m in ensemble)
    if ensemble and step is not None:
        raise ValueError("an ensemble loads each member at its latest step: give no step")
    params, cfg, tok = (ckpt_lib.ensemble([path, *ensemble]) if ensemble else ckpt_lib.load(path, step))
    if execute is not None:
        try:
            cfg = cfg.replace(execute=int(execute))  # VLAConfig checks 1 <= execute <= chunk
        except ValueError as e:
            raise PolicyOptionError(str(e)) from e
    if escape is None:
        escape = decode_defaults(path)["escape"]
    return VLAPolicy(params, cfg, tok, true_plan=true_plan, pick=pick, stick=stick, ensemble=tuple(ensemble),
                     escape=escape, seed=seed)


DECODE_DEFAULTS = {"escape": 0.0}


def decode_defaults(path: str | Path) -> dict:
    """The decoding a checkpoint is meant to run with: its config.json's "decode" section (a
    shipped policy carries the options its figures were measured with) over DECODE_DEFAULTS.
    Raises CheckpointError naming an unknown key or a bad value."""
    _, _, conf = ckpt_lib.read_run_files(Path(path))
    own = conf.get("decode", {})
    if not isinstance(own, dict) or set(own) - set(DECODE_DEFAULTS):
        raise ckpt_lib.CheckpointError(f"checkpoint {path}: config.json's \"decode\" must be an object with keys "
                                       f"from {sorted(DECODE_DEFAULTS)}, got {own!r}")
    out = {**DECODE_DEFAULTS, **own}
    try:
        esc = checks.nonneg("decode.escape", out["escape"])
    except ValueError as e:
        raise ckpt_lib.CheckpointError(f"checkpoint {path}: config.json's {e}") from None
    return {**out, "escape": esc}
