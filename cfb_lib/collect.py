"""The `collect@<context>` stages: one context's reward-free dataset, made on its own.

    python -m cfb_lib.collect top_left          # data/datasets/top_left.npz, top_left_inference.npz, metrics/collect/top_left.json

One DVC stage per entry of params.yaml's `contexts` (`foreach`), each tracking only its own context's
geometry and the collection settings, so a context added to params.yaml is collected alone and the others
keep their stored files. The stage writes the context's dataset, its dynamics-inference sub-sample
(`data.inference_size` transitions, uniform; the train context gets one too so that every context's stage
has the same outputs) and the coverage of the dataset and of a uniform-random baseline on the same budget.
The `data` stage (notebooks/01_data.py) then reports on all contexts (Figures 2 and 3, `metrics/data.json`).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from cfb_lib import common, config, data as data_lib, envs, long_run

DATA_DIR, CACHE_DIR, METRICS_DIR = "data/datasets", "data/cache", "metrics/collect"


def run(name: str, params_path: str | os.PathLike = "params.yaml", root: str | os.PathLike = ".",
        progress: bool = True) -> dict:
    """Collect context `name` (or load ExORL's buffer for `train` with `data.exorl_dir`), save its dataset and
    inference sub-sample under root/data/datasets and return (and write) its metrics."""
    root = Path(root)
    params = config.load_params(params_path)
    ctx = envs.get_context(name, params)  # an unknown name fails naming the contexts there are
    common.setup_torch(config.from_dict(common.RuntimeConfig, params.get("runtime", {}), "runtime"))
    cfg = config.from_dict(data_lib.DataConfig, params.get("data", {}), "data")
    action_repeat = envs.check_action_repeat(params.get("env", {}).get("action_repeat", 1))  # decisions held k steps
    steps = cfg.train_steps if ctx.name == "train" else cfg.test_steps
    exorl = ctx.name == "train" and cfg.exorl_dir
    long = ctx.name == "train" and not exorl and cfg.train_run_steps is not None  # a sub-sample of a long run
    jobs = [] if exorl or long else [(ctx, steps, None)]
    if cfg.random_baseline_steps != 0:  # same budget as the context's own collection unless set
        jobs.append((ctx, steps if cfg.random_baseline_steps < 0 else cfg.random_baseline_steps, "random"))
    t0 = time.perf_counter()
    collected = data_lib.collect_many(jobs, cfg, root / CACHE_DIR, progress=progress,  # side by side (data.workers)
                                      action_repeat=action_repeat)
    wall = time.perf_counter() - t0
    if exorl:  # the paper's train data: a uniform sub-sample of the buffer (the authors' loader)
        t1 = time.perf_counter()
        ds = data_lib.load_exorl(root / cfg.exorl_dir)
        if len(ds) > cfg.train_steps:
            ds = data_lib.subsample(ds, cfg.train_steps, cfg.train_sample_seed)
        ds.timing = {"seconds": round(time.perf_counter() - t1, 2), **common.machine_info()}
    elif long:  # resumable: an interrupted stage continues from the run's last chunk checkpoint
        key = long_run.run_key(ctx, cfg, action_repeat)
        if (named := long_run.find_finished(root / long_run.DATA_DIR, key)) is not None:
            # a finished run of the same settings made by `python -m cfb_lib.long_run` is taken, not re-collected
            print(f"train: the finished long run {named[0].relative_to(root)} has these settings; taken as it is")
            ds, run_metrics = named[1], named[2]
        else:
            run_dir = root / CACHE_DIR / f"train_run-{common.config_hash(key)}"
            ds, run_metrics = long_run.run(run_dir, ctx, cfg.train_run_steps, cfg.train_steps, cfg, action_repeat,
                                           cfg.train_sample_seed, cfg.chunk_steps, progress)
            long_run.finish(ds, run_metrics, run_dir, None)  # its chunk statistics go into this stage's metrics
    else:
        ds = collected[0]
    baseline = collected[-1] if cfg.random_baseline_steps != 0 else None
    data_lib.save_dataset(root / DATA_DIR / f"{ctx.name}.npz", ds)
    inference = data_lib.subsample(ds, cfg.inference_size, cfg.seed)
    data_lib.save_dataset(root / DATA_DIR / f"{ctx.name}_inference.npz", inference)
    coverage = {"rnd": round(float(data_lib.coverage(ds, ctx, cfg.coverage_cell)), 4)}
    if baseline is not None:
        coverage["random"] = round(float(data_lib.coverage(baseline, ctx, cfg.coverage_cell)), 4)
    metrics = {
        "context": ctx.name,
        "source": "exorl" if exorl else cfg.agent,
        "transitions": len(ds),
        "subsample_of": ds.meta.get("subsample_of"),  # the run (or ExORL buffer) it was drawn from; None: all of it
        "subsample_seed": ds.meta.get("subsample_seed"),
        "inference_size": len(inference),
        "collection_seconds": round(float(ds.timing.get("seconds", float("nan"))), 1),
        "collection_timing": ds.timing,  # seconds, CPU, threads of the collection (from the cache: when made)
        "wall_seconds_this_run": round(wall, 1),  # ~0 when it came from the cache
        "from_cache": sum(bool(d.timing.get("from_cache")) for d in collected),
        "coverage": coverage,
        "code_version": data_lib.code_version(),  # of this run (the collection's own is in its timing when cached)
        "machine": {**common.machine_info(), "workers": cfg.workers},  # of this process
    }
    if long:
        metrics["run"] = run_metrics
    common.write_json(root / METRICS_DIR / f"{ctx.name}.json", metrics)
    return metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("context", help="a context of params.yaml's `contexts` section")
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    args = ap.parse_args(argv)
    m = run(args.context, args.params, progress=not args.no_progress)
    print(f"{m['context']}: {m['transitions']:,} transitions, coverage {m['coverage']}, "
          f"{m['wall_seconds_this_run']} s this run")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
