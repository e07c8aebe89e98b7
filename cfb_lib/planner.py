"""Scripted reference controllers: a shortest-path planner that knows the walls, and a straight-line one.

The planner computes, on an occupancy grid of the free space (walls inflated by the ball radius plus a
safety margin), the shortest 8-connected path from every cell to the target, and steers towards a
waypoint a few cells further along it. It is a practical upper reference (not optimal control) used to
calibrate rewards and contexts. The straight-line controller ignores obstacles: where it loses most of
the planner's return, the context really changes what a policy must do.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from cfb_lib import envs

Policy = Callable[[np.ndarray], np.ndarray]


def _steer(target_xy: np.ndarray, pos: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(gain * (target_xy - pos), -1.0, 1.0)


def straight_line(task: str, gain: float = 30.0) -> Policy:
    """Policy obs [n, 4] -> action [n, 2] heading straight for the target, blind to walls."""
    target = np.asarray(envs.TARGETS[envs.check_task(task)])

    def policy(obs: np.ndarray) -> np.ndarray:
        return _steer(target, np.asarray(obs)[:, :2], gain)

    return policy


def waypoint_field(context: envs.Context, task: str, cell: float = 0.01, inflate: float = 0.018,
                   lookahead: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(waypoints [ny, nx, 2], path length [ny, nx] in metres) towards `task`'s target in `context`."""
    xs, ys = envs.grid_centers(cell)
    X, Y = np.meshgrid(xs, ys)
    pts = np.stack([X, Y], -1)  # [ny, nx, 2]
    free = context.free_mask(pts.reshape(-1, 2), inflate).reshape(X.shape)
    ny, nx = free.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    rows, cols, w = [], [], []
    for dy, dx in [(0, 1), (1, 0), (1, 1), (1, -1)]:
        y0, y1, x0, x1 = max(0, -dy), ny - max(0, dy), max(0, -dx), nx - max(0, dx)
        a, b = idx[y0:y1, x0:x1], idx[y0 + dy:y1 + dy, x0 + dx:x1 + dx]  # neighbour pairs
        fa, fb = free.ravel()[a.ravel()], free.ravel()[b.ravel()]
        keep = fa & fb
        if dx and dy:  # no diagonal corner cutting
            keep &= free.ravel()[(a + dx).ravel()] & free.ravel()[(a + dy * nx).ravel()]
        rows.append(a.ravel()[keep]); cols.append(b.ravel()[keep])
        w.append(np.full(keep.sum(), cell * np.hypot(dx, dy)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    graph = coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(ny * nx, ny * nx)).tocsr()
    target = np.asarray(envs.TARGETS[envs.check_task(task)])
    t_iy, t_ix = envs.cells_of(target[None], cell)
    dist, pred = dijkstra(graph, directed=False, indices=int(idx[t_iy[0], t_ix[0]]), return_predecessors=True)
    # Walk `lookahead` steps towards the target along the predecessor tree (pred points to the target side).
    nxt = np.arange(ny * nx)
    for _ in range(lookahead):
        step = pred[nxt]
        nxt = np.where(step >= 0, step, nxt)
    way = pts.reshape(-1, 2)[nxt].reshape(ny, nx, 2)
    near_goal = (dist <= lookahead * cell * 1.5).reshape(ny, nx)
    way[near_goal] = target
    unreachable = ~np.isfinite(dist).reshape(ny, nx)
    way[unreachable] = target
    return way, dist.reshape(ny, nx)


def shortest_path(context: str | envs.Context, task: str, gain: float = 30.0, cell: float = 0.01,
                  inflate: float = 0.018, lookahead: int = 4) -> Policy:
    """Policy obs [n, 4] -> action [n, 2] following the shortest free path to the target."""
    ctx = envs.get_context(context)
    way, _ = waypoint_field(ctx, task, cell, inflate, lookahead)

    def policy(obs: np.ndarray) -> np.ndarray:
        pos = np.asarray(obs, dtype=np.float64)[:, :2]
        iy, ix = envs.cells_of(pos, cell)
        return _steer(way[iy, ix], pos, gain)

    return policy
