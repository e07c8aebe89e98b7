"""The true-Δr ceiling against FB's training updates: is FB's budget the lever for CFB?

For each stored snapshot `model_<update>.pt` of the `fb@<seed>` stage runs (`fb.snapshot_every`), in each
asked test context: FB, CFB with the classifiers' Δr (`data/models/clf/seed<s>/<context>.pt`, when the
`classifiers@<seed>` stage has run) and CFB with the true Δr (`cfb.DynamicsOracle`) at each penalty,
`evaluation.rollouts` episodes each, with z from the seed's inference labels (as the `cfb` stage does).
Each (seed, update, context) point is cached as JSON in `data/cache/ceiling/` (keyed on the snapshot's bytes
and the settings), so a re-run after more training evaluates only the new snapshots. Writes
`results/ceiling_vs_updates.csv` (each seed's IQM over its rollouts) and `figures/ceiling_vs_updates.{png,pdf}`:
the ceiling (best penalty per point), CFB and FB against updates, the mean over seeds with the range of the
seeds as a band.

    python benchmarks/ceiling_vs_updates.py --seeds 0 --contexts top_left
    python benchmarks/ceiling_vs_updates.py --seeds 0 1 2 --contexts top_left top_middle middle_right
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cfb_lib import cfb, classifiers as clf_lib, common, config, data, envs, evaluation as ev  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

PENALTIES = (0.1, 0.3, 1.0, 3.0, 10.0, 100.0)


def snapshots(run_dir: Path) -> dict[int, Path]:
    """update -> model file of the run's snapshots (and its finished model.pt at num_steps)."""
    out = {int(m.group(1)): p for p in run_dir.glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))}
    return dict(sorted(out.items()))


def point(model_path: Path, seed: int, ctx: envs.Context, labels, env_cfg, eval_cfg, penalties, clf_path: Path,
          cache_dir: Path) -> dict:
    """Returns of FB, CFB (classifiers) and CFB (true Δr at each penalty) for one snapshot and context."""
    key = {"model": common.file_digest(model_path), "context": ctx.name, "obstacles": str(ctx.obstacles),
           "seed": seed, "penalties": list(penalties), "env": str(env_cfg), "eval": str(eval_cfg),
           "clf": common.file_digest(clf_path) if clf_path.exists() else None,
           "code": common.code_digest(["cfb", "classifiers", "fb", "evaluation"])}
    path = cache_dir / f"{ctx.name}_seed{seed}_{common.config_hash(key)}.json"
    if path.exists():
        return common.read_json(path)
    model = fb_lib.load_model(model_path)
    t0 = time.perf_counter()

    def returns(classifier=None) -> list[float]:
        pol = cfb.task_policy(model, labels, ctx.task, env_cfg, classifier)
        return [float(r) for r in ev.evaluate(pol, ctx, ctx.task, eval_cfg.rollouts, eval_cfg.eval_seed,
                                              env_cfg.reward, env_cfg.dense_margin)]

    rec = {"seed": seed, "context": ctx.name, "task": ctx.task, "FB": returns()}
    if clf_path.exists():
        rec["CFB"] = returns(clf_lib.load_classifier(clf_path))
    rec["true"] = {str(p): returns(cfb.DynamicsOracle(ctx, p)) for p in penalties}
    rec["seconds"] = round(time.perf_counter() - t0, 1)
    common.write_json(path, rec)
    return rec


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--contexts", nargs="+", default=["top_left"])
    ap.add_argument("--penalties", type=float, nargs="+", default=list(PENALTIES))
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    env_cfg = config.from_dict(ev.EnvConfig, P["env"], "env")
    eval_cfg = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    contexts = envs.load_contexts(P)
    train = data.load_dataset(ROOT / "data/datasets/train.npz")
    cache_dir = ROOT / "data/cache/ceiling"
    rows = []
    for seed in a.seeds:
        cfg = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": seed}, "fb")
        run_dir = ROOT / fb_lib.stage_run_dir(cfg, train.arrays())
        snaps = snapshots(run_dir)
        if not snaps:
            print(f"seed {seed}: no snapshots in {run_dir.relative_to(ROOT)} (fb.snapshot_every)")
        labels = cfb.inference_labels(train, cfg.inference_labels, seed)
        for update, path in snaps.items():
            for name in a.contexts:
                ctx = contexts[name]
                rec = point(path, seed, ctx, labels, env_cfg, eval_cfg, a.penalties,
                            ROOT / f"data/models/clf/seed{seed}/{name}.pt", cache_dir)
                best = max(rec["true"], key=lambda p: ev.iqm(rec["true"][p]))
                row = {"seed": seed, "update": update, "context": name, "FB": ev.iqm(rec["FB"]),
                       "CFB": ev.iqm(rec["CFB"]) if "CFB" in rec else np.nan,
                       **{f"true_{p}": ev.iqm(v) for p, v in sorted(rec["true"].items(), key=lambda kv: float(kv[0]))},
                       "best_penalty": float(best), "ceiling": ev.iqm(rec["true"][best])}
                rows.append(row)
                print({k: (round(v, 1) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
    if not rows:
        return
    table = pd.DataFrame(rows)
    common.atomic_write_text(ROOT / "results/ceiling_vs_updates.csv", table.round(2).to_csv(index=False))
    plot(table, a.contexts)


def plot(table: pd.DataFrame, contexts: list[str]) -> None:
    """Mean over seeds of each seed's IQM against updates; the band spans the seeds (with more than one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import plots

    fig, axes = plt.subplots(1, len(contexts), figsize=(4.6 * len(contexts), 3.4), squeeze=False)
    for ax, name in zip(axes[0], contexts):
        sub = table[table.context == name]
        for col, colour, label in (("ceiling", "#27ae60", "CFB, true Δr (best penalty)"),
                                   ("CFB", "#c0392b", "CFB (classifiers)"), ("FB", "#2c3e50", "FB")):
            g = sub.groupby("update")[col]
            x = np.array(sorted(sub["update"].unique()))
            m = g.mean().reindex(x).to_numpy()
            lo, hi = g.min().reindex(x).to_numpy(), g.max().reindex(x).to_numpy()
            ax.plot(x / 1e3, m, "o-", color=colour, label=label, ms=4)
            if sub.seed.nunique() > 1:
                ax.fill_between(x / 1e3, lo, hi, color=colour, alpha=0.15)
        seeds = sorted(sub.seed.unique())
        ax.set(xlabel="FB updates (thousands)", ylabel="return (IQM of 10 rollouts)", ylim=(0, 1000),
               xlim=(0, 1.1 * sub["update"].max() / 1e3),
               title=f"{name} (seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))})")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    plots.savefig(fig, "ceiling_vs_updates", ROOT / "figures")


if __name__ == "__main__":
    main()
