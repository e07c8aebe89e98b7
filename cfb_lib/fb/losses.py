"""FB's losses and training-time sampling: pure functions on tensors, tested on hand-computed cases.

The measure loss fits F(s, a, z)^T B(s') to the successor measure by TD on all (s, s') pairs of a batch; the
orthonormality loss keeps B B^T near the identity; the actor maximises min_k F_k(s, a, z)^T z. Training z
mix B of batch states with uniform draws on the sphere (paper Appendix B.2.2). `cfb_lib.fb` re-exports them.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cfb_lib.fb.model import project_z

def fb_measure_loss(M: Tensor, target_M: Tensor, discount: float | Tensor) -> Tensor:
    """sum_k [0.5 mean_{i!=j} (M_k[i,j] - gamma target_M[i,j])^2 - mean_i M_k[i,i]]; M [K, n, n], target [n, n].

    M_k[i,j] = F_k(s_i, a_i, z_i) . B(s'_j); the diagonal is the transition actually observed, the off-diagonal
    pairs sample the state distribution rho. `discount` is a float or per-transition [n] (rows).
    """
    n = M.shape[-1]
    if isinstance(discount, Tensor) and discount.ndim == 1:
        discount = discount.unsqueeze(-1)  # [n, 1]
    eye = torch.eye(n, dtype=torch.bool, device=M.device)
    diff = M - discount * target_M  # [K, n, n]
    off_diag = diff.square().masked_fill(eye, 0.0).sum(dim=(-2, -1)) / (n * (n - 1))  # [K]
    diag = M.diagonal(dim1=-2, dim2=-1).mean(-1)  # [K]
    return (0.5 * off_diag - diag).sum()


def ortho_loss(B: Tensor) -> Tensor:
    """Orthonormality of B on a batch: C = B B^T, mean_{i!=j} C_ij^2 - 2 mean_i C_ii; B [n, d]."""
    n = B.shape[0]
    C = B @ B.T  # [n, n]
    eye = torch.eye(n, dtype=torch.bool, device=B.device)
    return C.square().masked_fill(eye, 0.0).sum() / (n * (n - 1)) - 2.0 * C.diagonal().mean()


def actor_loss(F_out: Tensor, z: Tensor) -> Tensor:
    """-mean_i min_k F_k(s_i, a_i, z_i)^T z_i; F_out [K, n, d], z [n, d]."""
    return -(F_out * z).sum(-1).amin(dim=0).mean()


def smooth_action(mean: Tensor, noise: Tensor, clip: float) -> Tensor:
    """mean + clip(noise), clamped to [-1, 1] with a straight-through gradient to the mean."""
    a = mean + noise.clamp(-clip, clip)
    return a + (a.clamp(-1.0, 1.0) - a).detach()


def sample_sphere(n: int, d: int, generator: torch.Generator) -> Tensor:
    """n vectors uniform on the sphere of radius sqrt(d): [n, d]."""
    return project_z(torch.randn(n, d, generator=generator, device=generator.device))


def sample_train_z(backward_map: nn.Module, obs: Tensor, mix_ratio: float, generator: torch.Generator) -> Tensor:
    """Training z per batch element: B(s) of a permuted batch state with prob mix_ratio, else uniform; [n, d]."""
    n = obs.shape[0]
    perm = torch.randperm(n, generator=generator, device=generator.device)  # [n]
    with torch.no_grad():
        z_b = project_z(backward_map(obs[perm]))  # [n, d]
    z = sample_sphere(n, z_b.shape[-1], generator)  # [n, d]
    use_b = torch.rand(n, generator=generator, device=generator.device) < mix_ratio  # [n]
    return torch.where(use_b.unsqueeze(-1), z_b, z)
