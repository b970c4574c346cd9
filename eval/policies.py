"""Policies for closed-loop evaluation, behind one protocol, built from a spec string.

The protocol (docs/INTERFACES.md): `reset(n)` before a batch of n episodes, then
`policy(obs, states) -> (n, 2) float64` deltas in metres, where `obs` is the batched env
observation (rgb uint8 (n, H, W, 3), effector (n, 2) m, effector_target (n, 2) m, instruction
list[str]) and `states` the scene states (env.unwrapped.get_state()) or None.

Two optional extensions the rollout uses when a policy has them:
- `needs_states = True`: the rollout collects the scene states (the oracle); otherwise None.
  The state of a slot with no running episode is None (its action is dropped anyway).
- `state_only = True`: it acts on the scene states alone, never the pixels (the oracle, the
  state-BC MLP): what `langtable generate --label-with` requires of a teacher.
- `reset_slots(slots, seeds)` (or a bare `reset_env(i)`): reset only some batch slots,
  so a finished episode's slot takes the next episode at once (continuous batching). Without
  either the rollout runs in waves.
`seeds` are the episodes' env seeds: a stochastic policy seeds each slot from its episode, so an
episode's actions do not depend on the batch it ran in.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from langtable import codec

SPECS = ("oracle", "random")  # plus a checkpoint path
SHIPPED = "default"  # the spec that names the shipped policy (model.checkpoint.resolve) from any folder


def resolve_spec(spec: str) -> str:
    """"default" -> the shipped policy's folder (an absolute path); any other spec unchanged."""
    if spec != SHIPPED:
        return spec
    from model.checkpoint import resolve  # lazily: jax

    return str(resolve(spec))


def policy_key(spec: str | None) -> str | None:
    """A policy spec as a resume compares it: a checkpoint by its resolved absolute path, so that
    a relative path, an absolute one and "default" name the same shipped folder alike."""
    if spec is None or spec in SPECS:
        return spec
    return str(Path(resolve_spec(spec)).resolve())


@runtime_checkable
class Policy(Protocol):
    def reset(self, n: int) -> None: ...

    def __call__(self, obs: dict[str, Any], states: list[dict] | None) -> np.ndarray: ...


def _slot_seed(seed: int | None, episode_seed: int | None) -> np.random.SeedSequence | None:
    if seed is None and episode_seed is None:
        return None
    return np.random.SeedSequence([0 if seed is None else seed, 0 if episode_seed is None else episode_seed])


class RandomPolicy:
    """Uniform random codec bins on each axis: the floor every policy is compared with.

    Slot i draws from a generator seeded by (seed, its episode's env seed), so a rollout is
    reproducible whatever the batch size.
    """

    needs_states = False

    def __init__(self, seed: int = 0):
        self.seed = int(seed)
        self._rngs: list[np.random.Generator] = []

    @property
    def config(self) -> dict:
        return {"kind": "random", "seed": self.seed}

    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        # without seeds, slot i has a stream of its own (offset past eval's 32-bit episode seeds,
        # as VLAPolicy's escape does), not n copies of one
        self._rngs = [np.random.default_rng([self.seed, 2**32 + i]) for i in range(n)]
        if seeds is not None:
            self.reset_slots(list(range(n)), seeds)

    def reset_slots(self, slots: list[int], seeds: list[int]) -> None:
        for i, s in zip(slots, seeds, strict=True):
            self._rngs[i] = np.random.default_rng(_slot_seed(self.seed, s))

    def __call__(self, obs: dict[str, Any], states: list[dict] | None) -> np.ndarray:
        n = len(obs["instruction"])
        if n != len(self._rngs):
            raise ValueError(f"policy was reset for {len(self._rngs)} envs, got a batch of {n}")
        bins = np.stack([r.integers(-codec.N, codec.N + 1, size=2) for r in self._rngs])
        return codec.from_bins(bins)


class OraclePolicy:
    """The scripted oracle (langtable.oracle.Oracle) on each env's scene state: the ceiling."""

    needs_states = True
    state_only = True

    def __init__(self, noise: float = 0.0, seed: int = 0):
        self.noise = float(noise)
        self.seed = int(seed)
        self._oracles: list = []

    @property
    def config(self) -> dict:
        from langtable.oracle import Oracle

        return {"kind": "oracle", "seed": self.seed, **Oracle(noise=self.noise).config.__dict__}

    def _make(self, episode_seed: int | None):
        from langtable.oracle import Oracle

        return Oracle(noise=self.noise, seed=_slot_seed(self.seed, episode_seed))

    def reset(self, n: int, seeds: list[int] | None = None) -> None:
        seeds = [None] * n if seeds is None else list(seeds)
        self._oracles = [self._make(s) for s in seeds]

    def reset_slots(self, slots: list[int], seeds: list[int]) -> None:
        for i, s in zip(slots, seeds, strict=True):
            self._oracles[i] = self._make(s)

    def __call__(self, obs: dict[str, Any], states: list[dict] | None) -> np.ndarray:
        if states is None:
            raise ValueError("the oracle policy needs the scene states (states=None given)")
        if len(states) != len(self._oracles):
            raise ValueError(f"policy was reset for {len(self._oracles)} envs, got {len(states)} states")
        bins = np.stack([o.act(s) if s is not None else np.zeros(2, np.int64)  # None: an idle slot
                         for o, s in zip(self._oracles, states, strict=True)])
        return codec.from_bins(bins)


def check_checkpoint(path: str | Path) -> Path:
    """A checkpoint path that exists ("default": the shipped one), or ValueError naming the problem."""
    p = Path(resolve_spec(str(path)))
    if not p.exists():
        raise ValueError(f"checkpoint not found: {str(path)!r} (expected 'oracle', 'random', 'default' for the "
                         f"shipped policy, or a checkpoint path; a relative one is read from {Path.cwd()})")
    if not p.is_dir():
        raise ValueError(f"checkpoint {str(path)!r} is a file, not a folder: give the run or export "
                         "folder that holds config.json")
    return p


def decoding_kwargs(path: str | Path, escape: float | None, seed: int = 0) -> dict:
    """The decoding keywords of a checkpoint policy, resolved so that a record of them says what
    ran: {"escape": T} (plus "seed" when T > 0) for a VLA checkpoint, T being `escape` or, when
    None, its export's own (model.policy.decode_defaults); {} for a state-BC folder, which has
    no decoding. ValueError naming a missing or unreadable checkpoint."""
    p = check_checkpoint(path)
    from model import state_bc
    from model.checkpoint import CheckpointError
    from model.policy import decode_defaults

    if state_bc.is_state_bc(p):
        if escape:  # 0 or None: nothing asked of it
            raise ValueError(f"{str(p)!r} is a state-BC policy: it has no decoding to set (escape {escape})")
        return {}
    try:
        t = decode_defaults(p)["escape"] if escape is None else float(escape)
    except CheckpointError as e:
        raise ValueError(str(e)) from e
    return {"escape": t, "seed": int(seed)} if t else {"escape": t}


def load_checkpoint_policy(path: str | Path, **kw) -> Policy:
    """model.policy.load_policy(path), with a missing or unreadable checkpoint as a ValueError."""
    p = check_checkpoint(path)
    # lazily: jax is only needed for checkpoints
    from model import state_bc
    from model.policy import PolicyOptionError, load_policy

    if state_bc.is_state_bc(p):  # the privileged-state baseline (model/state_bc.py)
        if kw:
            raise ValueError(f"{str(p)!r} is a state-BC policy: it takes no options ({sorted(kw)})")
        return state_bc.StateBCPolicy(p)

    try:
        policy = load_policy(str(p), **kw)
    except PolicyOptionError as e:  # the checkpoint is readable; the option does not fit it
        raise ValueError(f"{str(p)!r} cannot take this option: {e}") from e
    except Exception as e:  # any failure to read it means it is not a checkpoint we can use
        if kw.get("ensemble"):  # the problem may be any member's: the message names which
            raise ValueError(f"--ensemble of {str(p)!r} and {kw['ensemble']}: {type(e).__name__}: {e}") from e
        raise ValueError(f"not a checkpoint: {str(p)!r}: {type(e).__name__}: {e}") from e
    return policy


def make_policy(spec: str, **kw) -> Policy:
    """"oracle" | "random" | "default" (the shipped policy) | a checkpoint path -> a Policy. kw go
    to the policy's constructor (oracle: noise, seed; random: seed; checkpoint:
    model.policy.load_policy's keywords)."""
    if spec == "oracle":
        return OraclePolicy(**kw)
    if spec == "random":
        return RandomPolicy(**kw)
    return load_checkpoint_policy(spec, **kw)  # check_checkpoint resolves "default"


def policy_config(policy: Any, spec: str) -> dict:
    """The policy's config as JSON-able data, for the results file."""
    cfg = getattr(policy, "config", None)
    if cfg is None:
        cfg = getattr(policy, "cfg", None)  # model.policy.VLAPolicy: its VLAConfig
    if cfg is None:
        out: dict = {}
    elif isinstance(cfg, dict):
        out = dict(cfg)
    elif hasattr(cfg, "__dataclass_fields__"):
        out = {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}
    else:
        out = {"repr": repr(cfg)}
    out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}
    out = {k: (v if isinstance(v, (int, float, str, bool, type(None), list, dict)) else repr(v)) for k, v in out.items()}
    res = {"spec": spec, "class": type(policy).__name__, **out}
    for k in ("pick", "stick", "escape", "seed", "ensemble", "weights"):  # model.policy.VLAPolicy: how it decodes, what
        if hasattr(policy, k):
            res[k] = getattr(policy, k)
    if spec not in SPECS:  # an exported checkpoint names its params' hash; so does each member
        manifest = _manifest(spec)
        if manifest is not None:
            res["manifest"] = manifest
        if getattr(policy, "ensemble", ()):
            res["ensemble_manifests"] = [_manifest(m) for m in policy.ensemble]
    return res


def _manifest(path: str) -> dict | None:
    """An export folder's manifest.json (its params' sha256), or None (a run folder, unreadable)."""
    manifest = Path(path) / "manifest.json"
    try:
        return json.loads(manifest.read_text()) if manifest.is_file() else None
    except ValueError:
        return None


def _accepts_seeds(fn) -> bool:
    try:
        return "seeds" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def batch_obs(obs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-env observations -> the batched observation a Policy takes (rgb (n, H, W, 3) uint8,
    effector and effector_target (n, 2) metres, instruction list[str])."""
    return {
        "rgb": np.stack([o["rgb"] for o in obs]),
        "effector": np.stack([np.asarray(o["effector"]) for o in obs]),
        "effector_target": np.stack([np.asarray(o["effector_target"]) for o in obs]),
        "instruction": [str(o["instruction"]) for o in obs],
    }


def act(policy: Any, obs: dict[str, Any], states: list[dict | None] | None) -> np.ndarray:
    """policy(obs, states) as (n, 2) float64 metres; ValueError naming the shape if it is not,
    and, as env.step does, an integer or bool array (bins, read as metres, are 5 cm steps)."""
    raw = np.asarray(policy(obs, states))
    if raw.dtype == np.bool_ or np.issubdtype(raw.dtype, np.integer):
        raise ValueError(f"policy returned {raw.dtype} actions, which look like action bins: a policy returns "
                         "float metres (langtable.codec.from_bins converts bins)")
    actions = raw.astype(np.float64)
    n = len(obs["instruction"])
    if actions.shape != (n, 2):
        raise ValueError(f"policy returned actions of shape {actions.shape}, expected ({n}, 2)")
    return actions


def can_reset_slots(policy: Any) -> bool:
    """Whether `reset_slots` works on this policy (it has reset_slots or reset_env): one finished
    env can then take a new episode while the others run on."""
    return callable(getattr(policy, "reset_slots", None)) or callable(getattr(policy, "reset_env", None))


def reset_slots(policy: Any, slots: list[int], seeds: list[int]) -> None:
    """Reset some batch slots: policy.reset_slots(slots, seeds), or reset_env(i) per slot."""
    if callable(getattr(policy, "reset_slots", None)):
        policy.reset_slots(list(slots), list(seeds))
    else:
        for i in slots:
            policy.reset_env(i)


def reset_policy(policy: Any, seeds: list[int]) -> None:
    """policy.reset(n), passing the episodes' seeds when the policy takes them."""
    if _accepts_seeds(policy.reset):
        policy.reset(len(seeds), seeds=list(seeds))
    else:
        policy.reset(len(seeds))
