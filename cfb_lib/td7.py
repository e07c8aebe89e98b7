"""Offline TD7 (Fujimoto et al. 2023): the oracle baseline, trained directly on each test-context dataset.

TD7 = TD3 + SALE state / state-action embeddings + LAP prioritised replay + value clipping, and, offline,
a TD3+BC behaviour-cloning term in the actor loss. The networks, losses and update order follow the
public reference implementation (sfujim/TD7, commit c1c280d, as used by the paper, Appendix B.3 and
Table 4); the defaults of `TD7Config` are its hyper-parameters. One update (`TD7Agent.update`) is:

1. Sample a batch with LAP: P(i) ∝ p_i, p_i = max(max_k |δ_k,i|, min_priority)^α, all p_i = 1 at load.
2. Encoder: MSE(g(f(s), a), f(s').detach()) with the live encoder (f, g).
3. Critic: y = r + not_done·γ·clip(min_k Q̄_k(s', a'), min_target, max_target) with
   a' = clamp(π̄(s') + clip(N(0, σ²), ±c), ±1); the targets use the fixed-TARGET encoder, the online
   critic the FIXED encoder; LAP-Huber loss. Then p of the sampled rows is set from |δ|.
4. Actor, every `policy_freq` updates: -mean(Q) + λ·mean|Q|.detach()·MSE(π(s), a_data) (TD3+BC).
5. Every `target_update_every` updates: hard copies actor -> target, critic -> target,
   fixed encoder -> fixed-target encoder, live encoder -> fixed encoder; the running [min, max] of all
   targets seen becomes the value-clipping range; the max priority is reset to the buffer max.

Deviations from the reference (all recorded in the report of the artifact):

- Sampling draws from a two-level (blocked) cumsum + searchsorted in float64 instead of one float32
  cumsum over the whole buffer. The distribution is the same (∝ p, up to rounding), but a float32
  cumsum over the 5-10 M rows of the maze datasets quantises the per-row mass (spacing ≈ 0.5-1 at
  1e7 while p ∈ [1, ~3]), and the blocked version costs O(B·K + N/K) per update instead of O(N).
- When one row is sampled twice in a batch, its new priority is the larger of the two |δ|-priorities
  (`scatter_reduce` amax) instead of whichever write lands last, so CUDA runs stay deterministic.
- Only the running min / max of the targets is kept as tensors (no `float()` sync per update);
  the values are the reference's: the range is the min / max of ALL targets seen so far, never reset,
  and it becomes active at the next target update (until the first one it is [0, 0]).

Speed (the same numbers up to float rounding; `benchmarks/td7_update.py --baseline-rev` times the change):
fused Adam, stepped through `adam_step` on gradients from torch.autograd.grad, with one call for the
encoder and the critic (nothing between the encoder's gradient and the critic's step reads the live
encoder); AvgL1Norm with a hand-written backward; layers on concatenated inputs as sums of per-input
products (`_linear_cat`: no input gradient for the frozen z_s, z_sa); ELU in place, and without gradients
as max(x, exp(min(x, 0)) - 1) instead of the costlier expm1. With `compile: true`, the encoder, target and
critic computations form one compiled graph and the actor loss another (torch.compile fuses the element-wise
work; the matrix products stay MKL's): 1.2x over eager on one CPU thread, after about a minute of compiling
per process, with float-rounding differences only (tests/test_td7.py).

Randomness (initialisation, batches, target-policy noise) comes from the seed and a checkpointed
torch.Generator, so an interrupted and resumed `train` ends with exactly the parameters of an
uninterrupted run on the same device.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.optim.adam import adam as adam_fn
from tqdm.auto import tqdm

from cfb_lib import common
from cfb_lib.common import (EXTENDABLE_KEYS, atomic_write_text, check_not_longer, get_device, load_checkpoint,
                            save_checkpoint)
from cfb_lib.config import from_dict, to_dict

_FORMAT = "cfb_lib.td7/1"
_AGENT_FORMAT = "cfb_lib.td7.agent/3"
_AGENT_FORMATS = {"cfb_lib.td7.agent/1": None, "cfb_lib.td7.agent/2": ("fixed_encoder", "actor", "critic"),
                  _AGENT_FORMAT: ("fixed_encoder", "actor", "critic")}
"""agent-file format -> the networks it holds (None: all of `_NETS`). Version 2 keeps only what `act` and
`q_values` read, 1.1 of 2.5 MB at the default size; the other networks are set from those on loading.
Version 3 stores those weights in float16 (0.54 MB; loaded back into float32 networks): the artifact store
carries 18 oracles, and the rounding's effect on the returns is measured (benchmarks/td7_half_precision.py,
docs/deviations.md)."""
_KEYS = ("observation", "action", "reward", "next_observation")
LOSS_NAMES = ("critic_loss", "actor_loss", "encoder_loss")
"""Loss columns of `curve.csv`, in order."""


# ------------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------------


@dataclass
class TD7Config:
    """Offline TD7 hyper-parameters; the defaults are the paper's Table 4 = sfujim/TD7 (the `paper` profile).

    Smaller profiles only change network sizes, batch and step counts. The checkpoint-policy options of
    online TD7 (max_eps_when_checkpointing 20, steps_before_checkpointing 750k, reset_weight 0.9, the
    Table 4 "checkpoint criteria" rows) and its exploration noise 0.1 / 25k seed steps are not fields:
    the reference switches the checkpoint policy off in offline mode (`--offline`), and no environment
    steps are taken offline. Evaluation uses the deterministic current actor.
    """

    # Generic
    batch_size: int = 256
    """Transitions per update (Table 4: 256)."""
    discount: float = 0.99
    """Discount γ (Table 4: 0.99)."""
    target_update_every: int = 250
    """Hard-copy targets and fixed encoders, reset max priority, refresh value clipping every N updates."""

    # TD3
    target_policy_noise: float = 0.2
    """Std σ of the Gaussian target-policy smoothing noise (Table 4: 0.2)."""
    noise_clip: float = 0.5
    """The target-policy noise is clipped to ±noise_clip (Table 4: 0.5)."""
    policy_freq: int = 2
    """Actor update every this many critic updates (Table 4: 2)."""

    # LAP
    alpha: float = 0.4
    """Priority exponent α: p = max(|δ|, min_priority)^α (Table 4 "probability smoothing": 0.4)."""
    min_priority: float = 1.0
    """Priority floor and LAP-Huber threshold (Table 4: 1)."""

    # TD3+BC
    bc_lambda: float = 0.1
    """Behaviour-cloning weight λ of the offline actor loss (Table 4: 0.1)."""

    # Encoder
    zs_dim: int = 256
    """Size of the SALE embeddings z_s and z_sa (Table 4 "latent dimension z": 256)."""
    enc_hidden: int = 256
    """Hidden units of the encoder MLPs f and g, ELU (Table 4: 256)."""

    # Critic / actor
    critic_hidden: int = 256
    """Hidden units of each critic head, ELU (Table 4: 256)."""
    actor_hidden: int = 256
    """Hidden units of the actor, ReLU (Table 4: 256)."""
    lr: float = 3e-4
    """Adam learning rate of encoder, critic and actor (Table 4: 3e-4)."""

    # Run
    num_steps: int = 1_000_000
    """Gradient updates in total (paper A.3: 1M on each test-context dataset)."""
    log_every: int = 1000
    """Append a learning-curve row and refresh the progress bar every this many updates."""
    eval_every: int = 5000
    """Call `eval_fn` every this many updates (reference offline protocol: 5000)."""
    checkpoint_every: int = 50_000
    """Write `checkpoint.pt` every this many updates (and at the end / at `stop_after`)."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:<i>'."""
    compile: bool = False
    """torch.compile the update's loss and target computations (same algorithm, float-rounding differences)."""
    seed: int = 0
    """Seed of the network initialisation and of the torch.Generator behind batches and noise."""

    def __post_init__(self) -> None:
        positive_int = ("batch_size", "target_update_every", "policy_freq", "zs_dim", "enc_hidden",
                        "critic_hidden", "actor_hidden", "num_steps", "log_every", "eval_every",
                        "checkpoint_every")
        for name in positive_int:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not 0.0 <= self.discount < 1.0:
            raise ValueError(f"discount must lie in [0, 1), got {self.discount!r}")
        for name in ("target_policy_noise", "noise_clip", "alpha", "bc_lambda"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        for name in ("min_priority", "lr"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")
        if not (self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:")):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:<i>', got {self.device!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")


# ------------------------------------------------------------------------------------------------
# Small pure functions (unit-tested on hand-computed values)
# ------------------------------------------------------------------------------------------------


def avg_l1_norm(x: Tensor, eps: float = 1e-8) -> Tensor:
    """AvgL1Norm: x / max(mean |x| over the last dim, eps); with gradients through `_AvgL1Norm`."""
    if torch.compiler.is_compiling():  # the compiler fuses the composite and derives its backward
        return x / x.abs().mean(-1, keepdim=True).clamp(min=eps)
    if torch.is_grad_enabled() and x.requires_grad:
        return _AvgL1Norm.apply(x, eps)
    return x / x.abs().mean(-1, keepdim=True).clamp_(min=eps)


class _AvgL1Norm(torch.autograd.Function):
    """y = x / m, m = max(mean|x|, eps) over the last dim, with the backward in 5 passes over x instead of
    autograd's ~9 for the composite (div, mul, neg, sgn, ...; ~0.2 ms at [256, 128] in an update):
    dL/dx = (g - sign(x)·mean(g·y)) / m, the second term dropped where the clamp is active."""

    @staticmethod
    def forward(ctx, x: Tensor, eps: float) -> Tensor:
        m = x.abs().mean(-1, keepdim=True)  # [..., 1]
        active = m >= eps  # where the clamp passes the gradient (as torch's clamp backward)
        m = m.clamp_(min=eps)
        y = x / m
        ctx.save_for_backward(y, m, active)
        return y

    @staticmethod
    def backward(ctx, g: Tensor) -> tuple[Tensor, None]:
        y, m, active = ctx.saved_tensors
        c = (g * y).mean(-1, keepdim=True).mul_(active)  # [..., 1]
        return torch.addcmul(g, y.sign(), c, value=-1.0).div_(m), None


AvgL1Norm = avg_l1_norm  # the reference's name


def _elu(x: Tensor) -> Tensor:
    """ELU of a fresh layer output, in place. With gradients: `F.elu_` (its backward uses the output).
    Without (targets, fixed encoders): max(x, exp(min(x, 0)) - 1), which is ELU (expm1(x) >= x) in four
    cheap passes: the vectorised expm1 costs ~2x as much. It differs from expm1 by float rounding only
    (exp(x) - 1 is exact for x in [-ln 2, 0]; |error| <= 6e-8 overall)."""
    if torch.compiler.is_compiling():
        return F.elu(x)
    if torch.is_grad_enabled():
        return F.elu(x, inplace=True)
    e = torch.clamp(x, max=0.0).exp_().sub_(1.0)
    return torch.maximum(x, e, out=x)


def _linear_cat(layer: nn.Linear, xs: list[Tensor]) -> Tensor:
    """layer(torch.cat(xs, 1)) as a sum of one product per input, x_i·W_iᵀ (W split by columns): no
    concatenated copy, and the backward pass computes input gradients only for the inputs that need them
    (a single product computes the gradient of the whole concatenation, e.g. 2/3 of it wasted in the
    critic's first layer, whose z_sa and z_s come from the frozen encoder)."""
    ws = layer.weight.split([x.shape[1] for x in xs], 1)
    out = F.linear(xs[-1], ws[-1], layer.bias)  # [B, out]
    compiling = torch.compiler.is_compiling()
    for x, w in zip(xs[:-1], ws[:-1]):
        # in place in eager mode: the product's backward does not need its output
        out = torch.addmm(out, x, w.t()) if compiling else out.addmm_(x, w.t())
    return out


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


def td3_bc_actor_loss(q: Tensor, pi: Tensor, a_data: Tensor, bc_lambda: float) -> Tensor:
    """TD3+BC actor loss: -mean(Q) + λ·mean|Q|.detach()·MSE(π(s), a_data).

    q [B, heads] are the critic heads at (s, π(s)) (the mean runs over both heads, as in the
    reference); pi, a_data [B, act_dim]."""
    loss = -q.mean()
    if bc_lambda:
        loss = loss + bc_lambda * q.abs().mean().detach() * F.mse_loss(pi, a_data)
    return loss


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


# ------------------------------------------------------------------------------------------------
# Networks
# ------------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """SALE encoders: f(s) -> z_s (AvgL1Norm on the output) and g(z_s, a) -> z_sa (no norm), ELU."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int) -> None:
        super().__init__()
        self.zs1, self.zs2, self.zs3 = (nn.Linear(obs_dim, hidden), nn.Linear(hidden, hidden),
                                        nn.Linear(hidden, zs_dim))
        self.zsa1, self.zsa2, self.zsa3 = (nn.Linear(zs_dim + act_dim, hidden), nn.Linear(hidden, hidden),
                                           nn.Linear(hidden, zs_dim))

    def zs(self, s: Tensor) -> Tensor:
        """[B, obs] -> z_s [B, zs_dim]."""
        return avg_l1_norm(self.zs3(_elu(self.zs2(_elu(self.zs1(s))))))

    def zsa(self, zs: Tensor, a: Tensor) -> Tensor:
        """z_s [B, zs_dim], a [B, act] -> z_sa [B, zs_dim]."""
        return self.zsa3(_elu(self.zsa2(_elu(_linear_cat(self.zsa1, [zs, a])))))


class _CriticHead(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int) -> None:
        super().__init__()
        self.embed = nn.Linear(obs_dim + act_dim, hidden)
        self.l1, self.l2, self.l3 = (nn.Linear(2 * zs_dim + hidden, hidden), nn.Linear(hidden, hidden),
                                     nn.Linear(hidden, 1))

    def forward(self, sa: Tensor, zsa: Tensor, zs: Tensor) -> Tensor:
        """sa [B, obs + act], z_sa, z_s [B, zs_dim] -> [B, 1]."""
        h = _linear_cat(self.l1, [avg_l1_norm(self.embed(sa)), zsa, zs])  # [B, hidden]
        return self.l3(_elu(self.l2(_elu(h))))


class Critic(nn.Module):
    """Twin Q heads; each: Linear(s, a) -> AvgL1Norm, concat [emb, z_sa, z_s], 2 ELU layers -> 1."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int) -> None:
        super().__init__()
        self.q1 = _CriticHead(obs_dim, act_dim, zs_dim, hidden)
        self.q2 = _CriticHead(obs_dim, act_dim, zs_dim, hidden)

    def forward(self, s: Tensor, a: Tensor, zsa: Tensor, zs: Tensor) -> Tensor:
        """-> Q [B, 2]."""
        sa = torch.cat([s, a], 1)  # [B, obs + act]
        return torch.cat([self.q1(sa, zsa, zs), self.q2(sa, zsa, zs)], 1)


class Actor(nn.Module):
    """Linear(s) -> AvgL1Norm, concat z_s, 2 ReLU layers, tanh."""

    def __init__(self, obs_dim: int, act_dim: int, zs_dim: int, hidden: int) -> None:
        super().__init__()
        self.l0 = nn.Linear(obs_dim, hidden)
        self.l1, self.l2, self.l3 = (nn.Linear(zs_dim + hidden, hidden), nn.Linear(hidden, hidden),
                                     nn.Linear(hidden, act_dim))

    def forward(self, s: Tensor, zs: Tensor) -> Tensor:
        """s [B, obs], z_s [B, zs_dim] -> a [B, act] in [-1, 1]."""
        h = _linear_cat(self.l1, [avg_l1_norm(self.l0(s)), zs])  # [B, hidden]
        return torch.tanh(self.l3(F.relu(self.l2(F.relu(h)))))


# ------------------------------------------------------------------------------------------------
# Agent
# ------------------------------------------------------------------------------------------------


def adam_step(optims: list[torch.optim.Adam], grads: list[Tensor]) -> None:
    """`opt.step()` for each of `optims` (fused Adam, one param group each, equal hyper-parameters) with the
    gradients `grads` of their parameters in order, as ONE call of torch.optim.adam.adam (the function behind
    Adam.step): the same update and optimiser state, without step()'s per-call Python (~0.15 ms each)."""
    params, exp_avgs, exp_avg_sqs, steps = [], [], [], []
    for opt in optims:
        (group,) = opt.param_groups
        for p in group["params"]:
            st = opt.state[p]
            if not st:  # Adam's lazy initialisation (fused: a float32 step on the parameter's device)
                st.update(step=torch.zeros((), dtype=torch.float32, device=p.device),
                          exp_avg=torch.zeros_like(p), exp_avg_sq=torch.zeros_like(p))
            params.append(p)
            exp_avgs.append(st["exp_avg"])
            exp_avg_sqs.append(st["exp_avg_sq"])
            steps.append(st["step"])
    group = optims[0].param_groups[0]
    hyper = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize")
    if any(o.param_groups[0][k] != group[k] for o in optims for k in hyper) or group["amsgrad"]:
        raise ValueError("adam_step: the optimisers must share their hyper-parameters (no amsgrad)")
    (b1, b2), wd = group["betas"], group["weight_decay"]
    adam_fn(params, grads, exp_avgs, exp_avg_sqs, [], steps, fused=True, amsgrad=False, beta1=b1,
            beta2=b2, lr=group["lr"], weight_decay=wd, eps=group["eps"], maximize=group["maximize"])


def _fused_layout(opt: torch.optim.Adam) -> None:
    """After `load_state_dict` of a checkpoint written by the earlier, non-fused Adam: mark the group fused
    (loading restores the saved flags) and keep each `step` where fused Adam does (float32 on the
    parameter's device; the earlier layout kept it on the CPU). A no-op on checkpoints of this version."""
    for group in opt.param_groups:
        group["fused"] = True
        for p in group["params"]:
            if opt.state.get(p):
                opt.state[p]["step"] = opt.state[p]["step"].to(p.device, torch.float32)


_NETS = ("encoder", "fixed_encoder", "fixed_encoder_target", "actor", "actor_target", "critic",
         "critic_target")
_OPTIMS = ("encoder_optim", "actor_optim", "critic_optim")


class TD7Agent:
    """Networks, optimisers, value clipping and the update counter of one TD7 learner."""

    def __init__(self, cfg: TD7Config, obs_dim: int, act_dim: int,
                 device: torch.device | str | None = None) -> None:
        self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
        self.device = torch.device(device) if device is not None else get_device(cfg.device)
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the global RNG
            torch.manual_seed(cfg.seed)
            encoder = Encoder(obs_dim, act_dim, cfg.zs_dim, cfg.enc_hidden)
            critic = Critic(obs_dim, act_dim, cfg.zs_dim, cfg.critic_hidden)
            actor = Actor(obs_dim, act_dim, cfg.zs_dim, cfg.actor_hidden)
        self.encoder = encoder.to(self.device)
        self.critic = critic.to(self.device)
        self.actor = actor.to(self.device)
        # Frozen copies: hard-copied every `target_update_every` updates, never trained.
        self.fixed_encoder = self._frozen(self.encoder)
        self.fixed_encoder_target = self._frozen(self.encoder)
        self.actor_target = self._frozen(self.actor)
        self.critic_target = self._frozen(self.critic)
        # Fused Adam (one kernel for all parameters instead of a Python loop of ~10 ops per parameter; the
        # same state_dict layout). `update` steps them through `adam_step`, with torch.autograd.grad.
        self.encoder_optim = torch.optim.Adam(self.encoder.parameters(), lr=cfg.lr, fused=True)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, fused=True)
        self.actor_optim = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=True)
        self._params = {k: list(getattr(self, k).parameters()) for k in ("encoder", "critic", "actor")}
        for name in ("_critic_step", "_actor_loss"):
            fn = getattr(self, name + "_eager")
            setattr(self, name, torch.compile(fn, dynamic=False) if cfg.compile else fn)
        self.value_clip = ValueClip(self.device)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(cfg.seed + 1)
        self.step = 0
        """Updates done so far."""
        self.last_actor_loss = torch.tensor(float("nan"), device=self.device)
        """Actor loss of the latest actor update (NaN before the first)."""

    @staticmethod
    def _frozen(net: nn.Module) -> nn.Module:
        c = copy.deepcopy(net)
        c.requires_grad_(False)
        return c

    @torch.no_grad()
    def act(self, obs: Tensor) -> Tensor:
        """Deterministic action π(s, f_fixed(s)): obs [n, obs_dim] -> [n, act_dim] in [-1, 1]."""
        obs = obs.to(self.device, torch.float32)
        return self.actor(obs, self.fixed_encoder.zs(obs)).clamp(-1.0, 1.0)

    @torch.no_grad()
    def q_values(self, obs: Tensor, action: Tensor | None = None) -> Tensor:
        """min(Q1, Q2) of the online critic on the fixed encoder (what the actor is trained on): obs [n, obs_dim],
        action [n, act_dim] or None for the actor's own action, V(s) = Q(s, π(s)) -> [n]."""
        obs = obs.to(self.device, torch.float32)
        zs = self.fixed_encoder.zs(obs)  # [n, zs]
        a = self.actor(obs, zs) if action is None else action.to(self.device, torch.float32)
        return self.critic(obs, a, self.fixed_encoder.zsa(zs, a), zs).amin(1)

    def update(self, buffer: LAPBuffer) -> Tensor:
        """One TD7 update (the reference's `train`). Returns the detached losses
        [critic, actor, encoder] as one tensor [3] (actor: the latest actor update's loss)."""
        cfg = self.cfg
        self.step += 1
        idx, s, a, r, s2, not_done = buffer.sample(cfg.batch_size, self.generator)
        noise = torch.randn(a.shape, generator=self.generator, device=self.device)  # [B, act]

        # Encoder and critic: one graph, one backward and one fused Adam call (their parameters are disjoint,
        # and nothing between the encoder's gradient and the critic's step reads the live encoder).
        encoder_loss, critic_loss, td, y, f_zs = self._critic_step(s, a, r, s2, not_done, noise, self.value_clip.lo,
                                                                   self.value_clip.hi)
        self.value_clip.observe(y)
        grads = torch.autograd.grad(encoder_loss + critic_loss, self._params["encoder"] + self._params["critic"])
        adam_step([self.encoder_optim, self.critic_optim], list(grads))
        buffer.update_priority(idx, td)

        # Actor (TD3+BC), every policy_freq updates; gradients only into the actor's parameters.
        if self.step % cfg.policy_freq == 0:
            self.critic.requires_grad_(False)  # no critic weight gradients in the (compiled) backward
            try:
                actor_loss = self._actor_loss(s, a, f_zs)
            finally:
                self.critic.requires_grad_(True)
            adam_step([self.actor_optim], torch.autograd.grad(actor_loss, self._params["actor"]))
            self.last_actor_loss = actor_loss.detach()

        if self.step % cfg.target_update_every == 0:
            self.actor_target.load_state_dict(self.actor.state_dict())
            self.critic_target.load_state_dict(self.critic.state_dict())
            self.fixed_encoder_target.load_state_dict(self.fixed_encoder.state_dict())
            self.fixed_encoder.load_state_dict(self.encoder.state_dict())
            buffer.reset_max_priority()
            self.value_clip.on_target_update()

        return torch.stack([critic_loss.detach(), self.last_actor_loss, encoder_loss.detach()])

    # The two computations of an update that build graphs: tensors in, tensors out (`compile` compiles each).

    def _critic_step_eager(self, s: Tensor, a: Tensor, r: Tensor, s2: Tensor, not_done: Tensor, noise: Tensor,
                           lo: Tensor, hi: Tensor) -> tuple[Tensor, ...]:
        """(encoder loss, critic loss, |δ| [B, 2], y [B, 1], f_fixed(s) [B, zs]); noise [B, act] ~ N(0, 1) and
        [lo, hi] the active value-clipping range."""
        cfg = self.cfg
        # Encoder: predict the live encoder's next embedding (a target without gradients).
        with torch.no_grad():
            next_zs = self.encoder.zs(s2)  # [B, zs]
        encoder_loss = F.mse_loss(self.encoder.zsa(self.encoder.zs(s), a), next_zs)
        with torch.no_grad():
            # TD target: target actor and critic on the fixed-target encoder.
            t_zs = self.fixed_encoder_target.zs(s2)
            noise = (noise * cfg.target_policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            a2 = (self.actor_target(s2, t_zs) + noise).clamp(-1.0, 1.0)
            q_next = self.critic_target(s2, a2, self.fixed_encoder_target.zsa(t_zs, a2), t_zs)  # [B, 2]
            y = r + not_done * cfg.discount * clip_value(q_next.amin(1, keepdim=True), lo, hi)  # [B, 1]
            # The online critic reads the fixed encoder.
            f_zs = self.fixed_encoder.zs(s)
            f_zsa = self.fixed_encoder.zsa(f_zs, a)
        td = (self.critic(s, a, f_zsa, f_zs) - y).abs()  # [B, 2]
        return encoder_loss, lap_huber(td, cfg.min_priority), td, y, f_zs

    def _actor_loss_eager(self, s: Tensor, a: Tensor, f_zs: Tensor) -> Tensor:
        """TD3+BC loss of π(s) under the online critic (fixed encoder)."""
        pi = self.actor(s, f_zs)
        q = self.critic(s, pi, self.fixed_encoder.zsa(f_zs, pi), f_zs)
        return td3_bc_actor_loss(q, pi, a, self.cfg.bc_lambda)

    # -- state -------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue training (not the buffer priorities)."""
        return {
            "nets": {k: getattr(self, k).state_dict() for k in _NETS},
            "optims": {k: getattr(self, k).state_dict() for k in _OPTIMS},
            "value_clip": self.value_clip.state_dict(),
            "generator": self.generator.get_state(),
            "step": self.step,
            "last_actor_loss": self.last_actor_loss,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for k in _NETS:
            getattr(self, k).load_state_dict(state["nets"][k])
        for k in _OPTIMS:
            opt = getattr(self, k)
            opt.load_state_dict(state["optims"][k])
            _fused_layout(opt)
        self.value_clip.load_state_dict(state["value_clip"])
        self.generator.set_state(state["generator"].cpu())
        self.step = int(state["step"])
        self.last_actor_loss = state["last_actor_loss"].to(self.device).clone()

    def tensors(self) -> dict[str, Tensor]:
        """All tensors of all networks (live, fixed and target copies), by qualified name."""
        return {f"{k}.{n}": t for k in _NETS for n, t in getattr(self, k).state_dict().items()}


# ------------------------------------------------------------------------------------------------
# Saving, loading, policies
# ------------------------------------------------------------------------------------------------


def _config_dict(cfg: TD7Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


TRAINING_CODE = ("td7",)
"""modules whose code (with what they import) a trained oracle depends on (`common.code_digest`)"""


def oracle_key(run_dir: str | Path) -> str:
    """What a finished oracle depends on: its checkpoint folder's name (settings and labelled data) and the
    digest of the training code; a stored model with this key is reused instead of retrained."""
    return f"{Path(run_dir).name}/{common.code_digest(TRAINING_CODE)}"


def _half(state: dict[str, Tensor], where: str) -> dict[str, Tensor]:
    """A state dict with its floating-point tensors rounded to float16; one that overflows float16 raises."""
    out = {}
    for name, t in state.items():
        if t.is_floating_point():
            h = t.detach().to(torch.float16)
            if not torch.isfinite(h).all() and torch.isfinite(t).all():
                raise OverflowError(f"{where}.{name}: weights beyond float16's range (max |w| "
                                    f"{t.abs().max().item():.3g}); not saved in format 3")
            t = h
        out[name] = t
    return out


def save_agent(agent: TD7Agent, path: str | Path, key: str | None = None) -> Path:
    """Save the networks that act and value (fixed encoder, actor, critic; no optimisers, no target copies)
    in float16 and the config as a plain dict, atomically. `key` (`oracle_key`) lets a later stage reuse the file
    (`agent_key`). What it loads into acts and values as the saved agent; it is not a training state."""
    state = {
        "format": _AGENT_FORMAT,
        "config": _config_dict(agent.cfg),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "step": agent.step,
        "nets": {k: _half(getattr(agent, k).state_dict(), f"{path}: {k}")
                 for k in _AGENT_FORMATS[_AGENT_FORMAT]},
    }
    if key is not None:
        state["key"] = key
    return save_checkpoint(path, state)


def agent_key(path: str | Path) -> str | None:
    """The key `save_agent` recorded in an agent file; None when it has none, is missing or is unreadable."""
    try:
        state = load_checkpoint(path)
    except (OSError, ValueError, RuntimeError):
        return None
    return state.get("key") if state.get("format") in _AGENT_FORMATS else None


def load_agent(path: str | Path, device: str | torch.device | None = None) -> TD7Agent:
    """Load a `save_agent` file (weights_only) onto `device` (default: the config's device rule)."""
    state = load_checkpoint(path)
    if state.get("format") not in _AGENT_FORMATS:
        raise ValueError(f"{path}: not a TD7 agent file (format {state.get('format')!r})")
    cfg = from_dict(TD7Config, state["config"], f"{path}: config")
    agent = TD7Agent(cfg, int(state["obs_dim"]), int(state["act_dim"]), device=device)
    nets = state["nets"]
    # version 2: the current encoder and the target copies are set from the saved networks
    source = {"encoder": "fixed_encoder", "fixed_encoder_target": "fixed_encoder", "actor_target": "actor",
              "critic_target": "critic"}
    for k in _NETS:
        net = getattr(agent, k)
        own = net.state_dict()
        saved = nets[k] if k in nets else nets[source[k]]
        net.load_state_dict({n: t.to(own[n].dtype) for n, t in saved.items()})  # float16 -> float32
    agent.step = int(state["step"])
    return agent


def make_policy(agent: TD7Agent) -> Callable[[np.ndarray], np.ndarray]:
    """A numpy policy for the shared evaluation code: obs [n, obs_dim] float32 -> actions [n, act_dim]."""

    def policy(obs: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=agent.device)
        return agent.act(o.reshape(-1, agent.obs_dim)).cpu().numpy().astype(np.float32)

    return policy


# ------------------------------------------------------------------------------------------------
# The td7@<seed> stage's runs (shared by notebooks/05_td7_oracle.py and benchmarks/td7_probe.py)
# ------------------------------------------------------------------------------------------------


def stage_runs(contexts: dict, train_tasks: list[str]) -> list[tuple[str, str]]:
    """(context, task) of every oracle of a td7 stage, in its order: each test context with its own task, then
    the train context with each of `train_tasks`."""
    runs = [(c.name, c.task) for c in contexts.values() if c.name != "train"]
    return runs + [("train", t) for t in train_tasks]


def labelled_arrays(ds, task: str, env_cfg) -> dict[str, np.ndarray]:
    """A dataset's transitions labelled with the reward r(s', a) of `task` (`env.reward`); episodes end by
    time limit only, so not_done = 1 everywhere and is left out."""
    arrays = {k: ds.arrays()[k] for k in ("observation", "action", "next_observation")}
    arrays["reward"] = ds.rewards(task, env_cfg.reward, env_cfg.dense_margin)  # [N]
    return arrays


def stage_run_dir(cfg: "TD7Config", context: str, task: str, arrays: dict[str, np.ndarray],
                  root: str | Path = "data/checkpoints") -> Path:
    """The checkpoint folder of one oracle, keyed on its config and its labelled data's content."""
    return common.run_dir(root, f"td7_{context}_{task}_seed{cfg.seed}", to_dict(cfg),
                          data_fingerprint(arrays))


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def _write_curve(path: Path, curve: list[dict[str, Any]]) -> None:
    cols = ["step", *LOSS_NAMES]
    for row in curve:
        cols += [k for k in row if k not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", restval="")
    w.writeheader()
    for row in curve:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    atomic_write_text(path, buf.getvalue())


def _config_diff(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    keys = [k for k in list(now) + [k for k in saved if k not in now] if k not in EXTENDABLE_KEYS]
    return [f"{k}: {saved.get(k, '<absent>')!r} (checkpoint) vs {now.get(k, '<absent>')!r} (now)"
            for k in keys if saved.get(k, "<absent>") != now.get(k, "<absent>")]


def _raise_if_bad(bad_step: Tensor) -> None:
    """bad_step [3]: first update at which each loss was non-finite (-1: never)."""
    bad = bad_step.tolist()
    hits = [(s, name) for s, name in zip(bad, LOSS_NAMES) if s >= 0]
    if hits:
        s, name = min(hits)
        raise FloatingPointError(f"TD7: non-finite {name} at step {s} (NaN or inf); training stopped")


def train(cfg: TD7Config, data: dict[str, np.ndarray], out_dir: str | Path, *,
          eval_fn: Callable[[TD7Agent, int], dict[str, float]] | None = None, progress: bool = True,
          stop_after: int | None = None) -> TD7Agent:
    """Train offline TD7 on `data`, resuming from `out_dir/checkpoint.pt` when it exists.

    data: 'observation' [N, obs_dim] float32, 'action' [N, act_dim] in [-1, 1], 'reward' [N],
    'next_observation' [N, obs_dim], optional 'not_done' [N] (default 1: time-limit-only episodes).
    Writes `out_dir/curve.csv` (step, losses, and the columns of `eval_fn(agent, step)`, called every
    `eval_every` updates and at the end), `out_dir/checkpoint.pt` (every `checkpoint_every` updates,
    at the end and at `stop_after`) and, once `num_steps` are done, the finished oracle `out_dir/model.pt`
    (`save_agent`, keyed with `oracle_key(out_dir)`). `stop_after=k` stops once k updates in total are done
    (to test resumption). A NaN / inf loss raises FloatingPointError naming the first bad update and loss.
    The checkpoint records the `data_fingerprint` of `data`; one made on other data is refused, never resumed.

    A `model.pt` of this folder's key with `num_steps` updates is loaded and returned untrained, with or
    without a checkpoint beside it (so it is never rewritten under a new code digest): the artifact store
    keeps only the finished model and curve of an oracle (its training state is 5x larger and left out,
    `.dvcignore`), so a restored oracle is reused; raising `num_steps` then trains afresh when there is no
    state to continue (on the machine that trained it, the checkpoint continues it). The agent returned
    after training is the saved model loaded back (float16 weights), so every path evaluates the same oracle.
    """
    out_dir = Path(out_dir)
    ckpt_path, curve_path = out_dir / "checkpoint.pt", out_dir / "curve.csv"
    model_path = out_dir / "model.pt"
    device = get_device(cfg.device)
    obs, act = _check_data(data)[:2]  # clear errors first; the buffer is built only if there is training to do
    fingerprint = {"n": obs.shape[0], "obs_dim": obs.shape[1], "act_dim": act.shape[1],
                   "sha": data_fingerprint(data)}
    curve: list[dict[str, Any]] = []
    cfg_dict = _config_dict(cfg)

    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        if state.get("format") != _FORMAT:
            raise ValueError(f"{ckpt_path}: not a TD7 training checkpoint (format {state.get('format')!r})")
        diff = _config_diff(state["config"], cfg_dict)
        if diff:
            raise ValueError(f"{ckpt_path} was written with a different TD7 config: " + "; ".join(diff))
        if state.get("device_type") != device.type:
            raise ValueError(f"{ckpt_path} was written on {state.get('device_type')}, this run uses "
                             f"{device.type}: generator states do not carry over between device types")
        if state.get("data") != fingerprint:
            raise ValueError(f"{ckpt_path} was trained on other data ({state.get('data')} vs {fingerprint}); it "
                             "is not resumed: train in a folder keyed on the data "
                             "(common.run_dir(..., td7.data_fingerprint(data)))")
    done = finished_oracle(cfg, out_dir, device)  # also beside its checkpoint: never re-keyed or rewritten
    if done is not None:
        return done
    buffer = LAPBuffer(data, device, cfg.alpha, cfg.min_priority)
    agent = TD7Agent(cfg, buffer.obs_dim, buffer.act_dim, device=device)
    if ckpt_path.exists():
        agent.load_state_dict(state["agent"])
        buffer.load_state_dict(state["buffer"])
        curve = list(state["curve"])
        check_not_longer(ckpt_path, agent.step, cfg.num_steps)

    def save() -> None:
        save_checkpoint(ckpt_path, {"format": _FORMAT, "config": cfg_dict, "data": fingerprint,
                                    "device_type": device.type,
                                    "agent": agent.state_dict(), "buffer": buffer.state_dict(),
                                    "curve": curve})

    end = cfg.num_steps if stop_after is None else min(cfg.num_steps, stop_after)
    bad_step = torch.full((3,), -1, dtype=torch.long, device=device)
    step_t = torch.tensor(agent.step, dtype=torch.long, device=device)
    bar = tqdm(total=cfg.num_steps, initial=agent.step, desc="TD7", disable=not progress,
               dynamic_ncols=True)
    try:
        while agent.step < end:
            losses = agent.update(buffer)  # [3] critic, actor, encoder
            step_t += 1
            step = agent.step
            nonfinite = ~torch.isfinite(losses)
            if step < cfg.policy_freq:  # no actor update yet: its loss is still the NaN placeholder
                nonfinite[1] = False
            bad_step = torch.where(nonfinite & (bad_step < 0), step_t, bad_step)
            bar.update(1)
            is_eval = eval_fn is not None and (step % cfg.eval_every == 0 or step == cfg.num_steps)
            if step % cfg.log_every == 0 or is_eval or step == cfg.num_steps:
                _raise_if_bad(bad_step)
                row: dict[str, Any] = {"step": step, **dict(zip(LOSS_NAMES, losses.tolist()))}
                if is_eval:
                    row.update({k: float(v) for k, v in eval_fn(agent, step).items()})
                curve.append(row)
                _write_curve(curve_path, curve)
                bar.set_postfix({k[:-5]: f"{v:.3g}" for k, v in row.items() if k in LOSS_NAMES})
            if step % cfg.checkpoint_every == 0 or step == end:
                _raise_if_bad(bad_step)
                save()
    finally:
        bar.close()
    _raise_if_bad(bad_step)
    if curve:
        _write_curve(curve_path, curve)
    if agent.step == cfg.num_steps:  # the oracle is its stored (float16) model, on every path
        save_agent(agent, model_path, key=oracle_key(out_dir))
        return load_agent(model_path, device=device)
    return agent


def finished_oracle(cfg: TD7Config, out_dir: str | Path, device: str | torch.device | None = None
                    ) -> TD7Agent | None:
    """The finished oracle `out_dir/model.pt` when it was written for this folder (the folder part of its
    `oracle_key`: settings and data) with this config and `cfg.num_steps` updates; None otherwise.

    One trained under other training code (the key's digest part) is still taken, with a warning, as FB
    continues its checkpoints: an oracle costs about half an hour of CPU, and whether a code change matters
    is for the user to judge from the warning (the td7 stage's metrics list such oracles)."""
    out_dir = Path(out_dir)
    path = out_dir / "model.pt"
    key, now = agent_key(path), oracle_key(out_dir)
    if key is None or key.split("/")[0] != now.split("/")[0]:
        return None
    agent = load_agent(path, device=device)
    if agent.step != cfg.num_steps or _config_diff(_config_dict(agent.cfg), _config_dict(cfg)):
        return None
    if key != now:
        warnings.warn(f"{path}: reusing an oracle trained under other training code (digest "
                      f"{key.split('/')[-1]}, now {now.split('/')[-1]}); delete the file to retrain it")
    return agent
