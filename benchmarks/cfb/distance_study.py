"""Where CFB's mechanism works: FB, CFB and the true-Δr ceiling as the obstacle moves away from the target.

The members are the contexts of `profiles/distance.yaml` (reach top left, a fixed cup whose outer corner is
D = 3, 5, 7 or 10 cm from the target, one spawn square in the cup's mouth), with `top_left` as the
reference. Per member, with the default profile's settings and library code:

1. Its test data: the `collect@<context>` stage's collection (`data.test_steps` reward-free RND transitions
   with free starts; no random baseline), of which the classifiers and the Δr check use only the
   `data.inference_size` sub-sample. That sub-sample is kept in `data/study/distance/` (stored until 2026-12-25 with
   `python -m cfb_lib.store track data/study/distance`; commit `fb6cc35` holds it), so the study continues on another machine.
2. Per seed: the two classifiers (`classifiers` section; as the classifiers stage trains them), kept beside
   it, and the Δr check on the seed's z-inference labels (`cfb.delta_r_report`: AUC, lowest-decile share,
   mean |Δr| on the unchanged labels).
3. Per seed, on FB snapshot `model_<update>.pt` of the `fb@<seed>` stage run: FB, CFB and CFB with the
   true Δr at the `cfb` stage's penalties (`ceiling_vs_updates.point`), `evaluation.rollouts` each, cached
   as JSON in `results/distance_study/`.

Writes `results/distance_study.csv` (IQM of the seeds' pooled rollouts with 95 % bootstrap CIs, per member
and method, with the Δr check), `figures/distance_study.{png,pdf}` and the members' mazes
`figures/distance_contexts.{png,pdf}`; with `--trajectories`, `figures/distance_trajectories.{png,pdf}`.

    python benchmarks/cfb/distance_study.py --seeds 0 1 2 --update 180000 [--trajectories]
    python benchmarks/cfb/distance_study.py --calibration-only
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks" / "cfb"))

import ceiling_vs_updates as cvu  # noqa: E402
from cfb_lib import cfb, classifiers as clf_lib, common, config, data, envs, evaluation as ev  # noqa: E402

PROFILE = ROOT / "profiles/distance.yaml"
STUDY = ROOT / "data/study/distance"  # inference sub-samples and classifiers (in the store of fb6cc35)
OUT = ROOT / "results/distance_study"  # per-point JSON (git)
REFERENCE = "top_left"


def members(P: dict) -> dict[str, envs.Context]:
    """The reference context, then the profile's members, nearest first."""
    contexts = envs.load_contexts(config.merge(P, config.load_yaml(PROFILE)))
    names = [REFERENCE] + list(config.load_yaml(PROFILE)["contexts"])
    return {n: contexts[n] for n in names}


def distance(ctx: envs.Context) -> float:
    """Metres from the task's target to the nearest point of the context's obstacles."""
    t = np.asarray(envs.TARGETS[ctx.task])
    return float(min(np.hypot(*np.maximum(np.abs(t - b.center) - b.half_size, 0.0)) for b in ctx.obstacles))


def inference_set(ctx: envs.Context, P: dict) -> data.Dataset:
    """The member's dynamics-inference sub-sample: the pipeline's own for the reference, else collected."""
    if ctx.name == REFERENCE:
        return data.load_dataset(ROOT / f"data/datasets/{ctx.name}_inference.npz")
    path = STUDY / f"{ctx.name}_inference.npz"
    if path.exists():
        return data.load_dataset(path)
    cfg = config.from_dict(data.DataConfig, {**P["data"], "random_baseline_steps": 0, "workers": 1}, "data")
    t0 = time.perf_counter()
    ds = data.collect_many([(ctx, cfg.test_steps, None)], cfg, ROOT / "data/cache", progress=False)[0]
    inference = data.subsample(ds, cfg.inference_size, cfg.seed)
    inference.timing = {**ds.timing, "study_seconds": round(time.perf_counter() - t0, 1)}
    data.save_dataset(path, inference)
    common.write_json(STUDY / f"{ctx.name}_collect.json",
                      {"context": ctx.name, "transitions": len(ds), "inference_size": len(inference),
                       "coverage": round(float(data.coverage(ds, ctx, cfg.coverage_cell)), 4),
                       "timing": ds.timing, "code_version": data.code_version()})
    print(f"{ctx.name}: collected {len(ds):,} transitions in {time.perf_counter() - t0:.0f} s", flush=True)
    return inference


def classifier_path(ctx: envs.Context, seed: int) -> Path:
    if ctx.name == REFERENCE:
        return ROOT / f"data/models/clf/seed{seed}/{ctx.name}.pt"
    return STUDY / f"clf/seed{seed}/{ctx.name}.pt"


def classifier(ctx: envs.Context, seed: int, P: dict, train: data.Dataset, inference: data.Dataset):
    path = classifier_path(ctx, seed)
    if not path.exists():
        cfg = config.from_dict(clf_lib.ClassifierConfig, {**P["classifiers"], "seed": seed}, "classifiers")
        clf, m = clf_lib.train_classifiers(cfg, train.arrays(), inference.arrays(), progress=False)
        clf_lib.save_classifier(clf, path)
        print(f"{ctx.name} seed {seed}: classifiers in {m['seconds']:.0f} s", flush=True)
    return clf_lib.load_classifier(path)


def delta_r_check(ctx: envs.Context, seed: int, clf, labels: data.Dataset) -> dict:
    path = OUT / f"{ctx.name}_seed{seed}_delta_r.json"
    key = common.file_digest(classifier_path(ctx, seed))
    if path.exists() and common.read_json(path).get("classifier") == key:
        return common.read_json(path)["check"]
    dr = clf.delta_r(labels.observation, labels.action, labels.next_observation).numpy()
    bad = cfb.DynamicsOracle(ctx).changed(labels.observation, labels.action, labels.next_observation)
    check = cfb.delta_r_report(dr, bad, cfb.starts_inside_obstacle(ctx, labels.observation))
    common.write_json(path, {"classifier": key, "check": check})
    return check


def main(argv: list[str] | None = None) -> None:
    ap = cvu.study_parser(__doc__)
    ap.add_argument("--members", nargs="+", default=None, help="a subset of the members (default: all)")
    ap.add_argument("--trajectories", action="store_true",
                    help="also draw FB's and the true-Δr CFB's episodes in every member (first seed)")
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    env_cfg, eval_cfg = cvu.setup(P)
    penalties = config.from_dict(cfb.CFBConfig, P["cfb"], "cfb").oracle_penalties
    fam = members(P)
    if a.members:
        fam = {n: c for n, c in fam.items() if n in a.members}
    OUT.mkdir(parents=True, exist_ok=True)
    plot_members(fam)
    cal_path = OUT / "calibration.json"
    cal = common.read_json(cal_path) if cal_path.exists() else {}
    todo = {n: c for n, c in fam.items() if n not in cal}
    if todo:  # the planner and the straight line in each member: is it a real change of dynamics?
        for row in ev.calibration_table(todo, episodes=P["data"]["calibration_episodes"], seed=0,
                                        margin=env_cfg.dense_margin,
                                        forms={"return": (env_cfg.reward, env_cfg.dense_margin)}):
            if row["context_task"]:
                cal[row["context"]] = {"planner": row["planner_return"], "straight": row["straight_return"]}
        common.write_json(cal_path, cal)
    print(pd.DataFrame(cal).T.round(0).to_string(), flush=True)
    if a.calibration_only:
        return

    train = data.load_dataset(ROOT / "data/datasets/train.npz")
    models = cvu.seed_snapshots(P, train, a.seeds, a.update)
    records = []
    for name, ctx in fam.items():
        inference = inference_set(ctx, P)
        for seed, (path, labels) in models.items():
            clf = classifier(ctx, seed, P, train, inference)
            check = delta_r_check(ctx, seed, clf, labels)
            rec = cvu.point(path, seed, ctx, labels, env_cfg, eval_cfg, penalties, classifier_path(ctx, seed), OUT)
            best = max(rec["true"], key=lambda p: ev.iqm(rec["true"][p]))
            records.append({"member": name, "seed": seed, "rec": rec, "best": best, "check": check})
            print(name, seed, {"FB": round(ev.iqm(rec["FB"]), 1), "CFB": round(ev.iqm(rec["CFB"]), 1),
                               "ceiling": round(ev.iqm(rec["true"][best]), 1), "at": best,
                               "auc": round(check.get("auc", float("nan")), 3)}, flush=True)
    if not records:
        return
    rows = []
    for name, ctx in fam.items():
        mine = [r for r in records if r["member"] == name]
        if not mine:
            continue
        row = {"member": name, "distance_cm": round(100 * distance(ctx), 2), "seeds": " ".join(str(r["seed"]) for r in mine),
               "planner": cal[name]["planner"], "straight": cal[name]["straight"]}
        for method, get in (("FB", lambda r: r["rec"]["FB"]), ("CFB", lambda r: r["rec"]["CFB"]),
                            ("ceiling", lambda r: r["rec"]["true"][r["best"]])):
            x = np.concatenate([np.asarray(get(r), dtype=float) for r in mine])
            row[method], row[f"{method}_lo"], row[f"{method}_hi"] = ev.iqm_ci(
                x, reps=a.bootstrap_reps, seed=eval_cfg.bootstrap_seed)
        row["best_penalties"] = " ".join(r["best"] for r in mine)
        for k in ("auc", "share_lowest_decile", "mean_abs_delta_r_unchanged", "n_impossible"):
            vals = [r["check"].get(k) for r in mine if r["check"].get(k) is not None]
            row[k] = float(np.mean(vals)) if vals else np.nan
        rows.append(row)
    table = pd.DataFrame(rows)
    common.atomic_write_text(ROOT / "results/distance_study.csv", table.round(3).to_csv(index=False))
    print(table.round(2).to_string(index=False), flush=True)
    plot(table)
    if a.trajectories:
        seed = min(models)
        best = {r["member"]: r["best"] for r in records if r["seed"] == seed}
        plot_trajectories({n: fam[n] for n in best}, seed, *models[seed], env_cfg, eval_cfg, best)


def plot_members(fam: dict[str, envs.Context]) -> None:
    """The members' mazes side by side (obstacles red, spawn square blue, target star)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import plots

    fig, axes = plt.subplots(1, len(fam), figsize=(2.6 * len(fam), 2.9), squeeze=False)
    for ax, (name, ctx) in zip(axes[0], fam.items()):
        plots.draw_maze(ax, ctx, ctx.task, title=f"{name}\n{100 * distance(ctx):.1f} cm to the target")
        ax.title.set_fontsize(9)
        ax.set(xlim=(-0.305, 0.0), ylim=(0.0, 0.305), xticks=[-0.3, -0.15, 0.0], yticks=[0.0, 0.15, 0.3])  # top-left room
    fig.suptitle("distance family: reach top left, the top-left room", fontsize=10)
    fig.tight_layout()
    plots.savefig(fig, "distance_contexts", ROOT / "figures")


def plot_trajectories(fam: dict[str, envs.Context], seed: int, model_path: Path, labels, env_cfg, eval_cfg,
                      best: dict[str, str], episodes: int = 5) -> None:
    """Where the ball goes in each member: FB, CFB with the true Δr at the seed's best penalty and at 100."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import fb as fb_lib, plots

    model = fb_lib.load_model(model_path)
    fig, axes = plt.subplots(1, len(fam), figsize=(2.8 * len(fam), 3.3), squeeze=False)
    for ax, (name, ctx) in zip(axes[0], fam.items()):
        plots.draw_maze(ax, ctx, ctx.task, title=f"{name} ({100 * distance(ctx):.1f} cm)")
        ax.title.set_fontsize(9)
        for clf, colour, label in ((None, "#2c3e50", "FB"),
                                   (cfb.DynamicsOracle(ctx, float(best[name])), "#27ae60", "true Δr, best penalty"),
                                   (cfb.DynamicsOracle(ctx, 100.0), "#8e44ad", "true Δr, penalty 100")):
            pol = cfb.task_policy(model, labels, ctx.task, env_cfg, clf)
            out = ev.rollout(pol, ctx, ctx.task, episodes, eval_cfg.eval_seed, env_cfg.reward, env_cfg.dense_margin,
                             record=True)
            plots.trajectories(ax, out["obs"][:, :, :2], colour, label)
        ax.set(xlim=(-0.305, 0.0), ylim=(0.0, 0.305), xticks=[-0.3, -0.15, 0.0], yticks=[0.0, 0.15, 0.3])
    axes[0][0].legend(fontsize=6.5, loc="lower left")
    fig.suptitle(f"seed {seed}, {episodes} episodes each (x: where an episode ends)", fontsize=10)
    fig.tight_layout()
    plots.savefig(fig, "distance_trajectories", ROOT / "figures")


def plot(table: pd.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import plots

    fig, ax = plt.subplots(figsize=(5.6, 3.8))
    x = table.distance_cm.to_numpy()
    for i, (method, colour, label) in enumerate((("ceiling", "#27ae60", "CFB, true Δr (best penalty)"),
                                                 ("CFB", "#c0392b", "CFB (classifiers)"), ("FB", "#2c3e50", "FB"))):
        y = table[method].to_numpy()
        err = np.stack([y - table[f"{method}_lo"].to_numpy(), table[f"{method}_hi"].to_numpy() - y])
        ax.errorbar(x + (i - 1) * 0.12, y, yerr=err, fmt="o-", color=colour, label=label, ms=4, capsize=3)
    ax.plot(x, table.planner, "k:", lw=1, label="shortest-path planner")
    for xi, name in zip(x, table.member):
        if name == REFERENCE:
            ax.annotate(name, (xi, 20), fontsize=7, ha="center")
    ax.set(xlabel="obstacle–target distance (cm)", ylabel="return (IQM, 95 % CI)", ylim=(0, 1000),
           title=f"reach top left, obstacle moved away (seeds {table.seeds.iloc[0]})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="center")
    fig.tight_layout()
    plots.savefig(fig, "distance_study", ROOT / "figures")


if __name__ == "__main__":
    main()
