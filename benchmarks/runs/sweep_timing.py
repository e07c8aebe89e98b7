"""Wall time of two FB seeds through the Ray sweep (side by side, one thread each) and serial `dvc repro`.

    python benchmarks/runs/sweep_timing.py [--fb-steps 2000] [--width 128]

In a temporary copy of the repository (smoke-size data, FB between smoke and default size, seeds [0, 1]):
the data stage runs once, then the same start is copied three times and `fb@0 fb@1` are brought up to
date back to back by (a) `dvc repro` with `runtime.threads: 1`, (b) `dvc repro` with `runtime.threads: 0`
(torch's default, all cores) and (c) `python -m cfb_lib.sweep` with `runtime.threads: 1`. Prints one JSON
record with the three wall times, and whether (a) and (c) wrote byte-identical models.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

from cfb_lib import common

ROOT = Path(__file__).resolve().parents[2]


def set_threads(repo: Path, threads: int) -> None:
    p = repo / "params.yaml"
    params = yaml.safe_load(p.read_text())
    params["runtime"]["threads"] = threads
    p.write_text(yaml.safe_dump(params, sort_keys=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--fb-steps", type=int, default=2000)
    ap.add_argument("--width", type=int, default=128)
    a = ap.parse_args()
    env = {**os.environ, "DVC_NO_ANALYTICS": "1", "MUJOCO_GL": "disable"}
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        base.mkdir()
        common.copy_worktree(ROOT, base, Path(sys.executable).parent.parent)
        subprocess.run([".venv/bin/python", "-m", "cfb_lib.config", "smoke"], cwd=base, check=True, env=env)
        p = base / "params.yaml"
        params = yaml.safe_load(p.read_text())
        w = a.width
        params["seeds"] = [0, 1]
        params["fb"].update(num_steps=a.fb_steps, batch_size=w, eval_every=a.fb_steps, checkpoint_every=a.fb_steps,
                            log_every=100, inference_labels=2000)
        params["fb"]["arch"].update(z_dim=50, preprocessor_hidden_dim=w, preprocessor_output_dim=w, f_hidden_dim=w,
                                    b_hidden_dim=w, actor_hidden_dim=w)
        p.write_text(yaml.safe_dump(params, sort_keys=False))
        subprocess.run([".venv/bin/dvc", "repro", "-q", "data"], cwd=base, check=True, env=env)
        runs = {"serial_1_thread": (1, [".venv/bin/dvc", "repro", "-q", "fb@0", "fb@1"]),
                "serial_default_threads": (0, [".venv/bin/dvc", "repro", "-q", "fb@0", "fb@1"]),
                "sweep_1_thread": (1, [".venv/bin/python", "-m", "cfb_lib.sweep", "fb@0", "fb@1"])}
        res: dict = {"fb_steps": a.fb_steps, "width": w, "batch": w, "cpu_count": os.cpu_count()}
        for name, (threads, cmd) in runs.items():
            repo = Path(tmp) / name
            shutil.copytree(base, repo, symlinks=True)
            set_threads(repo, threads)
            subprocess.run([".venv/bin/dvc", "repro", "-q", "check"], cwd=repo, check=True, env=env)
            t0 = time.perf_counter()
            subprocess.run(cmd, cwd=repo, check=True, env={**env, "PYTHONPATH": str(repo)}, capture_output=True)
            res[f"{name}_seconds"] = round(time.perf_counter() - t0, 1)
        same = all((Path(tmp) / "serial_1_thread" / f"data/models/fb/seed{s}.pt").read_bytes()
                   == (Path(tmp) / "sweep_1_thread" / f"data/models/fb/seed{s}.pt").read_bytes() for s in (0, 1))
        res["sweep_equals_serial_1_thread"] = same
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
