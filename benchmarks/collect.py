"""Throughput of the exploration collector: N environments side by side vs a single-environment loop.

    python benchmarks/collect.py --json [--steps 64000] [--profile params.yaml]

Both loops use the same RND agent and networks (the `data.rnd` section of params.yaml, the default
profile). Two figures each: acting only (actor forward + environment step, what batching accelerates)
and full collection with the agent's updates at the configured update ratio. Prints medians over
repetitions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from cfb_lib import config, envs
from cfb_lib.data import DataConfig, collect
from cfb_lib.rnd import RNDAgent


def acting_rate(cfg: DataConfig, n_envs: int, steps: int) -> float:
    """Transitions/s of actor forward + env step (no learning) with n_envs environments."""
    agent = RNDAgent(cfg.rnd, 4, 2, torch.device("cpu"), seed=0)
    venv = envs.VectorEnv("train", n=n_envs, seed=0)
    obs = venv.reset()
    t0, done = time.perf_counter(), 0
    while done < steps:
        obs, _, last = venv.step(agent.act(torch.as_tensor(obs)).numpy())
        done += n_envs
        if last:
            obs = venv.reset()
    return done / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=64_000, help="transitions per measurement")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--params", default="params.yaml")
    a = ap.parse_args()
    cfg = config.from_dict(DataConfig, config.load_params(a.params)["data"], "data")
    cfg.rnd.seed_steps = 0  # measure learning from the first step
    res: dict = {"n_envs": cfg.n_envs, "rnd": {k: getattr(cfg.rnd, k) for k in ("hidden", "batch_size", "update_every")},
                 "torch_threads": torch.get_num_threads()}
    for name, fn in {
        "acting_vector": lambda: acting_rate(cfg, cfg.n_envs, a.steps),
        "acting_single": lambda: acting_rate(cfg, 1, a.steps // 8),
        "collect_vector": lambda: a.steps / _timed(lambda: collect("train", a.steps, cfg.n_envs, 0, "rnd", cfg.rnd,
                                                                     "cpu", progress=False)),
        "collect_single": lambda: 8000 / _timed(lambda: collect("train", 8000, 1, 0, "rnd", cfg.rnd, "cpu",
                                                                 progress=False)),
    }.items():
        res[f"{name}_transitions_per_s"] = round(statistics.median(fn() for _ in range(a.reps)), 1)
    res["speedup_acting"] = round(res["acting_vector_transitions_per_s"] / res["acting_single_transitions_per_s"], 2)
    res["speedup_collect"] = round(res["collect_vector_transitions_per_s"] / res["collect_single_transitions_per_s"], 2)
    print(json.dumps(res, indent=2) if a.json else res)


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
