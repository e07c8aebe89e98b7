"""The true-Δr ceiling of lever-screen runs in all three test contexts, at each run's own action repeat.

    python benchmarks/fb/fb_screen_ceiling.py run_default_seed0 run_action_repeat2_seed0    # last snapshot (or checkpoint)
    python benchmarks/fb/fb_screen_ceiling.py run_default_seed0 --update 60000              # a given one
    python benchmarks/fb/fb_screen_ceiling.py --table                                       # the table only

Per run and test context: FB (z from the task reward) against CFB with the *true* Δr (`cfb.DynamicsOracle`:
−penalty on every transition the test obstacle forbids, penalties `PENALTIES`), acting with the actor and,
where the run keeps one, the averaged actor; IQM of `evaluation.rollouts` episodes in the test context, and
the same task in the train maze for reference. A ceiling above FB says the model holds a detour policy that
a perfect Δr would elicit; a ceiling of 0 says the detour is not in the model (docs/fb_study.md, "Lever
screen"). Each point goes to `results/fb_screen/ceilings/<run>_<update>.json` (keyed on the model's bytes:
a re-run skips it); `--table` writes `results/fb_screen/ceilings.md` and `ceilings.csv` from them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import fb_screen as S  # noqa: E402

from cfb_lib import cfb, common, config, envs, evaluation as ev  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402

OUT = S.RESULTS / "ceilings"
PENALTIES = (0.1, 0.3, 1.0, 3.0, 10.0)
TEST_CONTEXTS = ("top_left", "top_middle", "middle_right")


def ceiling(P: dict, run_dir: Path, update: int | None) -> dict:
    """The ceiling record of one run's snapshot (the last one when `update` is None)."""
    arm = common.read_json(run_dir / "arm.json")
    snaps = S.snapshots(run_dir)
    ckpt = run_dir / "checkpoint.pt"
    if not snaps and not ckpt.exists():
        raise SystemExit(f"{run_dir.relative_to(ROOT)}: no snapshot model_<update>.pt and no checkpoint")
    state = common.load_checkpoint(ckpt) if ckpt.exists() and update not in snaps else None
    if state is None or (update is None and snaps and max(snaps) >= state["step"]):
        update = update or max(snaps)
        if update not in snaps:
            raise SystemExit(f"{run_dir.relative_to(ROOT)}: no snapshot at {update} (has {sorted(snaps)})")
        source, state = snaps[update], None
    else:  # a carried run past its last snapshot: its checkpoint's model (the update it was stopped at)
        if update not in (None, state["step"]):
            raise SystemExit(f"{run_dir.relative_to(ROOT)}: no snapshot at {update} (snapshots {sorted(snaps)}, "
                             f"checkpoint at {state['step']})")
        source, update = ckpt, state["step"]
    env, evc, cfg, ds, _ = S.run_setup(P, arm["arm"], arm["sets"], arm["seed"], update)
    path = OUT / f"{run_dir.name}_{update}.json"
    key = common.file_digest(source)
    if path.exists() and common.read_json(path).get("model") == key:
        return common.read_json(path)
    t0 = time.perf_counter()
    if state is None:
        model = fb_lib.load_model(source)
    else:
        agent = fb_lib.FBAgent(cfg)
        agent.load_state_dict(state["agent"])
        model = agent.model.eval()
    labels = cfb.inference_labels(ds, cfg.inference_labels, arm["seed"])
    actions = ["actor"] + (["average"] if model.actor_avg is not None else [])
    rec = {"run": run_dir.name, "arm": arm["arm"], "sets": arm["sets"], "seed": arm["seed"], "update": update,
           "model": key, "action_repeat": env.action_repeat, "episodes": evc.rollouts, "contexts": {}}
    for name in TEST_CONTEXTS:
        ctx = envs.get_context(name, P)
        cells = {}
        for action in actions:
            def iqm(context, classifier=None, action=action):
                z = cfb.task_z(model, labels, ctx.task, env, classifier)
                r = ev.evaluate(fb_lib.make_policy(model, z, action), context, ctx.task, evc.rollouts,
                                evc.eval_seed, env.reward, env.dense_margin, env.action_repeat)
                return round(float(ev.iqm(np.asarray(r))), 1)

            cells[action] = {"train": iqm(envs.get_context("train", P)), "FB": iqm(ctx),
                             **{str(p): iqm(ctx, cfb.DynamicsOracle(ctx, p, action_repeat=env.action_repeat))
                                for p in PENALTIES}}
        rec["contexts"][name] = {"task": ctx.task, **cells}
    rec["seconds"] = round(time.perf_counter() - t0, 1)
    rec["machine"] = common.machine_info()["cpu"]
    common.write_json(path, rec)
    return rec


def table() -> pd.DataFrame:
    """One row per (run, update, context, action): train, FB, each penalty, the best ceiling and its margin."""
    rows = []
    for p in sorted(OUT.glob("*.json")):
        r = common.read_json(p)
        for name, c in r["contexts"].items():
            for action in ("actor", "average"):
                if action in c:
                    cell = c[action]
                    best = max(cell[str(q)] for q in PENALTIES)
                    rows.append({"run": r["run"], "update": r["update"], "k": r["action_repeat"], "context": name,
                                 "task": c["task"], "action": action, "train": cell["train"], "FB": cell["FB"],
                                 **{f"pen_{q}": cell[str(q)] for q in PENALTIES}, "ceiling": best,
                                 "margin": round(best - cell["FB"], 1)})
    df = pd.DataFrame(rows)
    if len(df):
        common.atomic_write_text(S.RESULTS / "ceilings.csv", df.to_csv(index=False))
        common.atomic_write_text(S.RESULTS / "ceilings.md", "# True-Δr ceiling of screen runs in the three test "
                                 "contexts (IQM, 10 episodes; `benchmarks/fb/fb_screen_ceiling.py`)\n\n"
                                 + df.to_markdown(index=False) + "\n")
    return df


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="*", help="run folders under data/study/fb_screen/")
    ap.add_argument("--update", type=int, default=None, help="the snapshot (default: each run's last)")
    ap.add_argument("--table", action="store_true", help="only write the table from the stored points")
    a = ap.parse_args()
    P = config.load_params(ROOT / "params.yaml")
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    for name in [] if a.table else a.runs:
        rec = ceiling(P, S.STUDY / name, a.update)
        print(f"{rec['run']} @ {rec['update']}: " + "; ".join(
            f"{c}: FB {v['actor']['FB']}, best true-Δr {max(v['actor'][str(p)] for p in PENALTIES)}"
            for c, v in rec["contexts"].items()) + f" ({rec.get('seconds', 0)} s)", flush=True)
    print(table().to_string(index=False))


if __name__ == "__main__":
    main()
