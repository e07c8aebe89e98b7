"""How broad is the paper's reward? Planner, straight line, FB, CFB and the true-Δr ceiling under each reward form.

FB's pretraining is reward-free, so a reward form changes only z inference (Eq. 3), CFB's relabelling and
the scores: every number here comes from the stored FB snapshots and classifiers, without retraining.

1. Calibration (`evaluation.calibration_table`): the shortest-path planner and the straight-line controller,
   `data.calibration_episodes` spawns per cell, rolled out once; the return under every form is computed
   from the same recorded (next state, action) pairs.
2. Per seed (FB snapshot `model_<update>.pt` of the `fb@<seed>` stage run), per form: FB with reward-inferred
   z on the train rows of Table 1, and in each test context FB, CFB (the seed's classifiers) and CFB with
   the true Δr at the penalties of the ceiling against updates (`ceiling_vs_updates.point`, the same code as the ceiling
   against updates), `evaluation.rollouts` episodes each.

Every point is cached as JSON in `results/reward_breadth/` (small, kept in git), so the study continues on
another machine where it stopped. Writes `results/reward_breadth_calibration.csv`, `results/reward_breadth.csv`
(one row per seed, form and cell) and `results/reward_breadth_summary.csv` (IQM over the seeds' pooled
rollouts with 95 % bootstrap CIs).

    python benchmarks/cfb/reward_breadth.py --calibration-only
    python benchmarks/cfb/reward_breadth.py --seeds 0 1 --update 180000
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
from cfb_lib import cfb, common, config, data, envs, evaluation as ev  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

FORMS = {  # column -> (env.reward, env.dense_margin)
    "dense_0.05": ("dense", 0.05),  # the default
    "dense_0.1": ("dense", 0.1),
    "dense_0.2": ("dense", 0.2),
    "dense_0.4": ("dense", 0.4),
    "linear": ("linear", 0.05),  # clip(1 - d / arena diagonal); the margin is unused
    "cone_0.3": ("cone", 0.3),  # linear within one room's width, 0 beyond
    "sparse": ("sparse", 0.05),  # ExORL's own reward; the margin is unused
}
OUT = ROOT / "results"
CACHE = OUT / "reward_breadth"


def env_for(form: str) -> ev.EnvConfig:
    kind, margin = FORMS[form]
    return ev.EnvConfig(reward=kind, dense_margin=margin)


def calibration(P: dict, contexts: dict) -> pd.DataFrame:
    episodes = int(P["data"]["calibration_episodes"])
    path = CACHE / f"calibration_{episodes}.json"
    if path.exists():
        rows = common.read_json(path)
    else:
        t0 = time.perf_counter()
        rows = ev.calibration_table(contexts, episodes=episodes, seed=0, forms=FORMS)
        common.write_json(path, rows)
        print(f"calibration: {time.perf_counter() - t0:.0f} s", flush=True)
    table = pd.DataFrame(rows)
    cells = table_cells(P, contexts)
    keep = [any(r.context == c and r.task == t for c, t in cells) for r in table.itertuples()]
    return table[keep].reset_index(drop=True)


def table_cells(P: dict, contexts: dict) -> list[tuple[str, str]]:
    """The (context, task) cells of Table 1: the train rows, then each test context's own task."""
    return ([("train", t) for t in envs.parse_train_tasks(P["train_tasks"])]
            + [(n, c.task) for n, c in contexts.items() if n != "train"])


def train_point(model_path: Path, seed: int, labels, env_cfg, eval_cfg, tasks) -> dict:
    key = {"model": common.file_digest(model_path), "seed": seed, "env": str(env_cfg), "eval": str(eval_cfg),
           "tasks": list(tasks), "code": common.code_digest(["cfb", "fb", "evaluation"])}
    path = CACHE / f"train_seed{seed}_{common.config_hash(key)}.json"
    if path.exists():
        return common.read_json(path)
    model = fb_lib.load_model(model_path)
    t0 = time.perf_counter()
    rec = {"seed": seed, "context": "train"}
    for task in tasks:
        pol = cfb.task_policy(model, labels, task, env_cfg)
        rec[task] = [float(r) for r in ev.evaluate(pol, "train", task, eval_cfg.rollouts, eval_cfg.eval_seed,
                                                    env_cfg.reward, env_cfg.dense_margin)]
    rec["seconds"] = round(time.perf_counter() - t0, 1)
    common.write_json(path, rec)
    return rec


def main(argv: list[str] | None = None) -> None:
    ap = cvu.study_parser(__doc__)
    ap.add_argument("--forms", nargs="+", default=list(FORMS), choices=list(FORMS))
    ap.add_argument("--contexts", nargs="+", default=None, help="test contexts (default: all of params.yaml)")
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    _, eval_cfg = cvu.setup(P)
    penalties = cvu.PENALTIES  # as the ceiling against updates (the cfb stage uses a subset)
    contexts = envs.load_contexts(P)
    CACHE.mkdir(parents=True, exist_ok=True)
    cal = calibration(P, contexts)
    common.atomic_write_text(OUT / "reward_breadth_calibration.csv", cal.round(1).to_csv(index=False))
    print(cal.round(0).to_string(index=False), flush=True)
    if a.calibration_only:
        return

    train = data.load_dataset(ROOT / "data/datasets/train.npz")
    test = [n for n in (a.contexts or contexts) if n != "train"]
    tasks = envs.parse_train_tasks(P["train_tasks"])
    rows = []
    models = cvu.seed_snapshots(P, train, a.seeds, a.update)
    # Test contexts first (the ceiling question), then the train rows.
    for name in test + ["train"]:
        for seed, (path, labels) in models.items():
            for form in a.forms:
                env_cfg = env_for(form)
                if name == "train":
                    rec = train_point(path, seed, labels, env_cfg, eval_cfg, tasks)
                    rows += [{"seed": seed, "form": form, "context": "train", "task": t, "method": "FB", "returns": rec[t]}
                             for t in tasks]
                    continue
                ctx = contexts[name]
                rec = cvu.point(path, seed, ctx, labels, env_cfg, eval_cfg, penalties,
                                ROOT / f"data/models/clf/seed{seed}/{name}.pt", CACHE)
                best = max(rec["true"], key=lambda p: ev.iqm(rec["true"][p]))
                base = {"seed": seed, "form": form, "context": name, "task": ctx.task}
                rows += [{**base, "method": "FB", "returns": rec["FB"]},
                         {**base, "method": "ceiling", "returns": rec["true"][best], "penalty": float(best)}]
                rows += [{**base, "method": f"true_{p}", "returns": v, "penalty": float(p)} for p, v in rec["true"].items()]
                if "CFB" in rec:
                    rows.append({**base, "method": "CFB", "returns": rec["CFB"]})
                print(name, seed, form, {"FB": round(ev.iqm(rec["FB"]), 1),
                                         "CFB": round(ev.iqm(rec["CFB"]), 1) if "CFB" in rec else None,
                                         "ceiling": round(ev.iqm(rec["true"][best]), 1), "at": best}, flush=True)
    if not rows:
        return
    long = pd.DataFrame(rows)
    per_seed = long.assign(iqm=long.returns.map(ev.iqm)).drop(columns="returns")
    common.atomic_write_text(OUT / "reward_breadth.csv", per_seed.round(2).to_csv(index=False))
    summary = []
    main_methods = long[long.method.isin(["FB", "CFB", "ceiling"])]  # the per-penalty rows stay per seed
    for (form, context, task, method), g in main_methods.groupby(["form", "context", "task", "method"], sort=False):
        pooled = np.concatenate([np.asarray(r, dtype=float) for r in g.returns])
        m, lo, hi = ev.iqm_ci(pooled, reps=a.bootstrap_reps, seed=eval_cfg.bootstrap_seed)
        summary.append({"form": form, "context": context, "task": task, "method": method, "seeds": g.seed.nunique(),
                        "iqm": m, "ci_low": lo, "ci_high": hi})
    common.atomic_write_text(OUT / "reward_breadth_summary.csv", pd.DataFrame(summary).round(1).to_csv(index=False))


if __name__ == "__main__":
    main()
