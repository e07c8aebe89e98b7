"""Speed of one FB training update (cfb_lib.fb.FBAgent.update, batch sampling included), fp32 and bf16 autocast.

    python benchmarks/fb/fb_update.py --arch paper --json [--steps N] [--threads T]
    python benchmarks/fb/fb_update.py --arch default --f-hidden-dim 512 --batch-size 512 --json
    python benchmarks/fb/fb_update.py --arch default --precisions fp32 --variants eager,fused_heads,compile

`--arch default` takes the widths and batch of params.yaml's `fb` section, `--arch paper` those of Table 3;
each `--<field>` overrides one width. Prints the median ms per update over `--steps` timed updates (after
`--warmup` untimed ones), the matmul GFLOP/s this achieves, and the machine's fp32 (and bf16) GEMM GFLOP/s, measured with a big torch.mm before and
after the updates (the median of both series; the peak varies with the load of the machine). `--variants`
times rewrites of the fp32 update beside the library's own in one run: `fused_heads` (the two F heads as one
matmul, then batched matmuls) and `compile` (the library's `fb.compile: true`: torch.compile of the update's
two loss computations; its compile time is in the warm-up, so give it `--warmup 20`).

FLOP count (matmuls only; 1 MAC = 2 FLOP; n = batch, d = z_dim; a Linear(i, o) costs i*o MAC per sample):
  forward                     1x  every Linear that runs
  weight gradient             1x  Linear whose parameters are being trained in that pass
  input gradient              1x  Linear whose input needs a gradient (not the first layer of a network fed
                                  with data or z, which need none)
  One update runs: B(s) for z mixing (fwd), pi(s', z) (fwd), target F and B (fwd), online F(s, a, z) and
  B(s') (fwd + weight grad + input grad), the matrices F B^T [2n, n], target F B^T and B B^T [n, n]
  (fwd + grads where trained), pi(s, z) (fwd + grads) and F(s, pi(s, z), z) with F frozen: fwd, plus
  input gradients along the action's path (P_F(s, a) and both heads; P_F(s, z) needs none).
  `gflop_per_update` counts exactly this work. `gflop_per_update_nominal` uses the 3x rule for every
  trained network pass and also counts F's weight gradients in the actor loss (what a straightforward
  implementation computes and then discards); ms against it gives `nominal_gflops`, comparable across
  implementations. `fraction_of_gemm_peak` = achieved_gflops / gemm_gflops_fp32 (fp32 and bf16 alike).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as nnf
from torch import nn

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib.fb import FBAgent, FBArch, FBConfig, ForwardMap  # noqa: E402

def _default_preset() -> dict:
    """The `default` profile's FB widths and batch, read from params.yaml (so the benchmark follows it)."""
    from cfb_lib import config

    fb = config.section(config.load_params(str(ROOT / "params.yaml")), "fb")
    arch = {k: v for k, v in fb["arch"].items() if k != "b_input"}
    return dict(arch=arch, batch_size=fb["batch_size"])


ARCHS = {
    "paper": lambda: dict(arch={}, batch_size=512),
    "default": _default_preset,
}


def _macs(net: nn.Module) -> int:
    return sum(m.in_features * m.out_features for m in net.modules() if isinstance(m, nn.Linear))


def _first(seq: nn.Sequential) -> int:
    return seq[0].in_features * seq[0].out_features


def count_flops(agent: FBAgent, n: int) -> tuple[float, float]:
    """(exact, nominal) matmul FLOPs of one update, following the module docstring."""
    m = agent.model
    F, B, pi = m.forward_map, m.backward_map, m.actor
    d = agent.cfg.arch.z_dim
    f, b, a = _macs(F), _macs(B), _macs(pi)
    f_first = _first(F.pre_sa) + _first(F.pre_sz)
    a_first = _first(pi.pre_s) + _first(pi.pre_sz)
    heads = sum(_macs(h) for h in F.heads)
    per_sample = (
        b + a + f + b  # z mixing B(s), pi(s', z), target F, target B
        + 3 * f - f_first + 3 * b - _first(B.net)  # online F and B with gradients
        + 3 * a - a_first  # actor with gradients
        + f + _macs(F.pre_sa) + heads  # frozen F in the actor loss: forward + input grads along the action
    )
    matrices = 3 * 2 * n * n * d + 2 * n * n * d + 3 * n * n * d  # F B^T (trained), target F B^T, B B^T (trained)
    nominal_per_sample = b + a + f + b + 3 * f + 3 * b + 3 * a + 3 * f
    return 2.0 * (n * per_sample + matrices), 2.0 * (n * nominal_per_sample + matrices)


def gemm_gflops(dtype: torch.dtype, size: int, reps: int) -> list[float]:
    x, y = torch.randn(size, size).to(dtype), torch.randn(size, size).to(dtype)
    x @ y  # warm-up
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        x @ y
        out.append(2 * size**3 / (time.perf_counter() - t) / 1e9)
    return out


def fused_heads_forward(self: ForwardMap, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """ForwardMap.forward with the two heads as one computation: the first layers as one [2P -> 2H] matmul,
    the later ones as batched matmuls over the heads. Same parameters, same math (the `fused_heads` variant)."""
    h = torch.cat([self.pre_sa(torch.cat([obs, action], -1)), self.pre_sz(torch.cat([obs, z], -1))], -1)  # [n, 2P]
    lins = [[m for m in head if isinstance(m, nn.Linear)] for head in self.heads]
    norms = [head[1] for head in self.heads]
    H = lins[0][0].out_features
    x = nnf.linear(h, torch.cat([l[0].weight for l in lins]), torch.cat([l[0].bias for l in lins]))  # [n, 2H]
    x = nnf.layer_norm(x.view(-1, 2, H).transpose(0, 1), (H,), eps=norms[0].eps)  # [2, n, H]
    x = torch.tanh(torch.addcmul(torch.stack([m.bias for m in norms]).unsqueeze(1), x,
                                 torch.stack([m.weight for m in norms]).unsqueeze(1)))
    for k in range(1, len(lins[0])):
        W = torch.stack([lins[0][k].weight, lins[1][k].weight]).transpose(1, 2)  # [2, in, out]
        x = torch.baddbmm(torch.stack([lins[0][k].bias, lins[1][k].bias]).unsqueeze(1), x, W)  # [2, n, out]
        if k < len(lins[0]) - 1:
            x = torch.relu(x)
    return x.float()  # [2, n, d]


VARIANTS = ("eager", "fused_heads", "compile")


def time_updates(cfg: FBConfig, warmup: int, steps: int, n_data: int = 100_000,
                 variant: str = "eager") -> tuple[list[float], FBAgent]:
    """ms of `steps` updates after `warmup` ones; variant 'fused_heads' swaps ForwardMap.forward for
    `fused_heads_forward`, 'compile' sets the library's `compile` (its compile time is in the warm-up)."""
    original = ForwardMap.forward
    if variant == "fused_heads":
        ForwardMap.forward = fused_heads_forward
    try:
        if variant == "compile":
            cfg = dataclasses.replace(cfg, compile=True)
        return _time_updates(cfg, warmup, steps, n_data)
    finally:
        ForwardMap.forward = original


def _time_updates(cfg: FBConfig, warmup: int, steps: int, n_data: int) -> tuple[list[float], FBAgent]:
    agent = FBAgent(cfg, "cpu")
    gen = torch.Generator().manual_seed(0)
    obs = torch.rand(n_data, cfg.arch.obs_dim) * 0.6 - 0.3
    act = torch.rand(n_data, cfg.arch.action_dim) * 2 - 1
    nxt = obs + 0.01 * torch.randn(n_data, cfg.arch.obs_dim)

    def update():
        idx = torch.randint(n_data, (cfg.batch_size,), generator=gen)
        return agent.update(obs[idx], act[idx], nxt[idx], gen)

    for _ in range(warmup):
        update()
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        losses = update()
        losses.sum().item()  # make sure the step is finished (no-op on CPU)
        times.append((time.perf_counter() - t) * 1e3)
    return times, agent


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--arch", choices=sorted(ARCHS), default="paper")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--steps", type=int, default=5, help="timed updates per precision")
    p.add_argument("--warmup", type=int, default=2, help="untimed updates per precision")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    p.add_argument("--precisions", default="fp32,bf16", help="comma-separated subset of fp32,bf16")
    p.add_argument("--variants", default="eager", help=f"comma-separated subset of {','.join(VARIANTS)} (fp32 only), "
                   "each timed in this run beside the others")
    p.add_argument("--gemm-size", type=int, default=4096)
    p.add_argument("--gemm-reps", type=int, default=3, help="big-GEMM repetitions before and after the updates")
    for name in FBArch.__dataclass_fields__:
        p.add_argument("--" + name.replace("_", "-").replace("preprocessor", "pre"), dest=name,
                       type=str if name == "b_input" else int, default=None, help=f"override arch.{name}")
    p.add_argument("--batch-size", type=int, default=None)
    args = p.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    preset = ARCHS[args.arch]()
    arch = dict(preset["arch"])
    arch.update({k: getattr(args, k) for k in FBArch.__dataclass_fields__ if getattr(args, k) is not None})
    batch = args.batch_size or preset["batch_size"]

    load_before = os.getloadavg()[0]
    peak32 = gemm_gflops(torch.float32, args.gemm_size, args.gemm_reps)
    peak16 = gemm_gflops(torch.bfloat16, args.gemm_size, args.gemm_reps)
    results = {}
    flops = nominal = None
    variants = args.variants.split(",")
    if not set(variants) <= set(VARIANTS):
        p.error(f"--variants: unknown {sorted(set(variants) - set(VARIANTS))}; choose from {', '.join(VARIANTS)}")
    runs = [(prec, "eager") for prec in args.precisions.split(",")]
    runs += [("fp32", v) for v in variants if v != "eager"]
    for prec, variant in runs:
        cfg = FBConfig(arch=FBArch(**arch), batch_size=batch, bf16=(prec == "bf16"), device="cpu")
        times, agent = time_updates(cfg, args.warmup + (3 if variant == "compile" else 0), args.steps, variant=variant)
        flops, nominal = count_flops(agent, batch)
        key = prec if variant == "eager" else f"{prec}_{variant}"
        results[key] = {"ms_per_update": round(statistics.median(times), 2), "ms_all": [round(t, 1) for t in times]}
        del agent
    peak32 += gemm_gflops(torch.float32, args.gemm_size, args.gemm_reps)
    peak16 += gemm_gflops(torch.bfloat16, args.gemm_size, args.gemm_reps)
    gemm32, gemm16 = statistics.median(peak32), statistics.median(peak16)
    for r in results.values():
        r["achieved_gflops"] = round(flops / r["ms_per_update"] / 1e6, 1)
        r["nominal_gflops"] = round(nominal / r["ms_per_update"] / 1e6, 1)
        r["fraction_of_gemm_peak"] = round(r["achieved_gflops"] / gemm32, 3)
    out = {
        "arch": args.arch, "fb_arch": dataclasses.asdict(FBArch(**arch)), "batch_size": batch,
        "threads": torch.get_num_threads(), "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
        "steps": args.steps, "warmup": args.warmup,
        "load_avg_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],  # other work on the machine
        "gflop_per_update": round(flops / 1e9, 2), "gflop_per_update_nominal": round(nominal / 1e9, 2),
        "gemm_gflops_fp32": round(gemm32, 1), "gemm_gflops_fp32_all": [round(g) for g in peak32],
        "gemm_gflops_bf16": round(gemm16, 1), "gemm_size": args.gemm_size,
        **results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{args.arch}: {out['gflop_per_update']} GFLOP/update; fp32 GEMM peak {out['gemm_gflops_fp32']} GFLOP/s")
        for prec, r in results.items():
            print(f"  {prec}: {r['ms_per_update']} ms/update, {r['achieved_gflops']} GFLOP/s "
                  f"({100 * r['fraction_of_gemm_peak']:.0f} % of the fp32 GEMM peak)")
    return out


if __name__ == "__main__":
    main()
