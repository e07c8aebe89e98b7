"""What storing the TD7 oracles in float16 changes (docs/deviations.md, "TD7 oracles stored in float16").

    python benchmarks/td7/td7_half_precision.py --seed 0 [--convert]

For each oracle of the `td7@<seed>` stage: the agent as saved
and the same agent with its weights rounded to float16 (what `td7.save_agent` stores since format 3), each
evaluated as the stage does (`evaluation.rollouts` episodes from `evaluation.eval_seed`), episode by episode,
plus the largest action difference over 20,000 of the context's dataset states. Writes
results/td7_half_precision_seed<s>.csv and prints it. With `--perturb K`, also K float32 copies whose
weights are each scaled by 1 + u, u uniform in ±2^-11 (as large as float16's rounding error, without its
structure): how much a cell's IQM moves under any perturbation of that size
(results/td7_half_precision_seed<s>_perturbed.csv; `--root` reads float32 folders kept elsewhere).

The oracle is read from its checkpoint folder's `model.pt` (what `td7.train` writes; the stage's copy
`data/models/td7/seed<s>/<context>_<task>.pt` when the folder has none), so it works before the stage has run.
With `--convert`, every float32 (format 2) oracle file is rewritten in format 3 under its own key (the
training code that made it), the folder's and the stage's copy alike, so that the store keeps the half-size
file; the evaluation above is made first, from the float32 weights.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from cfb_lib import common, config, data, envs, evaluation as ev
from cfb_lib import td7 as td7_lib


def rounded(agent: td7_lib.TD7Agent, key: str | None) -> td7_lib.TD7Agent:
    """The agent through a float16 save and load."""
    with tempfile.TemporaryDirectory() as tmp:
        path = td7_lib.save_agent(agent, Path(tmp) / "a.pt", key=key)
        return td7_lib.load_agent(path)


def perturbed(agent: td7_lib.TD7Agent, seed: int) -> td7_lib.TD7Agent:
    """A float32 copy of `agent` with every weight scaled by 1 + u, u ~ U(-2^-11, 2^-11) (float16's largest
    relative rounding error): a perturbation as large as the rounding but without its structure."""
    out = copy.deepcopy(agent)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for net in (out.fixed_encoder, out.actor, out.critic):
            for t in net.state_dict().values():
                if t.is_floating_point():
                    t.mul_(1 + (torch.rand(t.shape, generator=g) * 2 - 1) * 2 ** -11)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--convert", action="store_true", help="rewrite the stage's float32 oracle files in float16")
    ap.add_argument("--perturb", type=int, default=0, metavar="K",
                    help="also evaluate K float32 copies with every weight scaled by 1 + U(-2^-11, 2^-11)")
    ap.add_argument("--only", action="append", default=[], metavar="CONTEXT/TASK", help="only these oracles")
    ap.add_argument("--root", default="data/checkpoints", help="the checkpoint folders' root")
    a = ap.parse_args()
    torch.set_num_threads(1)
    P = config.fill(env=None, td7=None, evaluation=None, contexts=None, train_tasks=None)
    env = config.from_dict(ev.EnvConfig, P["env"], "env")
    evc = config.from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    cfg = config.from_dict(td7_lib.TD7Config, {**P["td7"], "seed": a.seed}, "td7")
    contexts = envs.load_contexts({"contexts": P["contexts"]})
    rows = []
    for ctx_name, task in td7_lib.stage_runs(contexts, envs.parse_train_tasks(P["train_tasks"])):
        if a.only and f"{ctx_name}/{task}" not in a.only:
            continue
        ds = data.load_dataset(f"data/datasets/{ctx_name}.npz")
        arrays = td7_lib.labelled_arrays(ds, task, env)
        run_model = td7_lib.stage_run_dir(cfg, ctx_name, task, arrays, root=a.root) / "model.pt"
        stage_file = Path(f"data/models/td7/seed{a.seed}/{ctx_name}_{task}.pt")
        source = run_model if run_model.exists() else stage_file
        if not source.exists():
            print(f"{ctx_name}/{task}: neither {run_model} nor {stage_file}, skipped", flush=True)
            continue
        fmt, key = common.load_checkpoint(source)["format"], td7_lib.agent_key(source)
        full = td7_lib.load_agent(source)
        half = rounded(full, key)
        obs = ds.arrays()["observation"]  # [N, obs_dim]
        pick = np.random.default_rng(0).choice(len(obs), size=min(20_000, len(obs)), replace=False)
        o = torch.as_tensor(obs[pick], dtype=torch.float32)  # [20000, obs_dim]
        with torch.no_grad():
            da = (full.act(o) - half.act(o)).abs().max().item()
        r = {}
        for name, agent in (("saved", full), ("float16", half)):
            r[name] = ev.evaluate(td7_lib.make_policy(agent), contexts[ctx_name], task, evc.rollouts,
                                  evc.eval_seed, env.reward, env.dense_margin)  # [rollouts]
        jitter = [ev.iqm(ev.evaluate(td7_lib.make_policy(perturbed(full, i)), contexts[ctx_name], task,
                                     evc.rollouts, evc.eval_seed, env.reward, env.dense_margin))
                  for i in range(a.perturb)]
        rows.append({"seed": a.seed, "context": ctx_name, "task": task, "format": fmt,
                     "iqm_saved": round(ev.iqm(r["saved"]), 1), "iqm_float16": round(ev.iqm(r["float16"]), 1),
                     "mean_abs_episode_diff": round(float(np.mean(np.abs(r["saved"] - r["float16"]))), 1),
                     "episodes_changed": int(np.sum(np.abs(r["saved"] - r["float16"]) > 1e-6)),
                     "max_action_diff": float(f"{da:.3g}"),
                     **({"perturbed_iqms": " ".join(f"{x:.1f}" for x in jitter)} if jitter else {})})
        print(rows[-1], flush=True)
        if a.convert and fmt != "cfb_lib.td7.agent/3":
            td7_lib.save_agent(full, source, key=key)
            converted = [source]
            if source != stage_file and stage_file.exists() and td7_lib.agent_key(stage_file) == key:
                common.atomic_copy(source, stage_file)
                converted.append(stage_file)
            print(f"  converted {', '.join(map(str, converted))}", flush=True)
    # an oracle already in float16 compares with itself: its row from before its conversion is kept
    path = Path(f"results/td7_half_precision_seed{a.seed}{'_perturbed' if a.perturb else ''}.csv")
    before = pd.read_csv(path) if path.exists() else pd.DataFrame(columns=["context", "task"])
    old = {(r.context, r.task): r._asdict() for r in before.drop(columns="Index", errors="ignore").itertuples()}
    # and the rows of oracles this call skipped (`--only`, not yet trained) stay
    merged = dict(old)
    for r in rows:
        key = (r["context"], r["task"])
        if r["format"] != "cfb_lib.td7.agent/3" or key not in old:
            merged[key] = r
    out = pd.DataFrame(list(merged.values())).drop(columns="Index", errors="ignore")
    common.atomic_write_text(path, out.to_csv(index=False))
    print(out.to_string(index=False))


if __name__ == "__main__":
    main()
