"""The FB model: its networks (F, B, the actor and its optional Polyak average), acting, and model files.

F(s, a, z) has two preprocessors, P1(s, a) and P2(s, z), whose embeddings are concatenated and fed to two
independent heads; B(s) is an MLP normalised onto the sphere of radius sqrt(d); the actor pi(s, z) has
preprocessors P1(s) and P2(s, z), a trunk and a tanh. Layer normalisation + Tanh after the first layer of
every MLP, ReLU elsewhere (paper Appendix B.2, Table 3; the defaults of `FBArch` are the paper's sizes).
Every network sees `FBModel.encode(obs)`: the observation (standardised if trained so) and, as a lever off by
default, Fourier features of the position (`FBArch.fourier_freqs`). Training lives in `cfb_lib.fb.training`; `cfb_lib.fb`
re-exports every name here.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as nnf
from torch import Tensor, nn

from cfb_lib.common import load_checkpoint, save_checkpoint
from cfb_lib.config import from_dict

MODEL_FORMAT = "cfb_lib.fb.model/1"

# ----------------------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------------------


def _require(ok: bool, name: str, msg: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{name} {msg}, got {value!r}")


@dataclass
class FBArch:
    """Network sizes; defaults are the paper's (Table 3, point-mass maze)."""

    obs_dim: int = 4
    """observation size (maze: x, y position and velocity)"""
    action_dim: int = 2
    """action size (maze: x, y tilt), actions lie in [-1, 1]"""
    z_dim: int = 100
    """latent task dimension d (100 for the maze); z lives on the sphere of radius sqrt(d)"""
    preprocessor_hidden_dim: int = 1024
    """hidden width of the (s,a), (s,z) and s preprocessors of F and the actor"""
    preprocessor_hidden_layers: int = 2
    """hidden layers of each preprocessor"""
    preprocessor_output_dim: int = 512
    """embedding size of each preprocessor"""
    f_hidden_dim: int = 1024
    """hidden width of each of the two F heads"""
    f_hidden_layers: int = 2
    """hidden layers of each F head"""
    b_hidden_dim: int = 256
    """hidden width of B"""
    b_hidden_layers: int = 3
    """hidden layers of B"""
    actor_hidden_dim: int = 1024
    """hidden width of the actor trunk (after its preprocessors)"""
    actor_hidden_layers: int = 2
    """hidden layers of the actor trunk"""
    b_input: str = "state"
    """what B sees: 'state' (the paper: position and velocity) or 'position' (x, y only, controllable_agent's maze goal space)"""
    fourier_freqs: tuple[float, ...] = ()
    """position Fourier features: for each f (cycles per metre) sin and cos of 2πf·x and 2πf·y join what F, B and
    the actor see (x, y: the first two observation entries); () = raw inputs (the paper)"""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "b_input":
                _require(v in ("state", "position"), f.name, "must be 'state' or 'position'", v)
                continue
            if f.name == "fourier_freqs":
                self.fourier_freqs = tuple(float(x) for x in v)
                _require(all(math.isfinite(x) and x > 0 for x in self.fourier_freqs), f.name,
                         "must be positive finite frequencies (cycles per metre)", v)
                _require(not self.fourier_freqs or self.obs_dim >= 2, f.name, "needs obs_dim >= 2 (x, y)", v)
                continue
            _require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, f.name, "must be an integer >= 1", v)

    @property
    def input_dim(self) -> int:
        """what the networks see per state: the observation, then 4 Fourier features per frequency"""
        return self.obs_dim + 4 * len(self.fourier_freqs)


# ----------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------


def mlp(in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int, *, out_relu: bool = False) -> nn.Sequential:
    """Linear -> LayerNorm -> Tanh, then (hidden_layers - 1) x [Linear -> ReLU], then a Linear output."""
    layers: list[nn.Module] = [nn.Linear(in_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.Tanh()]
    for _ in range(hidden_layers - 1):
        layers += [nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(hidden_dim, out_dim))
    if out_relu:  # preprocessor embeddings, as in both public FB implementations
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _preprocessor(in_dim: int, arch: FBArch) -> nn.Sequential:
    return mlp(in_dim, arch.preprocessor_hidden_dim, arch.preprocessor_hidden_layers, arch.preprocessor_output_dim,
               out_relu=True)


class ForwardMap(nn.Module):
    """F(s, a, z): preprocessors P1(s, a), P2(s, z) -> concatenation -> two independent heads."""

    def __init__(self, arch: FBArch):
        super().__init__()
        self.pre_sa = _preprocessor(arch.input_dim + arch.action_dim, arch)
        self.pre_sz = _preprocessor(arch.input_dim + arch.z_dim, arch)
        h = 2 * arch.preprocessor_output_dim
        self.heads = nn.ModuleList(mlp(h, arch.f_hidden_dim, arch.f_hidden_layers, arch.z_dim) for _ in range(2))

    def forward(self, obs: Tensor, action: Tensor, z: Tensor) -> Tensor:
        h = torch.cat([self.pre_sa(torch.cat([obs, action], -1)), self.pre_sz(torch.cat([obs, z], -1))], -1)  # [n, 2P]
        return torch.stack([head(h) for head in self.heads]).float()  # [2, n, d]


class BackwardMap(nn.Module):
    """B(s): MLP, then L2-normalised onto the sphere of radius sqrt(d). Its input is the encoded state
    (`FBModel.encode`); with b_input 'position' only x, y and their Fourier features."""

    def __init__(self, arch: FBArch):
        super().__init__()
        self.position_only, self.obs_dim = arch.b_input == "position", arch.obs_dim
        n_in = arch.input_dim - (arch.obs_dim - 2 if self.position_only else 0)
        self.net = mlp(n_in, arch.b_hidden_dim, arch.b_hidden_layers, arch.z_dim)

    def forward(self, obs: Tensor) -> Tensor:
        if self.position_only:  # x, y and the Fourier columns after the observation
            obs = torch.cat([obs[..., :2], obs[..., self.obs_dim:]], -1)
        return project_z(self.net(obs).float())  # [n, d]


class Actor(nn.Module):
    """pi(s, z): preprocessors P1(s), P2(s, z) -> concatenation -> trunk -> tanh (deterministic mean action)."""

    def __init__(self, arch: FBArch):
        super().__init__()
        self.pre_s = _preprocessor(arch.input_dim, arch)
        self.pre_sz = _preprocessor(arch.input_dim + arch.z_dim, arch)
        self.trunk = mlp(2 * arch.preprocessor_output_dim, arch.actor_hidden_dim, arch.actor_hidden_layers,
                         arch.action_dim)

    def forward(self, obs: Tensor, z: Tensor) -> Tensor:
        h = torch.cat([self.pre_s(obs), self.pre_sz(torch.cat([obs, z], -1))], -1)  # [n, 2P]
        return torch.tanh(self.trunk(h).float())  # [n, action_dim]


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal weights and zero biases for every Linear layer (controllable_agent's and metamotivo's init)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.orthogonal_(m.weight)
            nn.init.zeros_(m.bias)


def project_z(z: Tensor) -> Tensor:
    """Rescale the rows of z onto the sphere of radius sqrt(d)."""
    return math.sqrt(z.shape[-1]) * nnf.normalize(z, dim=-1)


ACTIONS = ("actor", "average", "greedy")
"""how an FB policy acts: the online actor pi(s, z); its Polyak average (`FBConfig.actor_ema`); or greedy on
the critic, argmax over a 7 x 7 action grid plus the actor's action of min_k F_k(s, a, z)^T z"""
GREEDY_GRID = 7


class FBModel(nn.Module):
    """The pre-trained FB model: forward map, backward map, actor (and optionally its Polyak average, which
    acts by default when present); task inference and acting."""

    def __init__(self, arch: FBArch | None = None, actor_average: bool = False):
        super().__init__()
        self.arch = arch or FBArch()
        self.forward_map = ForwardMap(self.arch)
        self.backward_map = BackwardMap(self.arch)
        self.actor = Actor(self.arch)
        self.actor_avg = copy.deepcopy(self.actor).requires_grad_(False) if actor_average else None
        # observation standardisation (FBConfig.standardize_obs): identity unless set from the data
        self.register_buffer("obs_loc", torch.zeros(self.arch.obs_dim))  # [obs_dim]
        self.register_buffer("obs_scale", torch.ones(self.arch.obs_dim))  # [obs_dim]
        # cycles per metre of the position features (FBArch.fourier_freqs); rebuilt from arch, not saved
        self.register_buffer("freqs", torch.tensor(self.arch.fourier_freqs, dtype=torch.float32), persistent=False)

    def normalize(self, obs: Tensor) -> Tensor:
        """(obs - obs_loc) / obs_scale (the identity unless standardize_obs was on)."""
        return (obs - self.obs_loc) / self.obs_scale

    def encode(self, obs: Tensor) -> Tensor:
        """What the networks see: the normalised observation, then sin and cos of 2πf·x and 2πf·y of the raw
        position for each f in `freqs` (none by default); obs [n, obs_dim] -> [n, arch.input_dim]."""
        x = self.normalize(obs)
        if not len(self.freqs):
            return x
        ang = (2 * math.pi) * obs[..., :2, None] * self.freqs  # [n, 2, k]
        return torch.cat([x, torch.sin(ang).flatten(-2), torch.cos(ang).flatten(-2)], -1)  # [n, obs_dim + 4k]

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _tensor(self, x) -> Tensor:
        return torch.as_tensor(x, dtype=torch.float32, device=self.device)

    @torch.no_grad()
    def reward_embedding(self, next_obs: Tensor, rewards: Tensor, batch_size: int = 4096) -> Tensor:
        """mean_k r_k B(s'_k), the unnormalised z of Eq. 3; next_obs [K, obs_dim], rewards [K] -> [d]."""
        next_obs, rewards = self._tensor(next_obs), self._tensor(rewards).reshape(-1)
        if next_obs.ndim != 2 or next_obs.shape[0] != rewards.shape[0] or rewards.shape[0] == 0:
            raise ValueError(f"infer_z: need next_obs [K, obs_dim] and rewards [K] with K >= 1, got "
                             f"{tuple(next_obs.shape)} and {tuple(rewards.shape)}")
        z = torch.zeros(self.arch.z_dim, device=self.device)  # [d]
        for i in range(0, rewards.shape[0], batch_size):
            B = self.backward_map(self.encode(next_obs[i:i + batch_size]))  # [k, d]
            z += rewards[i:i + batch_size] @ B  # [k] @ [k, d] -> [d]
        return z / rewards.shape[0]

    @torch.no_grad()
    def infer_z(self, next_obs: Tensor, rewards: Tensor, batch_size: int = 4096) -> Tensor:
        """Eq. 3: z = sqrt(d) * normalize(mean_k r_k B(s'_k)); next_obs [K, obs_dim], rewards [K] -> [d]."""
        return project_z(self.reward_embedding(next_obs, rewards, batch_size))

    @torch.no_grad()
    def infer_z_goal(self, goal_obs: Tensor) -> Tensor:
        """Goal-reaching task: z = B(goal) (already on the sphere); goal_obs [obs_dim] -> [d]."""
        return self.backward_map(self.encode(self._tensor(goal_obs).reshape(1, -1)))[0]

    @torch.no_grad()
    def value(self, obs: Tensor, z: Tensor) -> Tensor:
        """Q_z at the policy's own action: min_k F_k(s, pi(s, z), z)^T z (the actor's objective); obs [n, obs_dim],
        z [d] -> [n]."""
        obs, z = self.encode(self._tensor(obs)), self._tensor(z)
        if z.ndim == 1:
            z = z.expand(obs.shape[0], -1)  # [n, d]
        F_out = self.forward_map(obs, self.actor(obs, z), z)  # [2, n, d]
        return (F_out * z).sum(-1).amin(0)  # [n]

    @property
    def default_action(self) -> str:
        """'average' when the model carries an averaged actor (`FBConfig.actor_ema` > 0), else 'actor'."""
        return "actor" if self.actor_avg is None else "average"

    @torch.no_grad()
    def act(self, obs: Tensor, z: Tensor, action: str | None = None) -> Tensor:
        """Action of pi_z (no noise) as `action` (one of ACTIONS; None: `default_action`); obs [n, obs_dim],
        z [d] or [n, d] -> [n, action_dim]."""
        action = action or self.default_action
        if action not in ACTIONS:
            raise ValueError(f"unknown FB action {action!r} (choices: {', '.join(ACTIONS)})")
        if action == "average" and self.actor_avg is None:
            raise ValueError("this FB model has no averaged actor (trained with actor_ema = 0)")
        obs, z = self.encode(self._tensor(obs)), self._tensor(z)
        if z.ndim == 1:
            z = z.expand(obs.shape[0], -1)  # [n, d]
        actor = self.actor_avg if self.actor_avg is not None and action != "actor" else self.actor
        mean = actor(obs, z)  # [n, a]
        if action != "greedy":
            return mean
        n, k = obs.shape[0], GREEDY_GRID
        g = torch.linspace(-1.0, 1.0, k, device=obs.device)
        grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # [k*k, 2]
        cand = torch.cat([grid.expand(n, -1, -1), mean.unsqueeze(1)], 1)  # [n, k*k + 1, a]
        m = cand.shape[1]
        rep = lambda x: x.unsqueeze(1).expand(-1, m, -1).reshape(n * m, -1)  # noqa: E731  [n*m, .]
        F_out = self.forward_map(rep(obs), cand.reshape(n * m, -1), rep(z))  # [2, n*m, d]
        q = (F_out * rep(z)).sum(-1).amin(0).reshape(n, m)  # [n, m]
        return cand[torch.arange(n, device=obs.device), q.argmax(1)]


def make_policy(model: FBModel, z: Tensor, action: str | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """numpy policy for the evaluation code: obs [n, obs_dim] (or [obs_dim]) float32 -> actions [n, action_dim];
    `action` as in `FBModel.act` (None: the model's default)."""
    z = torch.as_tensor(z, dtype=torch.float32, device=model.device).reshape(-1)
    if action is not None and action not in ACTIONS:
        raise ValueError(f"unknown FB action {action!r} (choices: {', '.join(ACTIONS)})")

    def policy(obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        out = model.act(obs.reshape(1, -1) if single else obs, z, action).cpu().numpy()
        return out[0] if single else out

    return policy


PIECE_KEYS = ("from", "to", "code", "cpu", "cpu_count", "torch_threads", "cuda")
"""what a model file keeps of each training piece: no wall times, so identical runs give identical files"""


def save_model(model: FBModel, path, pieces: list[dict] | None = None) -> Path:
    """Save the final weights with the architecture (and the training pieces' `PIECE_KEYS`) as a plain dict
    (atomic); the checkpoint keeps the pieces' wall times too."""
    state = {"format": MODEL_FORMAT, "arch": dataclasses.asdict(model.arch), "state_dict": model.state_dict()}
    if pieces is not None:
        state["pieces"] = [{k: p.get(k) for k in PIECE_KEYS} for p in pieces]
    return save_checkpoint(path, state)


def train_pieces(path) -> list[dict]:
    """The pieces a checkpoint or model file records: one dict per training call that made updates, with
    `from`/`to` (update range), `code` (`common.code_digest` of the training code), `cpu`, `torch_threads`,
    `cuda`, `started` (UTC) and `seconds`. Files written before pieces were recorded give []."""
    return list(load_checkpoint(path, map_location="cpu").get("pieces", []))


def load_model(path, map_location: str | torch.device = "cpu") -> FBModel:
    """Rebuild an FBModel from `save_model` output (torch.load with weights_only=True)."""
    state = load_checkpoint(path, map_location=map_location)
    if not isinstance(state, dict) or state.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: not an FB model file (expected format {MODEL_FORMAT!r})")
    averaged = any(k.startswith("actor_avg.") for k in state["state_dict"])
    model = FBModel(from_dict(FBArch, state["arch"], "arch"), actor_average=averaged)
    weights = {"obs_loc": model.obs_loc, "obs_scale": model.obs_scale, **state["state_dict"]}  # older files: identity
    model.load_state_dict(weights)
    return model.to(map_location)
