# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 5. The oracle: offline TD7 on each context's own data
#
# The `td7` stage, one run per seed (`dvc repro td7@0`). TD7 (Fujimoto et al., 2023; the paper's
# Appendix B.3, Table 4) is trained offline on a context's full exploration dataset labelled with that
# context's task reward: one oracle per test context (with its task) and one per train-context task of
# Table 1. It sees test-context data with rewards, which FB and CFB never do, so it is an upper reference.
# Checkpoints resume after an interruption, as for FB (keyed on the config and the data's content). A
# finished oracle whose settings and labelled data are those of its stored model (the model file records
# its checkpoint folder's name and the digest of the training code) is loaded, not retrained: adding a context trains only the new oracles.

# %% tags=["parameters"]
runtime = None
env = None
contexts = None
evaluation = None
td7 = None
train_tasks = None
seed = 0  # TD7 seed (the DVC stage td7@<seed>)
progress = True

# %%
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import common, config, data, envs, evaluation as ev, plots
from cfb_lib import td7 as td7_lib

P = config.fill(runtime=runtime, env=env, contexts=contexts, evaluation=evaluation, td7=td7,
                train_tasks=train_tasks)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
ENV = config.from_dict(ev.EnvConfig, P["env"], "env")
EVAL = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
CFG = config.from_dict(td7_lib.TD7Config, {**P["td7"], "seed": seed}, "td7")
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
RUNS = td7_lib.stage_runs(CONTEXTS, envs.parse_train_tasks(P["train_tasks"]))
pd.DataFrame(RUNS, columns=["context", "task"])

# %% [markdown]
# ## Training
#
# Rewards r(s', a) of the run's task (the `env.reward` reward) label every transition; `not_done` = 1
# everywhere (episodes end by time limit only).

# %%
MODELS = Path(f"data/models/td7/seed{seed}")  # kept between runs of the stage (DVC `persist`)
MODELS.mkdir(parents=True, exist_ok=True)
wanted = {f"{c}_{t}.pt" for c, t in RUNS} | {f"{c}_{t}_curve.csv" for c, t in RUNS}
for stale in sorted(p for p in MODELS.iterdir() if p.name not in wanted):  # a context removed from params.yaml
    stale.unlink()
records, curves, seconds, reused, other_code = [], [], {}, [], {}
for ctx_name, task in RUNS:
    arrays = td7_lib.labelled_arrays(data.load_dataset(f"data/datasets/{ctx_name}.npz"), task, ENV)
    eval_fn = ev.curve_eval(td7_lib.make_policy, CONTEXTS[ctx_name], task, ENV, EVAL)
    # checkpoint folder keyed on the config and the labelled data's content: other data, new folder
    run_dir = td7_lib.stage_run_dir(CFG, ctx_name, task, arrays)
    model, curve_file = MODELS / f"{ctx_name}_{task}.pt", MODELS / f"{ctx_name}_{task}_curve.csv"
    key = td7_lib.oracle_key(run_dir)  # settings, data and training code
    t0 = time.perf_counter()
    if td7_lib.agent_key(model) == key and curve_file.exists():
        # this oracle's settings and data are those of the stored model (e.g. after adding a context)
        agent = td7_lib.load_agent(model)
        reused.append(f"{ctx_name}/{task}")
    else:
        # trains, continues a checkpoint, or loads the folder's finished model.pt (what the store keeps)
        agent = td7_lib.train(CFG, arrays, run_dir, eval_fn=eval_fn, progress=progress)
        trained_under = td7_lib.agent_key(run_dir / "model.pt")
        if trained_under != key:  # a stored oracle of other training code: kept under its own key, so the
            other_code[f"{ctx_name}/{task}"] = trained_under.split("/")[-1]  # warning shows on each run
        common.atomic_copy(run_dir / "model.pt", model)  # the oracle's own file, byte for byte
        common.atomic_write_text(curve_file, (run_dir / "curve.csv").read_text())
        seconds[f"{ctx_name}/{task}"] = round(time.perf_counter() - t0, 1)
    curve = pd.read_csv(curve_file).assign(context=ctx_name, task=task)
    curves.append(curve)
    r = ev.evaluate(td7_lib.make_policy(agent), CONTEXTS[ctx_name], task, EVAL.rollouts, EVAL.eval_seed,
                    ENV.reward, ENV.dense_margin, ENV.action_repeat)
    records += ev.return_records("TD7", ctx_name, task, seed, r)
curves = pd.concat(curves, ignore_index=True)
common.atomic_write_text(f"metrics/td7/seed{seed}_curves.csv", curves.to_csv(index=False))
returns = pd.DataFrame(records)
returns.groupby(["context", "task"])["return"].agg(iqm=ev.iqm, mean="mean", n="count").round(1)

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
for (ctx_name, task), g in curves.groupby(["context", "task"], sort=False):
    label = f"{ctx_name} / {task}"
    axes[0].plot(g.step, g.critic_loss, label=label)
    e = g.dropna(subset=["return"])
    axes[1].plot(e.step, e["return"], marker="o", ms=3, label=label)
axes[0].set(xlabel="update", ylabel="critic loss", yscale="log", title=f"TD7 (seed {seed})")
axes[1].set(xlabel="update", ylabel=f"return ({EVAL.curve_rollouts} episodes)", ylim=(0, 1000))
axes[1].legend(fontsize=6)
fig.tight_layout()
plots.savefig(fig, f"td7_curves_seed{seed}")
plt.show()

# %%
fig, axes = plt.subplots(1, len(RUNS), figsize=(2.6 * len(RUNS), 2.8))
for ax, (ctx_name, task) in zip(np.atleast_1d(axes), RUNS):
    agent = td7_lib.load_agent(MODELS / f"{ctx_name}_{task}.pt")
    out = ev.rollout(td7_lib.make_policy(agent), CONTEXTS[ctx_name], task, 5, EVAL.eval_seed, ENV.reward,
                     ENV.dense_margin, record=True,
                     action_repeat=ENV.action_repeat)
    plots.draw_maze(ax, CONTEXTS[ctx_name], task, title=f"{plots.context_title(ctx_name)}\n{task}")
    plots.trajectories(ax, out["obs"][..., :2], "#16a085")
fig.tight_layout()
plots.savefig(fig, f"td7_rollouts_seed{seed}")
plt.show()

# %%
common.write_json(f"metrics/td7/seed{seed}.json", {"seed": seed, "num_steps": CFG.num_steps, "returns": records})
# wall times go to a file of their own, outside metrics/td7/ (a dependency of the results stage): an identical
# re-run of TD7 then leaves the results stage up to date
common.write_json(f"metrics/td7_seconds_seed{seed}.json", {"seed": seed, "train_seconds_this_call": seconds,
                                                          "reused": reused,
                                                          "trained_under_other_code": other_code})
