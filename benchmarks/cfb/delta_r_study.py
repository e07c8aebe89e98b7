"""The Δr study (docs/cfb_study.md): which classifier settings and which Δr form mark what an obstacle forbids.

    python benchmarks/cfb/delta_r_study.py --out logs/delta_r_study.json                  # classifiers + Δr checks
    python benchmarks/cfb/delta_r_study.py --out logs/delta_r_study.json --fb data/models/fb/seed0.pt  # + CFB returns

For every setting (classifier input noise σ, what f_trans sees), classifier seed and test context, the two
classifiers are trained as the `classifiers` stage trains them (on `data/datasets/<context>_inference.npz`)
and Δr is read off in both forms (`residual`, Eq. 6; `full`, the transition log-ratio). Truth:
`cfb.DynamicsOracle` on the 10,000 z-inference labels of the classifier's seed. Per (setting, form, seed,
context): `cfb.delta_r_report` (AUC and lowest-decile share over the changed labels, split by whether they
start inside an obstacle; mean |Δr| over the unchanged ones). With `--fb`: ‖ΣΔr·B‖ / ‖Σr·B‖
(`cfb.delta_r_weight`) and CFB's IQM over `evaluation.rollouts` episodes with that one FB model, z from the
labels of its seed. Trained classifiers are kept in `--cache` (under a hash of their config, the bytes of their
training files and the code of cfb_lib.classifiers and its imports) and results in `--out`, so a re-run only
does what is missing. One torch thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from cfb_lib import cfb, classifiers as clf_lib, common, config, data, envs, evaluation as ev
from cfb_lib import fb as fb_lib

SETTINGS = {  # name -> classifier settings changed from params.yaml's `classifiers`
    "sigma1": {"noise_std": 1.0},
    "sigma0.1": {"noise_std": 0.1},
    "sigma0": {"noise_std": 0.0},
    "sigma1_delta": {"noise_std": 1.0, "trans_input": "delta"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--cache", default="data/cache/delta_r_study")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--fb", help="an FB model: adds the Δr weight and CFB's returns")
    ap.add_argument("--fb-seed", type=int, default=0, help="the seed of --fb (its z-inference labels)")
    ap.add_argument("--table", action="store_true", help="only print the --out results as a markdown table")
    a = ap.parse_args()
    if a.table:
        print(table(json.loads(Path(a.out).read_text())["rows"]))
        return
    torch.set_num_threads(1)
    P = config.fill(env=None, contexts=None, classifiers=None, fb=None, evaluation=None)
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    contexts = [c for c in envs.load_contexts({"contexts": P["contexts"]}).values() if c.name != "train"]
    K = config.from_dict(fb_lib.FBConfig, P["fb"], "fb").inference_labels
    train = data.load_dataset("data/datasets/train.npz")
    out_path = Path(a.out)
    rows = json.loads(out_path.read_text())["rows"] if out_path.exists() else []
    done = {(r["setting"], r["form"], r["seed"], r["context"], r.get("fb_seed")) for r in rows}
    model = fb_lib.load_model(a.fb) if a.fb else None
    fb_labels = cfb.inference_labels(train, K, a.fb_seed) if a.fb else None
    truth: dict = {}
    fb_iqm = {}
    if model is not None:
        for ctx in contexts:
            r = ev.evaluate(cfb.task_policy(model, fb_labels, ctx.task, env), ctx, ctx.task, evc.rollouts,
                            evc.eval_seed, env.reward, env.dense_margin)
            fb_iqm[ctx.name] = ev.iqm(r)
        print("FB IQM", fb_iqm, flush=True)
    for setting in a.settings.split(","):
        for seed in [int(s) for s in a.seeds.split(",")]:
            labels = cfb.inference_labels(train, K, seed)
            for ctx in contexts:
                if all((setting, f, seed, ctx.name, a.fb_seed if a.fb else None) in done for f in clf_lib.DELTA_R_FORMS):
                    continue
                cfg = config.from_dict(clf_lib.ClassifierConfig,
                                       {**P["classifiers"], **SETTINGS[setting], "seed": seed, "device": "cpu"},
                                       "classifiers")
                inf_path = f"data/datasets/{ctx.name}_inference.npz"
                key = {"config": dataclasses.asdict(cfg), "code": common.code_digest(["classifiers"]),
                       "files": [common.file_digest(p) for p in ("data/datasets/train.npz", inf_path)]}
                path = Path(a.cache) / f"{setting}_seed{seed}_{ctx.name}_{common.config_hash(key)}.pt"
                t0 = time.perf_counter()
                if path.exists():
                    clf, seconds = clf_lib.load_classifier(path, "cpu"), None
                else:
                    inf = data.load_dataset(inf_path)
                    clf, m = clf_lib.train_classifiers(cfg, train.arrays(), inf.arrays(), progress=False)
                    clf_lib.save_classifier(clf, path)
                    seconds = m["seconds"]
                if (seed, ctx.name) not in truth:
                    oracle = cfb.DynamicsOracle(ctx)
                    truth[(seed, ctx.name)] = (oracle.changed(labels.observation, labels.action, labels.next_observation),
                                               cfb.starts_inside_obstacle(ctx, labels.observation))
                bad, inside = truth[(seed, ctx.name)]
                for form in clf_lib.DELTA_R_FORMS:
                    clf.config = dataclasses.replace(clf.config, delta_r_form=form)
                    dr = cfb.delta_r_values(clf, labels.observation, labels.action, labels.next_observation)
                    row = {"setting": setting, "form": form, "seed": seed, "context": ctx.name,
                           "fb_seed": a.fb_seed if a.fb else None, "train_seconds": seconds,
                           **{k: (round(v, 4) if isinstance(v, float) else v)
                              for k, v in cfb.delta_r_report(dr, bad, inside).items()}}
                    if model is not None:
                        w = cfb.delta_r_weight(model, fb_labels, ctx.task, env, clf)
                        r = ev.evaluate(cfb.task_policy(model, fb_labels, ctx.task, env, clf), ctx, ctx.task,
                                        evc.rollouts, evc.eval_seed, env.reward, env.dense_margin)
                        row.update(ratio=round(w["ratio"], 3), cos_fb_cfb=round(w["cos_fb_cfb"], 3),
                                   cfb_iqm=round(ev.iqm(r), 1), fb_iqm=round(fb_iqm[ctx.name], 1))
                    rows = [x for x in rows if (x["setting"], x["form"], x["seed"], x["context"], x.get("fb_seed"))
                            != (setting, form, seed, ctx.name, row["fb_seed"])] + [row]
                    print(json.dumps(row), flush=True)
                common.write_json(out_path, {"rows": rows, "settings": SETTINGS, **common.machine_info()})
                print(f"{setting} seed {seed} {ctx.name}: {time.perf_counter() - t0:.0f} s", flush=True)


COLUMNS = {"auc": "AUC", "inside_auc": "AUC inside", "outside_auc": "AUC outside",
           "share_lowest_decile": "decile", "inside_share_lowest_decile": "decile inside",
           "mean_abs_delta_r_unchanged": "mean abs Δr unchanged", "mean_delta_r_changed": "mean Δr changed",
           "ratio": "ΣΔr·B / Σr·B", "cfb_iqm": "CFB IQM", "fb_iqm": "FB IQM"}


def table(rows: list[dict]) -> str:
    """Median over classifier seeds (and min-max in brackets) per (context, setting, form), as markdown."""
    import pandas as pd

    df = pd.DataFrame(rows)
    cols = [c for c in COLUMNS if c in df]
    g = df.groupby(["context", "setting", "form"], sort=False)[cols]
    med, lo, hi = g.median(), g.min(), g.max()
    out = med.copy().astype(object)
    for c in cols:
        fmt = "{:.0f}" if c.endswith("iqm") else "{:.2f}"
        out[c] = ["–" if np.isnan(m) else fmt.format(m) if a == b else f"{fmt.format(m)} [{fmt.format(a)}, {fmt.format(b)}]"
                  for m, a, b in zip(med[c], lo[c], hi[c])]
    out["seeds"] = g.size()
    return out.rename(columns=COLUMNS).reset_index().to_markdown(index=False)


if __name__ == "__main__":
    main()
