"""Batched closed-loop rollouts: many envs stepped together, the policy called on the whole batch.

An episode is named by (family, seed, episode index); its env seed is a hash of those three alone
(`env_seed`), so every policy meets the same scenes. The rollout keeps `num_envs` slots, each an
env of the slot's current family. Each step it stacks the slots' observations, calls the policy
once on the batch, and steps the slots whose episode is still running. Finished episodes are
yielded as they end. A policy with `reset_slots` (or model.policy's `reset_env(i)`) gets a new
episode in a freed slot at once (continuous batching); any other policy runs in waves of
`num_envs` episodes after `reset(n)`.
Slots with no running episode show the policy their last observation (and a None state) and
their action is dropped, so per-slot policy state never mixes two episodes.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from eval.failures import PushTracker
from eval.policies import act, batch_obs, can_reset_slots, reset_policy, reset_slots
from langtable import codec
from langtable.env import EnvConfig
from langtable.oracle import Oracle
from langtable.progress import progress_bar

SPLITS: dict[str, dict[str, Any]] = {
    "seen": {"instruction_split": "train", "odd_objects": False},
    "unseen_objects": {"instruction_split": "train", "odd_objects": True},
    "unseen_instructions": {"instruction_split": "test", "odd_objects": False},
}


def env_seed(family: str, seed: int, episode: int) -> int:
    """The env seed of episode `episode` of `family` in seed repeat `seed`: a 32-bit hash of the
    three, the same in every process and for every policy and split."""
    key = f"langtable-eval/{family}/{int(seed)}/{int(episode)}".encode()
    return int.from_bytes(hashlib.sha256(key).digest()[:4], "little")


def state_sha(state: dict) -> str:
    """A short digest of a scene state (its objects, effector and task), for comparing scenes."""
    keep = {k: state[k] for k in ("objects", "fallen", "effector", "effector_target", "task") if k in state}
    return hashlib.sha256(json.dumps(keep, sort_keys=True).encode()).hexdigest()[:16]


def split_config(split: str, **kw) -> EnvConfig:
    """The env config of an evaluation split (SPLITS), with overrides; its task is set per
    episode by make_env."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: expected one of {tuple(SPLITS)}")
    return EnvConfig(**{**SPLITS[split], **kw})


def make_env(family: str, cfg: EnvConfig):
    import gymnasium as gym

    import langtable

    return gym.make(langtable.ENV_ID, **asdict(replace(cfg, task=family)), render_mode="rgb_array",
                    disable_env_checker=True)


@dataclass(frozen=True)
class EpisodeSpec:
    family: str
    seed: int  # seed repeat index
    episode: int  # episode index within (family, seed)

    @property
    def env_seed(self) -> int:
        return env_seed(self.family, self.seed, self.episode)

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.family, self.seed, self.episode)


def episode_specs(families: list[str] | tuple[str, ...], seeds: int, episodes: int,
                  first_seed: int = 0) -> list[EpisodeSpec]:
    """Every episode of a run (seed repeats first_seed .. first_seed + seeds - 1), ordered
    seed-major then family, so a batch holds one family."""
    return [EpisodeSpec(f, s, e) for s in range(first_seed, first_seed + seeds) for f in families
            for e in range(episodes)]


@dataclass
class EpisodeResult:
    family: str
    seed: int
    episode: int
    env_seed: int
    instruction: str
    success: bool
    steps: int  # env steps taken (<= max_steps)
    fallen: list[str]
    scene_sha: str  # digest of the initial scene: equal for every policy on the same episode
    final_sha: str  # digest of the final scene
    pushes: int = 0  # steps that moved the named block >= 1 cm (eval/failures.py)
    push_angle: float | None = None  # their median angle to the goal direction, degrees
    other_pushes: int = 0  # steps that moved another object >= 1 cm
    lost: bool = False  # the named or the reference object fell off the board
    reversals: int = 0  # consecutive executed actions more than 90 degrees apart
    action_pairs: int = 0  # consecutive executed action pairs
    aimed_at: str | None = None  # the object the named block's net move points at (eval/failures.py)
    aimed_angle: float | None = None  # degrees between that move and the object's direction
    aimed_elsewhere: bool = False  # it points within failures.AIM_DEG at an object not the target
    aim_chance: float | None = None  # aimed_elsewhere's chance for a random direction, same scene
    first_aimed_at: str | None = None  # the same for the named block's first failures.AIM_MIN_M
    first_aimed_angle: float | None = None
    first_aimed_elsewhere: bool = False
    first_aim_step: int | None = None  # the env step that first took it that far (1 = the first)
    goal_start_m: float | None = None  # the named block's distance from its goal point at reset, metres
    closest_m: float | None = None  # its least distance from it after a step, metres
    closest_step: int | None = None  # that step
    oracle_steps: list[int] | None = None  # --oracle-labels: steps labelled per failures.PHASES phase
    oracle_l1: list[float] | None = None  # their summed |action - oracle label|, bins per axis
    oracle_off: list[int] | None = None  # those pointing more than 90 degrees from the label

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RolloutStats:
    env_steps: int = 0
    episodes: int = 0
    policy_calls: int = 0
    policy_s: float = 0.0  # seconds inside policy calls
    first_call_s: float = 0.0  # the first policy call (a model compiles there)
    wall_s: float = 0.0  # seconds in the rollout loop, envs and policy together

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.wall_s if self.wall_s > 0 else 0.0

    @property
    def warm_steps_per_s(self) -> float:
        """Throughput without the first policy call (JIT compilation)."""
        warm = self.wall_s - self.first_call_s
        return self.env_steps / warm if warm > 0 else 0.0

    def to_dict(self) -> dict:
        return {**asdict(self), "steps_per_s": self.steps_per_s, "warm_steps_per_s": self.warm_steps_per_s}


class EpisodeRecorder:
    """Receives one episode's frames for a video: `step` for each frame with the action taken
    from it, `finish` for the last frame with the result. Implemented in eval/video.py."""

    def step(self, frame: np.ndarray, action_text: str, t: int) -> None: ...

    def finish(self, frame: np.ndarray, result: EpisodeResult) -> None: ...

    def abort(self) -> None:
        """The episode will not finish (the run stopped): drop what was recorded."""


@dataclass
class _Slot:
    env: Any = None
    spec: EpisodeSpec | None = None  # None: no running episode
    obs: dict | None = None  # last observation
    steps: int = 0
    instruction: str = ""
    scene: str = ""
    recorder: EpisodeRecorder | None = None
    frame: np.ndarray | None = None  # pending frame of the recorder
    pushes: PushTracker | None = None
    positions: dict | None = None  # object centres after the last step (the next step's "before")
    envs: dict[str, Any] = field(default_factory=dict)  # family -> this slot's env


class BatchRollout:
    """Runs episodes through `num_envs` env slots with one policy call per step for the batch.

    `recorder(spec, instruction)` returns an EpisodeRecorder for the episodes to film, else None.
    `oracle_labels`: the oracle labels every state the policy meets, and each episode's record
    says how far the executed actions were from those labels (eval/failures.py).
    `stats` holds the throughput of the last `run`.
    """

    def __init__(self, policy: Any, env_cfg: EnvConfig, num_envs: int = 8,
                 recorder: Callable[[EpisodeSpec, str], EpisodeRecorder | None] | None = None,
                 progress: bool = True, desc: str = "eval", oracle_labels: bool = False):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.policy = policy
        self.env_cfg = env_cfg
        self.num_envs = num_envs
        self.recorder = recorder
        self.progress = progress
        self.desc = desc
        self.stats = RolloutStats()
        self._needs_states = bool(getattr(policy, "needs_states", False))
        self._oracle = Oracle() if oracle_labels else None  # labels the policy's states (failures.py)
        self._continuous = can_reset_slots(policy)
        self._slots: list[_Slot] = []

    def close(self) -> None:
        """Close the envs; a video of an episode cut short is discarded."""
        for slot in self._slots:
            if slot.recorder is not None:
                slot.recorder.abort()
                slot.recorder = None
            for env in slot.envs.values():
                env.close()
        self._slots = []

    def _start(self, slot: _Slot, spec: EpisodeSpec) -> None:
        env = slot.envs.get(spec.family)
        if env is None:
            env = slot.envs[spec.family] = make_env(spec.family, self.env_cfg)
        obs, info = env.reset(seed=spec.env_seed)
        slot.env, slot.spec, slot.obs, slot.steps = env, spec, obs, 0
        slot.instruction = str(obs["instruction"])
        slot.scene = state_sha(env.unwrapped.get_state())
        slot.pushes = PushTracker(env.unwrapped.task)
        slot.positions = env.unwrapped.positions()
        slot.recorder = self.recorder(spec, slot.instruction) if self.recorder is not None else None
        slot.frame = env.unwrapped.render() if slot.recorder is not None else None

    def run(self, episodes: list[EpisodeSpec]) -> Iterator[EpisodeResult]:
        """Yield each episode's result as it ends (not in input order)."""
        queue = list(episodes)[::-1]  # pop() from the end takes them in order
        n = min(self.num_envs, len(queue))
        self.stats = RolloutStats()
        if n == 0:
            return
        while len(self._slots) < n:
            self._slots.append(_Slot())
        slots = self._slots[:n]
        bar = progress_bar(len(queue), self.desc, self.progress, leave=False)
        successes = 0
        t0 = time.perf_counter()
        try:
            if self._continuous:
                first = [queue.pop() for _ in range(n)]
                for slot, spec in zip(slots, first, strict=True):
                    self._start(slot, spec)
                reset_policy(self.policy, [s.env_seed for s in first])
            while True:
                if not self._continuous and all(s.spec is None for s in slots):
                    if not queue:
                        break
                    wave = [queue.pop() for _ in range(min(n, len(queue)))]
                    slots = self._slots[: len(wave)]
                    for slot, spec in zip(slots, wave, strict=True):
                        self._start(slot, spec)
                    reset_policy(self.policy, [s.env_seed for s in wave])
                active = [i for i, s in enumerate(slots) if s.spec is not None]
                if not active:
                    break
                obs = batch_obs([s.obs for s in slots])
                states = None
                if self._needs_states:  # an idle slot's state is None: a state policy need not act on it
                    states = [s.env.unwrapped.get_state() if s.spec is not None else None for s in slots]
                tp = time.perf_counter()
                actions = act(self.policy, obs, states)
                dt = time.perf_counter() - tp
                self.stats.policy_s += dt
                self.stats.first_call_s = dt if self.stats.policy_calls == 0 else self.stats.first_call_s
                self.stats.policy_calls += 1
                freed: list[int] = []
                for i in active:
                    slot = slots[i]
                    a = actions[i]
                    if slot.recorder is not None:
                        slot.recorder.step(slot.frame, codec.encode(a), slot.steps)
                    if self._oracle is not None:
                        slot.pushes.label(codec.to_bins(a), self._oracle.label(slot.env.unwrapped.get_state()))
                    obs_i, _, terminated, truncated, info = slot.env.step(a)
                    before, slot.positions = slot.positions, slot.env.unwrapped.positions()
                    slot.pushes.step(before, slot.positions, a)
                    slot.obs, slot.steps = obs_i, slot.steps + 1
                    self.stats.env_steps += 1
                    if slot.recorder is not None:
                        slot.frame = slot.env.unwrapped.render()
                    if terminated or truncated:
                        res = self._result(slot, info)
                        if slot.recorder is not None:
                            slot.recorder.finish(slot.frame, res)
                        slot.spec, slot.recorder, slot.frame = None, None, None
                        successes += res.success
                        self.stats.episodes += 1
                        bar.update(1)
                        bar.set_postfix(success=f"{successes}/{self.stats.episodes}", refresh=False)
                        freed.append(i)
                        yield res
                if self._continuous and freed and queue:
                    refill = [(i, queue.pop()) for i in freed[: len(queue)]]
                    for i, spec in refill:
                        self._start(slots[i], spec)
                    reset_slots(self.policy, [i for i, _ in refill], [spec.env_seed for _, spec in refill])
        finally:
            self.stats.wall_s = time.perf_counter() - t0
            bar.close()

    def _result(self, slot: _Slot, info: dict) -> EpisodeResult:
        spec = slot.spec
        return EpisodeResult(
            family=spec.family, seed=spec.seed, episode=spec.episode, env_seed=spec.env_seed,
            instruction=slot.instruction, success=bool(info["success"]), steps=slot.steps,
            fallen=[str(x) for x in info.get("fallen", [])], scene_sha=slot.scene,
            final_sha=state_sha(slot.env.unwrapped.get_state()), **slot.pushes.record(),
        )


def rollout(policy: Any, episodes: list[EpisodeSpec], env_cfg: EnvConfig, num_envs: int = 8,
            **kw) -> list[EpisodeResult]:
    """All results of `episodes`, in input order."""
    runner = BatchRollout(policy, env_cfg, num_envs=num_envs, **kw)
    try:
        results = {(r.family, r.seed, r.episode): r for r in runner.run(episodes)}
    finally:
        runner.close()
    return [results[e.key] for e in episodes]
