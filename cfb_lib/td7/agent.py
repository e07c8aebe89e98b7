"""TD7's configuration and learner (part of `cfb_lib.td7`, which re-exports every name here): `TD7Config`, the
TD3+BC actor loss, the fused-Adam step and `TD7Agent`, whose `update` is one TD7 update (the steps are listed
in `cfb_lib.td7`'s docstring).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.optim.adam import adam as adam_fn

from cfb_lib.common import get_device
from cfb_lib.td7.lap import LAPBuffer, ValueClip, clip_value, lap_huber
from cfb_lib.td7.nets import Actor, Critic, Encoder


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
# The offline actor loss (unit-tested on hand-computed values)
# ------------------------------------------------------------------------------------------------


def td3_bc_actor_loss(q: Tensor, pi: Tensor, a_data: Tensor, bc_lambda: float) -> Tensor:
    """TD3+BC actor loss: -mean(Q) + λ·mean|Q|.detach()·MSE(π(s), a_data).

    q [B, heads] are the critic heads at (s, π(s)) (the mean runs over both heads, as in the
    reference); pi, a_data [B, act_dim]."""
    loss = -q.mean()
    if bc_lambda:
        loss = loss + bc_lambda * q.abs().mean().detach() * F.mse_loss(pi, a_data)
    return loss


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
