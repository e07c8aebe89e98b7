"""The adoption check of the screen (issue: adopt by comparison), from the committed screen points.

    python benchmarks/fb/adoption_check.py --update 150000                 # every arm with 3 seeds at 150k
    python benchmarks/fb/adoption_check.py --update 60000 --min-seeds 2    # a first look at the 60k points

Table 1's train rows (`train_tasks`: reach top left / top right / bottom right) are scored as Table 1 scores
them: each seed's `evaluation.rollouts` episodes from the same spawns (`evaluation.eval_seed`), the seeds'
episodes pooled, IQM with a 95 % stratified-bootstrap CI (`evaluation.iqm_ci`, Table 1's `bootstrap_reps` and
`bootstrap_seed`). The screen's points are those episodes (`fb_screen.py report`), one per run and snapshot,
so nothing is re-evaluated. The committed default is read from `results/table1.csv` (FB, train context).

Only arms trained on a long run's uniform sub-sample (`data.train_run=<name>`, the paper's kind of data) are
candidates unless `--any-data`: the issue adopts the new data together with the arm. An arm (with its way of
acting) is *adoptable* when its mean over the three rows is above the committed
default's and its CI lies above the default's on at least two of the three rows (its low end more than half a
point above the default's high end). The best adoptable arm is the one with the highest mean. The table also says how far
each arm stays below the train bar (850 / 600 / 500 / 300 on TL / TR / BL / BR), bottom left included.
Writes `results/fb_screen/adoption_<update/1000>k{,_any_data}.{md,csv}`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from fb_screen import POINTS, RESULTS, TRAIN_BAR  # noqa: E402  (the screen's own paths and train bar)

from cfb_lib import common, config, envs, evaluation as ev  # noqa: E402
ROWS_APART = 2
"""rows of Table 1's three train rows on which an adopted arm's CI must lie above the committed default's"""
APART = 0.5
"""how far (return points) a CI's low end must lie above the other's high end: Table 1 prints whole points, and
the dense reward's tails (returns like 1e-80) must not make [0, 0] lie "above" [0, 0]"""


def short(task: str) -> str:
    return task.removeprefix("reach_").replace("_", " ")


def committed_default(table1: Path, tasks: list[str]) -> dict[str, tuple[float, float, float]]:
    """{task: (IQM, CI low, CI high)} of the committed Table 1's FB train rows."""
    if not table1.exists():
        raise SystemExit(f"{table1.relative_to(ROOT)} is missing: `make restore` or `dvc repro results`")
    t = pd.read_csv(table1)
    rows = t[(t["context"] == "train") & (t["method"] == "FB")].set_index("task")
    missing = [task for task in tasks if task not in rows.index]
    if missing:
        raise SystemExit(f"{table1.relative_to(ROOT)} has no FB train row for {missing}")
    return {task: (float(rows.at[task, "iqm"]), float(rows.at[task, "ci_low"]), float(rows.at[task, "ci_high"]))
            for task in tasks}


def arm_points(points_dir: Path, update: int) -> dict[str, dict[int, dict]]:
    """{arm: {seed: point}} of every committed screen point at `update`."""
    out: dict[str, dict[int, dict]] = {}
    for path in sorted(points_dir.glob(f"*_{update}.json")):
        rec = common.read_json(path)
        if rec["update"] == update:
            out.setdefault(rec["arm"], {})[rec["seed"]] = rec
    return out


def data_of(point: dict) -> str:
    """The train data of a screen point's arm: a long run's name, or the first 1M of one run."""
    runs = [s.split("=", 1)[1] for s in point.get("sets", []) if s.startswith("data.train_run=")]
    return f"uniform 1M of {runs[-1]}" if runs else "first 1M"


def check(points: dict[str, dict[int, dict]], default: dict[str, tuple[float, float, float]], tasks: list[str],
          min_seeds: int, reps: int, seed: int, any_data: bool = False) -> pd.DataFrame:
    """One row per arm and way of acting with at least `min_seeds` seeds: Table 1's train rows pooled over the
    seeds, the mean of those rows, the rows whose CI lies above the default's, the verdict and how far each of
    the four train tasks stays below the bar. Best mean first."""
    rows = []
    base_mean = float(np.mean([default[t][0] for t in tasks]))
    for arm, by_seed in sorted(points.items()):
        if len(by_seed) < min_seeds:
            continue
        seeds = sorted(by_seed)
        data = data_of(by_seed[seeds[0]])
        if not any_data and data == "first 1M":
            continue
        for action in sorted(set.intersection(*(set(by_seed[s]["returns"]) for s in seeds))):
            cell = {t: ev.iqm_ci(np.concatenate([by_seed[s]["returns"][action][t] for s in seeds]), reps=reps,
                                 seed=seed) for t in envs.TASKS}
            apart = [t for t in tasks if cell[t][1] > default[t][2] + APART]
            mean = float(np.mean([cell[t][0] for t in tasks]))
            rows.append({"arm": arm, "data": data, "action": action, "seeds": " ".join(map(str, seeds)),
                         **{short(t): f"{cell[t][0]:.0f} [{cell[t][1]:.0f}, {cell[t][2]:.0f}]" for t in tasks},
                         "mean of Table 1's rows": round(mean, 1), "Δ mean vs default": round(mean - base_mean, 1),
                         "rows apart": " / ".join(short(t) for t in apart) or "none",
                         "adoptable": bool(mean > base_mean and len(apart) >= ROWS_APART),
                         "short of the bar (TL / TR / BL / BR)": " / ".join(
                             f"{max(TRAIN_BAR[t] - cell[t][0], 0.0):.0f}" for t in envs.TASKS)})
    df = pd.DataFrame(rows)
    return df.sort_values("mean of Table 1's rows", ascending=False) if len(df) else df


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--update", type=int, default=150_000, help="the snapshot the points were taken at")
    ap.add_argument("--min-seeds", type=int, default=3, help="arms with fewer seeds at --update are left out")
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    ap.add_argument("--points", default=str(POINTS))
    ap.add_argument("--table1", default=str(ROOT / "results/table1.csv"))
    ap.add_argument("--any-data", action="store_true", help="also arms on the first-1M data (not candidates)")
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    tasks = envs.parse_train_tasks(P["train_tasks"])
    default = committed_default(Path(a.table1), tasks)
    df = check(arm_points(Path(a.points), a.update), default, tasks, a.min_seeds, evc.bootstrap_reps,
               evc.bootstrap_seed, a.any_data)
    if not len(df):
        raise SystemExit(f"no arm has {a.min_seeds} seeds with a point at {a.update} updates in {a.points}")
    base = " / ".join(f"{short(t)} {v[0]:.0f} [{v[1]:.0f}, {v[2]:.0f}]" for t, v in default.items())
    best = df[df["adoptable"]].head(1)
    verdict = (f"adopt {best['arm'].item()} ({best['action'].item()}): best mean of Table 1's train rows, CIs "
               f"above the default's on {best['rows apart'].item()}" if len(best) else
               "nothing to adopt: no arm is above the default on the mean with its CI apart on "
               f"{ROWS_APART} rows")
    stem = RESULTS / f"adoption_{a.update // 1000}k{'_any_data' if a.any_data else ''}"
    note = (f"\nCommitted default (results/table1.csv, FB, train): {base}. Screen points at {a.update:,} "
            f"updates, seeds' episodes pooled, IQM [95 % CI, {evc.bootstrap_reps:,} stratified-bootstrap "
            f"resamples]. Verdict: {verdict}.\n")
    common.atomic_write_text(stem.with_suffix(".md"), df.to_markdown(index=False) + "\n" + note)
    common.atomic_write_text(stem.with_suffix(".csv"), df.to_csv(index=False))
    print(df.to_string(index=False))
    print(note)


if __name__ == "__main__":
    main()
