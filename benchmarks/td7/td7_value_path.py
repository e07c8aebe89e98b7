"""Why the TD7 oracle scores 0 where the planner scores: its value along the planner's path (docs/td7_study.md).

    python benchmarks/td7/td7_value_path.py --context middle_right --seed 0 --steps 64000 [--set discount=0.995]
    python benchmarks/td7/td7_value_path.py --context top_middle --seed 0 --steps 192000 --root data/study/td7_192k \
        --label column192k_seed0   # a finished oracle of the 192k column: loaded, not trained

Trains (or resumes) the oracle of (context, its task) in the `td7@<seed>` stage's checkpoint folder (or under `--root`) for the
default `td7` section with each `--set key=value` applied (a changed setting gets its own folder, so a lever
trial never touches the stage's run), up to `--steps` updates, with the stage's curve evaluation. Then, for
the oracle at that update:

- the planner and the oracle are rolled out from the evaluation spawns (`--episodes`);
- along the planner's paths: V(s) = min Q(s, π(s)) and Q(s, a_planner) of the oracle's critic, and the
  planner's discounted return-to-go G_t (its tail after the time limit bootstrapped as r_T / (1 - γ)), a
  lower bound of the optimal value that V should approach if the value has propagated;
- the data on those paths: the share of the dataset's states within `--radius` of a path point, and per
  path point the number of dataset states within that radius;
- the value map V(x, y) of the ball at rest.

Writes results/td7_value_path/<context>_seed<s>_<label>_<update>.json and
figures/td7_value_path_<context>_<label>.png / .pdf. `--label` names the trial (default: "default" or the
`--set` values).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from scipy.spatial import cKDTree

from cfb_lib import common, config, data, envs, evaluation as ev, planner, plots
from cfb_lib import td7 as td7_lib

DECILES = np.linspace(0.0, 1.0, 11)


def return_to_go(rewards: np.ndarray, discount: float) -> np.ndarray:
    """rewards [E, T] -> G [E, T]: Σ_k γ^k r_{t+k}, the tail after T bootstrapped as r_{T-1} / (1 - γ)."""
    g = rewards[:, -1] / (1.0 - discount)  # [E]
    out = np.empty_like(rewards)
    for t in range(rewards.shape[1] - 1, -1, -1):
        g = rewards[:, t] + discount * g
        out[:, t] = g
    return out


def path_progress(xy: np.ndarray) -> np.ndarray:
    """xy [E, T, 2] -> [E, T] share of each episode's path length covered so far (0 at the spawn, 1 at its end)."""
    seg = np.linalg.norm(np.diff(xy, axis=1), axis=-1)  # [E, T-1]
    arc = np.concatenate([np.zeros((len(xy), 1)), np.cumsum(seg, axis=1)], axis=1)  # [E, T]
    return arc / np.maximum(arc[:, -1:], 1e-9)


def by_decile(progress: np.ndarray, values: np.ndarray) -> list[float]:
    """Mean of values [E, T] in each tenth of the path (progress [E, T] in [0, 1])."""
    bins = np.clip(np.digitize(progress.ravel(), DECILES[1:-1]), 0, 9)
    v = values.ravel()
    return [round(float(v[bins == b].mean()), 2) if (bins == b).any() else float("nan") for b in range(10)]


def value_front(V: np.ndarray, G: np.ndarray, xy: np.ndarray, target: np.ndarray, share: float = 0.1) -> dict:
    """How far back from the target the value has travelled along each planner path: the steps between the
    path's arrival at the target (first step within 1.5 cm, else its end) and the last step before it where
    V < share x G (the value front); V [E, T], G [E, T], xy [E, T, 2]."""
    arrive, behind = [], []
    for v, g, p in zip(V, G, xy):
        near = np.flatnonzero(np.linalg.norm(p - target, axis=-1) <= envs.SPARSE_BOUND)
        t_end = int(near[0]) if len(near) else len(v) - 1
        low = np.flatnonzero(v[:t_end] < share * g[:t_end])
        arrive.append(t_end)
        behind.append(t_end - int(low[-1]) - 1 if len(low) else t_end)
    return {"steps_to_target": arrive, "value_front_steps_from_target": behind}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--context", required=True)
    ap.add_argument("--task", default=None, help="default: the context's own task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=64000, help="updates to train to (resumes the folder's run)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a td7 setting to change")
    ap.add_argument("--label", default=None)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--radius", type=float, default=0.02, help="m: a dataset state this close is 'on the path'")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--root", default="data/checkpoints",
                    help="the oracles' folders: the stage's, or a study's (data/study/td7_192k for the 192k column)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    params = config.load_params(a.params)
    P = {k: config.section(params, k) for k in ("env", "td7", "evaluation", "contexts")}
    section = config.apply_sets(P["td7"], a.set, "td7")
    label = a.label or ("default" if not a.set else "_".join(kv.replace("=", "") for kv in a.set))
    section["num_steps"] = max(int(section["num_steps"]), a.steps)
    cfg = config.from_dict(td7_lib.TD7Config, {**section, "seed": a.seed}, "td7")
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    if a.context not in contexts:
        raise SystemExit(f"unknown context {a.context!r}; known: {sorted(contexts)}")
    ctx = contexts[a.context]
    task = a.task or ctx.task
    if task is None:
        raise SystemExit(f"context {a.context!r} has no task of its own: pass --task")
    ds = data.load_dataset(f"data/datasets/{a.context}.npz")
    arrays = td7_lib.labelled_arrays(ds, task, env)
    run_dir = td7_lib.stage_run_dir(cfg, a.context, task, arrays, a.root)
    print(f"{a.context}/{task} seed {a.seed} [{label}] in {run_dir}", flush=True)

    t0 = time.perf_counter()
    agent = td7_lib.train(cfg, arrays, run_dir, eval_fn=ev.curve_eval(td7_lib.make_policy, ctx, task, env, evc),
                          progress=True,
                          stop_after=a.steps)
    train_seconds = time.perf_counter() - t0
    final = ev.evaluate(td7_lib.make_policy(agent), ctx, task, evc.rollouts, evc.eval_seed, env.reward,
                        env.dense_margin)

    # The planner's paths, the oracle's values along them, and its own rollouts.
    plan = ev.rollout(planner.shortest_path(ctx, task), ctx, task, a.episodes, evc.eval_seed, env.reward,
                      env.dense_margin, record=True)
    own = ev.rollout(td7_lib.make_policy(agent), ctx, task, a.episodes, evc.eval_seed, env.reward,
                     env.dense_margin, record=True)
    obs, act = plan["obs"][:, :-1], plan["actions"]  # [E, T, 4], [E, T, 2]
    rew = envs.reward(task, plan["obs"][:, 1:], act, env.reward, env.dense_margin)  # [E, T]
    G = return_to_go(rew, cfg.discount)  # [E, T]
    flat_obs = torch.as_tensor(obs.reshape(-1, obs.shape[-1]), dtype=torch.float32)
    V = agent.q_values(flat_obs).numpy().reshape(G.shape)  # [E, T]
    Qp = agent.q_values(flat_obs, torch.as_tensor(act.reshape(-1, 2), dtype=torch.float32)).numpy().reshape(G.shape)
    progress = path_progress(obs[..., :2])  # [E, T]

    # The data on the path.
    pos = ds.arrays()["observation"][:, :2].astype(np.float64)  # [N, 2]
    tree = cKDTree(pos)
    path_xy = obs[..., :2].reshape(-1, 2)
    near = tree.query_ball_point(path_xy, a.radius)
    on_path = np.unique(np.concatenate([np.asarray(n, dtype=np.int64) for n in near]))
    counts = np.array([len(n) for n in near]).reshape(G.shape)  # [E, T]
    target = np.asarray(envs.TARGETS[task])
    own_xy = own["obs"][..., :2]
    own_min_d = np.linalg.norm(own_xy - target, axis=-1).min(axis=1)

    # Value map at rest.
    cell = 0.01
    xs, ys = envs.grid_centers(cell)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X.ravel(), Y.ravel()], 1)  # [ny * nx, 2]
    grid_obs = torch.as_tensor(np.concatenate([pts, np.zeros_like(pts)], 1), dtype=torch.float32)
    vmap = agent.q_values(grid_obs).numpy().reshape(X.shape)
    vmap[~ctx.free_mask(pts, envs.BALL_RADIUS).reshape(X.shape)] = np.nan

    record = {
        "context": a.context, "task": task, "seed": a.seed, "label": label, "set": a.set, "update": agent.step,
        "run_dir": run_dir.name, "train_seconds_this_call": round(train_seconds, 1),
        "final_iqm": round(ev.iqm(final), 1), "planner_return_mean": round(float(plan["returns"].mean()), 1),
        "oracle_return_mean": round(float(own["returns"].mean()), 1),
        "oracle_min_distance_to_target_m": [round(float(d), 3) for d in own_min_d],
        "episodes": a.episodes, "radius_m": a.radius, "dataset_size": int(len(pos)),
        "data_share_on_path": round(float(len(on_path) / len(pos)), 4),
        "share_reward_over_half": round(float((arrays["reward"] > 0.5).mean()), 4),
        "deciles": {"V": by_decile(progress, V), "Q_planner_action": by_decile(progress, Qp),
                    "G_planner": by_decile(progress, G), "data_within_radius": by_decile(progress, counts)},
        **value_front(V, G, obs[..., :2], target),
        "V_over_G_at_spawn": round(float(np.mean(V[:, 0]) / max(np.mean(G[:, 0]), 1e-9)), 3),
        "vmap_range": [round(float(np.nanmin(vmap)), 2), round(float(np.nanmax(vmap)), 2)],
        **common.machine_info(),
    }
    out = Path("results/td7_value_path") / f"{a.context}_seed{a.seed}_{label}_{agent.step}.json"
    common.write_json(out, record)
    print({k: v for k, v in record.items() if k not in ("deciles",)}, flush=True)
    for k, v in record["deciles"].items():
        print(f"  {k:>20}: {v}", flush=True)

    # Figure: value map, data on the path, values along the path.
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.2), gridspec_kw={"width_ratios": [1, 1, 1.4]})
    im = plots.field(axes[0], vmap, cell, vmin=np.nanmin(vmap), vmax=np.nanmax(vmap), cmap="viridis")
    plots.draw_maze(axes[0], ctx, task, title=f"V(x, y) at rest, update {agent.step // 1000}k")
    plots.trajectories(axes[0], obs[..., :2], "white", "planner")
    plots.trajectories(axes[0], own_xy, "#e67e22", "TD7")
    axes[0].legend(loc="lower left", fontsize=7)
    fig.colorbar(im, ax=axes[0], fraction=0.046, pad=0.03)
    plots.heatmap(axes[1], data.occupancy(pos, 0.02), 0.02)
    plots.draw_maze(axes[1], ctx, task, title=f"data (log counts); {100 * record['data_share_on_path']:.1f} % "
                    f"within {100 * a.radius:.0f} cm of the path")
    plots.trajectories(axes[1], obs[..., :2], "white")
    ax = axes[2]
    for e in range(a.episodes):
        ax.plot(progress[e], G[e], color="k", lw=1, alpha=0.6, label="planner's return-to-go G" if e == 0 else None)
        ax.plot(progress[e], V[e], color="#e67e22", lw=1, alpha=0.8, label="TD7 V(s) = Q(s, π(s))" if e == 0 else None)
        ax.plot(progress[e], Qp[e], color="#2e86de", lw=1, ls="--", alpha=0.6,
                label="TD7 Q(s, planner's action)" if e == 0 else None)
    ax.set_xlabel("share of the planner's path covered (spawn → target)")
    ax.set_ylabel("discounted value")
    ax.set_title(f"{plots.context_title(a.context)}, {task}, seed {a.seed} [{label}]: IQM {record['final_iqm']:.0f}"
                 f" (planner {record['planner_return_mean']:.0f})", fontsize=9)
    ax2 = ax.twinx()
    ax2.plot(progress.mean(0), counts.mean(0), color="#7f8c8d", lw=0.8, ls=":", label="data states within radius")
    ax2.set_ylabel("dataset states within the radius", color="#7f8c8d")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left")
    fig.tight_layout()
    plots.savefig(fig, f"td7_value_path_{a.context}_{label}")
    print(f"wrote {out} and figures/td7_value_path_{a.context}_{label}.png", flush=True)


if __name__ == "__main__":
    main()
