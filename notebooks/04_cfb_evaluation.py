# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 4. Contextual FB vs FB under changed dynamics
#
# The `cfb` stage. For every seed, the K train-context transitions used for z inference are relabelled
# with r + Δr, using the classifiers of that test context and seed, and z is inferred by Eq. 3 with the FB
# model of the same seed (CFB). Vanilla FB uses r alone. Both policies are rolled out in the test context
# on its task, `evaluation.rollouts` episodes per seed, from the same spawns. In the train context
# Δr = 0 by definition, so FB and CFB are the same policy there (the paper's note under Table 1).

# %% tags=["parameters"]
runtime = None
env = None
contexts = None
evaluation = None
cfb = None
classifiers = None
fb = None
seeds = None
train_tasks = None
progress = True

# %%
import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import cfb as cfb_lib, classifiers as clf_lib, common, config, data, envs, evaluation as ev, plots
from cfb_lib import fb as fb_lib

P = config.fill(runtime=runtime, env=env, contexts=contexts, evaluation=evaluation, cfb=cfb,
                classifiers=classifiers, fb=fb, seeds=seeds,
                train_tasks=train_tasks)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
ENV = config.from_dict(ev.EnvConfig, P["env"], "env")
EVAL = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
CFB = config.from_dict(cfb_lib.CFBConfig, P["cfb"], "cfb")
SEEDS = config.parse_seeds(P["seeds"])  # distinct seeds: a repeat would count one run twice
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
TEST = [c for c in CONTEXTS.values() if c.name != "train"]
TRAIN = data.load_dataset("data/datasets/train.npz")
models = {s: fb_lib.load_model(f"data/models/fb/seed{s}.pt") for s in SEEDS}
clfs = {(c.name, s): clf_lib.load_classifier(f"data/models/clf/seed{s}/{c.name}.pt") for c in TEST for s in SEEDS}
# diagnostic beyond the paper: Δr from each test context's true dynamics at each penalty (see the last sections)
oracles = {(c.name, p): cfb_lib.DynamicsOracle(c, p, action_repeat=ENV.action_repeat)
           for c in TEST for p in CFB.oracle_penalties}
TRAJ_PENALTY = max(CFB.oracle_penalties)  # the trajectories show CFB with the true Δr at the largest penalty


K = config.from_dict(fb_lib.FBConfig, P["fb"], "fb").inference_labels
LABELS = {s: cfb_lib.inference_labels(TRAIN, K, s) for s in SEEDS}  # the same samples as in the fb stage


def policy(seed, task, classifier=None, labels=None):
    return cfb_lib.task_policy(models[seed], LABELS[seed] if labels is None else labels, task, ENV, classifier,
                               CFB.delta_r_scale, EVAL.fb_action)


# %% [markdown]
# ## Returns

# %%
records = []
for s in SEEDS:
    for task in envs.parse_train_tasks(P["train_tasks"]):  # train context: Δr = 0, CFB = FB
        r = ev.evaluate(policy(s, task), "train", task, EVAL.rollouts, EVAL.eval_seed, ENV.reward, ENV.dense_margin,
                        ENV.action_repeat)
        records += ev.return_records("FB", "train", task, s, r) + ev.return_records("CFB", "train", task, s, r)
    for ctx in TEST:
        for name, clf in (("FB", None), ("CFB", clfs[(ctx.name, s)])):
            r = ev.evaluate(policy(s, ctx.task, clf), ctx, ctx.task, EVAL.rollouts, EVAL.eval_seed, ENV.reward,
                            ENV.dense_margin, ENV.action_repeat)
            records += ev.return_records(name, ctx.name, ctx.task, s, r)
returns = pd.DataFrame(records)
summary = returns.groupby(["context", "task", "method"])["return"].agg(
    iqm=ev.iqm, mean="mean", n="count").unstack("method")
summary.round(1)

# %% [markdown]
# ## Trajectories of FB, CFB, and CFB with the true Δr (seed 0, 5 spawns; the largest `cfb.oracle_penalties`)

# %%
fig, axes = plt.subplots(1, len(TEST), figsize=(3.1 * len(TEST), 3.1))
s0 = SEEDS[0]
for ax, ctx in zip(np.atleast_1d(axes), TEST):
    plots.draw_maze(ax, ctx, ctx.task, title=f"{plots.context_title(ctx.name)} ({ctx.task})")
    for name, clf, color in (("FB", None, "#e67e22"), ("CFB", clfs[(ctx.name, s0)], "#8e44ad"),
                             (f"CFB, true Δr ×{TRAJ_PENALTY:g}", oracles[(ctx.name, TRAJ_PENALTY)], "#27ae60")):
        out = ev.rollout(policy(s0, ctx.task, clf), ctx, ctx.task, 5, EVAL.eval_seed, ENV.reward, ENV.dense_margin,
                         record=True, action_repeat=ENV.action_repeat)
        plots.trajectories(ax, out["obs"][..., :2], color, label=f"{name} ({out['returns'].mean():.0f})")
    ax.legend(fontsize=7, loc="lower left")
fig.tight_layout()
plots.savefig(fig, "cfb_trajectories")
plt.show()

# %% [markdown]
# ## Ablation on one test context
#
# Classifier input noise σ ∈ {0, 0.1, 1}, with and without standardisation, and the number of labelled
# transitions K used for z inference (seed 0 model; classifiers retrained with `cfb.ablation_steps`).

# %%
actx = cfb_lib.ablation_context(CONTEXTS, CFB.ablation_context)
ainf = data.load_dataset(f"data/datasets/{actx.name}_inference.npz")
base = config.from_dict(clf_lib.ClassifierConfig, {**P["classifiers"], "seed": s0}, "classifiers")
abl = []
for std in CFB.ablation_noise:
    for standardize in (True, False):
        cfg = dataclasses.replace(base, noise_std=std, standardize=standardize, num_steps=CFB.ablation_steps)
        clf, m = clf_lib.train_classifiers(cfg, TRAIN.arrays(), ainf.arrays(), progress=False)
        r = ev.evaluate(policy(s0, actx.task, clf), actx, actx.task, EVAL.rollouts, EVAL.eval_seed, ENV.reward,
                        ENV.dense_margin, ENV.action_repeat)
        abl.append({"noise_std": std, "standardize": standardize, "labels": K,
                    "heldout_acc_trans": m["heldout_acc_trans"], "cfb_iqm": ev.iqm(r), "cfb_mean": float(r.mean())})
for k in CFB.ablation_labels:
    lab = cfb_lib.inference_labels(TRAIN, k, s0)
    for name, clf in (("FB", None), ("CFB", clfs[(actx.name, s0)])):
        r = ev.evaluate(policy(s0, actx.task, clf, lab), actx, actx.task, EVAL.rollouts, EVAL.eval_seed,
                        ENV.reward, ENV.dense_margin, ENV.action_repeat)
        abl.append({"method": name, "labels": len(lab), "noise_std": base.noise_std, "standardize": base.standardize,
                    "cfb_iqm" if name == "CFB" else "fb_iqm": ev.iqm(r)})
ablation = pd.DataFrame(abl)
ablation.round(3)

# %% [markdown]
# ## Diagnostic beyond the paper: Δr from the true dynamics
#
# `cfb_lib.cfb.DynamicsOracle` replays each label's (s, a) in the test context's own physics and sets
# Δr = −penalty where the recorded s' cannot happen there (the ball touches or sits inside the new
# obstacle), 0 elsewhere. CFB with this Δr shows what the FB model can do when Δr is right; the gap to CFB
# with the classifiers is the classifiers' share of the error. The penalty matters: about 10 steps inside a
# bar cost 10 at penalty 1, while a detour round an obstacle costs 100 or more steps of reward, so a small
# penalty leaves the straight route optimal. `cfb.oracle_penalties` spans that range. It is not the paper's
# method (it needs the test simulator) and is not in Table 1.

# %%
oracle_rows, oracle_returns = [], []
for s in SEEDS:
    lab = LABELS[s]
    for ctx in TEST:
        flagged = oracles[(ctx.name, TRAJ_PENALTY)].changed(lab.observation, lab.action, lab.next_observation)
        mine = returns[(returns.seed == s) & (returns.context == ctx.name)]
        for pen in CFB.oracle_penalties:
            r = ev.evaluate(policy(s, ctx.task, oracles[(ctx.name, pen)]), ctx, ctx.task, EVAL.rollouts,
                            EVAL.eval_seed, ENV.reward, ENV.dense_margin, ENV.action_repeat)
            oracle_returns += [{**rec, "penalty": pen} for rec in
                               ev.return_records("CFB, true Δr", ctx.name, ctx.task, s, r)]
            oracle_rows.append({"seed": s, "context": ctx.name, "task": ctx.task, "penalty": pen,
                                "flagged_labels": int(flagged.sum()),
                                "fb_iqm": ev.iqm(mine[mine.method == "FB"]["return"]),
                                "cfb_iqm": ev.iqm(mine[mine.method == "CFB"]["return"]),
                                "cfb_true_delta_r_iqm": ev.iqm(r)})
oracle_table = pd.DataFrame(oracle_rows)
oracle_table.pivot_table(index=["context", "seed"], columns="penalty", values="cfb_true_delta_r_iqm").round(1)

# %% [markdown]
# ## Δr against the task reward in Eq. 3
#
# CFB's z is the direction of e_r + e_Δ, with e_r = mean_k r_k B(s'_k) and e_Δ = mean_k Δr_k B(s'_k). The dense
# reward is non-zero on a few percent of the labels while Δr is non-zero on all of them, so e_Δ can swamp e_r
# and point z away from the task. `ratio` = ‖e_Δ‖ / ‖e_r‖ (above 1: Δr dominates) and cos(z_FB, z_CFB) say how
# far Δr moves z; then CFB's return against `cfb.delta_r_scale` (r + scale · Δr; the paper's 1), with the
# classifiers of each seed.

# %%
weight_rows = []
for s in SEEDS:
    for ctx in TEST:
        weight_rows.append({"seed": s, "context": ctx.name, "task": ctx.task,
                            **cfb_lib.delta_r_weight(models[s], LABELS[s], ctx.task, ENV, clfs[(ctx.name, s)])})
delta_r_weight = pd.DataFrame(weight_rows)
display_cols = ["context", "seed", "ratio", "cos_fb_cfb", "mean_r", "mean_delta_r"]
delta_r_weight[display_cols].round(3)

# %%
scale_rows = []
for s in SEEDS:
    for ctx in TEST:
        for scale in CFB.scale_ablation:
            pol = cfb_lib.task_policy(models[s], LABELS[s], ctx.task, ENV, clfs[(ctx.name, s)], scale, EVAL.fb_action)
            r = ev.evaluate(pol, ctx, ctx.task, EVAL.rollouts, EVAL.eval_seed, ENV.reward, ENV.dense_margin,
                            ENV.action_repeat)
            scale_rows += [{**rec, "delta_r_scale": scale} for rec in ev.return_records("CFB", ctx.name, ctx.task, s, r)]
scale_returns = pd.DataFrame(scale_rows)
fb_ref = returns[returns.method == "FB"].groupby("context")["return"].agg(ev.iqm)
scale_table = scale_returns.groupby(["context", "delta_r_scale"])["return"].agg(ev.iqm).unstack("delta_r_scale")
scale_table.insert(0, "FB (scale 0)", fb_ref.reindex(scale_table.index))
scale_table.round(1)

# %%
# %% [markdown]
# ## The ceiling: CFB with the true Δr at each penalty, and with the classifiers' Δr at the same scales
#
# IQM over seeds × rollouts per context. FB is the flat reference (scale 0); the green curve is what the FB
# model can do with a perfect Δr of that size, the purple one what it does with the classifiers' Δr scaled
# by the same factor (`cfb.scale_ablation`).

# %%
true_iqm = pd.DataFrame(oracle_returns).groupby(["context", "penalty"])["return"].agg(ev.iqm).unstack("penalty")
fig, axes = plt.subplots(1, len(TEST), figsize=(3.3 * len(TEST), 3.0), sharey=True)
for ax, ctx in zip(np.atleast_1d(axes), TEST):
    ax.axhline(fb_ref.get(ctx.name, np.nan), color="#e67e22", lw=1.5, label="FB (no Δr)")
    ax.plot(true_iqm.columns, true_iqm.loc[ctx.name], "o-", color="#27ae60", label="CFB, true Δr (penalty)")
    ax.plot(scale_table.columns[1:], scale_table.loc[ctx.name].iloc[1:], "s--", color="#8e44ad",
            label="CFB, classifiers' Δr (scale)")
    ax.set_xscale("log")
    ax.set_xlabel("penalty / Δr scale")
    ax.set_title(f"{plots.context_title(ctx.name)} ({ctx.task})", fontsize=9)
    ax.grid(alpha=0.3)
np.atleast_1d(axes)[0].set_ylabel(f"IQM return ({len(SEEDS)} seeds × {EVAL.rollouts} rollouts)")
np.atleast_1d(axes)[0].legend(fontsize=7)
fig.tight_layout()
plots.savefig(fig, "cfb_true_delta_r_ceiling")
plt.show()
true_iqm.round(1)

# %%
common.write_json("metrics/cfb_delta_r_weight.json", {
    "weights": delta_r_weight.to_dict("records"), "scale_returns": scale_rows, "scales": CFB.scale_ablation,
    "iqm": {ctx: {str(k): float(v) for k, v in row.items()} for ctx, row in scale_table.iterrows()}})

# %%
common.write_json("metrics/cfb_returns.json", {"returns": records, "seeds": SEEDS, "rollouts": EVAL.rollouts})
common.write_json("metrics/cfb_ablation.json", {"context": actx.name, "rows": ablation.to_dict("records"),
                                                "true_delta_r": oracle_table.to_dict("records"),
                                                "true_delta_r_iqm": {c: {str(k): float(v) for k, v in row.items()}
                                                                     for c, row in true_iqm.iterrows()},
                                                "oracle_penalties": CFB.oracle_penalties})
