# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 7. How much test-context data does CFB need?
#
# The paper's "Next Steps" ask how sensitive CFB is to the size of the dataset recovered from the test
# context. The `dataset_size` stage answers it: for every seed, test context and size |d_c| in
# `cfb.dataset_sizes`, the two classifiers are retrained on the train dataset against |d_c| transitions
# drawn from that context's collection (a seeded uniform sample of `data/datasets/<context>.npz`; the
# `classifiers` stage uses the 10,000 of `<context>_inference.npz`), z is inferred with r + Δr from the same
# labels as in the `cfb` stage, and the policy is rolled out in the test context. FB (no Δr) and the TD7
# oracle are the references. Beside the returns: the Δr check of the `classifiers` notebook at each size,
# so that a flat curve can be told apart: classifiers that do not find the changed transitions (AUC near
# or below 0.5) versus an FB model that cannot use a right Δr.

# %% tags=["parameters"]
runtime = None
env = None
contexts = None
evaluation = None
cfb = None
classifiers = None
fb = None
seeds = None
progress = True

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import cfb as cfb_lib, common, config, data, envs, evaluation as ev, plots
from cfb_lib import dataset_size, fb as fb_lib, store

P = config.fill(runtime=runtime, env=env, contexts=contexts, evaluation=evaluation, cfb=cfb,
                classifiers=classifiers, fb=fb, seeds=seeds)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
ENV = config.from_dict(ev.EnvConfig, P["env"], "env")
EVAL = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
CFB = config.from_dict(cfb_lib.CFBConfig, P["cfb"], "cfb")
SEEDS = config.parse_seeds(P["seeds"])
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
TEST = [c for c in CONTEXTS.values() if c.name != "train"]
TRAIN = data.load_dataset("data/datasets/train.npz")
K = config.from_dict(fb_lib.FBConfig, P["fb"], "fb").inference_labels
LABELS = {s: cfb_lib.inference_labels(TRAIN, K, s) for s in SEEDS}  # the cfb stage's labels
models = {s: fb_lib.load_model(f"data/models/fb/seed{s}.pt") for s in SEEDS}
collected = {c.name: len(data.load_dataset(f"data/datasets/{c.name}.npz")) for c in TEST}
pd.DataFrame({c.name: {"collected": collected[c.name], "sizes": [min(n, collected[c.name]) for n in CFB.dataset_sizes]}
              for c in TEST})

# %% [markdown]
# ## Classifiers and CFB at each size
#
# `cfb_lib.dataset_size` runs the points (seed, context, size) in `cfb.workers` processes side by side, one
# torch thread each, so the result does not depend on the number of workers. Each finished point is cached in
# `data/cache/dataset_size/` under a hash of its settings and of the bytes of the files it reads (train and
# test datasets, the seed's FB model): an interrupted stage resumes with the points it has not done, and
# `python -m cfb_lib.dataset_size` computes them ahead of the stage. The folder is the stage's stored output
# (DVC `persist`): after a restore the committed run's points are reused, so a new context computes only its
# own, and the points this run does not read (superseded inputs, a removed context) are deleted.

# %%
points, settings = dataset_size.stage_points(P, SEEDS)
CACHE = "data/cache/dataset_size"
done = dataset_size.run_points(points, settings, CACHE, CFB.workers, progress)
pruned = store.prune_folder(CACHE, [dataset_size.cache_path(p, settings, CACHE) for p in points])
print(f"{len(points)} points; {len(pruned)} superseded cache entries deleted")
records = [rec for d in done for rec in d["records"]]
checks = [d["check"] for d in done]
returns = pd.DataFrame(records)
check = pd.DataFrame(checks)

# %% [markdown]
# References: FB (z from r alone; the same spawns and labels as the `cfb` stage, so the same returns) and the
# TD7 oracle of each seed (`metrics/td7/`).

# %%
fb_refs = []
for s in SEEDS:
    for ctx in TEST:
        r = ev.evaluate(cfb_lib.task_policy(models[s], LABELS[s], ctx.task, ENV, action=EVAL.fb_action), ctx, ctx.task,
                        EVAL.rollouts, EVAL.eval_seed, ENV.reward, ENV.dense_margin, ENV.action_repeat)
        fb_refs += ev.return_records("FB", ctx.name, ctx.task, s, r)
refs = pd.DataFrame(fb_refs)
for s in SEEDS:
    refs = pd.concat([refs, pd.DataFrame(common.read_json(f"metrics/td7/seed{s}.json")["returns"])])
refs = refs[refs.seed.isin(SEEDS) & refs.method.isin(["FB", "TD7"])]
rows = []
for (ctx, size), g in returns.groupby(["context", "size"]):
    point, lo, hi = ev.iqm_ci(g["return"].to_numpy(), EVAL.bootstrap_reps, EVAL.bootstrap_seed)
    rows.append({"context": ctx, "method": "CFB", "size": size, "iqm": point, "ci_low": lo, "ci_high": hi,
                 "n_runs": len(g)})
for (ctx, method), g in refs[refs.context.isin([c.name for c in TEST])].groupby(["context", "method"]):
    point, lo, hi = ev.iqm_ci(g["return"].to_numpy(), EVAL.bootstrap_reps, EVAL.bootstrap_seed)
    rows.append({"context": ctx, "method": method, "size": None, "iqm": point, "ci_low": lo, "ci_high": hi,
                 "n_runs": len(g)})
summary = pd.DataFrame(rows)
summary.round(1)

# %% [markdown]
# ## Figure: CFB's IQM against |d_c| (95 % CI), FB and TD7 as references; the Δr check below

# %%
fig, axes = plt.subplots(2, len(TEST), figsize=(3.6 * len(TEST), 5.6), sharex=True, squeeze=False)
for j, ctx in enumerate(TEST):
    ax, ax2 = axes[0, j], axes[1, j]
    c = summary[(summary.context == ctx.name) & (summary.method == "CFB")].sort_values("size")
    ax.fill_between(c["size"], c.ci_low, c.ci_high, color="#8e44ad", alpha=0.2)
    ax.plot(c["size"], c.iqm, "o-", color="#8e44ad", label="CFB")
    for method, color in (("FB", "#e67e22"), ("TD7", "#2c3e50")):
        ref = summary[(summary.context == ctx.name) & (summary.method == method)]
        if len(ref):
            r = ref.iloc[0]
            ax.axhspan(r.ci_low, r.ci_high, color=color, alpha=0.12)
            ax.axhline(r.iqm, color=color, ls="--", lw=1.2, label=f"{method} ({r.iqm:.0f})")
    ax.set(xscale="log", ylim=(0, 1000), title=f"{plots.context_title(ctx.name)} ({ctx.task})",
           ylabel="IQM return" if j == 0 else None)
    ax.legend(fontsize=7, loc="upper left")
    k = check[check.context == ctx.name].groupby("size")[["auc", "share_lowest_decile"]].mean()
    ax2.plot(k.index, k.auc, "s-", color="#16a085", label="AUC: impossible labels get lower Δr (chance 0.5)")
    ax2.plot(k.index, k.share_lowest_decile, "^-", color="#c0392b", label="impossible in lowest decile (chance 0.1)")
    ax2.axhline(0.5, color="#16a085", lw=0.6, ls=":")
    ax2.axhline(0.1, color="#c0392b", lw=0.6, ls=":")
    ax2.set(xscale="log", ylim=(0, 1), xlabel="|d_c| (test-context transitions)",
            ylabel="Δr check" if j == 0 else None)
    ax2.legend(fontsize=6.5, loc="upper left")
    sizes = sorted(returns[returns.context == ctx.name]["size"].unique())
    ax2.set_xticks(sizes, [f"{n / 1000:g}k" for n in sizes])
    ax2.minorticks_off()
fig.tight_layout()
plots.savefig(fig, "cfb_dataset_size")
plt.show()

# %%
common.write_json("metrics/cfb_dataset_size.json", {
    "sizes": CFB.dataset_sizes, "seeds": SEEDS, "rollouts": EVAL.rollouts,
    "summary": summary.astype(object).where(summary.notna(), None).to_dict("records"),  # size: null for references
    "delta_r_check": check.to_dict("records"), "returns": records})
