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
# This notebook is the `data` stage of the pipeline (`dvc repro data`). It
#
# 1. builds the four maze contexts of the paper (Figure 2): the unmodified ExORL point-mass maze (`train`)
#    and three test contexts whose obstacles change the dynamics;
# 2. calibrates the reward and the contexts with two scripted controllers (a shortest-path planner and a
#    straight-line controller that ignores obstacles);
# 3. collects a reward-free exploration dataset in every context with URLB's RND agent, draws the
#    dynamics-inference sub-samples and measures state coverage;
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
DATA_DIR, CACHE_DIR = "data/datasets", "data/cache"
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
# An RND agent (URLB's DDPG + Random Network Distillation, reward-free) explores each context with
# `data.n_envs` environments stepped side by side. Their episodes start at evenly spread phases
# (`data.stagger`), so that side-by-side episodes are run by different snapshots of the learning policy
# rather than being near-copies of one another; as in URLB, an episode enters the replay once it is
# finished. `data.workers` collections run side by side in separate processes (one torch thread each, so
# the result does not depend on how many run at once). The train dataset can instead be ExORL's own RND
# buffer (`data.exorl_dir`), when it is on disk. Finished collections are cached, so an interrupted stage
# resumes with the contexts still missing.
#
# Where episodes start (`data.test_starts`): the train context always starts in the spawn square, as
# ExORL's RND data does. The paper also runs RND from the task's spawn in the test contexts (`spawn`, the
# `paper` profile); at our budget that data stays trapped near the spawn (dense coverage 0.37 / 0.59 / 0.75),
# and the classifiers then learn the test data's state density instead of its dynamics. The default profile
# starts each test-context episode anywhere in the context's reachable free space (`free`), so that the
# test data covers the maze (docs/deviations.md, docs/cfb_study.md).

# %%
jobs = [(ctx, CFG.train_steps if ctx.name == "train" else CFG.test_steps, None) for ctx in CONTEXTS.values()
        if not (ctx.name == "train" and CFG.exorl_dir)]
baseline_jobs = [(ctx, steps if CFG.random_baseline_steps < 0 else CFG.random_baseline_steps, "random")
                 for ctx, steps, _ in jobs if CFG.random_baseline_steps != 0]
t0 = time.perf_counter()
collected = data_lib.collect_many(jobs + baseline_jobs, CFG, CACHE_DIR, progress=progress)
collection_wall = time.perf_counter() - t0
rnd_sets = {ctx.name: ds for (ctx, _, _), ds in zip(jobs, collected[:len(jobs)])}
random_sets = {ctx.name: ds for (ctx, _, _), ds in zip(baseline_jobs, collected[len(jobs):])}
datasets, seconds, inference = {}, {}, {}
for ctx in CONTEXTS.values():
    if ctx.name == "train" and CFG.exorl_dir:
        t0 = time.perf_counter()
        ds = data_lib.load_exorl(CFG.exorl_dir)
        ds.timing = {"seconds": time.perf_counter() - t0}
    else:
        ds = rnd_sets[ctx.name]
    data_lib.save_dataset(f"{DATA_DIR}/{ctx.name}.npz", ds)
    datasets[ctx.name] = ds
    seconds[ctx.name] = ds.timing.get("seconds", float("nan"))
    if ctx.name != "train":
        inference[ctx.name] = data_lib.subsample(ds, CFG.inference_size, CFG.seed)
        data_lib.save_dataset(f"{DATA_DIR}/{ctx.name}_inference.npz", inference[ctx.name])
pd.DataFrame({"transitions": {k: len(v) for k, v in datasets.items()}, "collection seconds": seconds})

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
    cov[name] = {"rnd": data_lib.coverage(ds, ctx, CFG.coverage_cell)}
    if name in random_sets:
        cov[name]["random"] = data_lib.coverage(random_sets[name], ctx, CFG.coverage_cell)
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
    # wall time of this run's collections (two at a time with data.workers: 2); ~0 when all came from the cache
    "collection_wall_seconds_this_run": round(float(collection_wall), 1),
    "collections_from_cache": sum(bool(d.timing.get("from_cache")) for d in collected),
    "machine": {**common.machine_info(), "workers": CFG.workers},  # of this process
    "collection_timing": {k: v.timing for k, v in datasets.items()},  # seconds, CPU, threads of each collection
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
