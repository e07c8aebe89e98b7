"""One evaluation protocol for every method: rollouts in any context, per-episode returns, rliable statistics.

A policy is any callable mapping observations [n, 4] float32 to actions [n, 2] in [-1, 1] (FB and TD7
policies use their mean action). Episodes last 1000 steps; the return is the summed per-step reward, so
the maximum is 1000. Statistics follow the paper ([1] = Agarwal et al., rliable): the interquartile mean
with a 95 % stratified bootstrap confidence interval, with fixed reps and random state.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Sequence

import numpy as np

from cfb_lib import envs, planner

Policy = Callable[[np.ndarray], np.ndarray]


@dataclasses.dataclass
class EnvConfig:
    """The evaluation reward shared by all stages."""

    reward: str = "dense"
    """reward of the reach tasks: dense (default), sparse (ExORL's), linear or cone"""
    dense_margin: float = envs.DEFAULT_DENSE_MARGIN
    """distance scale (m) of the reward: the dense reward's gaussian margin, the cone reward's radius"""
    action_repeat: int = 1
    """physics steps each decision is held (rewards summed over them; 1: the paper's, one action per 20 ms step)"""

    def __post_init__(self) -> None:
        envs.check_action_repeat(self.action_repeat)
        if self.reward not in envs.REWARDS:
            raise ValueError(f"env.reward must be one of {envs.REWARDS}, got {self.reward!r}")
        if self.dense_margin <= 0:
            raise ValueError(f"env.dense_margin must be positive, got {self.dense_margin}")


@dataclasses.dataclass
class EvalConfig:
    """Rollouts and statistics of the evaluation protocol."""

    rollouts: int = 10
    """episodes per (method, seed, context, task), run side by side"""
    bootstrap_reps: int = 50_000
    """stratified-bootstrap resamples of the confidence intervals"""
    bootstrap_seed: int = 0
    """random state of the bootstrap (fixed, so tables are reproducible byte for byte)"""
    eval_seed: int = 10_000
    """first environment seed of evaluation episodes (spawns differ from training data)"""
    curve_rollouts: int = 5
    """episodes per task of the periodic evaluations during training (learning curves)"""
    fb_action: str | None = None
    """how FB and CFB act: actor, average (the Polyak-averaged actor), greedy (argmax of the critic over a 7 x 7
    action grid plus the actor's action); None: the model's default (average if trained with fb.actor_ema > 0)"""

    def __post_init__(self) -> None:
        if self.rollouts <= 0 or self.bootstrap_reps <= 0:
            raise ValueError("evaluation.rollouts and evaluation.bootstrap_reps must be positive")
        if self.fb_action not in (None, "actor", "average", "greedy"):
            raise ValueError(f"evaluation.fb_action must be null, actor, average or greedy, got {self.fb_action!r}")


def rollout(policy: Policy, context: str | envs.Context, task: str, episodes: int = 10, seed: int = 0,
            reward: str = "dense", margin: float = envs.DEFAULT_DENSE_MARGIN,
            record: bool = False, action_repeat: int = 1) -> dict[str, np.ndarray]:
    """Run `episodes` episodes side by side: {"returns": [episodes]}, plus with `record`
    "obs" [episodes, T + 1, 4] and "actions" [episodes, T, 2], T = 1000 / action_repeat decisions."""
    venv = envs.VectorEnv(context, task, n=episodes, seed=seed, reward=reward, margin=margin,
                          action_repeat=action_repeat)
    obs = venv.reset()
    total = np.zeros(episodes)
    seen, acts = [obs], []
    while True:
        action = np.clip(np.asarray(policy(obs), dtype=np.float64), -1.0, 1.0)
        obs, rew, last = venv.step(action)
        total += rew
        if record:
            seen.append(obs)
            acts.append(action)
        if last:
            break
    out = {"returns": total}
    if record:
        out["obs"], out["actions"] = np.stack(seen, axis=1), np.stack(acts, axis=1)
    return out


def evaluate(policy: Policy, context: str | envs.Context, task: str, episodes: int = 10, seed: int = 0,
             reward: str = "dense", margin: float = envs.DEFAULT_DENSE_MARGIN, action_repeat: int = 1) -> np.ndarray:
    """Per-episode returns [episodes] of `policy` on (context, task)."""
    return rollout(policy, context, task, episodes, seed, reward, margin, action_repeat=action_repeat)["returns"]


def curve_eval(policy_of: Callable[[Any], Policy], context: str | envs.Context, task: str,
               env_cfg: "EnvConfig", eval_cfg: "EvalConfig") -> Callable[[Any, int], dict]:
    """A learning-curve evaluation for a trainer's `eval_fn(agent, step)`: the mean return of
    `policy_of(agent)` over `curve_rollouts` episodes on the curve spawns (seed `eval_seed` + 1,000,000, apart
    from the final evaluation's). It lives here, not beside the trainer, so that the trainer's code digest
    (what keys a stored oracle) does not cover the evaluation code."""

    def eval_fn(agent: Any, step: int) -> dict:
        r = evaluate(policy_of(agent), context, task, eval_cfg.curve_rollouts, eval_cfg.eval_seed + 1_000_000,
                     env_cfg.reward, env_cfg.dense_margin, env_cfg.action_repeat)
        return {"return": float(np.mean(r))}

    return eval_fn


def return_records(method: str, context: str, task: str, seed: int, returns: Sequence[float]) -> list[dict]:
    """Rows of a per-episode returns metrics file (one row per episode)."""
    return [{"method": method, "context": context, "task": task, "seed": int(seed), "episode": i,
             "return": float(r)} for i, r in enumerate(returns)]


def iqm(x: np.ndarray) -> float:
    """Interquartile mean (25 % trimmed mean over all values), rliable's aggregate_iqm."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(np.asarray(x, dtype=float).reshape(-1, 1)))


class _seeded_global_numpy:
    """rliable 1.2's StratifiedBootstrap draws its resamples from the *global* numpy RNG (its random_state
    only reaches arch's unused generator), so the global RNG is seeded here and restored afterwards."""

    def __init__(self, seed: int):
        self.seed = seed

    def __enter__(self):
        self.state = np.random.get_state()
        np.random.seed(self.seed)

    def __exit__(self, *exc):
        np.random.set_state(self.state)


def iqm_ci(scores: np.ndarray, reps: int = 50_000, seed: int = 0) -> tuple[float, float, float]:
    """(IQM, CI low, CI high) of scores [runs] or [runs, tasks] with a 95 % stratified bootstrap (rliable)."""
    from rliable import library as rly
    from rliable import metrics

    s = np.asarray(scores, dtype=float)
    s = s.reshape(-1, 1) if s.ndim == 1 else s
    with _seeded_global_numpy(seed):
        point, interval = rly.get_interval_estimates(
            {"m": s}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps,
            random_state=np.random.RandomState(seed))
    return float(point["m"][0]), float(interval["m"][0, 0]), float(interval["m"][1, 0])


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int = 50_000, seed: int = 0,
                               resolution: float = 0.01) -> tuple[float, float, float]:
    """P(X > Y) with a 95 % stratified bootstrap CI (rliable); x, y: [runs] or [runs, tasks].

    Returns are rounded to `resolution` first, so that episodes which both score about nothing (the dense
    reward's tails give returns like 1e-80 vs 1e-60) count as ties (1/2) instead of as improvements.
    """
    from rliable import library as rly
    from rliable import metrics

    if not resolution > 0:
        raise ValueError(f"resolution must be > 0, got {resolution!r}")
    x = np.round(np.asarray(x, float).reshape(len(x), -1) / resolution) * resolution
    y = np.round(np.asarray(y, float).reshape(len(y), -1) / resolution) * resolution
    with _seeded_global_numpy(seed):
        point, interval = rly.get_interval_estimates(
            {"p": (x, y)}, metrics.probability_of_improvement, reps=reps,
            random_state=np.random.RandomState(seed))
    lo, hi = np.ravel(interval["p"])  # interval is [[low], [high]]
    return float(point["p"]), float(lo), float(hi)


def flat_from(steps: Sequence[int], returns: Sequence[float], scale: float, tol: float = 0.1,
              min_points: int = 2) -> int | None:
    """The first evaluation step T from which a learning curve is flat over the last quarter of training.

    A run stopped at T is flat when the mean return of its evaluations in (3T/4, T] differs from the mean of
    those in (T/2, 3T/4] by at most tol·scale (scale: the cell's ceiling, e.g. the planner's return), each
    quarter holding at least `min_points` evaluations. Returns the smallest evaluated T at which this holds
    and keeps holding at every later evaluation step of the curve; None if the curve's own end is not flat.
    """
    t = np.asarray(steps, dtype=float)
    r = np.asarray(returns, dtype=float)
    if t.shape != r.shape or t.ndim != 1 or np.any(np.diff(t) <= 0):
        raise ValueError("flat_from: steps and returns must be 1-D, of equal length, steps increasing")
    flat = []
    for end in t:
        last, prev = r[(t > 0.75 * end) & (t <= end)], r[(t > 0.5 * end) & (t <= 0.75 * end)]
        flat.append(len(last) >= min_points and len(prev) >= min_points
                    and abs(last.mean() - prev.mean()) <= tol * scale)
    if not flat or not flat[-1]:
        return None
    i = len(flat) - 1
    while i > 0 and flat[i - 1]:
        i -= 1
    return int(t[i])


def window_change(steps: Sequence[int], returns: Sequence[float], end: int, window: int) -> tuple[float, int]:
    """(change, n): the mean return of the evaluations in (end - window/2, end] minus the mean of those in
    (end - window, end - window/2], and the fewer of the two halves' evaluation counts. A curve is flat over
    its last `window` updates when |change| is small against its scale (FB's plateau test, 100k updates).
    NaN when a half holds no evaluation."""
    t = np.asarray(steps, dtype=float)
    r = np.asarray(returns, dtype=float)
    if t.shape != r.shape or t.ndim != 1 or window <= 0:
        raise ValueError("window_change: steps and returns must be 1-D and of equal length, window > 0")
    mid = end - window / 2
    last, prev = r[(t > mid) & (t <= end)], r[(t > end - window) & (t <= mid)]
    n = min(len(last), len(prev))
    return (float(last.mean() - prev.mean()) if n else float("nan")), n


def evaluate_tasks(policy_for: Callable[[str], Policy], context: str | envs.Context, tasks: Sequence[str],
                   episodes: int, seed: int, env_cfg: EnvConfig) -> dict[str, np.ndarray]:
    """Per-episode returns {task: [episodes]} of the policy `policy_for(task)` on each task in `context`."""
    return {t: evaluate(policy_for(t), context, t, episodes, seed, env_cfg.reward, env_cfg.dense_margin,
                        env_cfg.action_repeat) for t in tasks}


TABLE_COLUMNS = ["context", "task", "method", "iqm", "ci_low", "ci_high", "n_runs", "n_seeds", "iqm_seed_mean"]


def summarize(returns, reps: int = 50_000, seed: int = 0):
    """Table-1 rows from per-episode returns (a DataFrame with method, context, task, seed, return).

    Per (context, task, method): the IQM over all seeds x rollouts with a 95 % stratified-bootstrap CI
    (rliable), and, as in the paper's text, the mean over seeds of each seed's IQM.
    """
    import pandas as pd

    rows = []
    for (context, task, method), g in returns.groupby(["context", "task", "method"], sort=False):
        point, lo, hi = iqm_ci(g["return"].to_numpy(), reps, seed)
        rows.append({"context": context, "task": task, "method": method, "iqm": point, "ci_low": lo, "ci_high": hi,
                     "n_runs": len(g), "n_seeds": g["seed"].nunique(),
                     "iqm_seed_mean": float(g.groupby("seed")["return"].apply(iqm).mean())})
    return pd.DataFrame(rows, columns=TABLE_COLUMNS)


TOP_SPEED = 0.002
"""the ball's top speed in metres per control step (terminal speed 0.1 m/s x 0.02 s)"""


DETOUR_FACTOR = 1.2
"""a cell is a detour cell when its free path to the target is longer than this times the straight line"""


def _value_grid(context: envs.Context, task: str, cell: float, region: str):
    """The planner's free-path grid: X, Y [ny, nx] cell centres, dist [ny, nx] free path (m), ok (reachable,
    finite path) and sel (ok, restricted to `region`)."""
    if region not in ("all", "detour"):
        raise ValueError(f"region must be 'all' or 'detour', got {region!r}")
    xs, ys = envs.grid_centers(cell)
    X, Y = np.meshgrid(xs, ys)
    _, dist = planner.waypoint_field(context, task, cell=cell)
    ok = envs.reachable_mask(context, cell) & np.isfinite(dist)
    sel = ok
    if region == "detour":
        tx, ty = envs.TARGETS[envs.check_task(task)]
        sel = ok & (dist > DETOUR_FACTOR * np.hypot(X - tx, Y - ty) + cell)
    return X, Y, dist, ok, sel


def true_values(context: str | envs.Context, task: str, cell: float = 0.02, discount: float = 0.99,
                region: str = "all") -> tuple[np.ndarray, np.ndarray]:
    """(positions [m, 2], gamma^(steps to the target) [m]) on the reachable grid cells of `context`.

    Steps are the planner's shortest free path length over the ball's top speed: a lower bound of the
    time to the target, so these values are an optimistic but correctly ranked value map. region='detour'
    keeps only the cells whose free path exceeds DETOUR_FACTOR x the straight line (a wall is in the way).
    """
    X, Y, dist, _, sel = _value_grid(envs.get_context(context), task, cell, region)
    return np.stack([X[sel], Y[sel]], -1), discount ** (dist[sel] / TOP_SPEED)


def value_map_correlation(value_fn: Callable[[np.ndarray], np.ndarray], context: str | envs.Context, task: str,
                          cell: float = 0.02, discount: float = 0.99) -> float:
    """Spearman correlation between a learnt value map and the true one (`true_values`) at zero velocity.

    `value_fn(obs [m, 4]) -> [m]`. A graded diagnostic: it rises before any rollout reaches the target.
    It is high (0.94) even for a myopic "closer is better" map; `value_map_ascent` is the sharper test.
    """
    from scipy.stats import spearmanr

    xy, v = true_values(context, task, cell, discount)
    obs = np.concatenate([xy, np.zeros_like(xy)], -1).astype(np.float32)  # [m, 4]
    est = np.asarray(value_fn(obs), dtype=np.float64).reshape(-1)
    if not np.isfinite(est).all():
        raise ValueError("value_map_correlation: the value map holds NaN or inf")
    if np.ptp(est) == 0:
        return 0.0  # a constant map ranks nothing
    return float(spearmanr(est, v).statistic)


def value_map_ascent(value_fn: Callable[[np.ndarray], np.ndarray], context: str | envs.Context, task: str,
                     cell: float = 0.02, region: str = "detour") -> float:
    """Share of grid cells where greedy ascent on the learnt value map goes the right way round the walls.

    For each reachable cell of `region` ('detour': a wall blocks the straight line to the target; 'all'),
    the reachable 4-neighbour with the highest learnt value (zero velocity) must be strictly closer to the
    target along the planner's free path. The true map scores 1; a myopic "closer is better" map fails
    where the straight line runs into a wall. `value_fn(obs [m, 4]) -> [m]`.
    """
    X, Y, dist, ok, sel = _value_grid(envs.get_context(context), task, cell, region)
    if not sel.any():
        return float("nan")
    grid_obs = np.stack([X[ok], Y[ok], np.zeros(ok.sum()), np.zeros(ok.sum())], -1).astype(np.float32)  # [m, 4]
    est = np.asarray(value_fn(grid_obs), dtype=np.float64).reshape(-1)
    if not np.isfinite(est).all():
        raise ValueError("value_map_ascent: the value map holds NaN or inf")
    V = np.full(ok.shape, -np.inf)
    V[ok] = est
    iy, ix = np.nonzero(sel)
    right = counted = 0
    for y, x in zip(iy, ix):
        best, best_d, closer = -np.inf, np.inf, False
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            ny, nx = y + dy, x + dx
            if 0 <= ny < ok.shape[0] and 0 <= nx < ok.shape[1] and ok[ny, nx]:
                closer |= dist[ny, nx] < dist[y, x]
                if V[ny, nx] > best:
                    best, best_d = V[ny, nx], dist[ny, nx]
        if closer:  # the target's own cell has no way down and is not counted
            counted += 1
            right += best_d < dist[y, x]
    return float(right / counted) if counted else float("nan")


CALIBRATION_REWARDS = ("dense", "sparse", "linear")  # the data stage's calibration columns


def calibration_table(contexts: dict[str, envs.Context], episodes: int = 20, seed: int = 0,
                      margin: float = envs.DEFAULT_DENSE_MARGIN,
                      forms: dict[str, tuple[str, float]] | None = None) -> list[dict]:
    """Mean return of the planner and the straight-line controller for every (context, task) and reward.

    Each controller is rolled out once per (context, task); the returns under every reward are computed
    from the recorded (next state, action) pairs, which is exact because rewards are functions of them.
    `forms` names the rewards as {column: (kind, margin)}; by default the data stage's columns (every
    kind of CALIBRATION_REWARDS at `margin`). Always one action per physics step (a calibration of the
    reward forms, whatever `env.action_repeat` the stages use).
    """
    forms = forms or {kind: (kind, margin) for kind in CALIBRATION_REWARDS}
    rows = []
    for name, ctx in contexts.items():
        for task in envs.TASKS:
            row = {"context": name, "task": task, "context_task": ctx.task == task}
            for ctrl, policy in (("planner", planner.shortest_path(ctx, task)), ("straight", planner.straight_line(task))):
                out = rollout(policy, ctx, task, episodes, seed, margin=margin, record=True)
                for col, (kind, m) in forms.items():
                    r = envs.reward(task, out["obs"][:, 1:], out["actions"], kind, m).sum(1)
                    row[f"{ctrl}_{col}"] = float(r.mean())
            rows.append(row)
    return rows
