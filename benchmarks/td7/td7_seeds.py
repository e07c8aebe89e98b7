"""TD7's stored oracles of every seed against the planner: Table 1's TD7 column cell by cell, with curves.

    python benchmarks/td7/td7_seeds.py [--seeds 0 1 2] [--figure td7_curves_all_seeds]

Reads the `td7@<seed>` stage outputs (`metrics/td7/seed<s>.json`: the 10 evaluation episodes of each stored
oracle; `metrics/td7/seed<s>_curves.csv`: its 5-episode evaluations during training) and the planner's
returns (`results/table1.csv`). Per cell and seed: the IQM, its ratio to the planner, the mean of the curve
over the last quarter of training, and `evaluation.flat_from` (the first update count from which the curve
is flat within 10 % of the planner's return; "not flat" when its end is not). Writes
`results/td7_seeds.csv` and one figure (a panel per cell, a line per seed, the planner and 0.8 x it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import common, plots  # noqa: E402
from cfb_lib import evaluation as ev  # noqa: E402


def load(seeds: list[int]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(episodes, curves) of the seeds' stage outputs; a missing file is an error naming it."""
    episodes, curves = [], []
    for s in seeds:
        mpath, cpath = ROOT / f"metrics/td7/seed{s}.json", ROOT / f"metrics/td7/seed{s}_curves.csv"
        for p in (mpath, cpath):
            if not p.is_file():
                raise FileNotFoundError(f"{p.relative_to(ROOT)} is missing: run `dvc repro td7@{s}` first")
        episodes.append(pd.DataFrame(json.loads(mpath.read_text())["returns"]))
        curves.append(pd.read_csv(cpath).assign(seed=s))
    return pd.concat(episodes), pd.concat(curves)


def summarise(episodes: pd.DataFrame, curves: pd.DataFrame, planner: dict) -> pd.DataFrame:
    rows = []
    for (c, t, s), ep in episodes.groupby(["context", "task", "seed"]):
        cur = curves[(curves.context == c) & (curves.task == t) & (curves.seed == s)].dropna(subset=["return"])
        steps, rets = cur.step.to_numpy(), cur["return"].to_numpy()
        end = steps.max()
        iqm = ev.iqm(ep["return"].to_numpy())
        flat = ev.flat_from(steps, rets, planner[(c, t)])
        rows.append({"context": c, "task": t, "seed": int(s), "iqm": round(iqm, 1),
                     "planner": round(planner[(c, t)], 1), "ratio": round(iqm / planner[(c, t)], 2),
                     "last_quarter_mean": round(float(rets[steps > 0.75 * end].mean()), 1),
                     "flat_from": flat if flat is not None else "not flat", "updates": int(end)})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--table", default="results/table1.csv", help="the planner's returns (method 'planner')")
    ap.add_argument("--out", default="results/td7_seeds.csv")
    ap.add_argument("--figure", default="td7_curves_all_seeds", help="figure name (written under figures/)")
    a = ap.parse_args()
    episodes, curves = load(a.seeds)
    t1 = pd.read_csv(ROOT / a.table)
    planner = {(r.context, r.task): r.iqm for r in t1[t1.method == "planner"].itertuples()}
    df = summarise(episodes, curves, planner)
    common.atomic_write_text(ROOT / a.out, df.to_csv(index=False))
    print(df.to_markdown(index=False))

    order = list(dict.fromkeys(zip(t1.context, t1.task)))  # Table 1's row order
    cells = sorted({(c, t) for c, t in zip(df.context, df.task)},
                   key=lambda ct: (ct[0] == "train", order.index(ct) if ct in order else len(order)))
    fig, axes = plt.subplots(2, 3, figsize=(11.5, 6.2), squeeze=False, sharex=True, sharey=True)
    colors = dict(zip(a.seeds, ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple"]))
    for ax, (c, t) in zip(axes.flat, cells):
        for i, s in enumerate(a.seeds):
            cur = curves[(curves.context == c) & (curves.task == t) & (curves.seed == s)].dropna(subset=["return"])
            ax.plot(cur.step / 1000, cur["return"], marker="o", ms=2.5, lw=1.2, color=colors[s])
        iqms = df[(df.context == c) & (df.task == t)].set_index("seed").iqm
        for i, s in enumerate(a.seeds):  # the stored oracles' IQMs, one line per seed, in the seed's colour
            ax.text(0.02, 0.97 - 0.075 * i, f"seed {s}: IQM {iqms[s]:.0f}", transform=ax.transAxes,
                    color=colors[s], fontsize=8, va="top",
                    bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.85, "pad": 0.4})
        ax.axhline(planner[(c, t)], color="k", lw=1, ls="--")
        ax.axhline(0.8 * planner[(c, t)], color="gray", lw=1, ls=":")
        ax.set_title(f"{plots.context_title(c)}: {t.replace('_', ' ')}", fontsize=10)
        ax.set_ylim(-20, 1250)
        ax.set_xlim(0, curves.step.max() / 1000 * 1.12)
    for ax in axes[-1]:
        ax.set_xlabel("updates (thousands)")
    for ax in axes[:, 0]:
        ax.set_ylabel("return (5 episodes)")
    for ax in axes.flat[len(cells):]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=colors[s], marker="o", ms=3, label=f"seed {s}") for s in a.seeds]
    handles += [plt.Line2D([], [], color="k", ls="--", label="planner"),
                plt.Line2D([], [], color="gray", ls=":", label="0.8 x planner")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, bbox_to_anchor=(0.5, -0.01))
    fig.suptitle("Offline TD7 oracles (default profile), return during training; IQM: the stored oracle "
                 "over 10 rollouts", y=0.995, fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    for p in plots.savefig(fig, a.figure):
        print("wrote", p)


if __name__ == "__main__":
    main()
