"""Re-collect one context's dataset with the current code and compare it, array by array, with a stored one.

    python benchmarks/data/recollect_check.py top_left [--against data/datasets/top_left.npz] [--json out.json]

The collection is deterministic: on the CPU type that made the stored file and with the same code it must
come out bit-identical; on another CPU type (or torch build) the floating-point sums of the RND agent
differ and the trajectories diverge after some step. This prints, for each array, whether it is
identical, the first row where it differs and the largest difference, and the machine. Only the RND
collection is run (no random baseline), in this process, with `runtime.threads` threads.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cfb_lib import common, config, data as data_lib, envs


def compare(a: data_lib.Dataset, b: data_lib.Dataset) -> dict[str, dict]:
    """Per array of the two datasets: identical?, first differing row, max |difference| (NaN if shapes differ)."""
    out = {}
    for k, x in a.arrays().items():
        y = b.arrays()[k]
        if x.shape != y.shape:
            out[k] = {"identical": False, "shape": [list(x.shape), list(y.shape)]}
            continue
        diff = np.flatnonzero((x != y).reshape(len(x), -1).any(1))
        out[k] = {"identical": not len(diff), "first_row": int(diff[0]) if len(diff) else None,
                  "rows_differing": int(len(diff)),
                  "max_abs": float(np.abs(x.astype(np.float64) - y.astype(np.float64)).max()) if x.size else 0.0}
    return out


def _meta(ds: data_lib.Dataset) -> str:
    """The metadata as the file stores it (JSON: tuples become lists), without the commit older files carry."""
    return json.dumps({k: v for k, v in ds.meta.items() if k != "code_version"}, sort_keys=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("context")
    ap.add_argument("--against", help="stored dataset (default data/datasets/<context>.npz)")
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--json", help="write the result here")
    a = ap.parse_args(argv)
    params = config.load_params(a.params)
    ctx = envs.get_context(a.context, params)
    common.setup_torch(config.from_dict(common.RuntimeConfig, params.get("runtime", {}), "runtime"))
    cfg = config.from_dict(data_lib.DataConfig, params["data"], "data")
    stored = data_lib.load_dataset(a.against or f"data/datasets/{ctx.name}.npz")
    t0 = time.perf_counter()
    ds = data_lib.collect(ctx, cfg.train_steps if ctx.name == "train" else cfg.test_steps, cfg.n_envs, cfg.seed,
                          cfg.agent, cfg.rnd, cfg.device, True, cfg.stagger, cfg.starts_of(ctx))
    result = {"context": ctx.name, "seconds": round(time.perf_counter() - t0, 1), "machine": common.machine_info(),
              "code_version": data_lib.code_version(),
              "meta_identical": _meta(ds) == _meta(stored),
              "arrays": compare(ds, stored)}
    result["identical"] = all(v["identical"] for v in result["arrays"].values())
    print(json.dumps(result, indent=1))
    if a.json:
        common.write_json(a.json, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
