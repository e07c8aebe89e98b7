"""TD7's networks (part of `cfb_lib.td7`, which re-exports every name here): the SALE encoder, the twin critic
and the actor, with the numerics they share (AvgL1Norm with a hand-written backward, ELU in place, layers on
concatenated inputs as sums of per-input products). The speed notes are in `cfb_lib.td7`'s docstring.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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
