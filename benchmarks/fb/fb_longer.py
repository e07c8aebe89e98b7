"""Probe outside the pipeline: continue the committed default FB run past its num_steps.

Copies the default profile's FB checkpoint folder (seed 0) to --out and trains on to --steps updates with
the same configuration (exactly what raising `fb.num_steps` would do), printing the train-context returns
of every periodic evaluation (`evaluation.curve_rollouts` episodes per task) and, at the end, the IQM over
`evaluation.rollouts` episodes. The committed stages are left alone.

    python benchmarks/fb/fb_longer.py --steps 200000 --out logs/fb_longer
"""

import argparse
import shutil

import numpy as np

from cfb_lib import cfb, common, config, data, envs, evaluation as ev
from cfb_lib import fb as fb_lib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000, help="total FB updates to reach")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", required=True, help="folder for the copied checkpoint (outside the repository)")
    args = ap.parse_args()

    P = config.fill(runtime=None, env=None, fb=None, evaluation=None)
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    cfg = config.from_dict(fb_lib.FBConfig, {**P["fb"], "seed": args.seed, "num_steps": args.steps}, "fb")
    train = data.load_dataset("data/datasets/train.npz")
    labels = cfb.inference_labels(train, cfg.inference_labels, args.seed)
    shutil.rmtree(args.out, ignore_errors=True)
    run = common.run_dir("data/checkpoints", f"fb_seed{args.seed}", config.to_dict(cfg),
                         fb_lib.data_fingerprint(train.arrays()))
    shutil.copytree(run, args.out)

    def returns(model, episodes, seed):
        return ev.evaluate_tasks(lambda t: cfb.task_policy(model, labels, t, env), "train", envs.TASKS,
                                 episodes, seed, env)

    def eval_fn(model, step):
        out = {f"return_{t}": float(np.mean(r)) for t, r in
               returns(model, evc.curve_rollouts, evc.eval_seed + 1_000_000).items()}
        print(step, {k: round(v) for k, v in out.items()}, flush=True)
        return out

    model = fb_lib.train(cfg, train.arrays(), args.out, eval_fn=eval_fn, progress=False)
    final = returns(model, evc.rollouts, evc.eval_seed)
    print("final IQM", {t: round(ev.iqm(r), 1) for t, r in final.items()}, flush=True)


if __name__ == "__main__":
    main()
