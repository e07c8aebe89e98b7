# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 6. Table 1: FB, CFB and the TD7 oracle under changed dynamics
#
# The `results` stage. It reads the per-episode returns written by the `cfb` and `td7` stages, adds the
# scripted shortest-path planner of the data stage on the same spawns, and computes, per (context, task,
# method), the interquartile mean over seeds × rollouts with a 95 % stratified bootstrap confidence
# interval (rliable; reps and random state from `evaluation`, so the table is the same byte for byte on
# every run). It writes `results/table1.{csv,md,tex}` and an interval plot, and puts the paper's numbers
# beside ours.

# %% tags=["parameters"]
env = None
contexts = None
evaluation = None
seeds = None
train_tasks = None

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import common, config, data, envs, evaluation as ev, planner, plots

P = config.fill(env=env, contexts=contexts, evaluation=evaluation, seeds=seeds, train_tasks=train_tasks)
ENV = config.from_dict(ev.EnvConfig, P["env"], "env")
EVAL = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
SEEDS = config.parse_seeds(P["seeds"])  # distinct seeds: a repeat would count one run twice
ROWS = [("train", t) for t in envs.parse_train_tasks(P["train_tasks"])]
ROWS += [(c.name, c.task) for c in CONTEXTS.values() if c.name != "train"]
records = common.read_json("metrics/cfb_returns.json")["returns"]
for s in SEEDS:
    records += common.read_json(f"metrics/td7/seed{s}.json")["returns"]
for ctx, task in ROWS:  # the planner is deterministic given the spawn: one set of the evaluation spawns
    r = ev.evaluate(planner.shortest_path(CONTEXTS[ctx], task), CONTEXTS[ctx], task, EVAL.rollouts, EVAL.eval_seed,
                    ENV.reward, ENV.dense_margin, ENV.action_repeat)
    records += ev.return_records("planner", ctx, task, 0, r)
returns = pd.DataFrame(records)
returns = returns[[(c, t) in ROWS for c, t in zip(returns.context, returns.task)]]
table = ev.summarize(returns, EVAL.bootstrap_reps, EVAL.bootstrap_seed)
order = {m: i for i, m in enumerate(["FB", "CFB", "TD7", "planner"])}
rank = {"row": [ROWS.index(k) for k in zip(table.context, table.task)], "m": table.method.map(order)}
table = table.assign(**rank).sort_values(["row", "m"]).drop(columns=["row", "m"]).reset_index(drop=True)
common.atomic_write_text("results/table1.csv", table.round(2).to_csv(index=False))
table.round(1)

# %% [markdown]
# ## Table 1, as in the paper (IQM [95 % CI]; max 1000)

# %%
PAPER = {  # the paper's Table 1 (IQM ± 95 % CI half-width, 5 seeds x 10 rollouts, full scale)
    ("train", "reach_top_left"): {"FB": "930 ± 10", "CFB": "930 ± 10", "TD7": "985 ± 7"},
    ("train", "reach_top_right"): {"FB": "810 ± 33", "CFB": "810 ± 10", "TD7": "905 ± 12"},
    ("train", "reach_bottom_right"): {"FB": "405 ± 33", "CFB": "405 ± 33", "TD7": "901 ± 10"},
    ("top_left", "reach_top_left"): {"FB": "250 ± 31", "CFB": "890 ± 10", "TD7": "965 ± 11"},
    ("top_middle", "reach_top_right"): {"FB": "112 ± 5", "CFB": "676 ± 28", "TD7": "812 ± 24"},
    ("middle_right", "reach_bottom_right"): {"FB": "88 ± 13", "CFB": "395 ± 42", "TD7": "889 ± 18"},
}
cell = table.assign(value=[f"{r.iqm:.0f} [{r.ci_low:.0f}, {r.ci_high:.0f}]" for r in table.itertuples()])
wide = cell.pivot_table(index=["context", "task"], columns="method", values="value", aggfunc="first", sort=False)
wide = wide[[m for m in order if m in wide.columns]]
for m in ("FB", "CFB", "TD7"):
    wide[f"paper {m}"] = [PAPER.get(k, {}).get(m, "-") for k in wide.index]
n_seeds = table.groupby("method").n_seeds.max().to_dict()
note = (f"IQM [95 % stratified-bootstrap CI] over seeds x {EVAL.rollouts} rollouts; seeds: "
        + ", ".join(f"{m} {n}" for m, n in n_seeds.items()) + f"; reward `{ENV.reward}`. FB = CFB in the train "
        "context (Δr = 0). Paper columns: the paper's Table 1 (IQM ± CI).")
common.atomic_write_text("results/table1.md", wide.reset_index().to_markdown(index=False) + f"\n\n{note}\n")
common.atomic_write_text("results/table1.tex", wide.reset_index().to_latex(index=False, escape=True)
                         + f"% {note}\n")
wide

# %% [markdown]
# ## Interval plot

# %%
fig, axes = plt.subplots(1, len(ROWS), figsize=(2.2 * len(ROWS), 2.8), sharey=True)
colors = {"FB": "#e67e22", "CFB": "#8e44ad", "TD7": "#16a085", "planner": "#7f8c8d"}
for ax, (ctx, task) in zip(axes, ROWS):
    g = table[(table.context == ctx) & (table.task == task)]
    for i, r in enumerate(g.itertuples()):
        ax.errorbar(i, r.iqm, yerr=[[r.iqm - r.ci_low], [r.ci_high - r.iqm]], fmt="o", color=colors[r.method],
                    capsize=3, label=r.method)
    ax.set_xticks(range(len(g)), g.method, rotation=45, fontsize=7)
    ax.set_title(f"{plots.context_title(ctx)}\n{task.removeprefix('reach_')}", fontsize=8)
    ax.set_ylim(0, 1000)
axes[0].set_ylabel("return (IQM, 95 % CI)")
fig.tight_layout()
plots.savefig(fig, "table1_intervals")
plt.show()

# %% [markdown]
# ## Probability that CFB improves on FB (rliable, per test context)

# %%
poi = []
for ctx, task in ROWS:
    if ctx == "train":
        continue
    g = returns[(returns.context == ctx) & (returns.task == task)]
    x, y = (g[g.method == m]["return"].to_numpy() for m in ("CFB", "FB"))
    p, lo, hi = ev.probability_of_improvement(x, y, EVAL.bootstrap_reps, EVAL.bootstrap_seed)
    poi.append({"context": ctx, "task": task, "p_cfb_gt_fb": p, "ci_low": lo, "ci_high": hi, "n": len(x)})
poi = pd.DataFrame(poi)
common.atomic_write_text("results/prob_improvement.csv", poi.round(4).to_csv(index=False))
poi.round(3)

# %% [markdown]
# The acceptance per test context, on returns rounded to 0.01 (as for P(CFB > FB)): the dense
# reward's tails give "zero" returns such as 1e-60 against 1e-80, which must not count as CFB > FB.

# %%
def r01(x):
    return round(float(x), 2)


acc = {}
for ctx, task in ROWS:
    if ctx == "train":
        continue
    g = table[(table.context == ctx) & (table.task == task)].set_index("method")
    acc[ctx] = {"cfb_above_fb": r01(g.loc["CFB", "iqm"]) > r01(g.loc["FB", "iqm"]),
                "cis_apart": r01(g.loc["CFB", "ci_low"]) > r01(g.loc["FB", "ci_high"]),
                "oracle_at_or_above_cfb": r01(g.loc["TD7", "iqm"]) >= r01(g.loc["CFB", "iqm"])}
pd.DataFrame(acc).T

# %% [markdown]
# ## The TD7 oracle against the planner, and whether it converged
#
# Per cell: TD7's IQM over the planner's (the TD7 study asks for ≥ 0.8 wherever the context's dataset holds
# transitions in the target's room; `room_share` of `metrics/data.json`), and the periodic evaluations of
# the last quarter of training (`metrics/td7/seed<s>_curves.csv`, mean over seeds): their range and the
# change from the first to the last of them. A flat last quarter is what "trained until convergence" can
# mean at this budget.

# %%
rooms = common.read_json("metrics/data.json")["room_share"]
curves = pd.concat([pd.read_csv(f"metrics/td7/seed{s}_curves.csv").assign(seed=s) for s in SEEDS])
curves = curves.dropna(subset=["return"])
td7_rows = []
for ctx, task in ROWS:
    g = table[(table.context == ctx) & (table.task == task)].set_index("method")
    c = curves[(curves.context == ctx) & (curves.task == task)].groupby("step")["return"].mean()
    last = c[c.index >= 0.75 * c.index.max()] if len(c) else c
    share = rooms.get(ctx, {}).get(data.target_room(task))
    td7_rows.append({"context": ctx, "task": task, "target_room_share": share,
                     "td7_iqm": g.loc["TD7", "iqm"], "planner_iqm": g.loc["planner", "iqm"],
                     "ratio": g.loc["TD7", "iqm"] / max(g.loc["planner", "iqm"], 1e-9),
                     "meets_0.8": bool(g.loc["TD7", "iqm"] >= 0.8 * g.loc["planner", "iqm"]),
                     "last_quarter_evals": len(last),
                     "last_quarter_range": float(last.max() - last.min()) if len(last) else float("nan"),
                     "last_quarter_change": float(last.iloc[-1] - last.iloc[0]) if len(last) else float("nan")})
td7_check = pd.DataFrame(td7_rows)
common.write_json("metrics/results.json", {"acceptance": acc, "table": table.round(2).to_dict("records"),
                                           "td7_oracle": td7_check.round(3).to_dict("records")})
td7_check.round(2)
