"""Is a screen run the `fb@<s>` stage's own training? Checked by training both from nothing and comparing.

    python benchmarks/fb/screen_to_stage.py check run_ar2_z200 --seed 0 --steps 12000

A screen arm trains the default profile's FB with the arm's settings (`fb_screen.ARMS`) and the screen's
bookkeeping (`fb_screen.SCREEN_FB`: evaluations every 10k with its own curve, snapshots, an averaged actor
that never enters training). If the default profile adopted the arm (its settings, the averaged actor, the
arm's data), the `fb@<s>` stage would train the same networks; this checks it. It trains, in two folders
under `--workdir` (removed afterwards unless `--keep`), the arm as the screen trains it and as the stage
would (the stage's config, its learning-curve evaluation `cfb.fb_curve_eval`), both for `--steps` updates
(past one evaluation, so that an evaluation that drew from the training's random streams would show), and
compares every weight of F, B, the actor and the averaged actor bit for bit. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import fb_screen as S  # noqa: E402

from cfb_lib import cfb, common, config  # noqa: E402
from cfb_lib import fb as fb_lib  # noqa: E402


def stage_config(P: dict, sets: list[str], seed: int, steps: int) -> fb_lib.FBConfig:
    """The fb@<seed> stage's config in a default profile that adopted the arm (`sets`) with its averaged actor."""
    _, fb_s = S.arm_sections(P, sets)
    return config.from_dict(fb_lib.FBConfig, {**fb_s, "actor_ema": S.SCREEN_FB["actor_ema"], "num_steps": steps,
                                             "seed": seed}, "fb")


def same_weights(a: fb_lib.FBModel, b: fb_lib.FBModel) -> list[str]:
    """Names of the tensors that differ (bit for bit) between two models' state dicts."""
    sa, sb = a.state_dict(), b.state_dict()
    if set(sa) != set(sb):
        return sorted(set(sa) ^ set(sb))
    return [k for k in sa if not torch.equal(sa[k], sb[k])]


def check(P: dict, arm: str, seed: int, steps: int, workdir: Path) -> dict:
    sets = S.ARMS[arm]
    env, evc, screen_cfg, ds, _ = S.run_setup(P, arm, sets, seed, steps)
    stage_cfg = stage_config(P, sets, seed, steps)
    labels = cfb.inference_labels(ds, screen_cfg.inference_labels, seed)
    out = {"arm": arm, "seed": seed, "steps": steps, "machine": common.machine_info()["cpu"]}
    t0 = time.perf_counter()
    screen = fb_lib.train(screen_cfg, ds.arrays(), workdir / "screen",
                          eval_fn=S.curve_fn(labels, env, evc, screen_cfg.discount), progress=False)
    out["screen_seconds"] = round(time.perf_counter() - t0, 1)
    t0 = time.perf_counter()
    stage = fb_lib.train(stage_cfg, ds.arrays(), workdir / "stage",
                         eval_fn=cfb.fb_curve_eval(labels, env, evc, stage_cfg.discount), progress=False)
    out["stage_seconds"] = round(time.perf_counter() - t0, 1)
    out["differing_tensors"] = same_weights(screen, stage)
    out["identical"] = not out["differing_tensors"]
    out["config_differences"] = {k: [v, config.to_dict(stage_cfg)[k]] for k, v in config.to_dict(screen_cfg).items()
                                 if config.to_dict(stage_cfg)[k] != v}
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check")
    c.add_argument("arm", choices=sorted(S.ARMS))
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--steps", type=int, default=12_000)
    c.add_argument("--workdir", default=None, help="where the two runs go (default: a temporary folder)")
    c.add_argument("--keep", action="store_true")
    c.add_argument("--params", default=str(ROOT / "params.yaml"))
    a = ap.parse_args(argv)
    P = config.load_params(a.params)
    common.setup_torch(config.from_dict(common.RuntimeConfig, P["runtime"], "runtime"))
    work = Path(a.workdir) if a.workdir else Path(tempfile.mkdtemp(prefix="screen_to_stage_"))
    try:
        print(json.dumps(check(P, a.arm, a.seed, a.steps, work)), flush=True)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
