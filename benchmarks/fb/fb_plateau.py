"""Is FB's training flat? The train-context learning curves of the default FB runs, seeds pooled.

Reads each seed's `fb@<seed>` stage run (`data/checkpoints/fb_seed<s>_<hash>/curve.csv`: the return of the
reward-inferred z on each train task, `evaluation.curve_rollouts` episodes every `fb.eval_every` updates)
and, per task, compares the seeds' mean return over the last `--window` / 2 updates with the one over the
`--window` / 2 before (`evaluation.window_change`). A task is flat when the change is at most `--tol` × 1000
(the episode's best return). Writes `results/fb_plateau.csv` and `figures/fb_train_curves.{png,pdf}`: each
seed's curve thin, the seeds' running mean (over 3 evaluations) thick, the window shaded, and the issue's
targets (850 / 500 / 300 / 200) dotted.

    python benchmarks/fb/fb_plateau.py --seeds 0 1 2 --window 100000
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import common, config, data, envs, evaluation as ev  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

TARGETS = {"reach_top_left": 850, "reach_top_right": 500, "reach_bottom_left": 300, "reach_bottom_right": 200}
"""the train-context IQMs that count as a trained FB (the FB-length issue's acceptance)"""


def curves(P: dict, seeds: list[int]) -> pd.DataFrame:
    """Long table: seed, step, task, return, from each seed's stage-run curve (evaluation rows only)."""
    train = data.load_dataset(ROOT / "data/datasets/train.npz")
    rows = []
    for seed in seeds:
        cfg = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": seed}, "fb")
        path = ROOT / fb_lib.stage_run_dir(cfg, train.arrays()) / "curve.csv"
        if not path.exists():
            print(f"seed {seed}: no curve at {path.relative_to(ROOT)}; skipped", flush=True)
            continue
        c = pd.read_csv(path)
        for task in envs.TASKS:
            e = c.dropna(subset=[f"return_{task}"])
            rows += [{"seed": seed, "step": int(s), "task": task, "return": float(r)}
                     for s, r in zip(e.step, e[f"return_{task}"])]
    return pd.DataFrame(rows)


def plateau_table(long: pd.DataFrame, window: int, tol: float) -> pd.DataFrame:
    """Per task: the seeds' common last update, the mean return in each half of the window, the change and
    whether it is flat (|change| <= tol * 1000)."""
    end = int(long.groupby("seed").step.max().min())  # the update every seed has reached
    out = []
    for task, g in long[long.step <= end].groupby("task", sort=False):
        mean = g.groupby("step")["return"].mean()  # [evaluations] the seeds' mean per evaluation
        change, n = ev.window_change(mean.index, mean.values, end, window)
        last = mean[(mean.index > end - window / 2)]
        out.append({"task": task, "seeds": " ".join(map(str, sorted(g.seed.unique()))), "end": end,
                    "window": window, "mean_last_half": round(float(last.mean()), 1),
                    "mean_first_half": round(float(last.mean()) - change, 1), "change": round(change, 1),
                    "evals_per_half": n, "flat": bool(abs(change) <= tol * 1000), "target": TARGETS[task]})
    return pd.DataFrame(out)


def plot(long: pd.DataFrame, table: pd.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import plots

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True, sharey=True)
    axes = axes.ravel()
    colours = ["#2980b9", "#e67e22", "#8e44ad", "#16a085"]
    n_seeds = long.seed.nunique()
    for ax, task in zip(axes, envs.TASKS):
        g = long[long.task == task]
        for i, (seed, s) in enumerate(g.groupby("seed")):
            ax.plot(s.step / 1e3, s["return"], lw=0.9, alpha=0.6, color=colours[i % 4], label=f"seed {seed}")
        per_step = g.groupby("step")["return"]
        mean = per_step.mean()[per_step.count() == n_seeds]  # only where every seed has an evaluation
        ax.plot(mean.index / 1e3, mean.rolling(3, min_periods=1).mean(), lw=2.2, color="black",
                label="mean of seeds (running, 3 evals)")
        row = table[table.task == task].iloc[0]
        ax.axvspan((row.end - row.window) / 1e3, row.end / 1e3, color="0.85", zorder=0,
                   label=f"last {row.window // 1000}k")
        ax.axhline(TARGETS[task], ls=":", color="#c0392b", label="target")
        ax.set(title=f"{task.replace('_', ' ')}\nchange {row.change:+.0f} ({'flat' if row.flat else 'not flat'})",
               ylim=(-20, 1020))
    for ax in axes[2:]:
        ax.set_xlabel("FB updates (thousands)")
    for ax in axes[::2]:
        ax.set_ylabel("return (5 episodes)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.suptitle("Default FB, train context: return of the reward-inferred z against updates", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    plots.savefig(fig, "fb_train_curves", ROOT / "figures")
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--window", type=int, default=100_000, help="updates at the end of training compared")
    ap.add_argument("--tol", type=float, default=0.1, help="flat: |change| <= tol * 1000")
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    long = curves(P, a.seeds)
    if long.empty:
        raise SystemExit("no FB curves found: run the fb@<seed> stages (or restore them) first")
    table = plateau_table(long, a.window, a.tol)
    print(table.to_string(index=False), flush=True)
    common.atomic_write_text(ROOT / "results/fb_plateau.csv", table.to_csv(index=False))
    plot(long, table)


if __name__ == "__main__":
    main()
