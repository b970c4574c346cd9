"""`LanguageTableEnv`: the Language-Table tabletop as a Gymnasium environment.

    env = gymnasium.make("langtable/LanguageTable-v0", task="block2block", blocks="block8")

Observation (Dict): "rgb" uint8 (H, W, 3) top-down image (default 96 x 128, up to 180 x 320);
"effector" float32 (2,) the pusher's centre, metres; "effector_target" float32 (2,) the
commanded target, metres; "instruction" str.

Action: Box(-0.05, 0.05, (2,), float64) (the bound float32's 0.05, so float32 actions fit), metres: a delta added to the previous *target*
(Language-Table semantics), then the target is clipped to the board. Each axis is first clipped
to [-codec.ACTION_MAX, codec.ACTION_MAX]. float64 actions are used as given (no float32 cast),
so `codec.decode(text)` replays bit for bit. A NaN/inf entry, a wrong shape, a non-numeric
action, a text action or an array of integer dtype (action bins, `codec.parse`'s output, read
as metres would be 5 cm steps) raises ValueError naming the problem.

Episode: terminated on success (Language-Table's rule for the family, tasks.is_success) or when
the named (or the reference) object has fallen off, a failure (info["success"] False); reward
1.0 on success else 0.0; truncated after `max_steps` control steps. An object whose centre leaves
the board falls off: it is removed and listed in info["fallen"] (every object fallen so far this
episode). info:
"success", "task" (family), "instruction", "fallen", "task_spec" (Task.to_dict()).

Vector envs: `gymnasium.make_vec(..., vectorization_mode="sync")` works as is; for "async" pass
vector_kwargs={"shared_memory": False}: gymnasium 1.x reads Text observations out of shared
memory only once, at construction, so the instructions would come back blank.

Reset (Language-Table's placement): the effector starts uniformly inside the board shrunk by
board.RESET_INSET; objects are placed uniformly in the same region with random yaw, each at
least max(MIN_BLOCK_SPACING, r_i + r_j) from the others (r the bounding radius: footprints never
overlap; Language-Table's 1.75 cm alone would let 4 cm blocks interpenetrate) and at least
max(MIN_EFFECTOR_CLEARANCE, r + EFFECTOR_RADIUS) from the effector. Then tasks.sample_task poses
the family; a layout that cannot pose it is resampled (up to MAX_LAYOUTS, then RuntimeError).
odd_objects=True adds the pen, banana and puck; with probability ODD_NAMED_PROB the episode then
insists that the named object be one of them (redrawing the task, then the layout), so most
episodes test unseen object dynamics while some keep a block as the named object.

State: `env.unwrapped.get_state()` is a JSON-serialisable dict (docs/INTERFACES.md) and
`env.reset(options={"state": s})` restores it exactly: further steps are bit-identical (see
physics.py for why that holds in pymunk). "state" is the only reset option; another key, a
state with objects or a target off the board, or a negative step is a ValueError. blocks="block1"
(one block, no odd objects) refuses the families that need a second object.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, replace

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from langtable import board, checks, codec, objects, physics, render, tasks
from langtable.tasks import positions  # noqa: F401  (langtable.env.positions, the documented name)

STATE_VERSION = 1
MAX_STEPS = 200  # the step limit of an episode, as in Language-Table
MAX_LAYOUTS = 200  # layouts tried before reset gives up on posing the task
MAX_PLACEMENT_TRIES = 200  # draws per object before the whole layout is redrawn
ODD_NAMED_PROB = 0.8  # odd_objects=True: chance that the named object must be an odd object
ODD_TASK_DRAWS = 8  # task draws per layout when an odd named object is required
INSTRUCTION_MAX_LEN = 256
INSTRUCTION_CHARSET = "".join(chr(i) for i in range(32, 127))  # printable ASCII
RENDER_UPSCALE = 4  # render() draws at this multiple of the observation size
EFFECTOR_MARGIN = 0.05  # m: the effector observation box extends this far past the board


@dataclass(frozen=True)
class EnvConfig:
    """Constructor arguments of LanguageTableEnv (see the module docstring)."""

    task: str = "all"  # one of tasks.FAMILIES or "all" (a family drawn uniformly per episode)
    blocks: str = "block8"  # one of objects.MODES
    obs_size: tuple[int, int] = render.DEFAULT_SIZE  # (H, W) pixels
    max_steps: int = MAX_STEPS
    odd_objects: bool = False
    instruction_split: str = "train"  # "train" or "test" phrasings
    block_split: str = "train"  # nchoosek: "train" or held-out "test" block subsets

    def __post_init__(self):
        if self.task != "all" and self.task not in tasks.FAMILIES:
            raise ValueError(f"unknown task {self.task!r}: expected 'all' or one of {tasks.FAMILIES}")
        if self.blocks not in objects.MODES:
            raise ValueError(f"unknown block mode {self.blocks!r}: expected one of {objects.MODES}")
        shape = np.asarray(self.obs_size)  # a tuple, a list or an array of integers (not bools)
        if shape.ndim != 1 or not np.issubdtype(shape.dtype, np.integer):
            raise ValueError(f"obs_size must be (H, W) integer pixels, got {self.obs_size!r}")
        size = tuple(int(v) for v in shape)
        if len(size) != 2 or not (16 <= size[0] <= render.MAX_SIZE[0] and 16 <= size[1] <= render.MAX_SIZE[1]):
            raise ValueError(f"obs_size must be (H, W) with 16 <= H <= {render.MAX_SIZE[0]} and "
                             f"16 <= W <= {render.MAX_SIZE[1]}, got {self.obs_size!r}")
        object.__setattr__(self, "obs_size", size)
        # stored as an int: numpy's int64 is not JSON
        object.__setattr__(self, "max_steps", checks.integer("max_steps", self.max_steps, 1))
        if not isinstance(self.odd_objects, (bool, np.bool_)):  # "false" is truthy
            raise ValueError(f"odd_objects must be True or False, got {self.odd_objects!r}")
        object.__setattr__(self, "odd_objects", bool(self.odd_objects))
        for name in ("instruction_split", "block_split"):
            if getattr(self, name) not in ("train", "test"):
                raise ValueError(f"{name} must be 'train' or 'test', got {getattr(self, name)!r}")
        if self.task in tasks.TWO_OBJECT_FAMILIES:
            self.require_poseable()

    def require_poseable(self) -> None:
        """ValueError if some family this config can draw needs two objects and only one block is
        on the table (block1 without odd objects). EnvConfig checks a named family itself; an env
        built with task="all" checks here (a config with "all" may be a template of one-block
        families, as an evaluation's is)."""
        if self.blocks != "block1" or self.odd_objects:
            return
        two = tasks.TWO_OBJECT_FAMILIES if self.task == "all" else {self.task} & set(tasks.TWO_OBJECT_FAMILIES)
        if two:
            one = [f for f in tasks.FAMILIES if f not in tasks.TWO_OBJECT_FAMILIES]
            raise ValueError(f"blocks='block1' puts one block on the table, but task={self.task!r} "
                             f"includes families that need two objects ({', '.join(sorted(two))}): "
                             f"use task {' or '.join(map(repr, one))} with block1, or another block mode")


    def require_families(self, families) -> None:
        """ValueError naming the first of `families` that this config cannot pose (as EnvConfig's
        task): what an evaluation over several families checks before any work."""
        for family in families:
            replace(self, task=family)


def sample_layout(names: tuple[str, ...], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Language-Table placement: (effector (2,), poses (n, 3) x, y, yaw) for objects `names`."""
    lo, hi = board.BOUNDS[0] + board.RESET_INSET, board.BOUNDS[1] - board.RESET_INSET
    radii = [objects.ALL_OBJECTS[n].radius for n in names]
    for _ in range(MAX_LAYOUTS):
        effector = rng.uniform(lo, hi)
        placed: list[np.ndarray] = []
        for r in radii:
            for _ in range(MAX_PLACEMENT_TRIES):
                xy = rng.uniform(lo, hi)
                if np.linalg.norm(xy - effector) < max(board.MIN_EFFECTOR_CLEARANCE, r + board.EFFECTOR_RADIUS):
                    continue
                if all(np.linalg.norm(xy - q) >= max(board.MIN_BLOCK_SPACING, r + radii[j])
                       for j, q in enumerate(placed)):
                    placed.append(xy)
                    break
            else:
                break
        if len(placed) == len(names):
            yaw = rng.uniform(-math.pi, math.pi, size=len(names))
            poses = np.concatenate([np.array(placed).reshape(-1, 2), yaw[:, None]], axis=1)
            return effector, poses
    raise RuntimeError(f"could not place {len(names)} objects without overlap in {MAX_LAYOUTS} layouts")


def _check_action(action) -> np.ndarray:
    if isinstance(action, (str, bytes)):
        raise ValueError(f"action {action!r} is text: env.step takes (dx, dy) in metres; decode a text "
                         "action first with langtable.codec.decode")
    a = np.asarray(action)
    if a.shape != (2,):
        raise ValueError(f"action must have shape (2,) (dx, dy in metres), got shape {a.shape}")
    if np.issubdtype(a.dtype, np.integer):  # an array's, or a list's of Python ints
        # codec.parse / codec.to_bins return integer bins; read as metres they would be 5 cm steps
        raise ValueError(f"action {a.tolist()} is integers ({a.dtype}), which look like action bins: "
                         "env.step takes float metres, e.g. [0.01, 0.0] (langtable.codec.from_bins or "
                         "decode converts bins and text)")
    if a.dtype == np.bool_ or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"action must be numeric, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {a.tolist()}")
    return a


class LanguageTableEnv(gym.Env):
    """Language-Table in pymunk + OpenCV. Constructor kwargs: EnvConfig's fields + render_mode."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "all", blocks: str = "block8",
                 obs_size: tuple[int, int] = render.DEFAULT_SIZE, max_steps: int = MAX_STEPS,
                 odd_objects: bool = False, instruction_split: str = "train",
                 block_split: str = "train", render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unsupported render_mode {render_mode!r}: expected one of "
                             f"{self.metadata['render_modes']} or None")
        # as given: EnvConfig names a bad type (int() made 2.9 steps 2, bool() made "false" True)
        self.config = EnvConfig(task, blocks, obs_size, max_steps, odd_objects, instruction_split, block_split)
        self.config.require_poseable()
        self.render_mode = render_mode
        # get_state's "config", built once (asdict is slow); get_state swaps its obs_size tuple for a list
        self._config_dict = {**asdict(self.config), "dt": physics.DT, "substeps": physics.SUBSTEPS}
        h, w = self.config.obs_size
        # float32 bounds that still contain every float64 board point once cast
        lo = np.nextafter(board.BOUNDS[0].astype(np.float32), np.float32(-np.inf))
        hi = np.nextafter(board.BOUNDS[1].astype(np.float32), np.float32(np.inf))
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (h, w, 3), np.uint8),
            "effector": spaces.Box(lo - EFFECTOR_MARGIN, hi + EFFECTOR_MARGIN, (2,), np.float32),
            "effector_target": spaces.Box(lo, hi, (2,), np.float32),
            "instruction": spaces.Text(INSTRUCTION_MAX_LEN, min_length=1, charset=INSTRUCTION_CHARSET),
        })
        # float64, so the codec's actions (codec.decode) lie in it as given; the bound is float32's
        # rounding of 5 cm (0.0500000007), so a float32 action at the edge lies in it too
        edge = max(codec.ACTION_MAX, float(np.float32(codec.ACTION_MAX)))
        self.action_space = spaces.Box(-edge, edge, (2,), np.float64)
        self._renderer = render.Renderer((h, w))
        self._big_renderer: render.Renderer | None = None
        self._scene: physics.Scene | None = None
        self.task: tasks.Task | None = None
        self._step = 0

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict such as {{'state': env.get_state()}}, got {options!r}")
        if options and (unknown := sorted(set(options) - {"state"})):
            raise ValueError(f"unknown reset option(s) {unknown}: the only option is 'state' (from get_state())")
        if options and options.get("state") is not None:
            self._restore(options["state"])
        else:
            self._new_episode(self.np_random)
        return self._obs(), self._info(self._success())

    def _new_episode(self, rng: np.random.Generator) -> None:
        cfg = self.config
        family = cfg.task if cfg.task != "all" else tasks.FAMILIES[int(rng.integers(len(tasks.FAMILIES)))]
        names = tuple(objects.sample_blocks(cfg.blocks, rng, cfg.block_split))
        want_odd = False
        if cfg.odd_objects:
            names += tuple(objects.ODD_OBJECTS)
            want_odd = bool(rng.random() < ODD_NAMED_PROB)
        for attempt in range(MAX_LAYOUTS):
            effector, poses = sample_layout(names, rng)
            xy = {n: poses[i, :2].copy() for i, n in enumerate(names)}
            # an odd named object is insisted on for the first half of the layouts only
            insist = want_odd and attempt < MAX_LAYOUTS // 2
            for _ in range(ODD_TASK_DRAWS if insist else 1):
                task = tasks.sample_task(family, xy, rng, cfg.instruction_split)
                if task is None or not insist or objects.ALL_OBJECTS[task.block].odd:
                    break
            if task is not None and (not insist or objects.ALL_OBJECTS[task.block].odd):
                break
        else:
            raise RuntimeError(f"could not pose a {family!r} task with blocks {cfg.blocks!r} "
                               f"({len(names)} objects) in {MAX_LAYOUTS} layouts")
        zeros = np.zeros_like(poses)
        self._scene = physics.Scene(physics.SceneState(names, poses, zeros, effector, np.zeros(2), effector))
        self.task = task
        self._step = 0

    def _require_reset(self) -> None:
        if self._scene is None:
            raise RuntimeError("call reset() first: the env has no scene yet")

    def step(self, action):
        self._require_reset()
        a = np.clip(_check_action(action), -codec.ACTION_MAX, codec.ACTION_MAX)
        target = board.clip(self._scene.target + a)
        fallen = self._scene.step(target)
        if fallen:
            self._scene = self._scene.without(fallen)
        self._step += 1
        success = self._success()
        # the named (or reference) object fell off: the task can never succeed, so end it here
        lost = any(n in self._scene.fallen for n in (self.task.block, self.task.target) if n)
        truncated = self._step >= self.config.max_steps and not lost
        return self._obs(), float(success), success or lost, truncated, self._info(success)

    def _success(self) -> bool:
        return bool(tasks.is_success(self.task, self.positions()))

    def _obs(self) -> dict:
        s = self._scene
        return {
            "rgb": self._renderer.draw(s.names, s.poses(), s.effector),
            "effector": s.effector.astype(np.float32),
            "effector_target": s.target.astype(np.float32),
            "instruction": self.task.instruction,
        }

    def _info(self, success: bool) -> dict:
        return {"success": success, "task": self.task.family, "instruction": self.task.instruction,
                "fallen": list(self._scene.fallen), "task_spec": self.task.to_dict()}

    # ------------------------------------------------------------------ state
    def positions(self) -> dict[str, np.ndarray]:
        """On-table object centres {name: float64 (2,) metres}, creation order."""
        self._require_reset()
        poses = self._scene.poses()
        return {n: poses[i, :2].copy() for i, n in enumerate(self._scene.names)}

    def get_state(self) -> dict:
        """The scene as a JSON-serialisable dict (docs/INTERFACES.md); reset(options={"state": s})
        restores it exactly."""
        self._require_reset()
        s = self._scene.state()
        objs = [{"name": n, "x": float(p[0]), "y": float(p[1]), "angle": float(p[2]),
                 "vx": float(v[0]), "vy": float(v[1]), "w": float(v[2])}
                for n, p, v in zip(s.names, s.poses, s.velocities, strict=True)]
        config = {**self._config_dict, "obs_size": list(self.config.obs_size)}
        return {
            "version": STATE_VERSION, "objects": objs, "fallen": list(s.fallen),
            "effector": [float(v) for v in s.effector], "effector_vel": [float(v) for v in s.effector_vel],
            "effector_target": [float(v) for v in s.target], "task": self.task.to_dict(),
            "step": int(self._step), "config": config,
        }

    def _restore(self, state: dict) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"state must be a dict from get_state(), got {type(state).__name__}")
        if type(state.get("version")) is not int or state["version"] != STATE_VERSION:  # True == 1
            raise ValueError(f"unsupported state version {state.get('version')!r}: expected {STATE_VERSION}")
        required = ("objects", "fallen", "effector", "effector_vel", "effector_target", "task", "step")
        if missing := [k for k in required if k not in state]:
            raise ValueError(f"state is missing {missing}")
        objs = state["objects"]
        keys = ("x", "y", "angle", "vx", "vy", "w")
        if not isinstance(objs, (list, tuple)) or not all(isinstance(o, dict) for o in objs):
            raise ValueError("state objects must be a list of objects (dicts), as get_state() writes them")
        for o in objs:
            if not isinstance(o.get("name"), str) or o["name"] not in objects.ALL_OBJECTS:
                raise ValueError(f"state names an unknown object {o.get('name')!r}")
            if any(k not in o for k in keys):
                raise ValueError(f"state object {o['name']!r} needs keys {keys}")
            if bad := [k for k in keys if isinstance(o[k], bool) or not isinstance(o[k], numbers.Real)]:
                raise ValueError(f"state object {o['name']!r}: {bad} must be numbers, got {[o[k] for k in bad]}")
        if not isinstance(state["fallen"], (list, tuple)) or not all(isinstance(n, str) for n in state["fallen"]):
            raise ValueError(f"state fallen must be a list of object names, got {state['fallen']!r}")
        for k in ("effector", "effector_vel", "effector_target"):
            v = np.asarray(state[k])  # a list, a tuple or an array of two numbers (not bools, not text)
            if v.shape != (2,) or not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
                raise ValueError(f"state {k} must be two numbers (metres), got {state[k]!r}")
        nums = np.array([[float(o[k]) for k in keys] for o in objs], dtype=np.float64).reshape(-1, 6)
        vecs = [np.array(state[k], dtype=np.float64) for k in ("effector", "effector_vel", "effector_target")]
        if not np.all(np.isfinite(nums)) or any(v.shape != (2,) or not np.all(np.isfinite(v)) for v in vecs):
            raise ValueError("state holds non-finite or malformed numbers")
        names = tuple(o["name"] for o in objs)
        if len(set(names)) != len(names):
            raise ValueError(f"state lists an object twice: {names}")
        lo, hi = board.BOUNDS
        # get_state never yields these: objects leaving the board are removed, targets are clipped
        # to it and the effector trails its target by at most the observation box's margin
        for what, xy, margin in [*((f"object {n!r}", nums[i, :2], 0.0) for i, n in enumerate(names)),
                                 ("effector_target", vecs[2], 0.0), ("effector", vecs[0], EFFECTOR_MARGIN)]:
            if np.any(xy < lo - margin) or np.any(xy > hi + margin):
                raise ValueError(f"state puts the {what} at {xy.tolist()} m, off the board "
                                 f"{lo.tolist()}..{hi.tolist()}" + (f" (+-{margin} m)" if margin else ""))
        checks.integer("state step", state["step"], 0)
        fallen = list(state["fallen"])
        if bad := [n for n in fallen if n not in objects.ALL_OBJECTS or n in names]:
            raise ValueError(f"state lists {bad} as fallen: a fallen object must be a known one that is "
                             "not on the table")
        if len(set(fallen)) != len(fallen):
            raise ValueError(f"state lists an object as fallen twice: {fallen}")
        task = tasks.Task.from_dict(state["task"])
        if not isinstance(task.block, str):
            raise ValueError(f"state's task has no block to move ({task.block!r}): it could never succeed")
        if not self.observation_space["instruction"].contains(task.instruction):
            raise ValueError(f"state's task instruction {task.instruction!r} is not one the env can observe "
                             f"(a str of 1 to {INSTRUCTION_MAX_LEN} characters of its charset)")
        if self.config.task != "all" and task.family != self.config.task:
            raise ValueError(f"state's task is a {task.family} task, but this env runs {self.config.task} "
                             "(make the env with task='all' or that family)")
        # a task about an object the scene never had could never succeed, nor fail by a fall
        for role, n in (("block", task.block), ("target", task.target)):
            if n is not None and n not in names and n not in fallen:
                raise ValueError(f"state's task names {n!r} as its {role}, which is neither on the table "
                                 f"{list(names)} nor fallen {fallen}")
        self._scene = physics.Scene(physics.SceneState(
            names, nums[:, :3], nums[:, 3:], vecs[0], vecs[1], vecs[2], fallen=fallen))
        self.task = task
        self._step = int(state["step"])

    # ------------------------------------------------------------------ rendering
    def render(self) -> np.ndarray:
        """A frame RENDER_UPSCALE times the observation size with the instruction below it."""
        self._require_reset()
        if self._big_renderer is None:
            h, w = self.config.obs_size
            self._big_renderer = render.Renderer((h * RENDER_UPSCALE, w * RENDER_UPSCALE))
        s = self._scene
        frame = self._big_renderer.draw(s.names, s.poses(), s.effector)
        return render.annotate(frame, self.task.instruction)
