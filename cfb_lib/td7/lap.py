"""TD7's LAP replay and value clipping (part of `cfb_lib.td7`, which re-exports every name here).

LAP (Fujimoto et al. 2020): the offline buffer sampled with P(i) ∝ p_i, p_i = max(max_k |δ_k,i|, min_priority)^α,
all p_i = 1 at load, and the LAP-Huber critic loss. Value clipping: the running [min, max] of all TD targets
seen becomes the target critic's clipping range at each target update. Also the validation of the arrays
TD7 trains on and their fingerprint. The two deviations from the reference that live here (blocked float64
sampling, amax on rows drawn twice) are described in `cfb_lib.td7`'s docstring.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from cfb_lib import common

_KEYS = ("observation", "action", "reward", "next_observation")


# ------------------------------------------------------------------------------------------------
# LAP loss and priority, value clipping (unit-tested on hand-computed values)
# ------------------------------------------------------------------------------------------------


def lap_huber(td: Tensor, min_priority: float = 1.0) -> Tensor:
    """LAP-Huber loss of |TD errors| td [B, heads]: 0.5x² if x < min_priority else min_priority·x,
    summed over the heads, mean over the batch."""
    return torch.where(td < min_priority, 0.5 * td.pow(2), min_priority * td).sum(1).mean()


def lap_priority(td: Tensor, alpha: float, min_priority: float) -> Tensor:
    """LAP priority of |TD errors| td [B, heads] -> [B]: max(max_k td_k, min_priority)^alpha."""
    return td.amax(1).clamp(min=min_priority).pow(alpha)


def clip_value(q: Tensor, lo: Tensor | float, hi: Tensor | float) -> Tensor:
    """Value clipping of the target critic: clamp q to [lo, hi] (tensors or floats)."""
    if isinstance(lo, Tensor):
        return torch.minimum(torch.maximum(q, lo), hi)
    return q.clamp(lo, hi)


class ValueClip:
    """Value clipping: the running [min, max] of all TD targets seen (tracked by `observe`) becomes the
    clipping range of the target critic at each target update (`on_target_update`), as in the reference
    (where the range starts at [0, 0] and the running values are never reset)."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.seen_min = torch.tensor(1e8, device=device)
        self.seen_max = torch.tensor(-1e8, device=device)
        self.lo = torch.tensor(0.0, device=device)
        self.hi = torch.tensor(0.0, device=device)

    def clip(self, q: Tensor) -> Tensor:
        """q clamped to the active range [lo, hi]."""
        return clip_value(q, self.lo, self.hi)

    def observe(self, y: Tensor) -> None:
        """Track the min / max of a batch of targets y (no host sync)."""
        lo, hi = torch.aminmax(y.detach())
        self.seen_min = torch.minimum(self.seen_min, lo)
        self.seen_max = torch.maximum(self.seen_max, hi)

    def on_target_update(self) -> None:
        """Make the tracked range the active clipping range."""
        self.lo = self.seen_min.clone()
        self.hi = self.seen_max.clone()

    def state_dict(self) -> dict[str, Tensor]:
        return {"seen_min": self.seen_min, "seen_max": self.seen_max, "lo": self.lo, "hi": self.hi}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        dev = self.lo.device
        for k in ("seen_min", "seen_max", "lo", "hi"):
            setattr(self, k, state[k].to(dev).clone())


# ------------------------------------------------------------------------------------------------
# LAP replay over the whole offline buffer
# ------------------------------------------------------------------------------------------------


class LAPBuffer:
    """The offline dataset on the device plus LAP priorities, sampled ∝ priority.

    Rows are stored as one [N, D] tensor [s | a | r | s' | not_done] so a batch is one gather.
    Priorities live in blocks of `block` = K rows (padded with zero mass); sampling picks a block by a float64
    cumsum + searchsorted over the N/K block sums, then a row inside it by a cumsum + searchsorted over
    its K priorities, which is exactly P(i) = p_i / Σp (up to rounding) at O(B·K + N/K) per batch.
    """

    def __init__(self, data: dict[str, np.ndarray], device: torch.device, alpha: float,
                 min_priority: float, block: int | None = None) -> None:
        obs, act, rew, nxt, nd = _check_data(data)
        self.n, self.obs_dim = obs.shape
        self.act_dim = act.shape[1]
        self.alpha, self.min_priority = alpha, min_priority
        self.device = device
        rows = np.concatenate([obs, act, rew[:, None], nxt, nd[:, None]], axis=1)
        self.rows = torch.as_tensor(rows, device=device)  # [N, 2·obs + act + 2]
        o, a = self.obs_dim, self.act_dim
        self._split = (o, a, 1, o, 1)
        # Blocks of K priorities. The cost per batch of B rows is ~ B·K + N/K, least at K ≈ sqrt(N/B);
        # default: that for B = 256, as a power of two.
        if block is None:
            block = 1 << max(0, math.ceil(math.log2(math.sqrt(self.n / 256))))
        if block < 1:
            raise ValueError(f"LAPBuffer block size must be >= 1, got {block}")
        self.block = int(block)
        self.n_blocks = -(-self.n // self.block)
        self.priority = torch.zeros(self.n_blocks * self.block, device=device)  # [n_blocks·K]
        self.reset_priorities()

    @property
    def blocks(self) -> Tensor:
        """Priorities as [n_blocks, K] (a view)."""
        return self.priority.view(self.n_blocks, self.block)

    def reset_priorities(self) -> None:
        """All priorities 1 (the reference's offline load) and max priority 1."""
        self.priority.zero_()
        self.priority[: self.n] = 1.0
        self.block_sum = self.blocks.sum(1, dtype=torch.float64)  # [n_blocks]
        self.max_priority = torch.tensor(1.0, device=self.device)

    def sample_indices(self, size: int, generator: torch.Generator) -> Tensor:
        """`size` row indices [size] drawn i.i.d. with P(i) ∝ priority_i."""
        csum = torch.cumsum(self.block_sum, 0)  # [n_blocks] float64
        u = torch.rand(size, generator=generator, device=self.device, dtype=torch.float64) * csum[-1]
        blk = torch.searchsorted(csum, u).clamp_(max=self.n_blocks - 1)  # [size]
        rest = u - (csum[blk] - self.block_sum[blk])  # mass left inside the chosen block
        inner = torch.cumsum(self.blocks[blk], 1, dtype=torch.float64)  # [size, K]
        j = torch.searchsorted(inner, rest.unsqueeze(1)).squeeze(1).clamp_(max=self.block - 1)
        return (blk * self.block + j).clamp_(max=self.n - 1)

    def sample(self, size: int, generator: torch.Generator) -> tuple[Tensor, ...]:
        """(idx [B], s [B,obs], a [B,act], r [B,1], s' [B,obs], not_done [B,1])."""
        idx = self.sample_indices(size, generator)
        return (idx, *self.rows[idx].split(self._split, dim=1))

    def update_priority(self, idx: Tensor, td: Tensor) -> None:
        """Set the priorities of rows idx [B] from their |TD errors| td [B, heads]."""
        p = lap_priority(td.detach(), self.alpha, self.min_priority)
        self.priority.scatter_reduce_(0, idx, p, reduce="amax", include_self=False)
        b = idx // self.block
        self.block_sum[b] = self.blocks[b].sum(1, dtype=torch.float64)
        self.max_priority = torch.maximum(self.max_priority, p.max())

    def reset_max_priority(self) -> None:
        """Max priority := current max over the buffer (reference: at every target update). Offline it
        is bookkeeping only: it would be the priority of newly added transitions."""
        self.max_priority = self.priority[: self.n].max()

    def state_dict(self) -> dict[str, Tensor]:
        return {"priority": self.priority[: self.n].clone(), "max_priority": self.max_priority}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        if state["priority"].shape[0] != self.n:
            raise ValueError(f"checkpoint holds {state['priority'].shape[0]} priorities, the data has "
                             f"{self.n} rows")
        self.priority[: self.n] = state["priority"].to(self.device)
        self.block_sum = self.blocks.sum(1, dtype=torch.float64)
        self.max_priority = state["max_priority"].to(self.device).clone()


def _check_data(data: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """Validated float32 arrays (s [N,o], a [N,a], r [N], s' [N,o], not_done [N])."""
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise ValueError(f"TD7 data lacks key(s) {missing} (needs {list(_KEYS)}, optional 'not_done')")
    unknown = sorted(set(data) - set(_KEYS) - {"not_done"})
    if unknown:
        raise ValueError(f"TD7 data has unknown key(s) {unknown}")
    obs, act, nxt = (np.asarray(data[k], dtype=np.float32) for k in ("observation", "action",
                                                                       "next_observation"))
    rew = np.asarray(data["reward"], dtype=np.float32).reshape(-1)
    n = obs.shape[0]
    nd = np.asarray(data.get("not_done", np.ones(n)), dtype=np.float32).reshape(-1)
    if obs.ndim != 2 or act.ndim != 2 or nxt.shape != obs.shape:
        raise ValueError(f"TD7 data: observation {obs.shape}, action {act.shape}, next_observation "
                         f"{nxt.shape}: expected [N, obs_dim], [N, act_dim], [N, obs_dim]")
    for k, arr in (("action", act), ("reward", rew), ("not_done", nd)):
        if arr.shape[0] != n:
            raise ValueError(f"TD7 data: {k} has {arr.shape[0]} rows, observation has {n}")
    if n == 0:
        raise ValueError("TD7 data is empty")
    for k, arr in (("observation", obs), ("action", act), ("reward", rew), ("next_observation", nxt),
                   ("not_done", nd)):
        if not np.isfinite(arr).all():
            raise ValueError(f"TD7 data: {k} holds NaN or inf")
    if np.abs(act).max() > 1.0 + 1e-6:
        raise ValueError(f"TD7 data: actions must lie in [-1, 1] (max |a| = {np.abs(act).max():.4g})")
    return obs, act, rew, nxt, nd


def data_fingerprint(data: dict[str, np.ndarray]) -> str:
    """Fingerprint of the arrays TD7 trains on (s, a, r, s', not_done as validated float32)."""
    names = ("observation", "action", "reward", "next_observation", "not_done")
    return common.data_fingerprint(dict(zip(names, _check_data(data))))
