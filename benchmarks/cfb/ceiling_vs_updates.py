"""The true-Δr ceiling against FB's training updates: is FB's budget the lever for CFB?

For each stored snapshot `model_<update>.pt` of the `fb@<seed>` stage runs (`fb.snapshot_every`), in each
asked test context: FB, CFB with the classifiers' Δr (`data/models/clf/seed<s>/<context>.pt`, when the
`classifiers@<seed>` stage has run) and CFB with the true Δr (`cfb.DynamicsOracle`) at each penalty,
`evaluation.rollouts` episodes each, with z from the seed's inference labels (as the `cfb` stage does).
Each (seed, update, context) point is cached as JSON in `data/cache/ceiling/` (keyed on the snapshot's bytes
and the settings), so a re-run after more training evaluates only the new snapshots. Writes
`results/ceiling_vs_updates.csv` (each seed's IQM over its rollouts), `results/ceiling_vs_updates_pooled.csv`
(the IQM of the seeds' pooled rollouts with 95 % bootstrap CIs) and `figures/ceiling_vs_updates.{png,pdf}`:
the ceiling (best penalty per seed and point), CFB and FB against updates, CIs as bands. `--variant` adds an
FB run with other settings (a capacity trial), dashed.

    python benchmarks/cfb/ceiling_vs_updates.py --seeds 0 --contexts top_left
    python benchmarks/cfb/ceiling_vs_updates.py --seeds 0 1 2 --contexts top_left top_middle middle_right
    python benchmarks/cfb/ceiling_vs_updates.py --seeds 0 1 2 --contexts top_middle --updates 240000 300000
    python benchmarks/cfb/ceiling_vs_updates.py --seeds 0 1 --variant arch.b_hidden_dim=256 arch.f_hidden_dim=256 \
        --variant-label "B, F width 256"
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import cfb, classifiers as clf_lib, common, config, data, envs, evaluation as ev  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

PENALTIES = (0.1, 0.3, 1.0, 3.0, 10.0, 100.0)


def study_parser(doc: str) -> argparse.ArgumentParser:
    """The options the sensitivity studies on the stored FB snapshots share (distance, reward breadth)."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--update", type=int, default=180_000, help="the FB snapshot (model_<update>.pt) of every seed")
    ap.add_argument("--calibration-only", action="store_true")
    ap.add_argument("--bootstrap-reps", type=int, default=2000,
                    help="bootstrap resamples per CI (rliable; the stages use evaluation.bootstrap_reps = 50,000, "
                         "about 80 s per CI on this study's CPU: too slow for the study's hundred CIs)")
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    return ap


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


def setup(P: dict) -> tuple[ev.EnvConfig, ev.EvalConfig]:
    """Torch threads from `runtime`; the `env` and `evaluation` configs (shared by the studies on snapshots)."""
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    return (config.from_dict(ev.EnvConfig, P["env"], "env"),
            config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation"))


def seed_snapshots(P: dict, train, seeds: list[int], update: int) -> dict[int, tuple[Path, object]]:
    """seed -> (snapshot model_<update>.pt of its fb@<seed> stage run, its z-inference labels); a seed
    without that snapshot is reported and left out."""
    out = {}
    for seed in seeds:
        cfg = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": seed}, "fb")
        path = ROOT / fb_lib.stage_run_dir(cfg, train.arrays()) / f"model_{update}.pt"
        if path.exists():
            out[seed] = (path, cfb.inference_labels(train, cfg.inference_labels, seed))
        else:
            print(f"seed {seed}: no snapshot {path.relative_to(ROOT)}; skipped", flush=True)
    return out


def fb_section(P: dict, sets: list[str]) -> dict:
    """The params.yaml `fb` section with each `KEY=VALUE` applied (dotted keys reach `arch`; YAML values)."""
    return config.apply_sets(P["fb"], sets, "fb")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--contexts", nargs="+", default=["top_left"])
    ap.add_argument("--penalties", type=float, nargs="+", default=list(PENALTIES))
    ap.add_argument("--updates", type=int, nargs="+", default=None,
                    help="only these snapshots (default: every stored one); e.g. the far-task contexts at the last two")
    ap.add_argument("--variant", nargs="+", default=[], metavar="KEY=VALUE",
                    help="also evaluate the FB run with these fb settings changed (its stage-run folder, "
                         "as benchmarks/fb/fb_probe.py --stage-run trains it), drawn dashed beside the default")
    ap.add_argument("--bootstrap-reps", type=int, default=2000,
                    help="bootstrap resamples per CI of the pooled table (rliable; the stages use 50,000)")
    ap.add_argument("--variant-label", default=None, help="the variant's name in the figure (default: its settings)")
    ap.add_argument("--name", default="ceiling_vs_updates",
                    help="the outputs' stem: results/<name>.csv, results/<name>_pooled.csv, figures/<name>.png")
    ap.add_argument("--params", default=str(ROOT / "params.yaml"))
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    env_cfg, eval_cfg = setup(P)
    contexts = envs.load_contexts(P)
    train = data.load_dataset(ROOT / "data/datasets/train.npz")
    cache_dir = ROOT / "data/cache/ceiling"
    runs = {"default": fb_section(P, [])}
    if a.variant:
        runs[a.variant_label or " ".join(a.variant)] = fb_section(P, a.variant)
    rows = []
    for fb_name, section in runs.items():
        for seed in a.seeds:
            cfg = config.from_dict(fb_lib.FBConfig, {**section, "seed": seed}, "fb")
            run_dir = ROOT / fb_lib.stage_run_dir(cfg, train.arrays())
            snaps = {u: p for u, p in snapshots(run_dir).items() if a.updates is None or u in a.updates}
            if not snaps:
                print(f"{fb_name}, seed {seed}: no snapshots in {run_dir.relative_to(ROOT)} (fb.snapshot_every)")
            labels = cfb.inference_labels(train, cfg.inference_labels, seed)
            for update, path in snaps.items():
                for name in a.contexts:
                    ctx = contexts[name]
                    # The classifiers do not depend on FB: the default run's serve every variant.
                    rec = point(path, seed, ctx, labels, env_cfg, eval_cfg, a.penalties,
                                ROOT / f"data/models/clf/seed{seed}/{name}.pt", cache_dir)
                    best = max(rec["true"], key=lambda p: ev.iqm(rec["true"][p]))
                    row = {"fb": fb_name, "seed": seed, "update": update, "context": name, "FB": ev.iqm(rec["FB"]),
                           "CFB": ev.iqm(rec["CFB"]) if "CFB" in rec else np.nan,
                           **{f"true_{p}": ev.iqm(v) for p, v in sorted(rec["true"].items(), key=lambda kv: float(kv[0]))},
                           "best_penalty": float(best), "ceiling": ev.iqm(rec["true"][best])}
                    print({k: (round(v, 1) if isinstance(v, float) else v) for k, v in row.items()}, flush=True)
                    rows.append({**row, "returns": {"FB": rec["FB"], "CFB": rec.get("CFB"), "ceiling": rec["true"][best]}})
    if not rows:
        return
    table = pd.DataFrame([{k: v for k, v in r.items() if k != "returns"} for r in rows])
    common.atomic_write_text(ROOT / f"results/{a.name}.csv", table.round(2).to_csv(index=False))
    pooled = pooled_table(rows, a.bootstrap_reps, eval_cfg.bootstrap_seed)
    common.atomic_write_text(ROOT / f"results/{a.name}_pooled.csv", pooled.round(1).to_csv(index=False))
    plot(pooled, a.contexts, a.name)


def pooled_table(rows: list[dict], reps: int, seed: int) -> pd.DataFrame:
    """Per (fb run, context, update, method): IQM of the seeds' pooled rollouts with its 95 % bootstrap CI.
    The ceiling pools each seed's best-penalty rollouts (the best penalty is chosen per seed)."""
    groups: dict[tuple, list] = {}
    for r in rows:
        for method, ret in r["returns"].items():
            if ret is not None:
                groups.setdefault((r["fb"], r["context"], r["update"], method), []).append((r["seed"], ret))
    out = []
    for (fb_name, context, update, method), items in groups.items():
        x = np.concatenate([np.asarray(ret, dtype=float) for _, ret in items])
        m, lo, hi = ev.iqm_ci(x, reps=reps, seed=seed)
        out.append({"fb": fb_name, "context": context, "update": update, "method": method,
                    "seeds": " ".join(str(s) for s, _ in items), "iqm": m, "ci_low": lo, "ci_high": hi})
    return pd.DataFrame(out).sort_values(["fb", "context", "method", "update"]).reset_index(drop=True)


def plot(pooled: pd.DataFrame, contexts: list[str], stem: str = "ceiling_vs_updates") -> None:
    """IQM of the seeds' pooled rollouts against updates, with the 95 % bootstrap CI as a band; a variant
    FB run (if any) dashed, without bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cfb_lib import plots

    fig, axes = plt.subplots(1, len(contexts), figsize=(5.4 * len(contexts), 3.8), squeeze=False)
    for ax, name in zip(axes[0], contexts):
        sub = pooled[pooled.context == name]
        seeds = ""
        for fb_name in sorted(sub.fb.unique(), key=lambda n: n != "default"):
            dashed = fb_name != "default"
            for method, colour, label in (("ceiling", "#27ae60", "CFB, true Δr (best penalty)"),
                                          ("CFB", "#c0392b", "CFB (classifiers)"), ("FB", "#2c3e50", "FB")):
                g = sub[(sub.fb == fb_name) & (sub.method == method)].sort_values("update")
                if g.empty or (dashed and method == "CFB"):
                    continue
                seeds = g.seeds.iloc[-1] if not dashed else seeds
                lab = f"{label}" + (f" [{fb_name}, seed{'s' if ' ' in g.seeds.iloc[-1] else ''} {g.seeds.iloc[-1]}]"
                                      if dashed else "")
                ax.plot(g["update"] / 1e3, g["iqm"], "s--" if dashed else "o-", color=colour, label=lab, ms=4,
                        alpha=0.8 if dashed else 1.0)
                if not dashed:
                    ax.fill_between(g["update"] / 1e3, g["ci_low"], g["ci_high"], color=colour, alpha=0.12)
        ax.set(xlabel="FB updates (thousands)", ylabel="return (IQM, 95 % CI)", ylim=(0, 1000),
               xlim=(0, 1.1 * sub["update"].max() / 1e3),
               title=f"{name}: " + (f"seeds {seeds} pooled" if " " in seeds else f"seed {seeds}") + ", 10 rollouts each")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="upper right", framealpha=0.9)
    fig.tight_layout()
    plots.savefig(fig, stem, ROOT / "figures")


if __name__ == "__main__":
    main()
