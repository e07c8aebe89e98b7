"""TD7 trained twice as long: `td7_probe.py` runs of 192k updates against the stored 96k oracles of the same seed.

    python benchmarks/td7_length.py results/td7_length/*.json [--figure td7_length]
    python benchmarks/td7_length.py --partial top_left/reach_top_left/2=logs/probe.log   # a run cut short

Each input is one `benchmarks/td7_probe.py` record (default `td7` settings, `--steps` above the stage's
96k, the stage's seed), written at its end. It trains from scratch with the same settings, data and seed as
the stored oracle, but its curve is an independent sample, not a repeat: the stored oracles were trained in
the stage's folders (checkpoints every 8k, evaluations every 4k) under an earlier snapshot of the training
code, and the column `first_96k_repeats_stage` says whether the shared evaluations agree. For each
record: the stored oracle's IQM, the probe's own IQM at 96k where it took one (`--iqm-at 96000`) (`results/td7_seeds.csv`, 10 rollouts), the probe's final IQM, both over
the planner (`results/table1.csv`), the mean return of each curve's last quarter (and of the probe's own
72k–96k window, so that the change from 96k to its end is read within one run) and `evaluation.flat_from`
(first update count from which the curve is flat, within 10 % of the planner). A record that stopped early
(no `final_iqm`) is drawn and tabled up to its last evaluation. Curves: the stage's (5-episode evaluations
every 4k, `metrics/td7/seed<s>_curves.csv`) and the probe's, one panel per record, to figures/<figure>.png/.pdf.
"""

from __future__ import annotations

import argparse
import ast
import json
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import evaluation as ev
from cfb_lib import plots


def stage_curve(context: str, task: str, seed: int) -> pd.DataFrame:
    """The stored oracle's learning curve: the evaluated rows (step, return) of its stage's curves file."""
    df = pd.read_csv(f"metrics/td7/seed{seed}_curves.csv")
    df = df[(df.context == context) & (df.task == task)].dropna(subset=["return"])
    return df[["step", "return"]].reset_index(drop=True)


def partial_record(spec: str) -> dict:
    """A record of a probe stopped before its end, from the evaluation lines it printed (`{'step': .., 'return': ..}`):
    spec is CONTEXT/TASK/SEED=LOGFILE."""
    cell, log = spec.split("=", 1)
    context, task, seed = cell.split("/")
    evals = []
    for line in Path(log).read_text().splitlines():
        if line.startswith("{'step'"):
            e = ast.literal_eval(line)
            if set(e) == {"step", "return"}:
                evals.append(e)
    if not evals:
        raise SystemExit(f"{log}: no evaluation lines")
    return {"context": context, "task": task, "seed": int(seed), "evaluations": evals, "final_iqm": None,
            "partial": True}


def quarter(steps: np.ndarray, rets: np.ndarray) -> float:
    """Mean return of the evaluations in the last quarter of the curve."""
    return float(np.mean(rets[steps > 0.75 * steps.max()]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("records", nargs="*")
    ap.add_argument("--partial", action="append", default=[], metavar="CONTEXT/TASK/SEED=LOG",
                    help="a probe that did not finish: its evaluations from its log")
    ap.add_argument("--figure", default="td7_length")
    ap.add_argument("--folder", default="figures")
    ap.add_argument("--csv", default="results/td7_length.csv")
    a = ap.parse_args()
    t1 = pd.read_csv("results/table1.csv")
    planner = {(r.context, r.task): r.iqm for r in t1[t1.method == "planner"].itertuples()}
    seeds = pd.read_csv("results/td7_seeds.csv")
    recs = [json.loads(Path(p).read_text()) for p in a.records] + [partial_record(x) for x in a.partial]
    if not recs:
        ap.error("give at least one record or --partial")
    rows = []
    recs.sort(key=lambda r: (r["context"], r["task"], int(r["seed"])))
    ncols = min(4, len(recs))
    nrows = -(-len(recs) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.3 * nrows + 0.4), squeeze=False)
    for ax in axes.flat[len(recs):]:
        ax.set_visible(False)
    for ax, rec in zip(axes.flat, recs):
        c, t, s = rec["context"], rec["task"], int(rec["seed"])
        top = planner[(c, t)]
        stored = seeds[(seeds.context == c) & (seeds.task == t) & (seeds.seed == s)].iloc[0]
        cur = stage_curve(c, t, s)
        ps = np.array([e["step"] for e in rec["evaluations"]], dtype=float)
        pr = np.array([e["return"] for e in rec["evaluations"]], dtype=float)
        common = cur[cur.step.isin(ps)]
        same = bool(len(common)) and np.allclose(common["return"].to_numpy(),
                                                 pr[np.isin(ps, common.step.to_numpy())], atol=1e-6)
        final = rec.get("final_iqm")
        flat = ev.flat_from(ps, pr, top) if len(ps) >= 4 else None
        rows.append({"context": c, "task": t, "seed": s, "planner": round(top, 1),
                     "iqm_96k": float(stored.iqm), "ratio_96k": round(float(stored.iqm) / top, 2),
                     "updates": int(ps.max()),
                     "iqm_96k_same_run": next((i["iqm"] for i in rec.get("iqms", []) if i["step"] == 96000), None),
                     "iqm_final": final,
                     "ratio_final": None if final is None else round(final / top, 2),
                     "last_quarter_96k": round(quarter(cur.step.to_numpy(float), cur["return"].to_numpy(float)), 1),
                     "last_quarter_final": round(quarter(ps, pr), 1),
                     # the same 72k-96k window of the probe's own curve: the within-run change from 96k on
                     "probe_72k_96k": round(float(np.mean(pr[(ps > 72000) & (ps <= 96000)])), 1)
                     if np.any((ps > 72000) & (ps <= 96000)) else None,
                     "flat_from": flat if flat is not None else "not flat",
                     "first_96k_repeats_stage": same, "ms_per_update": rec.get("ms_per_update"), "cpu": rec.get("cpu")})
        ax.plot(cur.step / 1000, cur["return"], color="tab:blue", lw=1.2, marker="o", ms=2, label="stored oracle (96k)")
        ax.plot(ps / 1000, pr, color="tab:orange", lw=1.2, marker="s", ms=2.5, ls="--",
                label="trained afresh, same settings and seed")
        ax.axhline(top, color="k", lw=1, ls="--", label="planner")
        ax.axhline(0.8 * top, color="gray", lw=1, ls=":", label="0.8 x planner")
        same96 = rows[-1]["iqm_96k_same_run"]
        note = (f"IQM: stored {stored.iqm:.0f}; afresh " + ("" if same96 is None else f"{same96:.0f} at 96k, ")
                + ("cut short" if final is None else f"{final:.0f} at {int(ps.max()) // 1000}k"))
        ax.set_title(f"{plots.context_title(c)}: {t.replace('_', ' ')}, seed {s}\n{note}", fontsize=9)
        ax.set_xlabel("updates (thousands)")
        ax.set_ylabel("return (5 episodes)")
        ax.set_ylim(-20, 1000)
        ax.set_xlim(0, 200)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, frameon=False, fontsize=8)
    fig.suptitle("Offline TD7 trained twice as long (default settings)", y=1.0)
    fig.tight_layout(rect=(0, 0.1 / nrows, 1, 1))
    df = pd.DataFrame(rows)
    Path(a.csv).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(a.csv).with_suffix(".csv.tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(a.csv)
    print(df.to_markdown(index=False))
    for p in plots.savefig(fig, a.figure, a.folder):
        print("wrote", p)


if __name__ == "__main__":
    main()
