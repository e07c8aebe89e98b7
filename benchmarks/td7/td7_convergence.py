"""The TD7 convergence study (docs/td7_study.md): learning curves of long `td7_probe.py` runs against the planner.

    python benchmarks/td7/td7_convergence.py logs/td7_study/*.json [--figure td7_convergence]

Each input is one `benchmarks/td7/td7_probe.py` record (one oracle: context, task, `--set` changes, evaluations
every `--eval-every` updates, final IQM). Prints one row per record: the target-copy interval, the final IQM
over `evaluation.rollouts` episodes and its ratio to the planner's return (`results/table1.csv`), the mean
return of the last quarter, and `evaluation.flat_from` (the first update count from which the curve is flat
over the last quarter of training, within 10 % of the planner's return). Draws the curves, one panel per
(context, task), with the planner's return and 0.8 x it, to figures/<figure>.png and .pdf.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import evaluation as ev
from cfb_lib import plots


def load(paths: list[str]) -> pd.DataFrame:
    rows = []
    for p in paths:
        rec = json.loads(Path(p).read_text())
        sets = dict(kv.split("=", 1) for kv in rec["set"])
        rows.append({"context": rec["context"], "task": rec["task"],
                     "interval": int(sets.get("target_update_every", 0)) or None, "steps": rec["steps"],
                     "evals": rec["evaluations"], "final_iqm": rec["final_iqm"],
                     "ms_per_update": rec["ms_per_update"], "cpu": rec.get("cpu"), "path": p})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", nargs="+")
    ap.add_argument("--table", default="results/table1.csv", help="the planner's returns (method 'planner')")
    ap.add_argument("--figure", default="td7_convergence", help="figure name (written under --folder)")
    ap.add_argument("--folder", default="figures")
    a = ap.parse_args()
    df = load(a.records)
    t1 = pd.read_csv(a.table)
    planner = {(r.context, r.task): r.iqm for r in t1[t1.method == "planner"].itertuples()}
    cells = sorted({(c, t) for c, t in zip(df.context, df.task)}, key=lambda ct: (ct[0] == "train", ct))
    print("| cell | interval | updates | final IQM | / planner | last-quarter mean | flat from | ms / update |")
    print("|---|---|---|---|---|---|---|---|")
    for c, t in cells:
        for r in df[(df.context == c) & (df.task == t)].sort_values(["interval", "steps"]).itertuples():
            steps = [e["step"] for e in r.evals]
            rets = [e["return"] for e in r.evals]
            last = np.mean([x for s, x in zip(steps, rets) if s > 0.75 * r.steps])
            flat = ev.flat_from(steps, rets, planner[(c, t)])
            print(f"| {c}, {t} | {r.interval} | {r.steps} | {r.final_iqm:.0f} | {r.final_iqm / planner[(c, t)]:.2f} "
                  f"| {last:.0f} | {flat if flat is not None else 'not flat'} | {r.ms_per_update} |")
    n = len(cells)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.7 * cols, 2.9 * rows), squeeze=False, sharex=True)
    colors = {25: "tab:blue", 250: "tab:orange"}
    xmax = df.steps.max() / 1000
    for ax, (c, t) in zip(axes.flat, cells):
        for r in df[(df.context == c) & (df.task == t)].sort_values(["interval", "steps"]).itertuples():
            steps = np.array([e["step"] for e in r.evals]) / 1000
            rets = [e["return"] for e in r.evals]
            color = colors.get(r.interval, "tab:green")
            ls = "-" if r.steps == df.steps.min() else "--"
            ax.plot(steps, rets, marker="o", ms=2.5, lw=1.2, color=color, ls=ls)
            ax.annotate(f"{r.final_iqm:.0f}", (steps[-1], rets[-1]), xytext=(4, 0), textcoords="offset points",
                        color=color, fontsize=7, va="center")
        ax.axhline(planner[(c, t)], color="k", lw=1, ls="--")
        ax.axhline(0.8 * planner[(c, t)], color="gray", lw=1, ls=":")
        ax.set_title(f"{plots.context_title(c)}: {t.replace('_', ' ')}")
        ax.set_ylim(-20, 1000)
        ax.set_xlim(0, xmax * 1.1)
        ax.set_xlabel("updates (thousands)")
        ax.set_ylabel("return (5 episodes)")
    for ax in axes.flat[n:]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=col, marker="o", ms=3, label=f"target copy every {iv}")
               for iv, col in colors.items() if iv in set(df.interval)]
    if df.steps.nunique() > 1:
        handles.append(plt.Line2D([], [], color="gray", ls="--", label=f"longer run ({df.steps.max() // 1000}k)"))
    handles += [plt.Line2D([], [], color="k", ls="--", label="planner"),
                plt.Line2D([], [], color="gray", ls=":", label="0.8 x planner")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, bbox_to_anchor=(0.5, -0.01))
    fig.suptitle("Offline TD7 (seed 0), return during training; number: final IQM over 10 rollouts", y=0.995)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    for p in plots.savefig(fig, a.figure, a.folder):
        print("wrote", p)


if __name__ == "__main__":
    main()
