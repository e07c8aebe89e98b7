"""Throughput of the exploration collector: N environments side by side vs a single-environment loop.

    python benchmarks/data/collect.py --json [--steps 64000] [--params params.yaml]
    python benchmarks/data/collect.py --json --update-only    # the update figures alone (a minute)
    python benchmarks/data/collect.py --json --profile        # ... and a cProfile of one 64k collection

First the RND agent update alone (median ms on a fixed batch, with 1 thread and torch's default, its
GFLOP and this CPU's fp32 GEMM rate), and the ratio of the update before `rnd.FusedAdam` (torch.optim's
Adam, `.grad` round trip) to the current one, measured in alternating rounds in one process. Both loops use the same RND agent and networks (the `data.rnd` section of params.yaml, the default
profile). Two figures each: acting only (actor forward + environment step, what batching accelerates)
and full collection with the agent's updates at the configured update ratio. Prints medians over
repetitions.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from cfb_lib import config, envs
from cfb_lib.common import machine_info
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


def update_ms(cfg: DataConfig, threads: int, reps: int = 5, n: int = 100) -> float:
    """Median ms of one RND agent update (RND predictor, critic, actor, target) on a fixed replay batch."""
    torch.set_num_threads(threads)
    agent = RNDAgent(cfg.rnd, 4, 2, torch.device("cpu"), seed=0)
    b = cfg.rnd.batch_size
    g = torch.Generator().manual_seed(0)
    batch = (torch.randn(b, 4, generator=g) * 0.1, torch.rand(b, 2, generator=g) * 2 - 1,
             torch.randn(b, 4, generator=g) * 0.1, torch.full((b, 1), cfg.rnd.discount ** cfg.rnd.nstep))
    for _ in range(20):
        agent.update(*batch)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(n):
            agent.update(*batch)
        times.append(1e3 * (time.perf_counter() - t0) / n)
    return statistics.median(times)


class TorchAdamAgent(RNDAgent):
    """The RND agent's update as it was before `rnd.FusedAdam`: `backward` into `.grad`, `torch.optim.Adam(fused=True)`
    steps, `lerp_` per target parameter. Same arithmetic (tests/test_long_run.py), for the side-by-side ratio."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        lr = self.cfg.lr
        self.opts = [torch.optim.Adam(m.parameters(), lr=lr, fused=True)
                     for m in (self.rnd.predictor, self.critic, self.actor)]

    def update(self, obs, action, next_obs, discount):
        cfg, (rnd_opt, critic_opt, actor_opt) = self.cfg, self.opts
        x, tgt = self.rnd.embed(obs)
        rnd_loss = self.rnd.error(x, tgt).mean()
        rnd_opt.zero_grad(set_to_none=True)
        rnd_loss.backward()
        rnd_opt.step()
        with torch.no_grad():
            err = self.rnd.error(x, tgt)
            reward = cfg.rnd_scale * err / (self.intr_std.update(err) + 1e-8)
            next_action = self._noisy(self.actor(next_obs), clip=cfg.stddev_clip)
            tq1, tq2 = self.critic_target(next_obs, next_action)
            target_q = reward + discount * torch.min(tq1, tq2)
        q1, q2 = self.critic(obs, action)
        critic_loss = torch.nn.functional.mse_loss(q1, target_q) + torch.nn.functional.mse_loss(q2, target_q)
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        mean = self.actor(obs)
        noise = (torch.randn(mean.shape, generator=self.gen) * cfg.stddev).clamp(-cfg.stddev_clip, cfg.stddev_clip)
        a = (mean + noise).clamp(-1 + 1e-6, 1 - 1e-6)
        a = mean + (a - mean).detach()
        aq1, aq2 = self.critic(obs, a)
        actor_loss = -torch.min(aq1, aq2).mean()
        actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward(inputs=list(self.actor.parameters()))
        actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, cfg.critic_tau)
        return {"critic_loss": critic_loss.detach()}


def update_ratio(cfg: DataConfig, rounds: int = 7, n: int = 100) -> dict:
    """ms per update of the torch.optim path and of the fused path, measured in alternating rounds in one
    process (so machine load hits both alike), their ratio, and whether their networks stay bit-identical."""
    torch.set_num_threads(1)
    b = cfg.rnd.batch_size
    g = torch.Generator().manual_seed(0)
    batch = (torch.randn(b, 4, generator=g) * 0.1, torch.rand(b, 2, generator=g) * 2 - 1,
             torch.randn(b, 4, generator=g) * 0.1, torch.full((b, 1), cfg.rnd.discount ** cfg.rnd.nstep))
    agents = {"torch_adam": TorchAdamAgent(cfg.rnd, 4, 2, torch.device("cpu"), seed=0),
              "fused": RNDAgent(cfg.rnd, 4, 2, torch.device("cpu"), seed=0)}
    for _ in range(20):
        for ag in agents.values():
            ag.update(*batch)
    same = all(torch.equal(p, q) for p, q in zip(agents["torch_adam"].critic.parameters(),
                                                  agents["fused"].critic.parameters()))
    times: dict[str, list[float]] = {k: [] for k in agents}
    for _ in range(rounds):
        for k, ag in agents.items():
            t0 = time.perf_counter()
            for _ in range(n):
                ag.update(*batch)
            times[k].append(1e3 * (time.perf_counter() - t0) / n)
    med = {k: statistics.median(v) for k, v in times.items()}
    ratios = [a / b for a, b in zip(times["torch_adam"], times["fused"])]
    return {"ms_torch_adam": round(med["torch_adam"], 2), "ms_fused": round(med["fused"], 2),
            "ratio_median": round(statistics.median(ratios), 2), "ratio_range": [round(min(ratios), 2), round(max(ratios), 2)],
            "bit_identical_after_20": same}


def collect_profile(cfg: DataConfig, steps: int) -> dict:
    """cProfile of one `collect` of `steps` train transitions: ms per transition and the shares of the
    agent's updates, the environment steps and the actor forwards."""
    import cProfile
    import pstats

    torch.set_num_threads(1)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.runcall(collect, "train", steps, cfg.n_envs, 0, "rnd", cfg.rnd, "cpu", progress=False)
    wall = time.perf_counter() - t0
    st = pstats.Stats(prof)
    cum = {f"{Path(k[0]).name}:{k[2]}": v[3] for k, v in st.stats.items()}  # cumulative seconds per function
    total = cum.get("data.py:collect", wall)
    share = {name: round(cum.get(key, 0.0) / total, 3) for name, key in
             (("update", "rnd.py:update"), ("env_step", "envs.py:step_some"), ("env_reset", "envs.py:reset_some"),
              ("act", "rnd.py:act"))}
    return {"transitions": steps, "ms_per_transition": round(1e3 * wall / steps, 3), "share": share}


def update_gflop(cfg: DataConfig) -> float:
    """Multiply-adds x 2 of one update, counted layer by layer (forward 1x, backward 2x the weights' GEMMs)."""
    r, h, b = cfg.rnd, cfg.rnd.hidden, cfg.rnd.batch_size
    pred = 4 * r.rnd_hidden + r.rnd_hidden ** 2 + r.rnd_hidden * r.rnd_rep_dim  # MACs per row
    actor = 4 * h + h * h + h * 2
    critic = 6 * h + 2 * (h * h + h)
    macs = (pred * (1 + 1 + 2 + 1)  # target once, predictor forward, its backward, forward after the step
            + actor + critic  # target action and target critic
            + critic * 3  # critic forward and backward
            + actor * 3 + critic * 2)  # actor forward, critic forward, gradient back to the action, actor backward
    return 2 * macs * b / 1e9


def gemm_gflops(threads: int, size: int = 512) -> float:
    """fp32 GEMM rate of this CPU (GFLOP/s) at `threads` threads: the ceiling of a compute-bound update."""
    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(20):
        a @ b
    return 2 * size ** 3 * 20 / (time.perf_counter() - t0) / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--steps", type=int, default=64_000, help="transitions per measurement")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--update-only", action="store_true", help="only the update figures (seconds, not minutes)")
    ap.add_argument("--profile", action="store_true",
                    help="the update figures, then a cProfile of one collection of --steps transitions")
    ap.add_argument("--params", default="params.yaml")
    a = ap.parse_args()
    cfg = config.from_dict(DataConfig, config.load_params(a.params)["data"], "data")
    cfg.rnd.seed_steps = 0  # measure learning from the first step
    threads = torch.get_num_threads()
    res: dict = {"cpu": machine_info()["cpu"], "update_gflop": round(update_gflop(cfg), 3)}
    for t in sorted({1, threads}):
        res[f"update_ms_{t}_threads"] = round(update_ms(cfg, t), 2)
        res[f"gemm_gflops_{t}_threads"] = round(gemm_gflops(t), 1)
    torch.set_num_threads(threads)
    res.update({"n_envs": cfg.n_envs, "rnd": {k: getattr(cfg.rnd, k) for k in ("hidden", "batch_size", "update_every")},
                 "torch_threads": torch.get_num_threads()})
    res["update_ratio"] = update_ratio(cfg)
    if a.update_only:
        print(json.dumps(res, indent=2) if a.json else res)
        return
    if a.profile:
        res["profile"] = collect_profile(cfg, a.steps)
        print(json.dumps(res, indent=2) if a.json else res)
        return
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
