"""The paper's kind of train data: a uniform sub-sample of one long RND run, collected resumably.

    python -m cfb_lib.long_run k1 --run-steps 10000000                    # data/study/train_run/k1/train.npz
    python -m cfb_lib.long_run k2 --run-steps 10000000 --action-repeat 2  # metrics/train_run/k2.json

ExORL's point-mass-maze RND buffer is one RND run of 10M steps, and the paper's 1M train transitions are
drawn from all of it uniformly without replacement with a fixed seed (the authors' loader). `run` streams
such a run through a `data.Collector` and keeps only the drawn rows: the indices are drawn up front over
the whole run (`np.random.default_rng(sample_seed).choice`, exactly `data.subsample` of the full run, a
test checks it), so memory is the replay ring plus the sample, whatever the run's length.

Per chunk of `chunk_steps` physics steps it records room shares, doorway crossings per room pair and
dense coverage, and writes a checkpoint (agent, optimisers, replay ring, open episodes, environment
states, every generator, the sample so far, the chunk statistics): a run stopped at any point resumes
from its last chunk and ends with the same bytes as an uninterrupted run on the same CPU type (test).
The checkpoint is removed once the sub-sample is written; a finished run (its `train.npz` and `run.json`,
which records its settings) is taken as it is by a later call with the same settings, so the data stage
uses a run made here (`python -m cfb_lib.long_run`) instead of collecting it again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cfb_lib import common, config, data as data_lib, envs

CHECKPOINT_FORMAT = "cfb_lib.long_run.checkpoint/1"
DATA_DIR, METRICS_DIR = Path("data/study/train_run"), Path("metrics/train_run")
RUN_FILE = "run.json"
"""a finished run's metrics with its settings (`run_key`), beside its sub-sample: a folder holding both is taken
as it is (`finished`), not collected again"""
PAIRS = [(a, b) for i, a in enumerate(data_lib.ROOMS) for b in data_lib.ROOMS[i + 1:]]
"""unordered room pairs whose doorway crossings are counted"""


class Stats:
    """Room visits, doorway crossings and cell visits of a stream of transitions, per chunk of run rows."""

    def __init__(self, n_chunks: int, cell: float):
        n = len(envs.grid_centers(cell)[0])
        self.cell = cell
        self.rooms = np.zeros((n_chunks, 4), np.int64)  # next state's room
        self.cross = np.zeros((n_chunks, 4, 4), np.int64)  # [from room, to room] of transitions that change room
        self.cells = np.zeros((n_chunks, n, n), np.int64)  # next state's grid cell

    def add(self, chunk: int, obs: np.ndarray, next_obs: np.ndarray) -> None:
        """Count transitions obs [n, 4] -> next_obs [n, 4] into `chunk`."""
        r0, r1 = data_lib.rooms_of(obs[:, :2]), data_lib.rooms_of(next_obs[:, :2])
        self.rooms[chunk] += np.bincount(r1, minlength=4)
        moved = r0 != r1
        np.add.at(self.cross[chunk], (r0[moved], r1[moved]), 1)
        self.cells[chunk] += data_lib.occupancy(next_obs[:, :2], self.cell)

    def summary(self, chunks: slice | list[int], context: envs.Context) -> dict:
        """Room shares, doorway crossings per room pair (both ways) and dense coverage of `chunks` together."""
        rooms, cross, cells = (a[chunks].sum(0) for a in (self.rooms, self.cross, self.cells))
        ix = {r: i for i, r in enumerate(data_lib.ROOMS)}
        return {"transitions": int(rooms.sum()),
                "room_share": {r: round(float(c) / max(int(rooms.sum()), 1), 4) for r, c in zip(data_lib.ROOMS, rooms)},
                "doorway_crossings": {f"{a}|{b}": int(cross[ix[a], ix[b]] + cross[ix[b], ix[a]]) for a, b in PAIRS},
                "dense_coverage": round(data_lib.dense_coverage_of(cells, context, self.cell), 4)}

    def state_dict(self) -> dict:
        return {k: torch.from_numpy(getattr(self, k)) for k in ("rooms", "cross", "cells")}

    def load_state_dict(self, state: dict) -> None:
        for k in ("rooms", "cross", "cells"):
            getattr(self, k)[...] = state[k].numpy()


def run_key(context: envs.Context, cfg: data_lib.DataConfig, action_repeat: int) -> dict:
    """The settings a long run's bytes depend on (its checkpoint is resumed only under the same ones)."""
    return {"context": context.key(), "run_steps": cfg.train_run_steps, "sample_size": cfg.train_steps,
            "sample_seed": cfg.train_sample_seed, "chunk_steps": cfg.chunk_steps, "action_repeat": action_repeat,
            "n_envs": cfg.n_envs, "seed": cfg.seed, "agent": cfg.agent, "rnd": dataclasses.asdict(cfg.rnd),
            "stagger": cfg.stagger, "starts": cfg.starts_of(context)}


def _json(x):
    return json.loads(json.dumps(x))  # tuples as lists: a key compares equal to its JSON copy


def finished(out_dir: str | os.PathLike, key: dict) -> tuple[data_lib.Dataset, dict] | None:
    """(sub-sample, metrics) of the finished run in `out_dir` when its `RUN_FILE` records the settings `key`,
    else None (no such run, or one of other settings)."""
    out_dir = Path(out_dir)
    if not ((out_dir / RUN_FILE).exists() and (out_dir / "train.npz").exists()):
        return None
    metrics = common.read_json(out_dir / RUN_FILE)
    if metrics.get("key") != _json(key):
        return None
    ds = data_lib.load_dataset(out_dir / "train.npz")
    ds.timing = {"seconds": metrics["seconds"], "pieces": metrics["pieces"], "code_version": metrics["code_version"],
                 "from_cache": True}  # when and where it was collected
    return ds, metrics


def find_finished(root: str | os.PathLike, key: dict) -> tuple[Path, data_lib.Dataset, dict] | None:
    """The first finished run of settings `key` among the folders of `root` (`DATA_DIR`: the named runs)."""
    for d in sorted(p for p in Path(root).glob("*") if p.is_dir()):
        if (got := finished(d, key)) is not None:
            return d, *got
    return None


def run(out_dir: str | os.PathLike, context: str | envs.Context, run_steps: int, sample_size: int,
        cfg: data_lib.DataConfig, action_repeat: int = 1, sample_seed: int = 42, chunk_steps: int = 1_000_000,
        progress: bool = True, stop_after_chunks: int | None = None) -> tuple[data_lib.Dataset, dict] | None:
    """RND run of `run_steps` physics steps in `context` (decisions of `action_repeat` steps, whole episodes,
    `cfg`'s collector settings), its uniform sub-sample of `sample_size` transitions and its chunk statistics.

    Resumes from out_dir/checkpoint.pt when its settings match (another run's checkpoint is an error naming
    the difference). `stop_after_chunks` stops after writing that many checkpoints in this call (returns None).
    A finished run of the same settings in out_dir (`finished`) is returned as it is.
    """
    out_dir = Path(out_dir)
    ctx = envs.get_context(context)
    k = envs.check_action_repeat(action_repeat)
    T = envs.decisions_per_episode(k)
    if run_steps % k or chunk_steps % k:
        raise ValueError(f"run_steps {run_steps} and chunk_steps {chunk_steps} must be multiples of the action "
                         f"repeat {k}")
    key = run_key(ctx, dataclasses.replace(cfg, train_run_steps=run_steps, train_steps=sample_size,
                                           train_sample_seed=sample_seed, chunk_steps=chunk_steps), k)
    if (done := finished(out_dir, key)) is not None:
        return done
    per_env = -(-(run_steps // k) // (cfg.n_envs * T))
    col = data_lib.Collector(ctx, per_env, cfg.n_envs, cfg.seed, cfg.agent, cfg.rnd, cfg.device, cfg.stagger,
                             cfg.starts_of(ctx), k)
    if sample_size > col.total:
        raise ValueError(f"cannot sub-sample {sample_size} transitions from a run of {col.total}")
    chunk_rows = chunk_steps // k
    n_chunks = -(-col.total // chunk_rows)
    keep = np.sort(np.random.default_rng(sample_seed).choice(col.total, size=sample_size, replace=False))
    sample = {key: np.zeros((sample_size, *shape), dtype) for key, (shape, dtype) in data_lib.SCHEMA.items()}
    stats, kept, pieces = Stats(n_chunks, cfg.coverage_cell), 0, []
    ckpt = out_dir / "checkpoint.pt"
    if ckpt.exists():
        state = common.load_checkpoint(ckpt)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt}: not a long-run checkpoint (format {state.get('format')!r})")
        if state["key"] != key:
            diff = sorted(n for n in key if state["key"].get(n) != key[n])
            raise ValueError(f"{ckpt} belongs to a run with other settings ({', '.join(diff)}); remove it or "
                             "choose another folder")
        col.load_state_dict(state["collector"])
        stats.load_state_dict(state["stats"])
        kept, pieces = int(state["kept"]), list(state["pieces"])
        for name in sample:
            sample[name][:kept] = state["sample"][name].numpy()
    piece = {"from": col.filled, **common.machine_info(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    t0, written = time.perf_counter(), 0

    def save() -> None:
        piece.update(to=col.filled, seconds=round(time.perf_counter() - t0, 1))
        common.save_checkpoint(ckpt, {"format": CHECKPOINT_FORMAT, "key": key, "collector": col.state_dict(),
                                      "stats": stats.state_dict(), "kept": kept, "pieces": pieces + [piece],
                                      "sample": {n: torch.from_numpy(a[:kept].copy()) for n, a in sample.items()}})

    bar = tqdm(total=col.total, initial=col.filled, desc=f"{ctx.name} run (k={k})", unit="tr",
               disable=not progress, mininterval=5, smoothing=0.05)
    while not col.finished:
        chunk_before = col.filled // chunk_rows
        for e, arrays in col.advance():
            lo = e * T  # run row of the episode's first transition
            rows = np.arange(lo, lo + T)
            for c in np.unique(rows // chunk_rows):
                sel = rows // chunk_rows == c
                stats.add(int(c), arrays["observation"][sel], arrays["next_observation"][sel])
            a, b = np.searchsorted(keep, [lo, lo + T])
            take = keep[a:b] - lo  # rows of this episode in the sub-sample
            for name, v in arrays.items():
                sample[name][a:b] = v[take]
            sample["episode"][a:b], sample["step"][a:b] = e, take
            kept = int(b)
            bar.update(T)
        if col.step % 1000 == 0:
            bar.set_postfix(updates=col.updates, kept=kept, refresh=False)
        if col.filled // chunk_rows > chunk_before and not col.finished:
            save()
            written += 1
            if stop_after_chunks is not None and written >= stop_after_chunks:
                bar.close()
                return None
    bar.close()
    piece.update(to=col.filled, seconds=round(time.perf_counter() - t0, 1))
    pieces.append(piece)
    meta = {**col.meta(cfg.agent, cfg.seed, cfg.stagger, cfg.starts_of(ctx), k, col.total),
            "subsample_of": col.total, "subsample_seed": sample_seed}
    ds = data_lib.Dataset(**sample, meta=meta)
    ds.timing = {"seconds": round(sum(p["seconds"] for p in pieces), 1), "pieces": pieces,
                 "code_version": data_lib.code_version(), **common.machine_info()}
    chunks = []
    for c in range(n_chunks):
        rows = (c * chunk_rows, min((c + 1) * chunk_rows, col.total))
        chunks.append({"physics_steps": [rows[0] * k, rows[1] * k], **stats.summary([c], ctx)})
    sample_stats = Stats(1, cfg.coverage_cell)
    sample_stats.add(0, ds.observation, ds.next_observation)
    metrics = {"context": ctx.name, "action_repeat": k, "run_physics_steps": col.total * k,
               "run_transitions": col.total, "requested_physics_steps": run_steps, "sample_size": sample_size,
               "sample_seed": sample_seed, "chunk_physics_steps": chunk_steps, "updates": col.updates,
               "sample": {**sample_stats.summary([0], ctx),
                          "coverage": round(data_lib.coverage(ds, ctx, cfg.coverage_cell), 4)},
               "chunks": chunks, "seconds": ds.timing["seconds"], "pieces": pieces,
               "code_version": ds.timing["code_version"], "key": _json(key)}
    if sample_size % chunk_rows == 0:  # the run's first sample_size transitions, what a plain collection keeps
        metrics["first"] = stats.summary(slice(0, sample_size // chunk_rows), ctx)
    return ds, metrics


def finish(ds: data_lib.Dataset, metrics: dict, out_dir: str | os.PathLike,
           metrics_path: str | os.PathLike | None) -> Path:
    """Write the sub-sample (out_dir/train.npz), its record (out_dir/`RUN_FILE`) and the metrics atomically,
    then drop the checkpoint."""
    out_dir = Path(out_dir)
    path = data_lib.save_dataset(out_dir / "train.npz", ds)
    common.write_json(out_dir / RUN_FILE, metrics)
    if metrics_path is not None:
        common.write_json(metrics_path, metrics)
    (out_dir / "checkpoint.pt").unlink(missing_ok=True)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("name", help="the run's name: data/study/train_run/<name>/, metrics/train_run/<name>.json")
    ap.add_argument("--run-steps", type=int, default=None,
                    help="physics steps of the run (default: data.train_run_steps, else 10,000,000)")
    ap.add_argument("--action-repeat", type=int, default=None, help="physics steps per decision (default: env.action_repeat)")
    ap.add_argument("--context", default="train")
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--stop-after-chunks", type=int, default=None, help="stop after this many checkpoints")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    params = config.load_params(args.params)
    common.setup_torch(config.from_dict(common.RuntimeConfig, params.get("runtime", {}), "runtime"))
    cfg = config.from_dict(data_lib.DataConfig, params.get("data", {}), "data")
    k = args.action_repeat or params.get("env", {}).get("action_repeat", 1)
    steps = args.run_steps or cfg.train_run_steps or 10_000_000
    out_dir = DATA_DIR / args.name
    got = run(out_dir, envs.get_context(args.context, params), steps, cfg.train_steps, cfg, k,
              cfg.train_sample_seed, cfg.chunk_steps, not args.no_progress, args.stop_after_chunks)
    if got is None:
        print(f"stopped at a checkpoint: {out_dir / 'checkpoint.pt'}")
        return 0
    path = finish(*got, out_dir, METRICS_DIR / f"{args.name}.json")
    m = got[1]
    print(f"{path}: {len(got[0]):,} of {m['run_transitions']:,} transitions ({m['run_physics_steps']:,} physics "
          f"steps, k = {k}), room shares {m['sample']['room_share']}, {m['seconds'] / 60:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
