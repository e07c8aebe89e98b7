"""URLB's RND exploration agent (reward-free): a DDPG learner driven by Random Network Distillation.

The actor and critic are URLB's state-based DDPG networks; the intrinsic reward is the prediction error
of a trained predictor against a frozen random target network, both fed running-normalised observations
(BatchNorm without affine parameters, clamped to +-5), divided by the running std of that error. Sizes,
rates and the update ratio are parameters; the defaults are URLB's values (the `paper` profile).
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn


@dataclasses.dataclass
class RNDConfig:
    """URLB's RND + DDPG hyperparameters (defaults = URLB, the `paper` profile)."""

    hidden: int = 1024
    """width of the DDPG actor and critic"""
    rnd_hidden: int = 1024
    """width of the RND predictor and target networks"""
    rnd_rep_dim: int = 512
    """output size of the RND predictor and target"""
    lr: float = 1e-4
    """Adam learning rate of actor, critic and RND predictor"""
    critic_tau: float = 0.01
    """Polyak rate of the critic target"""
    batch_size: int = 1024
    """replay batch per update"""
    nstep: int = 3
    """n-step return horizon"""
    discount: float = 0.99
    """discount of the intrinsic return"""
    update_every: int = 2
    """environment transitions collected per agent update (URLB: one update every 2 steps)"""
    seed_steps: int = 4000
    """first transitions taken with uniform random actions"""
    replay_size: int = 1_000_000
    """updates sample from the most recent `replay_size` transitions"""
    stddev: float = 0.2
    """std of the exploration / target-smoothing noise of the actor"""
    stddev_clip: float = 0.3
    """clip of the target-smoothing noise"""
    rnd_scale: float = 1.0
    """scale of the intrinsic reward"""
    obs_clip: float = 5.0
    """clamp of the normalised observations fed to RND"""

    def __post_init__(self) -> None:
        for name in ("hidden", "rnd_hidden", "rnd_rep_dim", "batch_size", "nstep", "update_every", "replay_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RNDConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.discount <= 1:
            raise ValueError(f"RNDConfig.discount must be in (0, 1], got {self.discount}")
        if self.seed_steps < 0:
            raise ValueError(f"RNDConfig.seed_steps must be >= 0, got {self.seed_steps}")


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):  # URLB: orthogonal weights, zero bias
        nn.init.orthogonal_(m.weight.data)
        nn.init.zeros_(m.bias.data)


class Actor(nn.Module):
    """obs -> [Linear, LayerNorm, Tanh] -> [Linear, ReLU] -> Linear -> tanh: the mean action."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.LayerNorm(hidden), nn.Tanh(),
            nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, action_dim),
        )
        self.apply(_init)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))  # [n, action_dim]


class Critic(nn.Module):
    """(obs, action) -> [Linear, LayerNorm, Tanh] trunk -> twin heads [Linear, ReLU, Linear]."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim + action_dim, hidden), nn.LayerNorm(hidden), nn.Tanh())
        self.q1 = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.q2 = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.apply(_init)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(torch.cat([obs, action], -1))
        return self.q1(h), self.q2(h)  # [n, 1] each


class RND(nn.Module):
    """Predictor and frozen target on BatchNorm-normalised, clamped observations."""

    def __init__(self, obs_dim: int, hidden: int, rep_dim: int, obs_clip: float):
        super().__init__()
        self.obs_clip = obs_clip
        self.normalize = nn.BatchNorm1d(obs_dim, affine=False)

        def mlp() -> nn.Sequential:
            return nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, rep_dim))

        self.predictor, self.target = mlp(), mlp()
        for p in self.target.parameters():
            p.requires_grad_(False)
        self.apply(_init)

    def embed(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(normalised, clamped inputs [n, obs_dim], frozen target features [n, rep_dim]).

        In train mode the BatchNorm normalises with the batch's own statistics, so for one batch both are
        the same before and after a predictor step: the update computes them once.
        """
        x = torch.clamp(self.normalize(obs), -self.obs_clip, self.obs_clip)
        with torch.no_grad():
            return x, self.target(x)

    def error(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Prediction error per row [n, 1] of the predictor on embedded inputs."""
        return torch.square(target - self.predictor(x)).mean(-1, keepdim=True)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Prediction error per row [n, 1] (updates the running normalisation in train mode)."""
        return self.error(*self.embed(obs))


class RunningStd:
    """Running mean/variance of a stream of batches (Chan et al. parallel update), as URLB's RMS."""

    def __init__(self, device: torch.device):
        self.mean = torch.zeros(1, device=device)
        self.var = torch.ones(1, device=device)
        self.count = 1e-4

    def update(self, x: torch.Tensor) -> torch.Tensor:
        bs = x.shape[0]
        delta = x.mean(0) - self.mean
        tot = self.count + bs
        new_mean = self.mean + delta * bs / tot
        m2 = self.var * self.count + x.var(0, unbiased=False) * bs + delta.square() * self.count * bs / tot
        self.mean, self.var, self.count = new_mean, m2 / tot, tot
        return self.var.sqrt()

    def state_dict(self) -> dict:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var = state["mean"].to(self.mean.device), state["var"].to(self.var.device)
        self.count = float(state["count"])


class FusedAdam:
    """Adam on a fixed list of parameters as one fused kernel call per step, gradients passed in.

    The same arithmetic as `torch.optim.Adam(fused=True)` (bit for bit: tests/test_data.py), without its
    per-step Python bookkeeping and `.grad` round trip, which at the collector's small widths cost as much
    as the kernel (docs/exploration.md, the RND update).
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = [torch.zeros((), dtype=torch.float32, device=p.device) for p in self.params]

    @torch.no_grad()
    def step(self, grads) -> None:
        """One Adam step with `grads` (one per parameter, in order)."""
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(self.params, list(grads), self.exp_avg, self.exp_avg_sq, [], self.steps, lr=self.lr,
                           beta1=self.betas[0], beta2=self.betas[1], weight_decay=0.0, eps=self.eps,
                           amsgrad=False, maximize=False)

    def state_dict(self) -> dict:
        return {"exp_avg": [t.clone() for t in self.exp_avg], "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": [t.clone() for t in self.steps]}

    def load_state_dict(self, state: dict) -> None:
        for key in ("exp_avg", "exp_avg_sq", "steps"):
            for dst, src in zip(getattr(self, key), state[key], strict=True):
                dst.copy_(src)


class RNDAgent:
    """RND-driven DDPG: `act` for collection, `update` on a replay batch."""

    def __init__(self, cfg: RNDConfig, obs_dim: int, action_dim: int, device: torch.device, seed: int):
        self.cfg, self.device, self.action_dim = cfg, device, action_dim
        torch.manual_seed(seed)
        self.gen = torch.Generator(device=device).manual_seed(seed)
        self.actor = Actor(obs_dim, action_dim, cfg.hidden).to(device)
        self.critic = Critic(obs_dim, action_dim, cfg.hidden).to(device)
        self.critic_target = Critic(obs_dim, action_dim, cfg.hidden).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.rnd = RND(obs_dim, cfg.rnd_hidden, cfg.rnd_rep_dim, cfg.obs_clip).to(device)
        self.actor_opt = FusedAdam(self.actor.parameters(), cfg.lr)
        self.critic_opt = FusedAdam(self.critic.parameters(), cfg.lr)
        self.rnd_opt = FusedAdam(self.rnd.predictor.parameters(), cfg.lr)
        self.intr_std = RunningStd(device)
        self._target_params = list(self.critic_target.parameters())

    def state_dict(self) -> dict:
        """Everything an update and `act` read: networks, optimiser moments, running std, generator."""
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(), "rnd": self.rnd.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
                "rnd_opt": self.rnd_opt.state_dict(), "intr_std": self.intr_std.state_dict(),
                "generator": self.gen.get_state()}

    def load_state_dict(self, state: dict) -> None:
        """Restore `state_dict()` in place (the agent continues bit for bit)."""
        for name in ("actor", "critic", "critic_target", "rnd", "actor_opt", "critic_opt", "rnd_opt", "intr_std"):
            getattr(self, name).load_state_dict(state[name])
        self.gen.set_state(state["generator"])

    def _noisy(self, mean: torch.Tensor, clip: float | None) -> torch.Tensor:
        noise = torch.randn(mean.shape, generator=self.gen, device=mean.device) * self.cfg.stddev
        if clip is not None:
            noise = noise.clamp(-clip, clip)
        return (mean + noise).clamp(-1 + 1e-6, 1 - 1e-6)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, random: bool = False) -> torch.Tensor:
        """Exploration actions [n, action_dim] for observations [n, obs_dim]: uniform or actor + noise."""
        if random:
            return torch.rand((obs.shape[0], self.action_dim), generator=self.gen, device=self.device) * 2 - 1
        return self._noisy(self.actor(obs), clip=None)

    def update(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
               discount: torch.Tensor) -> dict[str, torch.Tensor]:
        """One update of RND predictor, critic and actor on a batch; `discount` is gamma^n per row [n, 1]."""
        # RND predictor step on the batch observations, then URLB's intrinsic reward: the (updated)
        # predictor's error on those same observations `obs`, normalised by its running std.
        x, tgt = self.rnd.embed(obs)  # [n, obs_dim], [n, rep_dim]
        rnd_loss = self.rnd.error(x, tgt).mean()
        self.rnd_opt.step(torch.autograd.grad(rnd_loss, self.rnd_opt.params))
        with torch.no_grad():
            err = self.rnd.error(x, tgt)  # [n, 1]
            reward = self.cfg.rnd_scale * err / (self.intr_std.update(err) + 1e-8)
            next_action = self._noisy(self.actor(next_obs), clip=self.cfg.stddev_clip)
            tq1, tq2 = self.critic_target(next_obs, next_action)
            target_q = reward + discount * torch.min(tq1, tq2)
        q1, q2 = self.critic(obs, action)
        critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
        self.critic_opt.step(torch.autograd.grad(critic_loss, self.critic_opt.params))
        # Actor: maximise min(Q1, Q2) at a noisy (clipped) action; gradient flows through the mean.
        mean = self.actor(obs)
        noise = (torch.randn(mean.shape, generator=self.gen, device=mean.device) * self.cfg.stddev).clamp(
            -self.cfg.stddev_clip, self.cfg.stddev_clip)
        a = (mean + noise).clamp(-1 + 1e-6, 1 - 1e-6)
        a = mean + (a - mean).detach()  # straight-through clamp, as a truncated normal sample
        aq1, aq2 = self.critic(obs, a)
        actor_loss = -torch.min(aq1, aq2).mean()
        self.actor_opt.step(torch.autograd.grad(actor_loss, self.actor_opt.params))  # no critic gradients
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self.critic_opt.params, self.cfg.critic_tau)
        return {"rnd_loss": rnd_loss.detach(), "critic_loss": critic_loss.detach(),
                "actor_loss": actor_loss.detach(), "intr_reward": reward.mean()}
