"""Reward-free exploration datasets: collection, file format, ExORL loader, sub-samples and coverage.

A dataset is one compressed `.npz` per context with the transitions (observation, action,
next_observation), the episode index and step, and a JSON metadata record. On disk next_observation is
stored only where it is not the next row's observation (an episode's last transition; every row of a
random sub-sample), so a 1M-transition file holds each state once (`FILE_FORMAT`). Rewards are not stored: any task's reward is computed from (next_observation, action)
by `cfb_lib.envs.reward`, so one dataset serves every task and every reward.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

import cfb_lib
from cfb_lib import codec, common, envs
from cfb_lib.rnd import RNDAgent, RNDConfig

OBS_DIM, ACTION_DIM = 4, 2
COLLECTION_CODE = ("data",)
"""the modules whose code (with what they import) keys cached collections: see `collect_cached`"""
# key -> (trailing shape, dtype) of every array in a dataset file
SCHEMA = {
    "observation": ((OBS_DIM,), np.float32),
    "action": ((ACTION_DIM,), np.float32),
    "next_observation": ((OBS_DIM,), np.float32),
    "episode": ((), np.int32),
    "step": ((), np.int32),
}


@dataclasses.dataclass
class DataConfig:
    """The `data` stage: which datasets to collect, with which agent and budget."""

    train_steps: int = 1_000_000
    """transitions in the train dataset (the paper's 1M; with `train_run_steps` or `exorl_dir` a uniform
    sub-sample of that run, else the first ones of a run)"""
    train_run_steps: int | None = None
    """physics steps of the train-context RND run the train dataset is sub-sampled from (ExORL's 10M;
    null: a run of just `train_steps` transitions, all kept; `cfb_lib.long_run`)"""
    train_sample_seed: int = 42
    """seed of the uniform sub-sample without replacement of a long run or ExORL's buffer (the authors' loader: 42)"""
    chunk_steps: int = 1_000_000
    """physics steps per chunk of a long run: its statistics (metrics) and checkpoints"""
    test_steps: int = 5_000_000
    """transitions collected in each test context (paper: an RND agent run for 5M steps)"""
    n_envs: int = 16
    """environments stepped side by side by the collector"""
    seed: int = 0
    """seed of the collection (environments, agent, sub-sampling)"""
    agent: str = "rnd"
    """exploration agent: rnd (URLB's RND) or random (uniform actions)"""
    rnd: RNDConfig = dataclasses.field(default_factory=RNDConfig)
    """RND agent hyperparameters"""
    inference_size: int = 10_000
    """transitions in each test context's dynamics-inference dataset (uniform sub-sample)"""
    calibration_episodes: int = 20
    """spawns per (context, task) of the scripted-controller calibration table"""
    coverage_cell: float = 0.02
    """grid cell (m) of the coverage measure"""
    random_baseline_steps: int = -1
    """transitions of the uniform-random coverage baseline per context (-1: the context's budget, 0: off)"""
    stagger: bool = True
    """start the side-by-side environments' episodes at evenly spread phases (False: all in lock-step)"""
    test_starts: str = "spawn"
    """episode starts of the test-context collections: spawn (the task's spawn square, the paper's RND
    protocol) or free (uniform over the context's reachable free space, so the data covers the maze;
    docs/deviations.md). The train context always starts in the spawn square, as ExORL's RND data does"""
    workers: int = 1
    """collections run side by side in separate processes, one torch thread each (1: in this process)"""
    exorl_dir: str | None = None
    """folder of ExORL's point_mass_maze RND buffer (per-episode .npz); if set it is the train dataset"""
    device: str = "auto"
    """torch device of the RND agent: auto, cpu or cuda"""

    def __post_init__(self) -> None:
        if self.train_run_steps is not None and self.train_run_steps <= 0:
            raise ValueError(f"data.train_run_steps must be positive or null, got {self.train_run_steps}")
        for name in ("train_steps", "test_steps", "n_envs", "inference_size", "workers", "chunk_steps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"data.{name} must be positive, got {getattr(self, name)}")
        if self.agent not in ("rnd", "random"):
            raise ValueError(f"data.agent must be 'rnd' or 'random', got {self.agent!r}")
        if self.test_starts not in envs.STARTS:
            raise ValueError(f"data.test_starts must be one of {', '.join(envs.STARTS)}, got {self.test_starts!r}")

    def starts_of(self, context: envs.Context) -> str:
        """Episode starts of `context`'s collection: `test_starts` for a test context, spawn for train."""
        return "spawn" if context.name == "train" else self.test_starts


@dataclasses.dataclass
class Dataset:
    """Transitions of one context; arrays share their first dimension N."""

    observation: np.ndarray  # [N, 4] float32
    action: np.ndarray  # [N, 2] float32
    next_observation: np.ndarray  # [N, 4] float32
    episode: np.ndarray  # [N] int32
    step: np.ndarray  # [N] int32, time step within the episode
    meta: dict = dataclasses.field(default_factory=dict)
    timing: dict = dataclasses.field(default_factory=dict, compare=False)
    """how long it took to make, and where (never written into the file)"""

    def __len__(self) -> int:
        return len(self.observation)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in SCHEMA}

    def subset(self, idx: np.ndarray, **meta) -> "Dataset":
        return Dataset(**{k: v[idx] for k, v in self.arrays().items()}, meta={**self.meta, **meta})

    def rewards(self, task: str, kind: str = "dense", margin: float = envs.DEFAULT_DENSE_MARGIN) -> np.ndarray:
        """[N] float32 reward of each transition for `task` (reward of reaching next_observation)."""
        return envs.reward(task, self.next_observation, self.action, kind, margin).astype(np.float32)


def code_version() -> str:
    """cfb_lib version plus the git commit when available: recorded beside a dataset (metrics/collect), not in
    its file, so that the same collection at another commit is the same file (and DVC re-runs nothing)."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{cfb_lib.__version__}+{sha}" if sha else cfb_lib.__version__


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or does not match the expected format."""


FILE_FORMAT = "cfb_lib.data.dataset/2"
"""on-disk layout: SCHEMA's arrays but next_observation, replaced by `tail_index` [K] int64 (the rows whose
next_observation is not the next row's observation) and `tail_next_observation` [K, 4] float32 (theirs)"""
COMPACT_FORMAT = "cfb_lib.data.dataset/3"
"""the same arrays in `codec`'s lossless compact encoding (byte planes, predicted tails, LZMA): what
`save_dataset` writes; 25-30 % smaller than `FILE_FORMAT` (a long run's uniform sub-sample, where few rows
follow each other: 29 %)"""


def pack_next_observation(observation: np.ndarray, next_observation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tail_index [K], tail_next_observation [K, 4]): the rows of next_observation not equal, bit for bit,
    to the next row's observation, and their values; `unpack_next_observation` rebuilds the array exactly."""
    follows = np.zeros(len(observation), dtype=bool)  # [N] next_observation[i] is observation[i + 1]
    follows[:-1] = (next_observation[:-1].view(np.uint32) == observation[1:].view(np.uint32)).all(axis=1)
    tail = np.flatnonzero(~follows).astype(np.int64)
    return tail, next_observation[tail]


def unpack_next_observation(observation: np.ndarray, tail_index: np.ndarray,
                            tail_next_observation: np.ndarray) -> np.ndarray:
    """[N, 4] next_observation from the observation rows shifted by one and the stored tails."""
    nxt = np.empty_like(observation)
    nxt[:-1] = observation[1:]
    nxt[tail_index] = tail_next_observation
    return nxt


def save_dataset(path: str | os.PathLike, ds: Dataset, compact: bool = True) -> Path:
    """Validate and write `ds` atomically as a compressed .npz (`COMPACT_FORMAT`; `FILE_FORMAT` with
    `compact=False`, which `load_dataset` reads as well) with its metadata as JSON."""
    arrays = ds.arrays()
    _validate(arrays, str(path))
    tail, tail_next = pack_next_observation(arrays["observation"], arrays.pop("next_observation"))
    head = {"format": np.array(COMPACT_FORMAT if compact else FILE_FORMAT),
            "meta": np.array(json.dumps(ds.meta, sort_keys=True))}
    if compact:
        return common.atomic_npz(path, {**codec.encode(arrays, tail, tail_next), **head}, lzma=True)
    return common.atomic_savez(path, **arrays, tail_index=tail, tail_next_observation=tail_next, **head)


def _validate(arrays: dict[str, np.ndarray], name: str) -> None:
    missing = [k for k in SCHEMA if k not in arrays]
    if missing:
        raise DatasetError(f"{name}: missing key(s) {', '.join(missing)}")
    n = len(arrays["observation"])
    for k, (shape, dtype) in SCHEMA.items():
        a = arrays[k]
        if a.shape != (n, *shape):
            raise DatasetError(f"{name}: {k} has shape {a.shape}, expected {(n, *shape)}")
        if a.dtype != dtype:
            raise DatasetError(f"{name}: {k} has dtype {a.dtype}, expected {np.dtype(dtype)}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise DatasetError(f"{name}: {k} contains NaN or inf values")
    if n == 0:
        raise DatasetError(f"{name}: dataset is empty")


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Load and check a dataset file; a missing, corrupt or mismatched file raises DatasetError naming it."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: dataset file not found (run the data stage: dvc repro data)")
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as e:  # noqa: BLE001 - zip/pickle/format errors, re-raised with the file name
        raise DatasetError(f"{path}: not a readable .npz dataset ({type(e).__name__}: {e})") from e
    if str(arrays.get("format", "")) == COMPACT_FORMAT:
        try:
            decoded, tail, tail_next = codec.decode(arrays)
        except (ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{path}: a corrupt compact dataset ({e})") from e
        # the packed tails as the plain layout stores them: checked and unpacked below, as for that layout
        arrays = {**decoded, "tail_index": tail, "tail_next_observation": tail_next,
                  **{k: arrays[k] for k in ("meta",) if k in arrays}}
    if "next_observation" not in arrays and {"tail_index", "tail_next_observation", "observation"} <= set(arrays):
        tail, tail_next = arrays.pop("tail_index"), arrays.pop("tail_next_observation")
        n = len(arrays["observation"])
        if tail.ndim != 1 or tail.dtype.kind not in "iu" or len(tail) != len(tail_next) or len(tail) == 0 \
                or tail.min() < 0 or tail.max() >= n or tail[-1] != n - 1:
            raise DatasetError(f"{path}: tail_index / tail_next_observation are inconsistent with {n} rows")
        arrays["next_observation"] = unpack_next_observation(arrays["observation"], tail, tail_next)
    _validate(arrays, str(path))
    try:
        meta = json.loads(str(arrays.pop("meta"))) if "meta" in arrays else {}
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: metadata is not valid JSON ({e})") from e
    return Dataset(**{k: arrays[k] for k in SCHEMA}, meta=meta)


def load_exorl(folder: str | os.PathLike, max_episodes: int | None = None) -> Dataset:
    """ExORL's RND buffer: per-episode .npz files (observation/action/reward/discount/physics, row 0 a dummy;
    physics, which repeats the observation in float64, is not kept).

    Transition t (t = 1..T) is (observation[t-1], action[t], observation[t]); files are read in sorted name
    order (collection order). Stored rewards are ignored: rewards are recomputed from (s', a).
    """
    folder = Path(folder)
    files = sorted(glob.glob(str(folder / "*.npz")))
    if not files:
        raise DatasetError(f"{folder}: no ExORL episode .npz files found")
    files = files[:max_episodes] if max_episodes else files
    parts: dict[str, list] = {k: [] for k in SCHEMA}
    for ep, fname in enumerate(files):
        try:
            with np.load(fname, allow_pickle=False) as f:
                obs, act = f["observation"], f["action"]
        except KeyError as e:
            raise DatasetError(f"{fname}: ExORL episode lacks key {e}") from e
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{fname}: unreadable ExORL episode ({type(e).__name__}: {e})") from e
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM or act.shape != (len(obs), ACTION_DIM):
            raise DatasetError(f"{fname}: unexpected shapes observation {obs.shape}, action {act.shape}")
        T = len(obs) - 1
        parts["observation"].append(obs[:-1].astype(np.float32))
        parts["action"].append(act[1:].astype(np.float32))
        parts["next_observation"].append(obs[1:].astype(np.float32))
        parts["episode"].append(np.full(T, ep, np.int32))
        parts["step"].append(np.arange(T, dtype=np.int32))
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    _validate(arrays, str(folder))
    meta = {"context": "train", "agent": "exorl_rnd", "source": folder.name, "episodes": len(files),
            "steps": len(arrays["observation"])}
    return Dataset(**arrays, meta=meta)


def subsample(ds: Dataset, n: int, seed: int) -> Dataset:
    """A seeded uniform sub-sample (without replacement) of n transitions."""
    if n > len(ds):
        raise ValueError(f"cannot sub-sample {n} transitions from a dataset of {len(ds)}")
    idx = np.sort(np.random.default_rng(seed).choice(len(ds), size=n, replace=False))
    return ds.subset(idx, subsample_of=ds.meta.get("steps", len(ds)), subsample_seed=seed)


def coverage(ds_or_xy: Dataset | np.ndarray, context: envs.Context, cell: float = 0.02) -> float:
    """Fraction of the reachable free-space cells (grid of `cell` m) visited by the dataset's states."""
    xy = ds_or_xy.next_observation[:, :2] if isinstance(ds_or_xy, Dataset) else np.asarray(ds_or_xy)
    reach = envs.reachable_mask(context, cell)
    visited = np.zeros_like(reach)
    iy, ix = envs.cells_of(xy, cell)
    visited[iy, ix] = True
    return float((visited & reach).sum() / reach.sum())


ROOMS = ("top_left", "top_right", "bottom_left", "bottom_right")
"""the maze's four rooms, split at x = 0 and y = 0"""


def rooms_of(xy: np.ndarray) -> np.ndarray:
    """[n] index into ROOMS of positions xy [n, 2] (x < 0 is left, y >= 0 is top)."""
    xy = np.asarray(xy)
    return np.where(xy[:, 1] >= 0, 0, 2) + (xy[:, 0] >= 0)


def room_share(ds_or_xy: Dataset | np.ndarray) -> dict[str, float]:
    """Fraction of the transitions whose next state lies in each room."""
    xy = ds_or_xy.next_observation[:, :2] if isinstance(ds_or_xy, Dataset) else np.asarray(ds_or_xy)
    counts = np.bincount(rooms_of(xy), minlength=4) / max(len(xy), 1)
    return {r: float(c) for r, c in zip(ROOMS, counts)}


def target_room(task: str) -> str:
    """The room that holds the target of `task`."""
    return ROOMS[int(rooms_of(np.asarray(envs.TARGETS[envs.check_task(task)])[None])[0])]


def dense_coverage(ds_or_xy: Dataset | np.ndarray, context: envs.Context, cell: float = 0.02,
                   min_visits: int = 5) -> float:
    """Fraction of the reachable cells visited at least `min_visits` times (a dataset, not a path, covers them)."""
    xy = ds_or_xy.next_observation[:, :2] if isinstance(ds_or_xy, Dataset) else np.asarray(ds_or_xy)
    return dense_coverage_of(_binned_sums(xy, 0.0, cell)[1], context, cell, min_visits)


def dense_coverage_of(counts: np.ndarray, context: envs.Context, cell: float = 0.02, min_visits: int = 5) -> float:
    """`dense_coverage` from per-cell visit counts [ny, nx] on `envs.grid_centers(cell)` (`occupancy`)."""
    reach = envs.reachable_mask(context, cell)
    return float(((counts >= min_visits) & reach).sum() / reach.sum())


def _binned_sums(xy: np.ndarray, values: np.ndarray | float, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell sums of `values` and visit counts of positions xy [n, 2] on `envs.grid_centers(cell)`: [ny, nx] x2."""
    n = len(envs.grid_centers(cell)[0])
    iy, ix = envs.cells_of(xy, cell)
    s, c = np.zeros((n, n)), np.zeros((n, n), dtype=np.int64)
    np.add.at(s, (iy, ix), values)
    np.add.at(c, (iy, ix), 1)
    return s, c


def occupancy(xy: np.ndarray, cell: float = 0.01) -> np.ndarray:
    """[ny, nx] visit counts of positions xy [n, 2] on the grid of `envs.grid_centers(cell)`."""
    return _binned_sums(xy, 0.0, cell)[1]


def _sample_nstep(rng: np.random.Generator, lo: int, filled: int, nstep: int, batch: int,
                  episode: int = envs.EPISODE_STEPS) -> np.ndarray:
    """Indices of replay rows in [lo, filled) whose n-step successor (+nstep-1 rows) is in the same episode.

    The replay holds finished episodes only, each as `episode` consecutive rows from row 0.
    """
    out = np.empty(0, dtype=np.int64)
    while len(out) < batch:
        i = rng.integers(lo, filled, size=2 * batch)
        out = np.concatenate([out, i[i % episode + nstep - 1 < episode]])
    return out[:batch]


def episode_offsets(n_envs: int, stagger: bool, episode: int = envs.EPISODE_STEPS) -> np.ndarray:
    """[n_envs] vector step at which each environment starts its first episode (of `episode` steps).

    Staggered: evenly spread over one episode, so episodes start (and the agent's policy is sampled) at
    n_envs different phases instead of all together; lock-step: all at 0.
    """
    return (np.arange(n_envs) * episode) // n_envs if stagger else np.zeros(n_envs, dtype=np.int64)


class Collector:
    """The reward-free collection loop as a state machine: one `advance` is one vector step.

    `n_envs` environments step side by side with one batched actor forward; each runs `episodes_per_env`
    episodes back to back, env i starting `episode_offsets(n_envs, stagger)[i]` steps late. As in URLB, an
    episode enters the replay only once it is finished (`advance` hands it to the caller, in order of
    completion), and the agent (RND) learns online with one update per `rnd_cfg.update_every`
    transitions taken. The replay is a ring of the latest `rnd_cfg.replay_size` transitions (rounded up
    to whole episodes), so a run of any length holds at most that many; rows are addressed by their
    index in the whole run, which is what `_sample_nstep` draws. `state_dict` / `load_state_dict` make a
    run resumable bit for bit (`cfb_lib.long_run`).
    """

    KEYS = ("observation", "action", "next_observation")

    def __init__(self, context: str | envs.Context, episodes_per_env: int, n_envs: int = 16, seed: int = 0,
                 agent: str = "rnd", rnd_cfg: RNDConfig | None = None, device: str = "auto",
                 stagger: bool = True, starts: str = "spawn", action_repeat: int = 1):
        self.ctx = envs.get_context(context)
        self.rnd_cfg = rnd_cfg = rnd_cfg or RNDConfig()
        self.dev = dev = common.get_device(device)
        self.T = T = envs.decisions_per_episode(action_repeat)
        self.per_env, self.n_envs = episodes_per_env, n_envs
        self.total = episodes_per_env * n_envs * T  # transitions of the whole run
        cap = min(self.total, -(-rnd_cfg.replay_size // T) * T)  # whole episodes, so none wraps the ring
        self.ring = {k: np.zeros((cap, *SCHEMA[k][0]), SCHEMA[k][1]) for k in self.KEYS}
        self.ep = {k: np.zeros((n_envs, T, *SCHEMA[k][0]), SCHEMA[k][1]) for k in self.KEYS}
        self.rng = np.random.default_rng(seed)
        self.venv = envs.VectorEnv(self.ctx, self.ctx.task or envs.TASKS[0], n=n_envs, seed=seed * 100_003,
                                   starts=starts, action_repeat=action_repeat)
        self.learner = RNDAgent(rnd_cfg, OBS_DIM, ACTION_DIM, dev, seed) if agent == "rnd" else None
        self.gen = torch.Generator().manual_seed(seed)
        self.disc = torch.full((rnd_cfg.batch_size, 1), (rnd_cfg.discount ** rnd_cfg.nstep), device=dev)
        self.offsets = episode_offsets(n_envs, stagger, T)
        self.n_steps = int(self.offsets[-1]) + episodes_per_env * T  # vector steps of the whole run
        self.obs = np.zeros((n_envs, OBS_DIM), np.float32)
        self.step = self.taken = self.filled = self.done_eps = self.updates = 0
        self.debt = 0.0
        self.last_metrics: dict = {}

    @property
    def finished(self) -> bool:
        return self.step >= self.n_steps

    def advance(self) -> list[tuple[int, dict[str, np.ndarray]]]:
        """One vector step (and the updates it pays for): the episodes it finished, as (episode index in the
        run, {key: [T, ...] arrays}), in order of completion; their first row is run row `index * T`."""
        cfg, T, rel = self.rnd_cfg, self.T, self.step - self.offsets  # rel [n_envs]: steps since first reset
        active = np.flatnonzero((rel >= 0) & (rel < self.per_env * T))
        t = rel[active] % T  # [k] step within the episode
        starting = active[t == 0]
        if len(starting):
            self.obs[starting] = self.venv.reset_some(starting)
        if self.learner is None or self.taken < cfg.seed_steps:
            action = torch.rand((self.n_envs, ACTION_DIM), generator=self.gen).numpy() * 2 - 1
        else:
            action = self.learner.act(torch.as_tensor(self.obs, device=self.dev)).cpu().numpy()
        next_obs = self.venv.step_some(active, action[active])
        self.ep["observation"][active, t], self.ep["action"][active, t] = self.obs[active], action[active]
        self.ep["next_observation"][active, t] = next_obs
        self.obs[active] = next_obs
        self.taken += len(active)
        finished = []
        for i in active[t == T - 1]:  # finished episodes enter the replay, in order of completion
            sl = slice(self.filled % len(self.ring["observation"]), None)
            for k, v in self.ep.items():
                self.ring[k][sl][:T] = v[i]
            finished.append((self.done_eps, {k: v[i].copy() for k, v in self.ep.items()}))
            self.filled, self.done_eps = self.filled + T, self.done_eps + 1
        # learn once the random seed steps are taken and a finished episode is in the replay
        if self.learner is not None and self.taken >= cfg.seed_steps and self.filled:
            self.debt += len(active) / cfg.update_every
            cap = len(self.ring["observation"])
            while self.debt >= 1:
                self.debt -= 1
                idx = _sample_nstep(self.rng, max(0, self.filled - cfg.replay_size), self.filled, cfg.nstep,
                                    cfg.batch_size, T)  # run rows
                batch = [torch.as_tensor(a, device=self.dev) for a in
                         (self.ring["observation"][idx % cap], self.ring["action"][idx % cap],
                          self.ring["next_observation"][(idx + cfg.nstep - 1) % cap])]
                self.last_metrics = self.learner.update(*batch, self.disc)
                self.updates += 1
        self.step += 1
        return finished

    def state_dict(self) -> dict:
        """The whole loop state (agent, replay ring, open episodes, environments, every generator)."""
        return {"step": self.step, "taken": self.taken, "filled": self.filled, "done_eps": self.done_eps,
                "updates": self.updates, "debt": self.debt,
                "ring": {k: torch.from_numpy(v.copy()) for k, v in self.ring.items()},
                "ep": {k: torch.from_numpy(v.copy()) for k, v in self.ep.items()},
                "obs": torch.from_numpy(self.obs.copy()), "rng": self.rng.bit_generator.state,
                "gen": self.gen.get_state(), "envs": self.venv.state_dict(),
                "agent": self.learner.state_dict() if self.learner is not None else None}

    def load_state_dict(self, state: dict) -> None:
        for k in ("step", "taken", "filled", "done_eps", "updates"):
            setattr(self, k, int(state[k]))
        self.debt = float(state["debt"])
        for k in self.KEYS:
            self.ring[k][...] = state["ring"][k].numpy()
            self.ep[k][...] = state["ep"][k].numpy()
        self.obs[...] = state["obs"].numpy()
        self.rng.bit_generator.state = state["rng"]
        self.gen.set_state(state["gen"])
        self.venv.load_state_dict(state["envs"])
        if self.learner is not None:
            self.learner.load_state_dict(state["agent"])

    def meta(self, agent: str, seed: int, stagger: bool, starts: str, action_repeat: int, steps: int) -> dict:
        """The dataset metadata of this run (keys that are not the default recorded only where set)."""
        ctx = self.ctx
        meta = {"context": ctx.name, "obstacles": [dataclasses.asdict(b) for b in ctx.obstacles], "seed": seed,
                "agent": agent, "rnd": dataclasses.asdict(self.rnd_cfg) if self.learner else None, "steps": steps,
                "n_envs": self.n_envs, "stagger": stagger, "updates": self.updates}
        if ctx.spawn is not None:  # recorded only where set, so the files of contexts without one keep their bytes
            meta["spawn"] = [list(c) for c in ctx.spawn]
        if starts != "spawn":  # recorded only when not the default, so spawn-start files keep their bytes
            meta["starts"] = starts
        if action_repeat != 1:  # likewise
            meta["action_repeat"] = action_repeat
        return meta


def collect(context: str | envs.Context, steps: int, n_envs: int = 16, seed: int = 0, agent: str = "rnd",
            rnd_cfg: RNDConfig | None = None, device: str = "auto", progress: bool = True,
            stagger: bool = True, starts: str = "spawn", action_repeat: int = 1) -> Dataset:
    """Reward-free collection of >= `steps` transitions (whole 1000-step episodes) in `context`: every
    transition of a `Collector` run, in order of completion.

    With n_envs = 1 this is URLB's single-environment loop. Episodes start in the spawn square or, with
    `starts="free"`, anywhere in the context's reachable free space (`envs.STARTS`). With `action_repeat`
    k > 1 the agent decides every k physics steps (`envs.VectorEnv`): a transition is one decision, an
    episode 1000 / k of them, and `steps` counts decisions.
    """
    T = envs.decisions_per_episode(action_repeat)
    run = Collector(context, -(-steps // (n_envs * T)), n_envs, seed, agent, rnd_cfg, device, stagger, starts,
                    action_repeat)
    buf = {k: np.zeros((run.total, *shape), dtype) for k, (shape, dtype) in SCHEMA.items()}
    t0 = time.perf_counter()
    bar = tqdm(total=run.total, desc=f"collect {run.ctx.name} ({agent})", unit="tr", disable=not progress,
               mininterval=2)
    while not run.finished:
        for e, arrays in run.advance():
            sl = slice(e * T, (e + 1) * T)
            for k, v in arrays.items():
                buf[k][sl] = v
            buf["episode"][sl], buf["step"][sl] = e, np.arange(T)
            bar.update(T)
        if run.step % 500 == 0 and run.last_metrics:
            bar.set_postfix({k: f"{float(v):.3g}" for k, v in run.last_metrics.items()}, refresh=False)
    bar.close()
    ds = Dataset(**buf, meta=run.meta(agent, seed, stagger, starts, action_repeat, run.total))
    ds.timing = {"seconds": round(time.perf_counter() - t0, 2), "code_version": code_version(), **common.machine_info()}
    return ds


def collect_cached(context: envs.Context, steps: int, cfg: DataConfig, cache_dir: str | os.PathLike,
                   agent: str | None = None, progress: bool = True, action_repeat: int = 1) -> Dataset:
    """`collect`, resumable per context: a finished collection is cached under a hash of its settings
    (the context's geometry included) and of the code that collects it (`common.code_digest` of this module
    and what it imports), so a re-run after an interruption skips what is already done, and a change to the
    collector's code collects afresh. Its timing is kept beside it (`.json`), not in the dataset, so
    identical collections are identical files."""
    agent = agent or cfg.agent
    key = {"context": context.key(), "steps": steps, "n_envs": cfg.n_envs, "seed": cfg.seed,
           "agent": agent, "rnd": dataclasses.asdict(cfg.rnd) if agent == "rnd" else None,
           "stagger": cfg.stagger, "starts": cfg.starts_of(context), "code": common.code_digest(COLLECTION_CODE)}
    if action_repeat != 1:  # keyed only when set, so the cache of action-repeat-1 collections keeps its names
        key["action_repeat"] = action_repeat
    starts = key["starts"]
    path = Path(cache_dir) / f"{context.name}-{agent}-{common.config_hash(key)}.npz"
    timing_path = path.with_suffix(".json")
    if path.exists():
        try:
            ds = load_dataset(path)
            ds.timing = {**(common.read_json(timing_path) if timing_path.exists() else {}), "from_cache": True}
            return ds
        except DatasetError as e:  # a corrupt cache entry is re-collected, never trusted
            print(f"ignoring cache entry: {e}")
    ds = collect(context, steps, cfg.n_envs, cfg.seed, agent, cfg.rnd, cfg.device, progress, cfg.stagger, starts,
                 action_repeat)
    save_dataset(path, ds)
    common.write_json(timing_path, ds.timing)
    return ds


def _collect_job(args: tuple) -> Dataset:
    context, steps, cfg, cache_dir, agent, action_repeat = args
    return collect_cached(context, steps, cfg, cache_dir, agent, progress=False, action_repeat=action_repeat)


def collect_many(jobs: list[tuple[envs.Context, int, str | None]], cfg: DataConfig,
                 cache_dir: str | os.PathLike, progress: bool = True, action_repeat: int = 1) -> list[Dataset]:
    """`collect_cached` for several (context, steps, agent) jobs, `cfg.workers` processes side by side
    (every job deciding every `action_repeat` physics steps).

    Each worker runs one collection at a time with one torch thread, so a collection's result does not
    depend on how many run at once (bit-identical to `workers: 1`, `runtime.threads: 1`).
    """
    if cfg.workers <= 1:
        return [collect_cached(c, s, cfg, cache_dir, a, progress, action_repeat) for c, s, a in jobs]
    return common.map_processes(_collect_job, [(c, s, cfg, cache_dir, a, action_repeat) for c, s, a in jobs],
                                cfg.workers, desc="collections", progress=progress)


def binned_mean(xy: np.ndarray, values: np.ndarray, cell: float) -> np.ndarray:
    """[ny, nx] mean of `values` [n] over positions xy [n, 2] binned on `envs.grid_centers(cell)` (NaN if empty)."""
    s, c = _binned_sums(xy, values, cell)
    return np.where(c > 0, s / np.maximum(c, 1), np.nan)
