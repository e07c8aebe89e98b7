"""The point-mass maze of ExORL as a dm_control task, with contexts (obstacles) that change its dynamics.

Geometry, physics and reward follow ExORL's `point_mass_maze` (a 0.6 m x 0.6 m arena with a "+" cross that
leaves four doorways). A *context* adds axis-aligned box obstacles; the MJCF is generated from that
geometry, so a new context is data in `params.yaml`, not code. Rewards are pure vectorised functions of
(next state, action), so datasets can be relabelled for any task without re-running physics.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import re
from typing import Iterable, Sequence

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering needed; avoids a GLFW probe on headless machines

import mujoco as mujoco_lib  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base  # noqa: E402
from dm_control.utils import rewards as dm_rewards  # noqa: E402

from cfb_lib.config import ConfigError, check_type, load_params  # noqa: E402

# --- Geometry (metres), as in ExORL's point_mass_maze ------------------------------------------------
ARENA_HALF = 0.3  # outer walls at x, y = +-0.3
JOINT_RANGE = 0.29  # slide-joint limit of the ball centre
BALL_RADIUS = 0.01
BALL_MASS = 0.3
TIMESTEP = 0.02  # seconds per control step (one physics step)
EPISODE_STEPS = 1000  # 20 s time limit
ARENA_DIAGONAL = float(np.hypot(2 * ARENA_HALF, 2 * ARENA_HALF))  # 0.849 m, the `linear` reward's scale
SPAWN_LOW = np.array([-0.29, 0.15])  # spawn square of the ball centre (top-left room)
SPAWN_HIGH = np.array([-0.15, 0.29])
TARGETS = {  # goal positions of the four reach tasks
    "reach_top_left": (-0.15, 0.15),
    "reach_top_right": (0.15, 0.15),
    "reach_bottom_left": (-0.15, -0.15),
    "reach_bottom_right": (0.15, -0.15),
}
TASKS = tuple(TARGETS)
REWARDS = ("dense", "sparse", "linear", "cone")
SPARSE_BOUND = 0.015  # ExORL: reward 1 inside a 1.5 cm ball around the target
SPARSE_MARGIN = 0.015  # ExORL's gaussian margin
DEFAULT_DENSE_MARGIN = 0.05  # our dense reward: same tolerance, wider margin (see docs/deviations.md)
STARTS = ("spawn", "free")
"""episode starts: `spawn` = the task's spawn square (ExORL, evaluation); `free` = uniform over the context's
reachable free space (a collection protocol for test-context data that covers the maze)"""
FREE_START_CELL = 0.01  # grid (m) of the reachability check of free starts


def check_action_repeat(k: int) -> int:
    """`k` if it is a valid action repeat (an integer >= 1 that divides the 1000-step episode), else a ValueError."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 1 or EPISODE_STEPS % k:
        raise ValueError(f"action_repeat must be an integer >= 1 that divides {EPISODE_STEPS}, got {k!r}")
    return k


def decisions_per_episode(action_repeat: int = 1) -> int:
    """Decisions (transitions) of one 1000-physics-step episode when each action is held `action_repeat` steps."""
    return EPISODE_STEPS // check_action_repeat(action_repeat)


@dataclasses.dataclass(frozen=True)
class Box:
    """An axis-aligned wall box in the maze plane: centre (x, y) and half-size (hx, hy), in metres."""

    center: tuple[float, float]
    half_size: tuple[float, float]

    def __post_init__(self) -> None:
        c = tuple(float(v) for v in self.center)
        h = tuple(float(v) for v in self.half_size)
        if len(c) != 2 or len(h) != 2:
            raise ValueError(f"Box needs a 2-d center and half_size, got {self.center}, {self.half_size}")
        if min(h) <= 0:
            raise ValueError(f"Box half_size must be positive, got {h}")
        if any(abs(v) >= ARENA_HALF for v in c):
            raise ValueError(f"Box center {c} lies outside the arena (|x|, |y| < {ARENA_HALF})")
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "half_size", h)

    def contains(self, xy: np.ndarray, inflate: float = 0.0) -> np.ndarray:
        """Boolean mask [n] of points [n, 2] closer than `inflate` to the box (inside counts)."""
        d = np.maximum(np.abs(np.asarray(xy) - self.center) - self.half_size, 0.0)  # [n, 2]
        return np.hypot(d[..., 0], d[..., 1]) < inflate if inflate > 0 else np.all(d == 0.0, axis=-1)


CONTEXT_NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")
"""context names: they name files (data/datasets/<name>.npz, models, checkpoints), so plain identifiers only"""
DERIVED_SUFFIXES = ("_inference",)
"""suffixes the pipeline appends to a context's name for its own files (<name>_inference.npz)"""


def check_context_name(name: str) -> str:
    """Return `name` if it can safely name a context's files, else raise ValueError saying why."""
    if not isinstance(name, str) or not CONTEXT_NAME.fullmatch(name):
        raise ValueError(f"context name {name!r} is not allowed: use a lower-case letter, then up to 39 lower-case "
                         "letters, digits or _ (the name becomes part of file names such as "
                         "data/datasets/<name>.npz)")
    for suffix in DERIVED_SUFFIXES:
        if name.endswith(suffix):
            raise ValueError(f"context name {name!r} is not allowed: names ending in {suffix!r} would collide "
                             f"with the files the pipeline derives from another context's name "
                             f"(data/datasets/<name>{suffix}.npz)")
    return name


# ExORL's cross: two bars of half-length 0.18 and half-width 0.02 through the origin.
CROSS = (Box((0.0, 0.0), (0.18, 0.02)), Box((0.0, 0.0), (0.02, 0.18)))


@dataclasses.dataclass(frozen=True)
class Context:
    """A maze context: the unmodified maze plus extra `obstacles`; `task` is the context's test task."""

    name: str
    obstacles: tuple[Box, ...] = ()
    task: str | None = None
    spawn: tuple[tuple[float, float], tuple[float, float]] | None = None
    """(low, high) corners of the evaluation spawn rectangle of the ball centre; None: ExORL's square"""

    def __post_init__(self) -> None:
        check_context_name(self.name)
        obstacles = tuple(b if isinstance(b, Box) else Box(**b) for b in self.obstacles)
        object.__setattr__(self, "obstacles", obstacles)
        if self.task is not None and self.task not in TARGETS:
            raise ValueError(f"context {self.name!r}: unknown task {self.task!r} (tasks: {', '.join(TASKS)})")
        if self.spawn is not None:
            lo, hi = (tuple(float(v) for v in corner) for corner in self.spawn)
            if len(lo) != 2 or len(hi) != 2 or not (lo[0] < hi[0] and lo[1] < hi[1]):
                raise ValueError(f"context {self.name!r}: spawn needs low < high corners (x, y), got {self.spawn}")
            if max(abs(v) for v in lo + hi) > JOINT_RANGE:
                raise ValueError(f"context {self.name!r}: spawn {self.spawn} leaves the ball's range "
                                 f"(|x|, |y| <= {JOINT_RANGE})")
            object.__setattr__(self, "spawn", (lo, hi))
        lo, hi = self.spawn_box
        if not self.spawn_free_mask(_SPAWN_UNIT * (hi - lo) + lo).any():
            raise ValueError(
                f"context {self.name!r}: the obstacles cover the whole spawn area "
                f"[{lo[0]}, {hi[0]}] x [{lo[1]}, {hi[1]}]"
            )
        if self.task is not None and self.obstacles and not target_reachable(self, self.task):
            raise ValueError(
                f"context {self.name!r}: the target of {self.task} at {TARGETS[self.task]} cannot be reached "
                "from the spawn area (the obstacles seal its room or cover it)"
            )

    @property
    def spawn_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low [2], high [2]) of the evaluation spawn rectangle: the context's own, else ExORL's square."""
        if self.spawn is None:
            return SPAWN_LOW, SPAWN_HIGH
        return np.asarray(self.spawn[0]), np.asarray(self.spawn[1])

    def key(self) -> dict:
        """The context as a plain dict for cache keys and metadata; `spawn` only where it is set, so that
        the keys of contexts without one are those of earlier versions."""
        out = dataclasses.asdict(self)
        if self.spawn is None:
            del out["spawn"]
        return out

    @property
    def walls(self) -> tuple[Box, ...]:
        """Every box wall of this context: the cross and the obstacles."""
        return CROSS + self.obstacles

    def free_mask(self, xy: np.ndarray, inflate: float = BALL_RADIUS) -> np.ndarray:
        """[n] True where a ball centre at xy [n, 2] is inside the joint range and `inflate` from any wall."""
        xy = np.asarray(xy, dtype=float)
        ok = np.all(np.abs(xy) <= JOINT_RANGE + 1e-9, axis=-1)
        for box in self.walls:
            ok &= ~box.contains(xy, inflate)
        return ok

    def spawn_free_mask(self, xy: np.ndarray) -> np.ndarray:
        """[n] True where a spawn at xy [n, 2] does not touch an obstacle."""
        xy = np.asarray(xy, dtype=float)
        ok = np.ones(xy.shape[:-1], dtype=bool)
        for box in self.obstacles:
            ok &= ~box.contains(xy, BALL_RADIUS)
        return ok


_g = np.linspace(0.0, 1.0, 29)
_SPAWN_UNIT = np.stack(np.meshgrid(_g, _g), -1).reshape(-1, 2)  # [841, 2] probe of the unit square


def target_reachable(context: Context, task: str, cell: float = 0.01) -> bool:
    """Whether `task`'s target cell is free and 4-connected to the spawn area (`reachable_mask`, `cell` m)."""
    iy, ix = cells_of(np.asarray(TARGETS[check_task(task)])[None], cell)
    return bool(reachable_mask(context, cell)[iy[0], ix[0]])


def context_from_dict(name: str, spec: dict) -> Context:
    """Build a Context from its params.yaml entry: {task: ..., obstacles: [{center: [x, y], half_size: [hx, hy]}],
    spawn (optional): {low: [x, y], high: [x, y]}}."""
    if not isinstance(spec, dict):
        raise ValueError(f"context {name!r}: expected a mapping, got {spec!r}")
    unknown = set(spec) - {"task", "obstacles", "spawn"}
    if unknown:
        raise ValueError(f"context {name!r}: unknown key {sorted(unknown)[0]!r} (valid: task, obstacles, spawn)")
    spawn = spec.get("spawn")
    if spawn is not None:
        if not isinstance(spawn, dict) or set(spawn) != {"low", "high"}:
            raise ValueError(f"context {name!r}: spawn needs exactly the keys low and high, got {spawn!r}")
        spawn = (tuple(spawn["low"]), tuple(spawn["high"]))
    boxes = []
    for i, b in enumerate(spec.get("obstacles") or []):
        if not isinstance(b, dict) or set(b) != {"center", "half_size"}:
            raise ValueError(f"context {name!r}: obstacle {i} needs exactly the keys center and half_size")
        boxes.append(Box(tuple(b["center"]), tuple(b["half_size"])))
    return Context(name=name, obstacles=tuple(boxes), task=spec.get("task"), spawn=spawn)


def load_contexts(params: dict | None = None) -> dict[str, Context]:
    """All contexts of params.yaml's `contexts` section (the repository's params.yaml by default)."""
    if params is None:
        params = load_params()
    spec = params.get("contexts")
    if spec is None:
        raise ValueError("params.yaml has no `contexts` section")
    if not isinstance(spec, dict):
        raise ValueError(f"contexts: expected a mapping of context names to {{task, obstacles}}, got {spec!r}")
    contexts = {name: context_from_dict(name, s) for name, s in spec.items()}
    if "train" not in contexts or len(contexts) < 2:
        raise ValueError(f"the contexts section needs a `train` context and at least one test context "
                         f"(it has: {', '.join(contexts) or 'none'})")
    for c in contexts.values():
        if c.name != "train" and c.task is None:
            raise ValueError(f"context {c.name!r}: a test context needs a task (one of {', '.join(TASKS)})")
    return contexts


def parse_train_tasks(value: Any) -> list[str]:
    """The `train_tasks` section: distinct task names (the train-context rows of Table 1)."""
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"train_tasks: expected a list of tasks, got {value!r}")
    tasks = [check_type(v, str, f"train_tasks[{i}]") for i, v in enumerate(value)]
    for i, t in enumerate(tasks):
        if t not in TARGETS:
            raise ConfigError(f"train_tasks[{i}]: unknown task {t!r} (tasks: {', '.join(TASKS)})")
        if t in tasks[:i]:
            raise ConfigError(f"train_tasks: task {t!r} is listed twice")
    return tasks


def get_context(context: str | Context, params: dict | None = None) -> Context:
    """Resolve a context name (from params.yaml) or pass a Context through."""
    if isinstance(context, Context):
        return context
    contexts = load_contexts(params)
    if context not in contexts:
        raise ValueError(f"unknown context {context!r} (contexts in params.yaml: {', '.join(contexts)})")
    return contexts[context]


def check_task(task: str) -> str:
    if task not in TARGETS:
        raise ValueError(f"unknown task {task!r} (tasks: {', '.join(TASKS)})")
    return task


# --- Rewards ------------------------------------------------------------------------------------------
def control_factor(action: np.ndarray) -> np.ndarray:
    """ExORL's small-control factor (mean(1 - u^2) + 4) / 5 in [0.8, 1], per row of action [..., 2]."""
    u = np.asarray(action, dtype=np.float64)
    c = dm_rewards.tolerance(u, margin=1, value_at_margin=0, sigmoid="quadratic")  # 1 - u^2 on [-1, 1]
    return (np.mean(c, axis=-1) + 4.0) / 5.0


def reward(
    task: str, next_obs: np.ndarray, action: np.ndarray, kind: str = "dense", margin: float = DEFAULT_DENSE_MARGIN
) -> np.ndarray:
    """Reward of reaching next_obs [..., >=2] with action [..., 2] for `task`; vectorised, float64 [...].

    sparse: tolerance(d, bounds=(0, 0.015), margin=0.015, gaussian) x control factor (ExORL exactly).
    dense:  tolerance(d, bounds=(0, 0.015), margin=`margin`, gaussian) x control factor.
    linear: clip(1 - d / D, 0, 1) x control factor, D the arena diagonal (the paper's words read literally).
    cone:   clip(1 - d / `margin`, 0, 1) x control factor: `linear` within a radius of `margin` m, 0 beyond.
    """
    target = np.asarray(TARGETS[check_task(task)])
    d = np.linalg.norm(np.asarray(next_obs, dtype=np.float64)[..., :2] - target, axis=-1)
    if kind == "sparse":
        near = dm_rewards.tolerance(d, bounds=(0, SPARSE_BOUND), margin=SPARSE_MARGIN)
    elif kind == "dense":
        if margin <= 0:
            raise ValueError(f"dense reward margin must be positive, got {margin}")
        near = dm_rewards.tolerance(d, bounds=(0, SPARSE_BOUND), margin=margin)
    elif kind == "linear":
        near = np.clip(1.0 - d / ARENA_DIAGONAL, 0.0, 1.0)
    elif kind == "cone":
        if margin <= 0:
            raise ValueError(f"cone reward radius must be positive, got {margin}")
        near = np.clip(1.0 - d / margin, 0.0, 1.0)
    else:
        raise ValueError(f"unknown reward {kind!r} (rewards: {', '.join(REWARDS)})")
    return near * control_factor(action)


# --- MJCF and the dm_control task ------------------------------------------------------------------
def _box_geom(name: str, box: Box) -> str:
    (x, y), (hx, hy) = box.center, box.half_size
    return f'<geom name="{name}" class="wall" pos="{x:.6g} {y:.6g} 0.02" size="{hx:.6g} {hy:.6g} 0.02"/>'


def make_xml(context: Context, task: str) -> str:
    """MJCF of the maze for `context`, with the (visual-only) target of `task`."""
    tx, ty = TARGETS[check_task(task)]
    walls = "\n    ".join(
        [_box_geom("maze_y", CROSS[0]), _box_geom("maze_x", CROSS[1])]
        + [_box_geom(f"obstacle_{i}", b) for i, b in enumerate(context.obstacles)]
    )
    h = ARENA_HALF
    return f"""<mujoco model="point_mass_maze_{context.name}">
  <option timestep="{TIMESTEP}"/>
  <default>
    <joint type="slide" limited="true" range="-{JOINT_RANGE} {JOINT_RANGE}" damping="1"/>
    <motor gear="0.1" ctrlrange="-1 1" ctrllimited="true"/>
    <default class="wall">
      <geom type="box" contype="1" conaffinity="1" rgba="0.5 0.5 0.6 1"/>
    </default>
  </default>
  <worldbody>
    <geom name="ground" type="plane" pos="0 0 0" size="{h} {h} 0.1" contype="0" conaffinity="0"/>
    <geom name="wall_px" type="plane" pos="{h} 0 0.02" zaxis="-1 0 0" size="0.02 {h} 0.02"/>
    <geom name="wall_nx" type="plane" pos="-{h} 0 0.02" zaxis="1 0 0" size="0.02 {h} 0.02"/>
    <geom name="wall_py" type="plane" pos="0 {h} 0.02" zaxis="0 -1 0" size="{h} 0.02 0.02"/>
    <geom name="wall_ny" type="plane" pos="0 -{h} 0.02" zaxis="0 1 0" size="{h} 0.02 0.02"/>
    {walls}
    <body name="pointmass" pos="0 0 0.01">
      <joint name="root_x" axis="1 0 0"/>
      <joint name="root_y" axis="0 1 0"/>
      <geom name="pointmass" type="sphere" size="{BALL_RADIUS}" mass="{BALL_MASS}" rgba="0.8 0.3 0.2 1"/>
    </body>
    <geom name="target" type="sphere" pos="{tx} {ty} 0.01" size="0.015" contype="0" conaffinity="0"
          rgba="0.2 0.8 0.2 0.5"/>
  </worldbody>
  <tendon>
    <fixed name="t1"><joint joint="root_x" coef="1"/><joint joint="root_y" coef="0"/></fixed>
    <fixed name="t2"><joint joint="root_x" coef="0"/><joint joint="root_y" coef="1"/></fixed>
  </tendon>
  <actuator>
    <motor name="t1" tendon="t1"/>
    <motor name="t2" tendon="t2"/>
  </actuator>
</mujoco>
"""


class MazeReach(base.Task):
    """Reach `task`'s target in `context`; each episode starts at zero velocity, at a position drawn by
    `starts`: "spawn" (uniform in the top-left square, as ExORL) or "free" (uniform over the reachable free
    space; the default profile's test-context collections).

    Positions are drawn from the task's own seeded RandomState (ExORL used the global numpy RNG), and
    re-drawn where the ball would overlap an obstacle.
    """

    def __init__(self, context: Context, task: str, reward_kind: str = "dense",
                 margin: float = DEFAULT_DENSE_MARGIN, random=None, starts: str = "spawn"):
        if reward_kind not in REWARDS:
            raise ValueError(f"unknown reward {reward_kind!r} (rewards: {', '.join(REWARDS)})")
        self.context, self.task_name = context, check_task(task)
        self.reward_kind, self.margin = reward_kind, margin
        self.starts = check_starts(starts)
        # [ny, nx] reachable cells of the free starts (a start must not sit in a region sealed off by obstacles)
        self._reach = reachable_mask(context, FREE_START_CELL) if starts == "free" else None
        super().__init__(random=random)

    def sample_spawn(self) -> np.ndarray:
        """The ball's start position [2]: uniform in the spawn square, or over the reachable free space."""
        lo, hi = self.context.spawn_box
        for _ in range(10_000):
            if self.starts == "spawn":
                xy = self.random.uniform(lo, hi)
                if self.context.spawn_free_mask(xy[None])[0]:
                    return xy
            else:
                xy = self.random.uniform(-JOINT_RANGE, JOINT_RANGE, size=2)
                iy, ix = cells_of(xy[None], FREE_START_CELL)
                if self.context.free_mask(xy[None])[0] and self._reach[iy[0], ix[0]]:
                    return xy
        raise RuntimeError(f"context {self.context.name!r}: no free {self.starts} start found in 10,000 draws")

    def initialize_episode(self, physics) -> None:
        physics.data.qpos[:] = self.sample_spawn()
        physics.data.qvel[:] = 0.0
        super().initialize_episode(physics)

    def get_observation(self, physics) -> collections.OrderedDict:
        obs = np.concatenate([physics.data.qpos, physics.data.qvel]).astype(np.float32)
        return collections.OrderedDict(observations=obs)

    def get_reward(self, physics) -> float:
        return float(reward(self.task_name, physics.data.qpos, physics.control(), self.reward_kind, self.margin))


def check_starts(starts: str) -> str:
    """`starts` if it is one of STARTS, else a ValueError naming the choices."""
    if starts not in STARTS:
        raise ValueError(f"unknown episode starts {starts!r} (choices: {', '.join(STARTS)})")
    return starts


def make(context: str | Context = "train", task: str = "reach_top_left", seed: int = 0,
         reward: str = "dense", margin: float = DEFAULT_DENSE_MARGIN, params: dict | None = None,
         starts: str = "spawn") -> control.Environment:
    """A dm_control Environment for (context, task); observation {"observations": float32[4] = x, y, vx, vy}.

    Episodes start at rest in the spawn square (`starts="spawn"`, ExORL's and every evaluation's) or
    uniformly over the context's reachable free space (`"free"`, for collecting covering test-context data).
    """
    ctx = get_context(context, params)
    physics = mujoco.Physics.from_xml_string(make_xml(ctx, task))
    return control.Environment(
        physics, MazeReach(ctx, task, reward, margin, random=seed, starts=starts),
        time_limit=EPISODE_STEPS * TIMESTEP,
    )


_INTEGRATION = mujoco_lib.mjtState.mjSTATE_INTEGRATION
"""MuJoCo's state signature of everything `mj_step` reads (what `VectorEnv.state_dict` saves)"""


class VectorEnv:
    """N maze environments stepped side by side (same context and task, seeds seed, seed+1, ...).

    Resets go through each dm_control Environment (the task's seeded spawn); steps call
    `physics.set_control` and `physics.step` directly, which is exactly what `Environment.step` does for
    this task, without its per-step Python bookkeeping (observation dicts, reward, time-limit checks).
    The reward is the vectorised `reward`, identical to the task's. All episodes last exactly 1000 steps,
    so the N episodes start and end together. A test checks equality with `Environment.step`.

    With `action_repeat` k > 1 one step is one *decision*: the action is held for k physics steps and the
    reward is summed over them, so an episode is still 20 s (1000 / k decisions) and a return stays on the
    0-1000 scale.
    """

    def __init__(self, context: str | Context, task: str = "reach_top_left", n: int = 8, seed: int = 0,
                 reward: str = "dense", margin: float = DEFAULT_DENSE_MARGIN, params: dict | None = None,
                 starts: str = "spawn", action_repeat: int = 1):
        ctx = get_context(context, params)
        self.context, self.task, self.reward_kind, self.margin = ctx, task, reward, margin
        self.action_repeat = check_action_repeat(action_repeat)
        self.envs = [make(ctx, task, seed=seed + i, reward=reward, margin=margin, starts=starts) for i in range(n)]
        self.t = 0

    def __len__(self) -> int:
        return len(self.envs)

    def _obs(self) -> np.ndarray:
        return np.stack([np.concatenate([e.physics.data.qpos, e.physics.data.qvel]) for e in self.envs]).astype(
            np.float32)

    def reset(self) -> np.ndarray:
        """Observations [n, 4] float32 after a reset of every environment."""
        for e in self.envs:
            e.reset()
        self.t = 0
        return self._obs()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Step each env with actions [n, 2] (held `action_repeat` physics steps): (next observations [n, 4],
        rewards [n] summed over the physics steps, episode over)."""
        actions = np.asarray(actions, dtype=np.float64)
        rew = np.zeros(len(self.envs))
        for _ in range(self.action_repeat):
            for e, a in zip(self.envs, actions):
                e.physics.set_control(a)
                e.physics.step()
            obs = self._obs()
            rew += reward(self.task, obs, actions, self.reward_kind, self.margin)
        self.t += 1
        return obs, rew, self.t >= EPISODE_STEPS // self.action_repeat

    def reset_some(self, idx: Sequence[int]) -> np.ndarray:
        """Reset only the environments `idx` (each one's own seeded start): their observations [k, 4]."""
        for i in idx:
            self.envs[i].reset()
        return self._obs_of(idx)

    def step_some(self, idx: Sequence[int], actions: np.ndarray) -> np.ndarray:
        """Step only the environments `idx` with actions [k, 2]: their next observations [k, 4].

        For collectors whose environments run out of phase (staggered episodes); the caller keeps time.
        Each action is held `action_repeat` physics steps.
        """
        for i, a in zip(idx, np.asarray(actions, dtype=np.float64)):
            self.envs[i].physics.set_control(a)
            for _ in range(self.action_repeat):
                self.envs[i].physics.step()
        return self._obs_of(idx)

    def state_dict(self) -> list[dict]:
        """Per environment: MuJoCo's whole integration state (positions, velocities, controls, solver warm
        start, time) and the task's spawn generator, so that a restored VectorEnv steps bit for bit on."""
        import torch  # the state travels in a torch checkpoint (weights_only)

        out = []
        for e in self.envs:
            m, d = e.physics.model.ptr, e.physics.data.ptr
            phys = np.empty(mujoco_lib.mj_stateSize(m, _INTEGRATION))
            mujoco_lib.mj_getState(m, d, phys, _INTEGRATION)
            rs = e.task.random.get_state(legacy=False)
            out.append({"physics": torch.from_numpy(phys), "key": torch.from_numpy(rs["state"]["key"].astype(np.int64)),
                        "pos": int(rs["state"]["pos"]), "has_gauss": int(rs["has_gauss"]), "gauss": float(rs["gauss"])})
        return out

    def load_state_dict(self, states: list[dict]) -> None:
        if len(states) != len(self.envs):
            raise ValueError(f"state of {len(states)} environments for a VectorEnv of {len(self.envs)}")
        for e, st in zip(self.envs, states):
            m, d = e.physics.model.ptr, e.physics.data.ptr
            mujoco_lib.mj_setState(m, d, st["physics"].numpy(), _INTEGRATION)
            # dm_control's (legacy) `physics.step` runs mj_step2 then mj_step1, so between steps the
            # position- and velocity-dependent quantities are up to date: recompute them as it would.
            mujoco_lib.mj_step1(m, d)
            e.task.random.set_state({"bit_generator": "MT19937", "has_gauss": st["has_gauss"], "gauss": st["gauss"],
                                     "state": {"key": st["key"].numpy().astype(np.uint32), "pos": st["pos"]}})

    def _obs_of(self, idx: Sequence[int]) -> np.ndarray:
        return np.stack([np.concatenate([self.envs[i].physics.data.qpos, self.envs[i].physics.data.qvel])
                         for i in idx]).astype(np.float32)


def grid_centers(cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Centres (xs, ys) of a square grid of `cell` metres over the joint range [-0.29, 0.29]^2."""
    n = int(np.ceil(2 * JOINT_RANGE / cell))
    c = -JOINT_RANGE + cell * (np.arange(n) + 0.5)
    return c, c


def reachable_mask(context: Context, cell: float, inflate: float = BALL_RADIUS) -> np.ndarray:
    """[ny, nx] cells whose centre is free and 4-connected to the spawn area (flood fill)."""
    xs, ys = grid_centers(cell)
    X, Y = np.meshgrid(xs, ys)
    free = context.free_mask(np.stack([X, Y], -1).reshape(-1, 2), inflate).reshape(X.shape)
    lo, hi = context.spawn_box
    seed = free & (X >= lo[0]) & (X <= hi[0]) & (Y >= lo[1]) & (Y <= hi[1])
    reach = seed.copy()
    while True:  # grow by 4-neighbourhood until stable
        grown = reach.copy()
        grown[1:, :] |= reach[:-1, :]
        grown[:-1, :] |= reach[1:, :]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if (grown == reach).all():
            return reach
        reach = grown


def cells_of(xy: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Grid indices (iy, ix) of positions xy [n, 2] on the grid of `grid_centers(cell)`."""
    n = len(grid_centers(cell)[0])
    idx = np.floor((np.asarray(xy) + JOINT_RANGE) / cell).astype(int)
    idx = np.clip(idx, 0, n - 1)
    return idx[..., 1], idx[..., 0]


def contexts_table(contexts: Iterable[Context]) -> list[dict]:
    """Rows describing contexts (name, task, obstacles), for notebooks and metadata."""
    rows = []
    for c in contexts:
        obs = "; ".join(f"centre {b.center}, half-size {b.half_size}" for b in c.obstacles) or "-"
        rows.append({"context": c.name, "task": c.task or "all four", "obstacles": obs})
    return rows


def spawn_points(n: int, seed: int, context: Context) -> np.ndarray:
    """n spawn positions [n, 2] as the environments with seeds seed..seed+n-1 would draw them."""
    return np.stack([MazeReach(context, TASKS[0], random=seed + i).sample_spawn() for i in range(n)])


__all__: Sequence[str] = [
    "Box", "Context", "CROSS", "TARGETS", "TASKS", "REWARDS", "make", "VectorEnv", "reward", "control_factor",
    "load_contexts", "get_context", "context_from_dict", "reachable_mask", "grid_centers", "cells_of",
]
