"""One trial of the exploration study (docs/exploration.md): collect, then measure coverage and room shares.

    python benchmarks/data/explore_study.py --context train --steps 128000 --seed 0 --stagger 1 \
        --update-every 8 --out logs/explore/trial.json

Settings not given come from the `data` section of params.yaml (the default profile). The collection is
not cached and nothing under data/ is touched; one JSON record (settings, metrics, seconds, CPU) is
written to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from cfb_lib import common, config, envs
from cfb_lib import data as data_lib


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--context", default="train")
    ap.add_argument("--steps", type=int, default=128_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-envs", type=int)
    ap.add_argument("--stagger", type=int, choices=(0, 1))
    ap.add_argument("--update-every", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    params = config.load_params(a.params)
    cfg = config.from_dict(data_lib.DataConfig, params["data"], "data")
    rnd = dataclasses.replace(cfg.rnd, **{k: v for k, v in (("update_every", a.update_every),
                                                            ("batch_size", a.batch_size)) if v is not None})
    n_envs = a.n_envs or cfg.n_envs
    stagger = cfg.stagger if a.stagger is None else bool(a.stagger)
    ctx = envs.load_contexts(params)[a.context]
    t0 = time.perf_counter()
    ds = data_lib.collect(ctx, a.steps, n_envs, a.seed, "rnd", rnd, "cpu", progress=False, stagger=stagger)
    seconds = time.perf_counter() - t0
    rec = {"context": a.context, "steps": len(ds), "seed": a.seed, "n_envs": n_envs, "stagger": stagger,
           "update_every": rnd.update_every, "batch_size": rnd.batch_size, "hidden": rnd.hidden,
           "updates": ds.meta["updates"], "seconds": round(seconds, 1),
           "ms_per_update": round(1e3 * seconds / max(ds.meta["updates"], 1), 2),
           "coverage": round(data_lib.coverage(ds, ctx, cfg.coverage_cell), 4),
           "dense_coverage": round(data_lib.dense_coverage(ds, ctx, cfg.coverage_cell), 4),
           "room_share": {k: round(v, 4) for k, v in data_lib.room_share(ds).items()},
           **({"target_room_share": round(data_lib.room_share(ds)[data_lib.target_room(ctx.task)], 4)}
              if ctx.task else {}),
           **common.machine_info()}
    common.write_json(a.out, rec)
    print(json.dumps(rec))


if __name__ == "__main__":
    main()
