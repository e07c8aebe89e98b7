"""Time one offline TD7 update (cfb_lib.td7.TD7Agent.update) at the paper size and at a smaller size.

    python benchmarks/td7_update.py --json [--hidden 256 --zs 256 --batch 256 --buffer 1000000 --steps N]

Random maze-shaped data (obs 4, act 2). Each repetition times `--steps` consecutive updates (an even
number, so updates with and without the actor step count equally: the mean over the repetition is the
average of the two kinds); the reported figure is the median over `--reps` repetitions after
`--warmup` untimed updates. Target copies every 250 updates are included at their natural rate.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cfb_lib.common import get_device  # noqa: E402
from cfb_lib.td7 import LAPBuffer, TD7Agent, TD7Config  # noqa: E402


def fake_data(n: int, obs_dim: int = 4, act_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"observation": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "reward": rng.uniform(0, 1, n).astype(np.float32),
            "next_observation": rng.normal(size=(n, obs_dim)).astype(np.float32)}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_updates(hidden: int, zs: int, batch: int, buffer: LAPBuffer, steps: int, reps: int,
                 warmup: int, device: torch.device) -> dict:
    cfg = TD7Config(batch_size=batch, zs_dim=zs, enc_hidden=hidden, critic_hidden=hidden,
                    actor_hidden=hidden, device=device.type)
    agent = TD7Agent(cfg, buffer.obs_dim, buffer.act_dim, device=device)
    for _ in range(warmup):
        agent.update(buffer)
    sync(device)
    per_rep = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(steps):
            agent.update(buffer)
        sync(device)
        per_rep.append((time.perf_counter() - t0) / steps * 1e3)
    ms = statistics.median(per_rep)
    return {"hidden": hidden, "zs_dim": zs, "batch": batch, "ms_per_update": round(ms, 3),
            "ms_per_update_reps": [round(x, 3) for x in per_rep], "hours_per_1M": round(ms * 1e6 / 3.6e6, 2)}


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
    ap.add_argument("--json", action="store_true", help="print one JSON object (else a short table)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = max(2, args.steps + args.steps % 2)
    device = get_device(args.device)
    buffer = LAPBuffer(fake_data(args.buffer), device, alpha=0.4, min_priority=1.0)
    sizes = [(args.hidden, args.zs)] + ([] if args.no_small else [(args.small_hidden, args.small_zs)])
    results = [time_updates(h, z, args.batch, buffer, steps, args.reps, args.warmup, device)
               for h, z in sizes]
    cpu = f"cpu ({platform.processor() or platform.machine()})"
    out = {
        "benchmark": "td7_update",
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "buffer": args.buffer,
        "steps_per_rep": steps,
        "reps": args.reps,
        "warmup": args.warmup,
        "results": results,
    }
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['device']}, torch {out['torch']}, {out['threads']} threads, buffer {args.buffer}")
        for r in results:
            print(f"  H{r['hidden']} zs{r['zs_dim']} batch {r['batch']}: {r['ms_per_update']:.2f} ms/update "
                  f"({r['hours_per_1M']:.2f} h per 1M)")


if __name__ == "__main__":
    main()
