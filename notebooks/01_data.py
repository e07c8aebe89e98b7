# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # 1. The maze, its contexts, and the exploration datasets
#
# This notebook is the `data` stage of the pipeline (`dvc repro data`), the report on the `collect@<context>`
# stages. It
#
# 1. builds the four maze contexts of the paper (Figure 2): the unmodified ExORL point-mass maze (`train`)
#    and three test contexts whose obstacles change the dynamics;
# 2. calibrates the reward and the contexts with two scripted controllers (a shortest-path planner and a
#    straight-line controller that ignores obstacles);
# 3. reads the reward-free exploration dataset of every context (made by the `collect@<context>` stages
#    with URLB's RND agent, with its dynamics-inference sub-sample) and measures state coverage;
# 4. draws Figure 3 (state occupancy of every dataset) and writes `metrics/data.json`.
#
# All logic lives in `cfb_lib` (`envs`, `planner`, `rnd`, `data`, `plots`); this notebook tells the story.

# %% tags=["parameters"]
# Sections of params.yaml, injected by `python -m cfb_lib.run_notebook`; None reads params.yaml.
runtime = None
contexts = None
env = None
data = None
progress = True  # tqdm progress bars

# %%
import os
import time

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import common, config, data as data_lib, envs, plots
from cfb_lib.evaluation import EnvConfig
from cfb_lib.evaluation import calibration_table

P = config.fill(runtime=runtime, contexts=contexts, env=env, data=data)
common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
CONTEXTS = envs.load_contexts({"contexts": P["contexts"]})
ENV = config.from_dict(EnvConfig, P["env"], "env")
CFG = config.from_dict(data_lib.DataConfig, P["data"], "data")
TEST = [c for c in CONTEXTS.values() if c.name != "train"]
DATA_DIR, METRICS_DIR = "data/datasets", "metrics/collect"
pd.DataFrame(envs.contexts_table(CONTEXTS.values()))

# %% [markdown]
# ## The maze and its contexts (Figure 2)
#
# A 0.6 m × 0.6 m arena with a "+" cross (arm half-length 0.18 m) that leaves four doorways; a ball of
# radius 1 cm and mass 0.3 kg on two slide joints (±0.29 m, damping 1) driven by motors of gear 0.1, so a
# full control of 1 gives a terminal speed of 0.1 m/s. One control step is 0.02 s and an episode has
# 1000 steps. The ball spawns uniformly in the top-left square [−0.29, −0.15] × [0.15, 0.29] (blue) at
# rest. Each test context adds obstacles (red) between the spawn and its task's target (star).

# %%
fig, axes = plt.subplots(1, len(CONTEXTS), figsize=(2.3 * len(CONTEXTS), 2.5))
for ax, ctx in zip(np.atleast_1d(axes), CONTEXTS.values()):
    plots.draw_maze(ax, ctx, ctx.task, title=plots.context_title(ctx.name) + (f"\n{ctx.task}" if ctx.task else "\nall four tasks"))
    if ctx.task is None:  # the train context is evaluated on every task: mark all four targets
        for t in envs.TASKS:
            plots.draw_target(ax, t, alpha=0.6)
fig.tight_layout()
plots.savefig(fig, "fig2_contexts")
plt.show()

# %% [markdown]
# ## Rewards
#
# Every reward is a function of the next state s' = (x, y, ·) and the action u, multiplied by ExORL's
# small-control factor c(u) = (mean_i(1 − u_i²) + 4) / 5 ∈ [0.8, 1]. With d = ‖(x, y) − target‖:
#
# * **sparse** (ExORL exactly): r = tolerance(d; bounds = (0, 0.015), margin = 0.015, gaussian) · c(u),
#   i.e. 1 inside 1.5 cm and exp(log(0.1)·((d − 0.015)/0.015)²) beyond.
# * **dense** (default, the paper's "dense" reward): the same tolerance with a wider margin m
#   (`env.dense_margin`, 0.05 m): r = exp(log(0.1)·((d − 0.015)/m)²) · c(u) for d > 0.015.
# * **linear** (the paper's words read literally): r = clip(1 − d / D, 0, 1) · c(u), D = 0.849 m the
#   arena diagonal.
#
# The calibration below rolls out a shortest-path planner (occupancy grid of the free space, walls
# inflated by the ball radius plus a margin, waypoint follower) and a straight-line controller that
# ignores obstacles, `data.calibration_episodes` spawns each (20 by default), for every context and task.

# %%
t0 = time.perf_counter()
calib = pd.DataFrame(calibration_table(CONTEXTS, episodes=CFG.calibration_episodes, seed=0, margin=ENV.dense_margin))
calib_seconds = time.perf_counter() - t0
calib.round(1)

# %%
r = ENV.reward
own = calib[calib.context_task].copy()
own["straight / planner"] = own[f"straight_{r}"] / own[f"planner_{r}"]
own["straight loses >= half"] = own["straight / planner"] <= 0.5
own[["context", "task", f"planner_{r}", f"straight_{r}", "straight / planner", "straight loses >= half"]].round(3)

# %% [markdown]
# Under the default reward the straight-line controller must lose at least half of the planner's return
# in every test context; otherwise the context would not really change what a policy has to do. Under the
# `linear` reward a mass stuck a few centimetres from the target still earns most of the maximum, so
# `top_left` would test nothing there (see `docs/deviations.md`).

# %%
if not own["straight loses >= half"].all():
    raise AssertionError(f"a test context is not a real change of dynamics under the {r} reward:\n{own}")

# %% [markdown]
# ## Exploration datasets
#
# Each context's dataset is made by its own stage, `collect@<context>` (`python -m cfb_lib.collect <context>`),
# so a context added to params.yaml is collected alone and the others keep their stored files. There an RND
# agent (URLB's DDPG + Random Network Distillation, reward-free) explores the context with `data.n_envs`
# environments stepped side by side. Their episodes start at evenly spread phases (`data.stagger`), so that
# side-by-side episodes are run by different snapshots of the learning policy rather than being near-copies
# of one another; as in URLB, an episode enters the replay once it is finished. The RND collection and its
# uniform-random coverage baseline run side by side (`data.workers`, one torch thread each, so the result
# does not depend on how many run at once). The train dataset can instead be ExORL's own RND buffer
# (`data.exorl_dir`), when it is on disk. This notebook reads what those stages wrote.
#
# Where episodes start (`data.test_starts`): the train context always starts in the spawn square, as
# ExORL's RND data does. The paper also runs RND from the task's spawn in the test contexts (`spawn`, the
# `paper` profile); at our budget that data stays trapped near the spawn (dense coverage 0.37 / 0.59 / 0.75),
# and the classifiers then learn the test data's state density instead of its dynamics. The default profile
# starts each test-context episode anywhere in the context's reachable free space (`free`), so that the
# test data covers the maze (docs/deviations.md, docs/cfb_study.md).

# %%
datasets, inference, collected = {}, {}, {}
for ctx in CONTEXTS.values():
    for f in (f"{DATA_DIR}/{ctx.name}.npz", f"{METRICS_DIR}/{ctx.name}.json"):
        if not os.path.exists(f):
            raise FileNotFoundError(f"{f} is missing: run `dvc repro collect@{ctx.name}` (or `make restore`)")
    datasets[ctx.name] = data_lib.load_dataset(f"{DATA_DIR}/{ctx.name}.npz")
    collected[ctx.name] = common.read_json(f"{METRICS_DIR}/{ctx.name}.json")
    if ctx.name != "train":
        inference[ctx.name] = data_lib.load_dataset(f"{DATA_DIR}/{ctx.name}_inference.npz")
seconds = {k: m["collection_seconds"] for k, m in collected.items()}
pd.DataFrame({"transitions": {k: len(v) for k, v in datasets.items()}, "collection seconds": seconds,
              "source": {k: m["source"] for k, m in collected.items()}})

# %% [markdown]
# ## Coverage and room shares
#
# * coverage: the fraction of reachable free-space cells (2 cm grid, cells connected to the spawn area)
#   that a dataset visits at least once, for RND and for uniform-random actions on the same budget;
# * dense coverage: the fraction visited at least 5 times (a dataset, not a single path, covers them);
# * room shares: the fraction of transitions whose next state lies in each room (split at x = 0, y = 0);
#   for a test context, its target room's share in the full dataset and in the dynamics-inference sample.

# %%
cov, dense, rooms, target_share = {}, {}, {}, {}
for name, ds in datasets.items():
    ctx = CONTEXTS[name]
    cov[name] = collected[name]["coverage"]  # of the dataset and of the random baseline (collect stage)
    dense[name] = data_lib.dense_coverage(ds, ctx, CFG.coverage_cell)
    rooms[name] = data_lib.room_share(ds)
    if ctx.task:
        room = data_lib.target_room(ctx.task)
        target_share[name] = {"room": room, "full": rooms[name][room],
                              "inference": data_lib.room_share(inference[name])[room]}
coverage = pd.DataFrame(cov).T.assign(dense_rnd=pd.Series(dense))
display_rooms = pd.DataFrame(rooms).T
coverage.round(3)

# %%
display_rooms.round(3)

# %%
pd.DataFrame(target_share).T

# %% [markdown]
# ## State occupancy of the datasets (Figure 3)

# %%
fig, axes = plt.subplots(1, len(datasets), figsize=(2.6 * len(datasets) + 0.8, 3.5))
for ax, (name, ds) in zip(np.atleast_1d(axes), datasets.items()):
    im = plots.heatmap(ax, data_lib.occupancy(ds.next_observation[:, :2], 0.01), 0.01)
    plots.draw_maze(ax, CONTEXTS[name], spawn=False,
                    title=f"{plots.context_title(name)}\n{len(ds) / 1e3:,.0f}k transitions\ncoverage {cov[name]['rnd']:.0%}")
    sh = rooms[name]
    ax.set_xlabel(f"TL {sh['top_left']:.2f}  TR {sh['top_right']:.2f}\nBL {sh['bottom_left']:.2f}  "
                  f"BR {sh['bottom_right']:.2f}", fontsize=8)
fig.colorbar(im, ax=axes, shrink=0.8, label="log10(1 + visits), 1 cm cells")
plots.savefig(fig, "fig3_datasets")
plt.show()

# %%
metrics = {
    "transitions": {k: len(v) for k, v in datasets.items()},
    "inference_size": CFG.inference_size,
    "collection_seconds": {k: round(float(v), 1) for k, v in seconds.items()},
    "collection_seconds_total": round(float(sum(seconds.values())), 1),
    "collection_timing": {k: m["collection_timing"] for k, m in collected.items()},  # seconds, CPU, threads
    "calibration_seconds": round(calib_seconds, 1),
    "machine": common.machine_info(),  # of this process
    "coverage": {k: {m: round(float(x), 4) for m, x in row.items()} for k, row in cov.items()},
    "dense_coverage": {k: round(float(v), 4) for k, v in dense.items()},
    "room_share": {k: {r_: round(float(v), 4) for r_, v in row.items()} for k, row in rooms.items()},
    "target_room_share": {k: {"room": v["room"], "full": round(float(v["full"]), 4),
                              "inference": round(float(v["inference"]), 4)} for k, v in target_share.items()},
    "calibration": {f"{r_['context']}/{r_['task']}": {k: round(v, 1) for k, v in r_.items() if k.startswith(("planner", "straight"))}
                    for r_ in calib.to_dict("records")},
    "agent": CFG.agent,
    "test_starts": CFG.test_starts,
    "train_source": "exorl" if CFG.exorl_dir else CFG.agent,
}
common.write_json("metrics/data.json", metrics)
metrics["coverage"]
