"""Figures: the maze seen from above, occupancy heat maps, trajectories, and saving as PNG + PDF."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from cfb_lib import envs

WALL = "#4a4a5a"
OBSTACLE = "#c0392b"
SPAWN = "#2e86de"
TARGET = "#27ae60"

plt.rcParams.update({"figure.dpi": 110, "savefig.dpi": 200, "font.size": 9, "axes.titlesize": 10})


def context_title(name: str) -> str:
    return name.replace("_", "-").upper()


def draw_maze(ax: matplotlib.axes.Axes, context: envs.Context, task: str | None = None, spawn: bool = True,
              title: str | None = None, wall_alpha: float = 1.0) -> None:
    """Draw the arena, the cross, the context's obstacles (red), the spawn square and the task target."""
    h = envs.ARENA_HALF
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, lw=2.0, ec=WALL, zorder=3))
    for box, color in [(b, WALL) for b in envs.CROSS] + [(b, OBSTACLE) for b in context.obstacles]:
        (cx, cy), (hx, hy) = box.center, box.half_size
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, fc=color, ec="none", alpha=wall_alpha, zorder=3))
    if spawn:
        lo, hi = context.spawn_box
        ax.add_patch(Rectangle(lo, *(hi - lo), fc=SPAWN, alpha=0.12, ec=SPAWN, lw=0.8, ls="--", zorder=2))
        ax.plot(*((lo + hi) / 2), "o", color=SPAWN, ms=6, zorder=4)
    if task is not None:
        draw_target(ax, task)
    ax.set_xlim(-h - 0.01, h + 0.01)
    ax.set_ylim(-h - 0.01, h + 0.01)
    ax.set_aspect("equal")
    ax.set_xticks([-0.3, 0, 0.3])
    ax.set_yticks([-0.3, 0, 0.3])
    ax.tick_params(labelsize=7)
    if title:
        ax.set_title(title)


def draw_target(ax: matplotlib.axes.Axes, task: str, alpha: float = 1.0) -> None:
    """Mark `task`'s target (star) and its 1.5 cm reward ball."""
    tx, ty = envs.TARGETS[task]
    ax.plot(tx, ty, marker="*", color=TARGET, ms=14, mec="k", mew=0.6, alpha=alpha, zorder=5)
    ax.add_patch(plt.Circle((tx, ty), envs.SPARSE_BOUND, fc="none", ec=TARGET, lw=0.8, zorder=5))


def heatmap(ax: matplotlib.axes.Axes, counts: np.ndarray, cell: float, log: bool = True, cmap: str = "viridis"):
    """Show a [ny, nx] count grid over the joint range with a log colour scale."""
    r = envs.JOINT_RANGE
    data = np.log10(1 + counts) if log else counts
    data = np.ma.masked_where(counts == 0, data)
    return ax.imshow(data, origin="lower", extent=(-r, r, -r, r), cmap=cmap, interpolation="nearest", zorder=1)


def trajectories(ax: matplotlib.axes.Axes, xy: np.ndarray, color: str, label: str | None = None,
                 alpha: float = 0.7) -> None:
    """Plot trajectories xy [episodes, T, 2] with their end points."""
    for i, path in enumerate(xy):
        ax.plot(path[:, 0], path[:, 1], color=color, lw=1.0, alpha=alpha, label=label if i == 0 else None, zorder=4)
        ax.plot(*path[-1], "x", color=color, ms=5, zorder=6)


def savefig(fig: matplotlib.figure.Figure, name: str, folder: str | os.PathLike = "figures") -> list[Path]:
    """Save `fig` as folder/name.png and folder/name.pdf (atomically: temp file, then rename)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        path = folder / f"{name}.{ext}"
        tmp = folder / f".{name}.tmp.{ext}"
        fig.savefig(tmp, bbox_inches="tight", metadata={"CreationDate": None} if ext == "pdf" else {"Software": None})
        os.replace(tmp, path)
        paths.append(path)
    return paths


def field(ax: matplotlib.axes.Axes, grid: np.ndarray, cell: float, vmin: float, vmax: float, cmap: str = "RdBu"):
    """Show a [ny, nx] field (NaN = no data) over the joint range with a diverging colour map."""
    r = envs.JOINT_RANGE
    return ax.imshow(np.ma.masked_invalid(grid), origin="lower", extent=(-r, r, -r, r), cmap=cmap, vmin=vmin,
                     vmax=vmax, interpolation="nearest", zorder=1)
