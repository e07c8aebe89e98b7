"""One trial of the FB study (docs/fb_study.md): FB on the committed train dataset with some `fb` settings changed.

    python benchmarks/fb/fb_probe.py --steps 5000 --eval-every 1000 --set lr_b=1.0e-6 --set init=orthogonal \
        --out logs/fb_study/metamotivo.json

The default profile's `fb` section with each `--set key=value` applied (dotted keys reach `arch`, e.g.
`arch.b_input=position`; values are read as YAML), trained from scratch in a temporary folder. Every
`--eval-every` updates: the mean train-context return per task over `evaluation.curve_rollouts` episodes
and the value-map Spearman ρ per task (`cfb.train_context_eval`, what the FB notebook logs), with the
mean FB, orthonormality and actor losses of the log interval that ends there. Writes one JSON
record: the settings, ms per update (evaluations excluded), the evaluations and the CPU.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time

import numpy as np
import torch

from cfb_lib import cfb, common, config, data, envs, evaluation as ev
from cfb_lib import fb as fb_lib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--eval-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an fb setting to change")
    ap.add_argument("--out", help="the JSON record (not with --stage-run, whose record is the checkpoint folder's curve.csv)")
    ap.add_argument("--stage-run", action="store_true",
                    help="train in the checkpoint folder the FB stage would use with these settings (the stage's "
                         "own config: its num_steps, evaluations and checkpoints), stopping after --steps updates; "
                         "a later `dvc repro` with the same settings in params.yaml resumes it (a run in pieces)")
    ap.add_argument("--constant-actions", action="store_true",
                    help="instead of training: the returns of the 9 constant actions {-1, 0, 1}^2 on the same "
                         "evaluation spawns, to recognise an actor collapsed onto a corner of the action box")
    a = ap.parse_args()
    if not a.stage_run and not a.out:
        ap.error("--out is required (except with --stage-run)")
    torch.set_num_threads(a.threads)
    P = config.fill(env=None, fb=None, evaluation=None)
    if a.constant_actions:
        env = config.from_dict(ev.EnvConfig, P["env"], "env")
        evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
        rows = []
        for ax in (-1.0, 0.0, 1.0):
            for ay in (-1.0, 0.0, 1.0):
                act = np.array([ax, ay], dtype=np.float32)
                rets = ev.evaluate_tasks(lambda t: (lambda o: np.tile(act, (len(o), 1))), "train", envs.TASKS,
                                         evc.curve_rollouts, evc.eval_seed + 1_000_000, env)
                rows.append({"action": [ax, ay], **{f"return_{t}": round(float(np.mean(r)), 4) for t, r in rets.items()}})
                print(rows[-1], flush=True)
        common.write_json(a.out, {"constant_actions": rows, "episodes": evc.curve_rollouts})
        return
    fb_section = config.apply_sets(P["fb"], a.set, "fb")
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    train = data.load_dataset("data/datasets/train.npz")

    if a.stage_run:  # the FB notebook's config, folder and evaluations (notebooks/02_fb_pretraining.py)
        cfg = config.from_dict(fb_lib.FBConfig, {**fb_section, "seed": a.seed}, "fb")
        run_dir = fb_lib.stage_run_dir(cfg, train.arrays())
        labels = cfb.inference_labels(train, cfg.inference_labels, a.seed)
        print(f"training in {run_dir} up to {min(a.steps, cfg.num_steps)} of {cfg.num_steps} updates", flush=True)
        t0 = time.perf_counter()
        model = fb_lib.train(cfg, train.arrays(), run_dir, progress=False, stop_after=min(a.steps, cfg.num_steps),
                             eval_fn=cfb.fb_curve_eval(labels, env, evc, cfg.discount))
        print(open(run_dir / "curve.csv").read(), flush=True)
        print(f"this call: {(time.perf_counter() - t0) / 60:.1f} min wall (a resumed run counts only its new updates)",
              flush=True)
        if a.steps >= cfg.num_steps:  # finished: the notebook's final evaluation (reward-inferred z, Eq. 3)
            _, rets = cfb.train_context_returns(model, labels, env, evc.rollouts, evc.eval_seed)
            print("final IQM:", {t: round(ev.iqm(np.asarray(r)), 1) for t, r in rets.items()}, flush=True)
        return
    cfg = config.from_dict(fb_lib.FBConfig, {**fb_section, "seed": a.seed, "num_steps": a.steps,
                                             "eval_every": a.eval_every, "checkpoint_every": 0,
                                             "device": "cpu"}, "fb")
    labels = cfb.inference_labels(train, cfg.inference_labels, a.seed)
    curve = cfb.fb_curve_eval(labels, env, evc, cfg.discount)
    evals, eval_seconds = [], [0.0]

    def eval_fn(model, step):
        t0 = time.perf_counter()
        out = curve(model, step)
        evals.append({"step": step, **{k: round(v, 4) for k, v in out.items()}})
        print(evals[-1], flush=True)
        eval_seconds[0] += time.perf_counter() - t0
        return out

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        fb_lib.train(cfg, train.arrays(), tmp, eval_fn=eval_fn, progress=False)
        seconds = time.perf_counter() - t0
        with open(f"{tmp}/curve.csv") as f:  # the mean losses of the log interval that ends at each evaluation
            losses = {int(r["step"]): r for r in csv.DictReader(f)}
    for e in evals:
        row = losses.get(e["step"], {})
        e.update({k: round(float(row[k]), 2) for k in fb_lib.LOSS_NAMES if row.get(k)})
    common.write_json(a.out, {"set": a.set, "steps": a.steps, "seed": a.seed, "threads": a.threads,
                              "ms_per_update": round(1e3 * (seconds - eval_seconds[0]) / a.steps, 1),
                              "wall_seconds": round(seconds, 1), "evaluations": evals,
                              **common.machine_info()})


if __name__ == "__main__":
    main()
