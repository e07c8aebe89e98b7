"""Time one offline TD7 update (cfb_lib.td7.TD7Agent.update) at the paper size and at a smaller size.

    python benchmarks/td7/td7_update.py --json [--hidden 256 --zs 256 --batch 256 --buffer 1000000 --steps N]
    python benchmarks/td7/td7_update.py --threads 1 --hidden 128 --zs 128 --no-small --buffer 416000 --baseline-rev HEAD

Random maze-shaped data (obs 4, act 2). Each repetition times `--steps` consecutive updates (an even
number, so updates with and without the actor step count equally: the mean over the repetition is the
average of the two kinds); the reported figure is the median over `--reps` repetitions after
`--warmup` untimed updates. Target copies every 250 updates are included at their natural rate.

`--baseline-rev REV` also loads `cfb_lib/td7.py` as committed at REV (`git show`, into a temporary module)
and times it interleaved with the working-tree version: same data, same thread count, the two alternating
repetition by repetition (order swapped every repetition), so both see the same machine load. It prints
both medians, their ratio, and the largest relative difference of the losses of the warmup updates (both
agents start from the same seed, so this is the numerical agreement of the two implementations).

`--compile` times the working tree with `td7.compile` on (compiled during the untimed warmup); `--profile`
adds one profiled repetition of it and prints how many matrix products an update runs and how long they take:
the floor that no change to the rest of the arithmetic can go below.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import td7  # noqa: E402
from cfb_lib.common import get_device  # noqa: E402


def fake_data(n: int, obs_dim: int = 4, act_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"observation": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "reward": rng.uniform(0, 1, n).astype(np.float32),
            "next_observation": rng.normal(size=(n, obs_dim)).astype(np.float32)}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def cpu_model() -> str:
    """`model name` of /proc/cpuinfo (else platform.processor())."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_revision(rev: str) -> ModuleType:
    """`cfb_lib/td7.py` as committed at `rev` (`cfb_lib/td7/__init__.py` after the package move), imported
    from a temporary file as module `td7_<rev>`."""
    for path in ("cfb_lib/td7.py", "cfb_lib/td7/__init__.py"):
        got = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, capture_output=True, text=True)
        if got.returncode == 0:
            break
    else:
        raise SystemExit(f"{rev}: holds neither cfb_lib/td7.py nor cfb_lib/td7/__init__.py")
    src = got.stdout
    name = "td7_" + "".join(c if c.isalnum() else "_" for c in rev)
    with tempfile.NamedTemporaryFile("w", suffix=".py", prefix=name + "_", delete=False) as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(name, f.name)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    Path(f.name).unlink()
    return mod


class Runner:
    """One implementation (a td7 module) with its own agent and buffer over the shared data."""

    def __init__(self, mod: ModuleType, data: dict, hidden: int, zs: int, batch: int, device: torch.device,
                 **extra):
        cfg = mod.TD7Config(batch_size=batch, zs_dim=zs, enc_hidden=hidden, critic_hidden=hidden,
                            actor_hidden=hidden, device=device.type, **extra)
        self.buffer = mod.LAPBuffer(data, device, alpha=0.4, min_priority=1.0)
        self.agent = mod.TD7Agent(cfg, self.buffer.obs_dim, self.buffer.act_dim, device=device)
        self.device = device

    def run(self, steps: int) -> list[torch.Tensor]:
        return [self.agent.update(self.buffer) for _ in range(steps)]

    def time(self, steps: int) -> tuple[float, float]:
        """(wall, CPU) ms per update over `steps` consecutive updates; the CPU time of this thread is the
        better measure on a shared machine (it leaves out the time other processes hold the core)."""
        sync(self.device)
        t0, c0 = time.perf_counter(), time.thread_time()
        self.run(steps)
        sync(self.device)
        return (time.perf_counter() - t0) / steps * 1e3, (time.thread_time() - c0) / steps * 1e3


def time_updates(hidden: int, zs: int, batch: int, data: dict, steps: int, reps: int, warmup: int,
                 device: torch.device, baseline: ModuleType | None = None, compile: bool = False,
                 profile: bool = False) -> dict:
    runners = {"new": Runner(td7, data, hidden, zs, batch, device, compile=compile)}
    if baseline is not None:
        runners["baseline"] = Runner(baseline, data, hidden, zs, batch, device)
    losses = {k: torch.stack(r.run(warmup)) for k, r in runners.items()}  # [warmup, 3]
    wall: dict[str, list[float]] = {k: [] for k in runners}
    cpu: dict[str, list[float]] = {k: [] for k in runners}
    for i in range(reps):
        for k in (list(runners) if i % 2 == 0 else list(runners)[::-1]):  # alternate the order
            w, c = runners[k].time(steps)
            wall[k].append(w)
            cpu[k].append(c)
    if profile:  # the share of the matrix products, which no change of the arithmetic's overhead can remove
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as torch_profile
        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            runners["new"].run(steps)
        ev = [e for e in prof.key_averages() if e.key in ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")]
        total = sum(e.self_cpu_time_total for e in prof.key_averages())
        products_ms = sum(e.self_cpu_time_total for e in ev) / steps / 1e3
    med = {k: statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    out = {"hidden": hidden, "zs_dim": zs, "batch": batch, "ms_per_update": round(med["new"], 3),
           "cpu_ms_per_update": round(med_cpu["new"], 3), "ms_per_update_reps": [round(x, 3) for x in wall["new"]],
           "hours_per_1M": round(med["new"] * 1e6 / 3.6e6, 2)}
    if profile:
        out.update({"profiled_products_ms_per_update": round(products_ms, 3),
                    "profiled_products_per_update": sum(e.count for e in ev) / steps,
                    "profiled_products_share": round(sum(e.self_cpu_time_total for e in ev) / total, 3)})
    if baseline is not None:
        ref = losses["baseline"][:, [0, 2]]  # critic, encoder (the actor loss starts as NaN)
        rel = ((losses["new"][:, [0, 2]] - ref).abs() / ref.abs().clamp(min=1e-12)).max()
        out.update({"baseline_ms_per_update": round(med["baseline"], 3),
                    "baseline_cpu_ms_per_update": round(med_cpu["baseline"], 3),
                    "baseline_ms_per_update_reps": [round(x, 3) for x in wall["baseline"]],
                    "speedup": round(med["baseline"] / med["new"], 3),
                    "cpu_speedup": round(med_cpu["baseline"] / med_cpu["new"], 3),
                    "warmup_loss_max_rel_diff": float(rel)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=256, help="hidden units of all networks (paper: 256)")
    ap.add_argument("--zs", type=int, default=256, help="SALE embedding size (paper: 256)")
    ap.add_argument("--small-hidden", type=int, default=128, help="hidden units of the smaller size")
    ap.add_argument("--small-zs", type=int, default=128, help="embedding size of the smaller size")
    ap.add_argument("--no-small", action="store_true", help="time only --hidden / --zs")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--buffer", type=int, default=1_000_000, help="rows of the offline buffer")
    ap.add_argument("--steps", type=int, default=50, help="updates per timed repetition (made even)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: leave as is)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--baseline-rev", default=None, metavar="REV",
                    help="also time cfb_lib/td7.py as committed at REV (e.g. HEAD), interleaved with this one")
    ap.add_argument("--compile", action="store_true", help="time the working tree with td7.compile on (the "
                    "compilation happens in the untimed warmup)")
    ap.add_argument("--profile", action="store_true", help="also profile one repetition of the working tree: "
                    "the time and share of its matrix products (torch.profiler self time)")
    ap.add_argument("--json", action="store_true", help="print one JSON object (else a short table)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = max(2, args.steps + args.steps % 2)
    device = get_device(args.device)
    baseline = load_revision(args.baseline_rev) if args.baseline_rev else None
    data = fake_data(args.buffer)
    sizes = [(args.hidden, args.zs)] + ([] if args.no_small else [(args.small_hidden, args.small_zs)])
    results = [time_updates(h, z, args.batch, data, steps, args.reps, args.warmup, device, baseline, args.compile,
                            args.profile)
               for h, z in sizes]
    out = {
        "benchmark": "td7_update",
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({cpu_model()})",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "buffer": args.buffer,
        "steps_per_rep": steps,
        "reps": args.reps,
        "warmup": args.warmup,
        "baseline_rev": args.baseline_rev,
        "compile": args.compile,
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['device']}, torch {out['torch']}, {out['threads']} threads, compile {args.compile}, buffer {args.buffer}, "
              f"{args.reps} reps of {steps} updates")
        for r in results:
            print(f"  H{r['hidden']} zs{r['zs_dim']} batch {r['batch']}: {r['ms_per_update']:.2f} ms/update "
                  f"(CPU {r['cpu_ms_per_update']:.2f} ms; {r['hours_per_1M']:.2f} h per 1M)")
            if args.profile:
                print(f"    profiled: {r['profiled_products_per_update']:.0f} matrix products per update, "
                      f"{r['profiled_products_ms_per_update']:.2f} ms ({100 * r['profiled_products_share']:.0f} % "
                      "of the profiled time)")
            if baseline is not None:
                print(f"    baseline {args.baseline_rev}: {r['baseline_ms_per_update']:.2f} ms/update (CPU "
                      f"{r['baseline_cpu_ms_per_update']:.2f} ms); speed-up {r['speedup']:.2f}x wall, "
                      f"{r['cpu_speedup']:.2f}x CPU; warmup losses agree to {r['warmup_loss_max_rel_diff']:.1e} "
                      "(max rel. diff)")


if __name__ == "__main__":
    main()
