"""Is Δr's weight in Eq. 3 its constant part? CFB with Δr centred over the K z-inference labels.

    python benchmarks/cfb/delta_r_center.py [--seed 0]

A diagnostic beyond the paper, on the committed FB model and classifiers of one seed. The mean of Δr over
train transitions estimates −KL between the dynamics and is far from 0 when the classifiers learn a state-
density difference (`metrics/clf_seed0.json`), and through z's normalisation a constant added to every
label moves z towards −mean B(s'). Centring removes that part: z = normalize(Σ (r + Δr − mean Δr) B(s')).
For each test context it prints ‖Σ Δr·B‖ / ‖Σ r·B‖ raw and centred, cos(z_FB, z_centred) and the centred
CFB's IQM over `evaluation.rollouts` episodes on the stage's spawns (compare `metrics/cfb_returns.json`).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import yaml

from cfb_lib import cfb, classifiers as clf_lib, config, data, envs, evaluation as ev
from cfb_lib import fb as fb_lib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default="params.yaml")
    a = ap.parse_args()
    torch.set_num_threads(1)
    P = yaml.safe_load(open(a.params))
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    model = fb_lib.load_model(f"data/models/fb/seed{a.seed}.pt")
    k = config.from_dict(fb_lib.FBConfig, P["fb"], "fb").inference_labels
    labels = cfb.inference_labels(data.load_dataset("data/datasets/train.npz"), k, a.seed)  # the stage's labels
    print("| context | ratio, raw Δr | ratio, centred Δr | cos(z_FB, z_centred) | CFB IQM, centred Δr |")
    print("|---|---|---|---|---|")
    for ctx in (c for c in contexts.values() if c.name != "train"):
        clf = clf_lib.load_classifier(f"data/models/clf/seed{a.seed}/{ctx.name}.pt")
        r = labels.rewards(ctx.task, env.reward, env.dense_margin).astype(np.float32)  # [K]
        dr = cfb.delta_r_values(clf, labels.observation, labels.action, labels.next_observation)  # [K]
        centred = (dr - dr.mean()).astype(np.float32)  # [K]
        e_r = model.reward_embedding(labels.next_observation, r)  # [d]
        e_raw = model.reward_embedding(labels.next_observation, dr.astype(np.float32))  # [d]
        e_c = model.reward_embedding(labels.next_observation, centred)  # [d]
        cos = torch.nn.functional.cosine_similarity(e_r, e_r + e_c, dim=0)
        z, _ = cfb.infer_task(model, labels.next_observation, r + centred)  # Eq. 3 on the centred relabels
        rets = ev.evaluate(fb_lib.make_policy(model, z), ctx, ctx.task, evc.rollouts, evc.eval_seed, env.reward,
                           env.dense_margin)
        print(f"| {ctx.name} | {float(e_raw.norm() / e_r.norm()):.1f} | {float(e_c.norm() / e_r.norm()):.1f} | "
              f"{float(cos):.2f} | {ev.iqm(np.asarray(rets)):.1f} |", flush=True)


if __name__ == "__main__":
    main()
