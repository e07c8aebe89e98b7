# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 2. Forward-Backward pretraining on the train context
#
# The `fb` stage (one run per seed: `dvc repro fb@0`). A Forward-Backward behaviour foundation model
# (Touati & Ollivier; the paper's §2 and Appendix B.2) is pretrained offline, reward-free, on the
# train-context exploration dataset. At test time a task vector is inferred from reward-labelled
# transitions (Eq. 3),
#
# $$z = \sqrt{d}\,\frac{\sum_k r(s'_k, a_k)\,B(s'_k)}{\lVert \sum_k r(s'_k, a_k)\,B(s'_k) \rVert},$$
#
# and the policy π(s, z) is rolled out. Training resumes from its latest checkpoint after an interruption.

# %% tags=["parameters"]
# Sections of params.yaml, injected by `python -m cfb_lib.run_notebook`; None reads params.yaml.
runtime = None
env = None
fb = None
evaluation = None
seed = 0  # FB seed (the DVC stage fb@<seed>)
progress = True

# %%
import time

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import cfb, common, config, data, envs, evaluation as ev, plots
from cfb_lib import fb as fb_lib

P = config.fill(runtime=runtime, env=env, fb=fb, evaluation=evaluation)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
ENV = config.from_dict(ev.EnvConfig, P["env"], "env")
EVAL = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
CFG = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": seed}, "fb")
TRAIN = data.load_dataset("data/datasets/train.npz")
# z-inference labels: K transitions of the train dataset, a seeded uniform sample per FB seed
LABELS = cfb.inference_labels(TRAIN, CFG.inference_labels, seed)
device = common.get_device(CFG.device)
print(f"device {device}, {len(TRAIN):,} train transitions, {len(LABELS):,} z-inference labels")
pd.Series(config.to_dict(CFG.arch)).to_frame("arch").T

# %% [markdown]
# ## Task inference and evaluation
#
# Rewards of the labels come from `cfb_lib.envs.reward` (the `env.reward` reward) on (s', a). The same
# function evaluates every method: 1000-step rollouts with the mean action, many episodes side by side.

# %%
# The learning curve: every `fb.eval_every` updates, the mean return per task and two value-map diagnostics of
# V_z(s) = min_k F_k(s, π(s, z), z)·z on the reachable grid (zero velocity): the Spearman ρ with the true
# γ^(steps to target) from the planner's path length, and the ascent share, the share of cells behind a wall
# where V's best neighbour is closer along the free path (a myopic "closer is better" map scores about 0.65
# there, the true map 1).
eval_fn = cfb.fb_curve_eval(LABELS, ENV, EVAL, CFG.discount)
MYOPIC_ASCENT = float(np.mean([ev.value_map_ascent(  # the reference line: a straight-line "closer is better" map
    lambda o, t=t: -np.hypot(o[:, 0] - envs.TARGETS[t][0], o[:, 1] - envs.TARGETS[t][1]), "train", t)
    for t in envs.TASKS]))


# %% [markdown]
# ## Pretraining
#
# Checkpoints go to `data/checkpoints/` under a hash of the configuration and of the train data's content
# (`fb.data_fingerprint`), outside the stage's outputs, so an interrupted `dvc repro` resumes where it stopped
# and a run on other data starts in a new folder (the old one is left alone). `num_steps` is not part of the
# hash: raising it continues the finished shorter run (same result as one long run); the finished model is
# `data/models/fb/seed<seed>.pt`.

# %%
run_dir = fb_lib.stage_run_dir(CFG, TRAIN.arrays())
t0 = time.perf_counter()
model = fb_lib.train(CFG, TRAIN.arrays(), run_dir, eval_fn=eval_fn, progress=progress)
train_seconds = time.perf_counter() - t0
PIECES = fb_lib.run_pieces(run_dir)  # how the updates were made: range, code, machine, minutes
fb_lib.save_model(model, f"data/models/fb/seed{seed}.pt", PIECES)
curve = pd.read_csv(f"{run_dir}/curve.csv")
common.atomic_write_text(f"metrics/fb_seed{seed}_curve.csv", curve.to_csv(index=False))
print(f"trained {CFG.num_steps:,} updates in {train_seconds / 60:.1f} min (this call; resumed runs count the rest)")
pd.DataFrame(PIECES)

# %%
loss_cols = [c for c in curve.columns if c.endswith("_loss")]
ret_cols = [c for c in curve.columns if c.startswith("return_")]
corr_cols = [c for c in curve.columns if c.startswith("corr_")]
ascent_cols = [c for c in curve.columns if c.startswith("ascent_")]
fig, axes = plt.subplots(1, 4, figsize=(17, 3))
for c in loss_cols:
    axes[0].plot(curve.step, curve[c], label=c)
axes[0].set(xlabel="update", ylabel="loss", title=f"FB losses (seed {seed})")
axes[0].legend(fontsize=7)
ev_rows = curve.dropna(subset=ret_cols) if ret_cols else curve.iloc[:0]
for c in ret_cols:
    axes[1].plot(ev_rows.step, ev_rows[c], marker="o", ms=3, label=c.removeprefix("return_"))
axes[1].set(xlabel="update", ylabel=f"return ({EVAL.curve_rollouts} episodes)", ylim=(0, 1000),
            title="train-context returns")
axes[1].legend(fontsize=7)
for c in corr_cols:
    rows = curve.dropna(subset=[c])
    axes[2].plot(rows.step, rows[c], marker="o", ms=3, label=c.removeprefix("corr_"))
axes[2].axhline(0, color="grey", lw=0.5)
axes[2].set(xlabel="update", ylabel="Spearman ρ", ylim=(-1, 1), title="value map vs true value (train)")
axes[2].legend(fontsize=7)
for c in ascent_cols:
    rows = curve.dropna(subset=[c])
    axes[3].plot(rows.step, rows[c], marker="o", ms=3, label=c.removeprefix("ascent_"))
axes[3].axhline(MYOPIC_ASCENT, color="grey", lw=0.8, ls="--", label="straight-line map")
axes[3].set(xlabel="update", ylabel="share of cells", ylim=(0, 1), title="value ascent goes round walls")
axes[3].legend(fontsize=7)
fig.tight_layout()
plots.savefig(fig, f"fb_curves_seed{seed}")
plt.show()

# %% [markdown]
# ## Zero-shot evaluation in the train context
#
# `evaluation.rollouts` episodes per task, with z from reward-labelled transitions (Eq. 3, the paper's
# protocol) and, as a documented second option, from the goal state z = B([x_g, y_g, 0, 0]).

# %%
goal_z = {t: model.infer_z_goal(np.array([*envs.TARGETS[t], 0.0, 0.0], dtype=np.float32)) for t in envs.TASKS}
reward_z, reward_returns = cfb.train_context_returns(model, LABELS, ENV, EVAL.rollouts, EVAL.eval_seed,
                                                     EVAL.fb_action)  # Eq. 3
goal_returns = ev.evaluate_tasks(lambda t: fb_lib.make_policy(model, goal_z[t], EVAL.fb_action), "train", envs.TASKS,
                                 EVAL.rollouts, EVAL.eval_seed, ENV)
rng = np.random.default_rng(0)
random_returns = ev.evaluate_tasks(lambda t: (lambda o: rng.uniform(-1, 1, (len(o), 2))), "train", envs.TASKS,
                                   EVAL.rollouts, EVAL.eval_seed, ENV)
value_corr = {t: ev.value_map_correlation(lambda o: model.value(o, reward_z[t]).cpu().numpy(),
                                          "train", t, discount=CFG.discount) for t in envs.TASKS}
value_ascent = {t: ev.value_map_ascent(lambda o: model.value(o, reward_z[t]).cpu().numpy(), "train", t)
                for t in envs.TASKS}
table = pd.DataFrame({
    "FB (reward z)": {t: ev.iqm(r) for t, r in reward_returns.items()},
    "value-map ρ": value_corr,
    "ascent share": value_ascent,
    "FB (goal z)": {t: ev.iqm(r) for t, r in goal_returns.items()},
    "random policy": {t: ev.iqm(r) for t, r in random_returns.items()},
})
table.round(1)

# %%
fig, axes = plt.subplots(1, 4, figsize=(10, 2.8))
for ax, task in zip(axes, envs.TASKS):
    out = ev.rollout(fb_lib.make_policy(model, reward_z[task], EVAL.fb_action), "train", task, 5, EVAL.eval_seed,
                     ENV.reward, ENV.dense_margin, record=True,
                     action_repeat=ENV.action_repeat)
    plots.draw_maze(ax, envs.get_context("train"), task, title=f"{task}\nIQM {ev.iqm(reward_returns[task]):.0f}")
    plots.trajectories(ax, out["obs"][..., :2], color="#8e44ad")
fig.tight_layout()
plots.savefig(fig, f"fb_rollouts_seed{seed}")
plt.show()

# %%
records = []
for name, rets in (("FB", reward_returns), ("FB_goal", goal_returns), ("random", random_returns)):
    for task, r in rets.items():
        records += ev.return_records(name, "train", task, seed, r)
common.write_json(f"metrics/fb_seed{seed}.json", {
    "seed": seed, "num_steps": CFG.num_steps, "train_seconds_this_call": round(train_seconds, 1),
    "pieces": PIECES, "train_seconds": round(sum(p["seconds"] for p in PIECES), 1),
    "device": str(device), "iqm": table.drop(columns=["value-map ρ", "ascent share"]).round(2).to_dict(),
    "value_map_corr": {t: round(v, 4) for t, v in value_corr.items()},
    "value_map_ascent": {t: round(v, 4) for t, v in value_ascent.items()}, "returns": records})
