"""The long RND runs of the train context (`cfb_lib.long_run`): their chunks and sub-samples against the first 1M.

    python benchmarks/data/train_runs.py                 # every metrics/train_run/<name>.json

Per run (k1: decisions of one physics step, the paper's; k2: of two) and per 1M-physics-step chunk: room
shares, doorway crossings per room pair and dense coverage, then the same for the uniform 1M sub-sample the
FB runs train on and for the run's first 1M transitions (what a plain collection keeps: the committed
`data/datasets/train.npz` is such a first 1M). Writes `results/train_run/chunks.csv`, `summary.md` and
`figures/train_runs.{png,pdf}` (room shares per chunk; occupancy of each sub-sample beside the committed data).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from cfb_lib import common, data, envs, long_run, plots  # noqa: E402

OUT = ROOT / "results/train_run"
ROOM_COLORS = {"top_left": "#2e86de", "top_right": "#e67e22", "bottom_left": "#27ae60", "bottom_right": "#8e44ad"}


def rows(name: str, m: dict) -> list[dict]:
    """One row per chunk, then the sub-sample and the first 1M (where recorded)."""
    out = []
    parts = [(f"chunk {i}", c) for i, c in enumerate(m["chunks"])] + [("sub-sample", m["sample"])]
    if "first" in m:
        parts.append(("first 1M", m["first"]))
    for label, c in parts:
        out.append({"run": name, "k": m["action_repeat"], "part": label,
                    "physics_steps": "-".join(f"{s / 1e6:g}M" for s in c["physics_steps"]) if "physics_steps" in c else "",
                    "transitions": c["transitions"], **{f"share_{r}": c["room_share"][r] for r in data.ROOMS},
                    **{f"cross_{p}": v for p, v in c["doorway_crossings"].items()}, "dense_coverage": c["dense_coverage"]})
    return out


def main() -> None:
    runs = {p.stem: common.read_json(p) for p in sorted((ROOT / long_run.METRICS_DIR).glob("*.json"))}
    if not runs:
        raise SystemExit(f"no {long_run.METRICS_DIR}/<name>.json: run `python -m cfb_lib.long_run <name>` first")
    df = pd.DataFrame([r for name, m in runs.items() for r in rows(name, m)])
    OUT.mkdir(parents=True, exist_ok=True)
    common.atomic_write_text(OUT / "chunks.csv", df.to_csv(index=False))
    short = {"top_left": "TL", "top_right": "TR", "bottom_left": "BL", "bottom_right": "BR"}
    table = df.rename(columns={f"share_{r}": short[r] for r in data.ROOMS} | {
        f"cross_{a}|{b}": f"{short[a]}-{short[b]}" for a, b in long_run.PAIRS})
    keep = ["run", "k", "part", "physics_steps", "transitions", *short.values(),
            *[f"{short[a]}-{short[b]}" for a, b in long_run.PAIRS], "dense_coverage"]
    lines = ["# Long RND runs of the train context: chunks, sub-sample and first 1M",
             "", "Room shares (next state), doorway crossings per room pair (both ways), dense coverage (2 cm "
             "cells with >= 5 visits). `benchmarks/data/train_runs.py`.", ""]
    for name, m in runs.items():
        secs = m["seconds"]
        cpu = {p.get("cpu") for p in m["pieces"]}
        lines += [f"## {name}: k = {m['action_repeat']}, {m['run_physics_steps']:,} physics steps, "
                  f"{m['run_transitions']:,} transitions, sub-sample {m['sample_size']:,} (seed {m['sample_seed']})",
                  "", f"{m['updates']:,} RND updates; {secs / 60:.1f} min in {len(m['pieces'])} piece(s) on "
                  f"{', '.join(sorted(c for c in cpu if c))}.", "",
                  table[table.run == name][keep].drop(columns=["run"]).to_markdown(index=False), ""]
    common.atomic_write_text(OUT / "summary.md", "\n".join(lines) + "\n")
    figure(runs)
    print("\n".join(lines))


def figure(runs: dict[str, dict]) -> None:
    """Room shares per chunk (top row, one panel per run) and the occupancy of each sub-sample and of the
    committed data (bottom row)."""
    samples = {n: ROOT / long_run.DATA_DIR / n / "train.npz" for n in runs}
    samples = {n: p for n, p in samples.items() if p.exists()}
    committed = ROOT / "data/datasets/train.npz"
    maps = {**{f"{n}: uniform 1M of the run": p for n, p in samples.items()},
            **({"committed: first 1M of a run": committed} if committed.exists() else {})}
    ncol = max(len(runs), len(maps))
    fig, grid = plt.subplots(2, ncol, figsize=(3.6 * ncol, 6.8), squeeze=False)
    axes, map_axes = grid[0], grid[1]
    for ax in [*axes[len(runs):], *map_axes[len(maps):]]:
        ax.set_visible(False)
    for ax, (name, m) in zip(axes, runs.items()):
        shares = np.array([[c["room_share"][r] for r in data.ROOMS] for c in m["chunks"]])  # [chunks, 4]
        lo = np.array([c["physics_steps"][0] for c in m["chunks"]]) / 1e6  # [chunks] M physics steps
        width = np.array([c["physics_steps"][1] - c["physics_steps"][0] for c in m["chunks"]]) / 1e6
        bottom = np.zeros(len(shares))
        for i, r in enumerate(data.ROOMS):
            ax.bar(lo, shares[:, i], width, bottom=bottom, align="edge", color=ROOM_COLORS[r], alpha=0.9,
                   label=r.replace("_", " "), edgecolor="white", linewidth=0.5)
            bottom += shares[:, i]
        ax.set(xlim=(0, lo[-1] + width[-1]), ylim=(0, 1), xlabel="physics steps of the run (M)",
               ylabel="room share of the chunk", title=f"{name} (k = {m['action_repeat']}): rooms per 1M-step chunk")
        if ax is axes[0]:
            ax.legend(loc="lower left", fontsize=7, framealpha=0.85)
    train = envs.get_context("train")
    for ax, (title, path) in zip(map_axes, maps.items()):
        ds = data.load_dataset(path)
        im = plots.heatmap(ax, data.occupancy(ds.next_observation[:, :2], 0.01), 0.01)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="log10(1 + visits), 1 cm cells")
        plots.draw_maze(ax, train, spawn=True, wall_alpha=0.9)
        share = data.room_share(ds)
        ax.set_title(f"{title}\nTL/TR/BL/BR {' / '.join(f'{share[r]:.2f}' for r in data.ROOMS)}", fontsize=8)
    fig.tight_layout()
    plots.savefig(fig, "train_runs", ROOT / "figures")
    plt.close(fig)


if __name__ == "__main__":
    main()
