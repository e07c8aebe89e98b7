"""One trial of the TD7 study (docs/td7_study.md): one offline TD7 oracle with some `td7` settings changed.

    python benchmarks/td7/td7_probe.py --context train --task reach_top_left --steps 16000 \
        --set target_update_every=100 --out logs/td7_study/i100_train_tl.json

The default profile's `td7` section with each `--set key=value` applied (values read as YAML), trained from
scratch in a temporary folder on data/datasets/<context>.npz labelled with the task's reward, exactly as
the TD7 notebook does for one (context, task). Every `--eval-every` updates: the mean return over
`evaluation.curve_rollouts` episodes on the notebook's curve spawns; at the end the IQM over
`evaluation.rollouts` episodes on the evaluation spawns. Writes one JSON record: the settings, ms per update
(evaluations excluded), the evaluations, the final IQM and the CPU; the record is rewritten after each evaluation
(`final_iqm` null, `partial` true), so a run cut short leaves its curve. `--iqm-at 96000` also takes the final
evaluation's IQM at that update of the same run (`iqms`), to compare two lengths within one run.

    python benchmarks/td7/td7_probe.py --stage-run --seed 1 [--steps 8000]

With `--stage-run`, the oracles of the `td7@<seed>` stage (its config, order, evaluations and checkpoint
folders, notebooks/05_td7_oracle.py) are trained one after the other, each up to `--steps` updates or to
its end when `--steps` is left out. So a seed can be trained in pieces beside other work, and a later
`dvc repro` of that stage resumes or just loads them. `--out`, `--eval-every` and `--iqm-at` do not apply.
`--only top_middle/reach_top_right` (repeatable) trains only those (context, task) runs of the stage.

    python benchmarks/td7/td7_probe.py --stage-run --seed 0 --set num_steps=192000 --root data/study/td7_192k

`--root` puts the stage's run folders (same names: the folder key leaves out `num_steps`) under another
folder. There, and only there, `--set`
applies: a longer column is trained beside the committed one without touching it, and its finished
folders are later copied into `data/checkpoints/` for the stage to load (docs/td7_study.md).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from cfb_lib import common, config, data, envs, evaluation as ev
from cfb_lib import td7 as td7_lib

STAGE_ROOT = "data/checkpoints"
"""where the td7 stage's run folders are (td7.stage_run_dir's default)"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--context", default="train")
    ap.add_argument("--task", default=None, help="default: the context's own task")
    ap.add_argument("--steps", type=int, default=None, help="default: 16000 (--stage-run: the stage's num_steps)")
    ap.add_argument("--eval-every", type=int, default=None, help="default: 2000")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a td7 setting to change")
    ap.add_argument("--out", default=None, help="the JSON record (required without --stage-run)")
    ap.add_argument("--iqm-at", type=int, action="append", default=[], metavar="STEP",
                    help="also the final evaluation's IQM (evaluation.rollouts) at this update (an evaluation step)")
    ap.add_argument("--stage-run", action="store_true", help="train the td7@<seed> stage's oracles in its folders")
    ap.add_argument("--only", action="append", default=[], metavar="CONTEXT/TASK",
                    help="with --stage-run: train only these runs of the stage")
    ap.add_argument("--root", default=STAGE_ROOT,
                    help=f"with --stage-run: the folder of the run folders (default {STAGE_ROOT}, the stage's)")
    a = ap.parse_args()
    if not a.stage_run and a.out is None:
        ap.error("--out is required without --stage-run")
    if a.stage_run and (a.out or a.eval_every is not None or a.iqm_at):
        ap.error("--stage-run keeps the stage's records and evaluations: --out, --eval-every and --iqm-at do not apply")
    if a.stage_run and a.set and Path(a.root).resolve() == Path(STAGE_ROOT).resolve():
        ap.error(f"--set with --stage-run needs --root other than {STAGE_ROOT}: the stage's folders hold "
                 "its committed oracles")
    if not a.stage_run and a.root != STAGE_ROOT:
        ap.error("--root applies only with --stage-run")
    torch.set_num_threads(a.threads)
    P = config.fill(env=None, td7=None, evaluation=None, contexts=None, train_tasks=None)
    section = config.apply_sets(P["td7"], a.set, "td7")
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    if a.stage_run:
        stage_run({**P, "td7": section}, env, evc, a.seed, a.steps, a.only, a.root)
        return
    a.steps = 16000 if a.steps is None else a.steps
    a.eval_every = 2000 if a.eval_every is None else a.eval_every
    cfg = config.from_dict(td7_lib.TD7Config, {**section, "seed": a.seed, "num_steps": a.steps,
                                               "eval_every": a.eval_every, "checkpoint_every": a.steps,
                                               "device": "cpu"}, "td7")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    if a.context not in contexts:
        raise SystemExit(f"unknown context {a.context!r}; known: {sorted(contexts)}")
    task = a.task or contexts[a.context].task
    if task is None:
        raise SystemExit(f"context {a.context!r} has no task of its own: pass --task")
    arrays = td7_lib.labelled_arrays(data.load_dataset(f"data/datasets/{a.context}.npz"), task, env)
    bad = [s for s in a.iqm_at if s <= 0 or s >= a.steps or s % a.eval_every]
    if bad:
        ap.error(f"--iqm-at {bad}: each must be a multiple of --eval-every ({a.eval_every}) below --steps")
    evals, iqms, eval_seconds = [], [], [0.0]
    head = {"context": a.context, "task": task, "set": a.set, "steps": a.steps, "seed": a.seed, "threads": a.threads}

    def final_iqm(agent) -> float:
        """The final evaluation's protocol: IQM over `evaluation.rollouts` episodes on the evaluation spawns."""
        r = ev.evaluate(td7_lib.make_policy(agent), contexts[a.context], task, evc.rollouts, evc.eval_seed,
                        env.reward, env.dense_margin)
        return round(float(ev.iqm(r)), 1)

    def eval_fn(agent, step):
        t0 = time.perf_counter()
        r = ev.evaluate(td7_lib.make_policy(agent), contexts[a.context], task, evc.curve_rollouts,
                        evc.eval_seed + 1_000_000, env.reward, env.dense_margin)
        evals.append({"step": step, "return": round(float(np.mean(r)), 1)})
        print(evals[-1], flush=True)
        if step in a.iqm_at:  # the final evaluation's protocol, at an intermediate update of the same run
            iqms.append({"step": step, "iqm": final_iqm(agent)})
            print(iqms[-1], flush=True)
        eval_seconds[0] += time.perf_counter() - t0
        # a record so far, so that a run cut short leaves its curve (final_iqm None)
        common.write_json(a.out, {**head, "evaluations": evals, "iqms": iqms, "final_iqm": None, "partial": True,
                                  **common.machine_info()})
        return {"return": float(np.mean(r))}

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        agent = td7_lib.train(cfg, arrays, tmp, eval_fn=eval_fn, progress=False)
    seconds = time.perf_counter() - t0
    record = {**head, "ms_per_update": round(1e3 * (seconds - eval_seconds[0]) / a.steps, 1),
              "wall_seconds": round(seconds, 1), "evaluations": evals, "iqms": iqms,
              "final_iqm": final_iqm(agent), **common.machine_info()}
    print(record, flush=True)
    common.write_json(a.out, record)


def stage_run(P: dict, env, evc, seed: int, steps: int | None, only: list[str] = (),
              root: str = STAGE_ROOT) -> None:
    """Train the oracles of stage td7@<seed> with the notebook's runs, folders (under `root`) and curve
    evaluation, with `P["td7"]` as their settings."""
    cfg = config.from_dict(td7_lib.TD7Config, {**P["td7"], "seed": seed}, "td7")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    runs = td7_lib.stage_runs(contexts, envs.parse_train_tasks(P["train_tasks"]))
    unknown = sorted(set(only) - {f"{c}/{t}" for c, t in runs})
    if unknown:
        raise SystemExit(f"--only {unknown}: not runs of the stage; its runs: {[f'{c}/{t}' for c, t in runs]}")
    for ctx_name, task in runs:
        if only and f"{ctx_name}/{task}" not in only:
            continue
        arrays = td7_lib.labelled_arrays(data.load_dataset(f"data/datasets/{ctx_name}.npz"), task, env)
        run_dir = td7_lib.stage_run_dir(cfg, ctx_name, task, arrays, root)
        stop = cfg.num_steps if steps is None else min(steps, cfg.num_steps)
        t0 = time.perf_counter()
        eval_fn = ev.curve_eval(td7_lib.make_policy, contexts[ctx_name], task, env, evc)
        td7_lib.train(cfg, arrays, run_dir, eval_fn=eval_fn,
                      progress=False, stop_after=stop)
        print(f"{ctx_name}/{task}: {stop} of {cfg.num_steps} updates in {run_dir} "
              f"({(time.perf_counter() - t0) / 60:.1f} min this call)", flush=True)


if __name__ == "__main__":
    main()
