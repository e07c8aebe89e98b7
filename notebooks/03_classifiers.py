# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 3. Context classifiers and the reward correction Δr
#
# The `classifiers` stage, one run per seed over every test context: `dvc repro classifiers@0`. Two
# DARC-style classifiers (the paper's §3 and Appendix B.1) tell train-context transitions (label 0) from
# the test context's dynamics-inference dataset (label 1):
#
# * q_sa(·|s, a) = softmax(f_sa(s, a)) and q_trans(·|s, a, s') = softmax(f_trans(s, a, s') + f_sa(s, a));
# * trained with L_trans + L_sa (cross-entropy, Eqs. 9–10) on balanced batches, Gaussian input noise;
# * Δr(s, a, s') = [log p(test|s,a,s') − log p(train|s,a,s')] − [log p(test|s,a) − log p(train|s,a)]
#   (Eq. 6 in DARC's form, noise off).
#
# Δr should be strongly negative for train-context transitions that the new obstacle makes impossible.

# %% tags=["parameters"]
runtime = None
env = None
contexts = None
classifiers = None
seed = 0  # classifier seed (the DVC stage classifiers@<seed>)
progress = True

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import cfb, classifiers as clf_lib, common, config, data, envs, plots
from cfb_lib.evaluation import EnvConfig

P = config.fill(runtime=runtime, env=env, contexts=contexts, classifiers=classifiers)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
ENV = config.from_dict(EnvConfig, P["env"], "env")
CFG = config.from_dict(clf_lib.ClassifierConfig, {**P["classifiers"], "seed": seed}, "classifiers")
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
TEST = [c for c in CONTEXTS.values() if c.name != "train"]  # Δr = 0 in the train context: no classifier there
TRAIN = data.load_dataset("data/datasets/train.npz")
INFERENCE = {c.name: data.load_dataset(f"data/datasets/{c.name}_inference.npz") for c in TEST}
pd.Series({c: len(d) for c, d in INFERENCE.items()}, name="test-context transitions").to_frame().T

# %%
clfs, summary, fingerprints = {}, {}, {}
for ctx in TEST:
    clf, m = clf_lib.train_classifiers(CFG, TRAIN.arrays(), INFERENCE[ctx.name].arrays(), progress=progress)
    clf_lib.save_classifier(clf, f"data/models/clf/seed{seed}/{ctx.name}.pt")
    clfs[ctx.name] = clf
    summary[ctx.name] = {k: m[k] for k in ("heldout_acc_sa", "heldout_acc_trans", "final_loss_sa",
                                           "final_loss_trans", "seconds", "ms_per_update")}
    fingerprints[ctx.name] = m["data_fingerprint"]  # of the (train, inference) data, also in the saved file
pd.DataFrame(summary).round(4)

# %% [markdown]
# ## Where Δr is negative
#
# Mean Δr of train-context transitions binned by position of s (2 cm cells). Transitions that the obstacle
# blocks in the test context (moving into or through it) should get strongly negative values.

# %%
rows = data.subsample(TRAIN, min(len(TRAIN), 200_000), seed=seed)
fig, axes = plt.subplots(1, len(TEST), figsize=(3.5 * len(TEST), 3.2))
for ax, ctx in zip(np.atleast_1d(axes), TEST):
    dr = clfs[ctx.name].delta_r(rows.observation, rows.action, rows.next_observation).numpy()
    summary[ctx.name]["delta_r_mean"] = float(dr.mean())
    summary[ctx.name]["delta_r_p01"] = float(np.percentile(dr, 1))
    mean_dr = data.binned_mean(rows.observation[:, :2], dr, 0.02)
    lim = max(float(np.nanpercentile(np.abs(mean_dr), 98)), 1e-3)
    im = plots.field(ax, mean_dr, 0.02, vmin=-lim, vmax=lim)
    plots.draw_maze(ax, ctx, ctx.task, spawn=False, title=f"mean Δr, {plots.context_title(ctx.name)}", wall_alpha=0.6)
    fig.colorbar(im, ax=ax, shrink=0.8)
fig.tight_layout()
plots.savefig(fig, f"clf_delta_r_seed{seed}")
plt.show()

# %% [markdown]
# ## The z-inference rewards before and after relabelling
#
# The task reward r(s', a) of each context's task on the train-context labels, and r + Δr, at s'.

# %%
labels = data.subsample(TRAIN, min(len(TRAIN), 10_000), seed=seed)
fig, axes = plt.subplots(2, len(TEST), figsize=(3.5 * len(TEST), 6.2))
for j, ctx in enumerate(TEST):
    r = labels.rewards(ctx.task, ENV.reward, ENV.dense_margin)
    r_cfb = r + clfs[ctx.name].delta_r(labels.observation, labels.action, labels.next_observation).numpy()
    for i, (vals, name) in enumerate(((r, "r (FB)"), (r_cfb, "r + Δr (CFB)"))):
        ax = axes[i, j]
        lim = max(1.0, float(np.percentile(np.abs(vals), 99)))
        order = np.argsort(np.abs(vals))
        sc = ax.scatter(*labels.next_observation[order, :2].T, c=vals[order], s=2, cmap="RdBu", vmin=-lim, vmax=lim,
                        zorder=2)
        plots.draw_maze(ax, ctx, ctx.task, spawn=False, title=f"{plots.context_title(ctx.name)}: {name}",
                        wall_alpha=0.6)
        fig.colorbar(sc, ax=ax, shrink=0.8)
fig.tight_layout()
plots.savefig(fig, f"clf_rewards_seed{seed}")
plt.show()

# %% [markdown]
# ## Do the classifiers find the changed transitions? (the Δr check)
#
# The paper's mechanism needs Δr to be low exactly on the train-context transitions that the test
# context's dynamics make impossible. `cfb.DynamicsOracle` knows which those are: it replays each label's
# (s, a) in the test context's physics and flags the labels whose recorded s' does not follow. For the
# 10,000 z-inference labels (the same labels FB uses for this seed), we report the share of the impossible
# ones that Δr ranks in its lowest decile (chance: 0.1) and the probability that an impossible label gets
# a lower Δr than a possible one (AUC; chance: 0.5). In MuJoCo's discrete step an obstacle's contact acts
# one step after the ball touches it, so the changed labels start inside the ball-inflated obstacle, a
# region the test data cannot visit: both numbers are also given for the changed labels that start inside
# an obstacle and for the rest (`cfb.delta_r_report`), beside the mean |Δr| over the unchanged labels
# (what Δr changes where nothing changed). Δr is read in the configured form (`classifiers.delta_r_form`).

# %%
check = {}
for ctx in TEST:
    dr = clfs[ctx.name].delta_r(labels.observation, labels.action, labels.next_observation).numpy()
    bad = cfb.DynamicsOracle(ctx, action_repeat=ENV.action_repeat).changed(labels.observation, labels.action,
                                                                          labels.next_observation)
    check[ctx.name] = cfb.delta_r_report(dr, bad, cfb.starts_inside_obstacle(ctx, labels.observation))
    summary[ctx.name]["delta_r_check"] = check[ctx.name]
pd.DataFrame(check).T

# %%
common.write_json(f"metrics/clf_seed{seed}.json", {"seed": seed, "contexts": summary,
                                                   "data_fingerprints": fingerprints})
pd.DataFrame(summary).round(4)
