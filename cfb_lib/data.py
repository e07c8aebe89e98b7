"""Reward-free exploration datasets: collection, file format, ExORL loader, sub-samples and coverage.

A dataset is one compressed `.npz` per context with the transitions (observation, action,
next_observation), the physics state at each observation, the episode index and step, and a JSON
metadata record. Rewards are not stored: any task's reward is computed from (next_observation, action)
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
from cfb_lib import common, envs
from cfb_lib.rnd import RNDAgent, RNDConfig

OBS_DIM, ACTION_DIM = 4, 2
# key -> (trailing shape, dtype) of every array in a dataset file
SCHEMA = {
    "observation": ((OBS_DIM,), np.float32),
    "action": ((ACTION_DIM,), np.float32),
    "next_observation": ((OBS_DIM,), np.float32),
    "physics": ((4,), np.float64),
    "episode": ((), np.int32),
    "step": ((), np.int32),
}


@dataclasses.dataclass
class DataConfig:
    """The `data` stage: which datasets to collect, with which agent and budget."""

    train_steps: int = 5_000_000
    """transitions collected in the train context (ExORL's RND buffer has 10M; the paper's test sets 5M)"""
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
    exorl_dir: str | None = None
    """folder of ExORL's point_mass_maze RND buffer (per-episode .npz); if set it is the train dataset"""
    device: str = "auto"
    """torch device of the RND agent: auto, cpu or cuda"""

    def __post_init__(self) -> None:
        for name in ("train_steps", "test_steps", "n_envs", "inference_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"data.{name} must be positive, got {getattr(self, name)}")
        if self.agent not in ("rnd", "random"):
            raise ValueError(f"data.agent must be 'rnd' or 'random', got {self.agent!r}")


@dataclasses.dataclass
class Dataset:
    """Transitions of one context; arrays share their first dimension N."""

    observation: np.ndarray  # [N, 4] float32
    action: np.ndarray  # [N, 2] float32
    next_observation: np.ndarray  # [N, 4] float32
    physics: np.ndarray  # [N, 4] float64, physics state at `observation`
    episode: np.ndarray  # [N] int32
    step: np.ndarray  # [N] int32, time step within the episode
    meta: dict = dataclasses.field(default_factory=dict)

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
    """cfb_lib version plus the git commit when available."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).parent, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        sha = ""
    return f"{cfb_lib.__version__}+{sha}" if sha else cfb_lib.__version__


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or does not match the expected format."""


def save_dataset(path: str | os.PathLike, ds: Dataset) -> Path:
    """Validate and write `ds` atomically as a compressed .npz with its metadata as JSON."""
    _validate(ds.arrays(), str(path))
    return common.atomic_savez(path, **ds.arrays(), meta=np.array(json.dumps(ds.meta, sort_keys=True)))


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
    _validate(arrays, str(path))
    try:
        meta = json.loads(str(arrays.pop("meta"))) if "meta" in arrays else {}
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: metadata is not valid JSON ({e})") from e
    return Dataset(**{k: arrays[k] for k in SCHEMA}, meta=meta)


def load_exorl(folder: str | os.PathLike, max_episodes: int | None = None) -> Dataset:
    """ExORL's RND buffer: per-episode .npz files (observation/action/reward/discount/physics, row 0 a dummy).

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
                obs, act, phys = f["observation"], f["action"], f["physics"]
        except KeyError as e:
            raise DatasetError(f"{fname}: ExORL episode lacks key {e}") from e
        except Exception as e:  # noqa: BLE001
            raise DatasetError(f"{fname}: unreadable ExORL episode ({type(e).__name__}: {e})") from e
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM or act.shape != (len(obs), ACTION_DIM) or len(phys) != len(obs):
            raise DatasetError(f"{fname}: unexpected shapes observation {obs.shape}, action {act.shape}, "
                               f"physics {phys.shape}")
        T = len(obs) - 1
        parts["observation"].append(obs[:-1].astype(np.float32))
        parts["action"].append(act[1:].astype(np.float32))
        parts["next_observation"].append(obs[1:].astype(np.float32))
        parts["physics"].append(phys[:-1, :4].astype(np.float64))
        parts["episode"].append(np.full(T, ep, np.int32))
        parts["step"].append(np.arange(T, dtype=np.int32))
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    _validate(arrays, str(folder))
    meta = {"context": "train", "agent": "exorl_rnd", "source": folder.name, "episodes": len(files),
            "steps": len(arrays["observation"]), "code_version": code_version()}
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


def _sample_nstep(rng: np.random.Generator, lo: int, filled: int, n_envs: int, nstep: int,
                  batch: int) -> np.ndarray:
    """Indices of rows whose n-step successor (same env, +nstep-1 rows of n_envs) is in the same episode."""
    out = np.empty(0, dtype=np.int64)
    while len(out) < batch:
        i = rng.integers(lo, filled, size=2 * batch)
        t = (i // n_envs) % envs.EPISODE_STEPS
        ok = (t + nstep - 1 < envs.EPISODE_STEPS) & (i + (nstep - 1) * n_envs < filled)
        out = np.concatenate([out, i[ok]])
    return out[:batch]


def collect(context: str | envs.Context, steps: int, n_envs: int = 16, seed: int = 0, agent: str = "rnd",
            rnd_cfg: RNDConfig | None = None, device: str = "auto", progress: bool = True) -> Dataset:
    """Reward-free collection of >= `steps` transitions (whole 1000-step episodes) in `context`.

    `n_envs` environments step side by side with one batched actor forward; the agent (RND) learns online
    with one update per `rnd_cfg.update_every` transitions. Rows are stored in (round, step, env) order.
    """
    ctx = envs.get_context(context)
    rnd_cfg = rnd_cfg or RNDConfig()
    dev = common.get_device(device)
    rounds = -(-steps // (n_envs * envs.EPISODE_STEPS))
    total = rounds * n_envs * envs.EPISODE_STEPS
    buf = {k: np.zeros((total, *shape), dtype) for k, (shape, dtype) in SCHEMA.items()}
    rng = np.random.default_rng(seed)
    venv = envs.VectorEnv(ctx, ctx.task or envs.TASKS[0], n=n_envs, seed=seed * 100_003)
    learner = RNDAgent(rnd_cfg, OBS_DIM, ACTION_DIM, dev, seed) if agent == "rnd" else None
    gen = torch.Generator().manual_seed(seed)
    disc = torch.full((rnd_cfg.batch_size, 1), (rnd_cfg.discount ** rnd_cfg.nstep), device=dev)
    filled, debt, updates, t0 = 0, 0.0, 0, time.perf_counter()
    bar = tqdm(total=total, desc=f"collect {ctx.name} ({agent})", unit="tr", disable=not progress, mininterval=2)
    last_metrics: dict = {}
    for r in range(rounds):
        obs = venv.reset()
        for t in range(envs.EPISODE_STEPS):
            if learner is None or filled < rnd_cfg.seed_steps:
                action = torch.rand((n_envs, ACTION_DIM), generator=gen).numpy() * 2 - 1
            else:
                action = learner.act(torch.as_tensor(obs, device=dev)).cpu().numpy()
            sl = slice(filled, filled + n_envs)
            buf["physics"][sl] = venv.physics_states()
            next_obs, _, _ = venv.step(action)
            buf["observation"][sl], buf["action"][sl], buf["next_observation"][sl] = obs, action, next_obs
            buf["episode"][sl] = r * n_envs + np.arange(n_envs)
            buf["step"][sl] = t
            filled += n_envs
            obs = next_obs
            # learn once the random seed steps are done and an n-step successor can be sampled
            if learner is not None and filled >= max(rnd_cfg.seed_steps, (rnd_cfg.nstep + 1) * n_envs):
                debt += n_envs / rnd_cfg.update_every
                while debt >= 1:
                    debt -= 1
                    idx = _sample_nstep(rng, max(0, filled - rnd_cfg.replay_size), filled, n_envs,
                                        rnd_cfg.nstep, rnd_cfg.batch_size)
                    nidx = idx + (rnd_cfg.nstep - 1) * n_envs
                    batch = [torch.as_tensor(a, device=dev) for a in
                             (buf["observation"][idx], buf["action"][idx], buf["next_observation"][nidx])]
                    last_metrics = learner.update(*batch, disc)
                    updates += 1
            if t % 100 == 99:
                bar.update(100 * n_envs)
                if last_metrics:
                    bar.set_postfix({k: f"{float(v):.3g}" for k, v in last_metrics.items()}, refresh=False)
    bar.close()
    seconds = time.perf_counter() - t0
    meta = {"context": ctx.name, "obstacles": [dataclasses.asdict(b) for b in ctx.obstacles], "seed": seed,
            "agent": agent, "rnd": dataclasses.asdict(rnd_cfg) if learner else None, "steps": total,
            "n_envs": n_envs, "updates": updates, "seconds": round(seconds, 2), "code_version": code_version()}
    return Dataset(**buf, meta=meta)


def collect_cached(context: envs.Context, steps: int, cfg: DataConfig, cache_dir: str | os.PathLike,
                   agent: str | None = None, progress: bool = True) -> Dataset:
    """`collect`, resumable per context: a finished collection is cached under a hash of its settings
    (the context's geometry included), so a re-run after an interruption skips what is already done."""
    agent = agent or cfg.agent
    key = {"context": dataclasses.asdict(context), "steps": steps, "n_envs": cfg.n_envs, "seed": cfg.seed,
           "agent": agent, "rnd": dataclasses.asdict(cfg.rnd) if agent == "rnd" else None}
    path = Path(cache_dir) / f"{context.name}-{agent}-{common.config_hash(key)}.npz"
    if path.exists():
        try:
            return load_dataset(path)
        except DatasetError as e:  # a corrupt cache entry is re-collected, never trusted
            print(f"ignoring cache entry: {e}")
    ds = collect(context, steps, cfg.n_envs, cfg.seed, agent, cfg.rnd, cfg.device, progress)
    save_dataset(path, ds)
    return ds


def binned_mean(xy: np.ndarray, values: np.ndarray, cell: float) -> np.ndarray:
    """[ny, nx] mean of `values` [n] over positions xy [n, 2] binned on `envs.grid_centers(cell)` (NaN if empty)."""
    s, c = _binned_sums(xy, values, cell)
    return np.where(c > 0, s / np.maximum(c, 1), np.nan)
