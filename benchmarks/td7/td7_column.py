"""The TD7 column trained to 192k updates beside the committed 96k one, against it, cell by cell.

    python benchmarks/td7/td7_column.py [--root data/study/td7_192k] [--steps 192000] [--logs logs/td7_192k/*.log]

The column is the td7 stages' own runs (`benchmarks/td7/td7_probe.py --stage-run --set num_steps=192000 --root
data/study/td7_192k`): the same settings, data, seeds, folder names, checkpoints (every 8k) and curve
evaluations (5 episodes every 4k) as the committed oracles, only longer. Its first 96k updates therefore
repeat the committed oracle's run when the training code and CPU give the same bits; the column
`repeats_96k` checks that on the logged losses (every 1k updates, exactly, against the committed folder's
`curve.csv`), so that the 96k → 192k change is read within
one run. For each (seed, context, task) of the td7 stages: the committed oracle's IQM (`results/td7_seeds.csv`,
10 rollouts at 96k), the 192k oracle's IQM with the same protocol (its `model.pt`, evaluated here), both over
the planner (`results/table1.csv`), the mean curve return over 48k–96k and over 144k–192k, and
`evaluation.flat_from` (first update count from which the curve is flat, within 10 % of the planner). A run
still training is drawn and tabled up to its last evaluation (`updates` < 192k). Minutes per oracle come from
the trainer's logs (`--logs`). Writes results/td7_192k.csv and figures/td7_192k.png/.pdf (one row per seed).

    python benchmarks/td7/td7_column.py --install

Once every oracle of the column is finished: copies each folder's `model.pt` and `curve.csv` into the stage's
folder of the same name under `data/checkpoints/` (where the committed 96k oracle was), after checking that
each model is the finished oracle of its folder with `--steps` updates and the column's config, and prints the commands that make it the committed
column (`td7.num_steps` in params.yaml, `store track`, `dvc repro` of the td7 stages and what reads them).

    python benchmarks/td7/td7_column.py --save-unfinished     # before a sitting ends, then `make store`
    python benchmarks/td7/td7_column.py --load-unfinished     # on the next machine, after `make restore`

A column oracle's training state (`checkpoint.pt`, 6 MB) is not stored with its finished folder
(`.dvcignore`), so a run cut off by the end of a sitting would start again. `--save-unfinished` copies the
state of every column run that has one but no finished oracle to `data/study/unfinished_td7_192k/<run>/`
(`--state-root`) and tracks each copy (`store track`), and drops the copies (and their `.dvc` files) of runs
that have finished since; `--load-unfinished` puts each stored state back into its run folder where that
folder has none, so that `td7_probe.py --stage-run` continues it.
"""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from cfb_lib import common, config, data, envs, evaluation as ev, plots, store
from cfb_lib import td7 as td7_lib

LINE = re.compile(r"^(\S+)/(\S+): (\d+) of (\d+) updates in (\S+) \(([\d.]+) min this call\)")
"""what `td7_probe.py --stage-run` prints when an oracle's call ends"""


def minutes_from_logs(paths: list[str]) -> dict[str, float]:
    """Run folder name -> minutes of the calls that trained it (summed over calls), from the trainer's logs."""
    out: dict[str, float] = {}
    for p in paths:
        for line in Path(p).read_text().splitlines():
            m = LINE.match(line)
            if m:
                name = Path(m.group(5)).name
                out[name] = out.get(name, 0.0) + float(m.group(6))
    return out


def known_minutes(logged: dict[str, float], csv: str | Path) -> dict[str, float]:
    """`logged` (from this machine's logs) completed with the minutes the previous table recorded for runs that
    these logs do not name: a run trained on an earlier machine keeps its cost when its log is gone."""
    out = dict(logged)
    if Path(csv).exists():
        prev = pd.read_csv(csv)
        if "minutes" in prev and "folder" in prev:
            for f, m in zip(prev["folder"], prev["minutes"]):
                if f not in out and pd.notna(m):
                    out[f] = float(m)
    return out


def window_mean(steps: np.ndarray, rets: np.ndarray, lo: int, hi: int) -> float | None:
    sel = (steps > lo) & (steps <= hi)
    return round(float(rets[sel].mean()), 1) if sel.any() else None


def install(runs: list[tuple[td7_lib.TD7Config, Path]], stage_root: str = "data/checkpoints") -> list[Path]:
    """Copy the column's finished oracles (`model.pt`, `curve.csv`) into the stage folders of the same name.

    Each (config, folder) must hold the oracle `td7.finished_oracle` accepts for that config (its folder's key,
    the config, `num_steps` updates); otherwise nothing is copied."""
    bad = [f"{d}: no finished oracle of {cfg.num_steps} updates with the column's config"
           for cfg, d in runs if td7_lib.finished_oracle(cfg, d, "cpu") is None]
    if bad:
        raise SystemExit("not installed, the column is not finished:\n  " + "\n  ".join(bad))
    folders = [d for _, d in runs]
    out = []
    for d in folders:
        dest = Path(stage_root) / d.name
        for name in ("model.pt", "curve.csv"):
            common.atomic_copy(d / name, dest / name)
        out.append(dest)
    return out


STATE_ROOT = "data/study/unfinished_td7_192k"
"""where the training state of unfinished column runs is carried (outside the `.dvcignore` pattern)"""


def save_unfinished(runs: list[tuple[td7_lib.TD7Config, Path]], state_root: str | Path = STATE_ROOT
                    ) -> tuple[list[Path], list[Path]]:
    """Copy each unfinished run's `checkpoint.pt` to `state_root/<run>/`; drop the copies of finished runs.

    Unfinished: the folder has a checkpoint but no oracle that `td7.finished_oracle` accepts for its config.
    Returns (the state folders written, the state folders removed, with their `.dvc` files)."""
    state_root = Path(state_root)
    saved, dropped = [], []
    for cfg, d in runs:
        dest = state_root / d.name
        if td7_lib.finished_oracle(cfg, d, "cpu") is not None:
            if dest.exists():
                shutil.rmtree(dest)
                (state_root / f"{d.name}.dvc").unlink(missing_ok=True)
                dropped.append(dest)
        elif (d / "checkpoint.pt").exists():
            common.atomic_copy(d / "checkpoint.pt", dest / "checkpoint.pt")
            saved.append(dest)
    return saved, dropped


def load_unfinished(runs: list[tuple[td7_lib.TD7Config, Path]], state_root: str | Path = STATE_ROOT
                    ) -> list[Path]:
    """Put each carried `checkpoint.pt` back into its run folder where that folder has no checkpoint and no
    finished oracle (a folder that has one was trained here and is as new or newer); the folders filled."""
    state_root = Path(state_root)
    out = []
    for cfg, d in runs:
        src = state_root / d.name / "checkpoint.pt"
        if src.exists() and not (d / "checkpoint.pt").exists() and td7_lib.finished_oracle(cfg, d, "cpu") is None:
            common.atomic_copy(src, d / "checkpoint.pt")
            out.append(d)
    return out


def column_runs(P: dict, env, runs: list[tuple[str, str]], steps: int, root: str):
    """(seed, context, task, config, folder) of every oracle of the column; each dataset is labelled once."""
    arrays = {(c, t): td7_lib.labelled_arrays(data.load_dataset(f"data/datasets/{c}.npz"), t, env) for c, t in runs}
    for seed in P["seeds"]:
        cfg = config.from_dict(td7_lib.TD7Config, {**P["td7"], "seed": seed, "num_steps": steps}, "td7")
        for c, t in runs:
            yield seed, c, t, cfg, td7_lib.stage_run_dir(cfg, c, t, arrays[(c, t)], root)


def summary(df: pd.DataFrame, bar: float = 0.8) -> pd.DataFrame:
    """Per seed, over its finished 192k runs: cells at `bar` x the planner at 96k and at 192k, and the mean
    ratio at each length (the same cells at both, so the two lengths are compared within the same runs)."""
    done = df.dropna(subset=["ratio_192k"])
    rows = []
    for seed, g in list(done.groupby("seed")) + [("all", done)]:
        rows.append({"seed": seed, "cells": len(g), f"at_{bar}_96k": int((g.ratio_96k >= bar).sum()),
                     f"at_{bar}_192k": int((g.ratio_192k >= bar).sum()),
                     "mean_ratio_96k": round(float(g.ratio_96k.mean()), 2),
                     "mean_ratio_192k": round(float(g.ratio_192k.mean()), 2)})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default="data/study/td7_192k")
    ap.add_argument("--steps", type=int, default=192000, help="the column's num_steps")
    ap.add_argument("--logs", nargs="*", default=[])
    ap.add_argument("--figure", default="td7_192k")
    ap.add_argument("--csv", default="results/td7_192k.csv")
    ap.add_argument("--install", action="store_true", help="copy the finished column into the stage folders")
    ap.add_argument("--save-unfinished", action="store_true", help="carry the unfinished runs' training state")
    ap.add_argument("--load-unfinished", action="store_true", help="put the carried training state back")
    ap.add_argument("--state-root", default=STATE_ROOT)
    a = ap.parse_args()
    if a.install + a.save_unfinished + a.load_unfinished > 1:
        ap.error("--install, --save-unfinished and --load-unfinished are separate steps: give one")
    P = config.fill(env=None, td7=None, evaluation=None, contexts=None, train_tasks=None, seeds=None)
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    runs = td7_lib.stage_runs(contexts, envs.parse_train_tasks(P["train_tasks"]))
    t1 = pd.read_csv("results/table1.csv")
    planner = {(r.context, r.task): r.iqm for r in t1[t1.method == "planner"].itertuples()}
    stored = pd.read_csv("results/td7_seeds.csv").set_index(["context", "task", "seed"])
    minutes = known_minutes(minutes_from_logs(a.logs), a.csv)
    seeds = list(P["seeds"])
    column = list(column_runs(P, env, runs, a.steps, a.root))  # each dataset labelled once, for every step below
    folders = [(cfg, d) for _, _, _, cfg, d in column]
    if a.save_unfinished:
        saved, dropped = save_unfinished(folders, a.state_root)
        for d in dropped:
            print("dropped (finished)", d)
        if saved:
            store.track([str(d) for d in saved])
        for d in saved:
            print("saved", d)
        print("next: make store, then commit", a.state_root)
        return
    if a.load_unfinished:
        filled = load_unfinished(folders, a.state_root)
        for d in filled:
            print("state put back into", d)
        print(f"{len(filled)} run(s) to continue with td7_probe.py --stage-run --root {a.root}")
        return
    if a.install:
        for d in install(folders):
            print("installed", d)
        print(f"next: td7.num_steps: {a.steps} in params.yaml, then\n"
              "  .venv/bin/python -m cfb_lib.store track data/checkpoints/td7_*_seed[0-9]_??????????\n"
              "  .venv/bin/dvc repro  # td7@<seed>, dataset_size, results\n  make store")
        return
    fig, axes = plt.subplots(len(seeds), len(runs), figsize=(3.3 * len(runs), 2.7 * len(seeds) + 0.5), squeeze=False)
    rows = []
    short = int(P["td7"]["num_steps"])  # the committed column's length
    for seed, c, t, cfg, run_dir in column:
        i, j = seeds.index(seed), runs.index((c, t))
        ax = axes[i, j]
        top = planner[(c, t)]
        # the committed oracle's own log (stored with its folder; every float at full precision, unlike the
        # stage's metrics copy), so that `repeats` is an exact comparison
        old = pd.read_csv(Path("data/checkpoints") / run_dir.name / "curve.csv", float_precision="round_trip")
        old = old.set_index("step")
        ax.axhline(top, color="k", lw=1, ls="--", label="planner")
        ax.axhline(0.8 * top, color="gray", lw=1, ls=":", label="0.8 x planner")
        ev_old = old.dropna(subset=["return"])
        ax.plot(ev_old.index / 1000, ev_old["return"], color="tab:blue", lw=1.6, label="committed oracle (96k)")
        ax.set_title(f"{plots.context_title(c)}: {t.replace('reach_', '').replace('_', ' ')}, s{seed}", fontsize=9)
        ax.set_ylim(-20, 1000)
        ax.set_xlim(0, a.steps / 1000 * 1.04)
        ax.axvline(short / 1000, color="gray", lw=0.6)
        if i == len(seeds) - 1:
            ax.set_xlabel("updates (thousands)")
        if j == 0:
            ax.set_ylabel("return (5 episodes)")
        base = float(stored.loc[(c, t, seed), "iqm"])
        curve_path = run_dir / "curve.csv"
        if not curve_path.exists():
            ax.set_title(ax.get_title() + f"\nIQM {base:.0f} at 96k; 192k not started", fontsize=9)
            continue
        cur = pd.read_csv(curve_path, float_precision="round_trip").set_index("step")
        both = cur.index.intersection(old.index)
        both = both[both <= short]
        repeats = bool(len(both)) and bool((cur.loc[both, "critic_loss"] == old.loc[both, "critic_loss"]).all())
        evals = cur.dropna(subset=["return"]) if "return" in cur else cur.iloc[:0]
        s_, r_ = evals.index.to_numpy(float), evals["return"].to_numpy(float) if len(evals) else np.zeros(0)
        done = (run_dir / "model.pt").exists() and int(cur.index.max()) >= a.steps
        iqm = None
        if done:
            agent = td7_lib.load_agent(run_dir / "model.pt", "cpu")
            r = ev.evaluate(td7_lib.make_policy(agent), contexts[c], t, evc.rollouts, evc.eval_seed,
                            env.reward, env.dense_margin)
            iqm = round(float(ev.iqm(r)), 1)
        flat = ev.flat_from(s_, r_, top) if done else None
        rows.append({"context": c, "task": t, "seed": seed, "planner": round(top, 1), "iqm_96k": base,
                     "ratio_96k": round(base / top, 2), "updates": int(cur.index.max()), "iqm_192k": iqm,
                     "ratio_192k": None if iqm is None else round(iqm / top, 2),
                     "curve_48k_96k": window_mean(s_, r_, short // 2, short),
                     "curve_144k_192k": window_mean(s_, r_, 3 * a.steps // 4, a.steps),
                     "flat_from": flat if flat is not None else ("not flat" if done else "running"),
                     "repeats_96k": repeats, "minutes": minutes.get(run_dir.name), "folder": run_dir.name})
        ax.plot(s_ / 1000, r_, color="tab:orange", lw=1.1, ls="--", label="same run to 192k")
        note = f"IQM {base:.0f} at 96k, " + (f"{iqm:.0f} at 192k" if done else f"running ({int(cur.index.max()) // 1000}k)")
        ax.set_title(ax.get_title() + "\n" + note, fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, frameon=False, fontsize=9)
    fig.suptitle(f"Offline TD7: the committed 96k oracles and the same runs continued to {a.steps // 1000}k", y=1.0)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    df = pd.DataFrame(rows)
    Path(a.csv).parent.mkdir(parents=True, exist_ok=True)
    common.atomic_write_text(a.csv, df.to_csv(index=False))
    print(df.drop(columns="folder").to_markdown(index=False))
    print(summary(df).to_markdown(index=False))
    for p in plots.savefig(fig, a.figure):
        print("wrote", p)


if __name__ == "__main__":
    main()
