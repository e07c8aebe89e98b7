"""FB's agent and offline pre-training (part of `cfb_lib.fb`, which re-exports every name here; the networks,
acting and model files are in `cfb_lib.fb.model`, the losses in `cfb_lib.fb.losses`).

FB learns, from reward-free transitions, a forward map F(s, a, z), a backward map B(s') and a family of
policies pi(s, z) such that F(s, a, z)^T B(s') approximates the successor measure of pi_z and pi_z is greedy
for Q_z(s, a) = F(s, a, z)^T z. Any reward r is then solved zero-shot by z = E[r(s') B(s')] (paper Eq. 3),
which is what CFB builds on: it only changes the rewards fed to `FBModel.infer_z`.

Architecture and hyper-parameters follow the CFB paper (Appendix B.2, Table 3); the defaults of `FBConfig` are
the paper's values (the `paper` profile). Layer normalisation + Tanh after the first layer of every MLP, ReLU
elsewhere. Details the paper leaves open follow the public FB implementations: orthogonal weights and zero
biases at init, a ReLU on the 512-d preprocessor embeddings, the online actor for the TD target actions, a straight-through clamp of the
smoothed actions, z mixing with B of the current (not next) batch states. Levers beyond the paper, each off
by default (`NEUTRAL`): an averaged actor for acting, fewer or more actor steps per F/B step.

Training is deterministic given `FBConfig.seed`: all sampling (batches, z, policy noise) draws from one
torch.Generator whose state is checkpointed, so an interrupted and resumed run ends with exactly the same
parameters as an uninterrupted one. A run may be continued on another machine, CPU type or code version
(`data/checkpoints/` travels in the artifact store, `cfb_lib.store`): every continuation is one "piece" of
the run, recorded in the checkpoint and the model file with its update range, code digest and machine
(`train_pieces`), and a continuation under changed training code is announced with a warning.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from cfb_lib import common
from cfb_lib.common import (EXTENDABLE_KEYS, check_not_longer, get_device, load_checkpoint,
                            save_checkpoint)
from cfb_lib.config import from_dict, to_dict
from cfb_lib.fb.losses import (actor_loss, fb_measure_loss, ortho_loss, sample_sphere,
                               sample_train_z, smooth_action)
from cfb_lib.fb.model import (ACTIONS, GREEDY_GRID, MODEL_FORMAT, PIECE_KEYS, Actor, BackwardMap,  # noqa: F401 (used below or by tests through cfb_lib.fb)
                              FBArch, FBModel, ForwardMap, _require, load_model, make_policy, mlp, orthogonal_init,
                              project_z, save_model, train_pieces)

LOSS_NAMES = ("fb_loss", "ortho_loss", "actor_loss")
DATA_KEYS = ("observation", "action", "next_observation")
CHECKPOINT_FORMAT = "cfb_lib.fb.checkpoint/1"
TRAINING_CODE = ("fb",)
"""the modules whose code (with what they import) a training piece records: `common.code_digest`"""
PIECES_FILE = "pieces.json"
"""beside the checkpoint: its pieces with their wall times, so a finished run stored without its training
state (model.pt, curve.csv, pieces.json) still says how it was made"""


# ----------------------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------------------


@dataclass
class FBConfig:
    """FB pre-training; defaults are the paper's Table 3 values (the `paper` profile)."""

    arch: FBArch = field(default_factory=FBArch)
    """network sizes"""
    lr: float = 1e-4
    """Adam learning rate of F, B and the actor (unless one of the three below is set)"""
    lr_f: float | None = None
    """learning rate of F (None: lr; metamotivo's maze config: 1e-4)"""
    lr_b: float | None = None
    """learning rate of B (None: lr; metamotivo's maze config: 1e-6)"""
    lr_actor: float | None = None
    """learning rate of the actor (None: lr; metamotivo's maze config: 1e-6)"""
    actor_ema: float = 0.0
    """Polyak coefficient of an averaged copy of the actor, kept beside the online one and used for acting
    (0: off, acting uses the online actor, the paper's); the averaged copy never enters training"""
    actor_every: int = 1
    """one actor step every this many F/B steps (TD3's policy delay; 1: every step, the paper's)"""
    actor_steps: int = 1
    """actor steps per actor update, on the same batch and z with fresh smoothing noise (1: the paper's)"""
    lr_decay_steps: int = 0
    """cosine decay of every learning rate over this many updates, then held (0: constant lr, the paper's)"""
    lr_decay_to: float = 0.1
    """learning-rate multiplier reached at lr_decay_steps (with lr_decay_steps > 0)"""
    grad_clamp: float | None = None
    """clamp every gradient element of F, B and the actor to +-grad_clamp before Adam (None: off; zero-shot-rl: 1)"""
    init: str = "orthogonal"
    """weight init: 'orthogonal' (orthogonal weights, zero biases: the public FB code's, which the paper leaves open) or 'default' (PyTorch's)"""
    target_heads: str = "min"
    """FB target from the two target F heads: 'min' (the paper's) or 'mean' (metamotivo; the actor still uses min)"""
    standardize_obs: bool = False
    """networks see observations z-scored with the train data's mean and std (stored in the model; paper: raw)"""
    batch_size: int = 512
    """transitions per update (the paper halves zero-shot-rl's 1024)"""
    discount: float = 0.99
    """discount factor gamma (0.99 for the maze)"""
    tau: float = 0.01
    """Polyak coefficient of the target F and B: target <- (1 - tau) target + tau online"""
    ortho_coef: float = 1.0
    """weight of B's orthonormality loss"""
    z_mix_ratio: float = 0.5
    """probability that a training z is B(s) of a batch state instead of uniform on the sphere"""
    policy_noise: float = 0.2
    """std of the Gaussian policy-smoothing noise (TD3 style)"""
    noise_clip: float = 0.3
    """the smoothing noise is clipped to [-noise_clip, noise_clip]"""
    num_steps: int = 1_000_000
    """gradient updates"""
    inference_labels: int = 10_000
    """reward-labelled transitions used to infer z at test time (Eq. 3)"""
    log_every: int = 1_000
    """append the mean losses since the last log to the learning curve every this many updates"""
    eval_every: int = 20_000
    """call eval_fn every this many updates (0: never)"""
    checkpoint_every: int = 10_000
    """write a resumable checkpoint every this many updates (0: only at the end)"""
    compile: bool = False
    """torch.compile the update's two loss computations (same algorithm and random draws, float-rounding
    differences); a run may switch it on or off when resumed"""
    snapshot_every: int = 0
    """also keep the model every this many updates (`model_<update>.pt` in the run folder; 0: none), for
    studies along training such as the true-Δr ceiling against updates"""
    bf16: bool = False
    """run the network forward passes under bfloat16 autocast (losses and optimiser stay in fp32)"""
    device: str = "auto"
    """'auto' (CUDA when available), 'cpu' or 'cuda'"""
    seed: int = 0
    """seeds the network initialisation and the training generator"""

    def __post_init__(self) -> None:
        if isinstance(self.arch, dict):
            self.arch = from_dict(FBArch, self.arch, "arch")
        _require(isinstance(self.arch, FBArch), "arch", "must be an FBArch", self.arch)
        for name in ("lr", "lr_f", "lr_b", "lr_actor", "grad_clamp"):
            v = getattr(self, name)
            if v is not None or name == "lr":
                _require(v > 0 and math.isfinite(v), name, "must be a positive number", v)
        _require(0.0 <= self.actor_ema < 1.0, "actor_ema", "must be in [0, 1) (0: off)", self.actor_ema)
        for name in ("actor_every", "actor_steps"):
            v = getattr(self, name)
            _require(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name, "must be an integer >= 1", v)
        _require(self.lr_decay_steps >= 0, "lr_decay_steps", "must be >= 0 (0: constant lr)", self.lr_decay_steps)
        _require(0.0 <= self.lr_decay_to <= 1.0, "lr_decay_to", "must be in [0, 1]", self.lr_decay_to)
        _require(self.init in ("default", "orthogonal"), "init", "must be 'default' or 'orthogonal'", self.init)
        _require(self.target_heads in ("min", "mean"), "target_heads", "must be 'min' or 'mean'", self.target_heads)
        _require(self.batch_size >= 2, "batch_size", "must be >= 2 (the FB loss uses off-diagonal pairs)", self.batch_size)
        _require(0.0 <= self.discount < 1.0, "discount", "must be in [0, 1)", self.discount)
        _require(0.0 < self.tau <= 1.0, "tau", "must be in (0, 1]", self.tau)
        _require(self.ortho_coef >= 0.0, "ortho_coef", "must be >= 0", self.ortho_coef)
        _require(0.0 <= self.z_mix_ratio <= 1.0, "z_mix_ratio", "must be in [0, 1]", self.z_mix_ratio)
        _require(self.policy_noise >= 0.0, "policy_noise", "must be >= 0", self.policy_noise)
        _require(self.noise_clip >= 0.0, "noise_clip", "must be >= 0", self.noise_clip)
        _require(self.num_steps >= 1, "num_steps", "must be >= 1", self.num_steps)
        _require(self.inference_labels >= 1, "inference_labels", "must be >= 1", self.inference_labels)
        _require(self.log_every >= 1, "log_every", "must be >= 1", self.log_every)
        _require(self.eval_every >= 0, "eval_every", "must be >= 0", self.eval_every)
        _require(self.checkpoint_every >= 0, "checkpoint_every", "must be >= 0", self.checkpoint_every)
        _require(self.snapshot_every >= 0, "snapshot_every", "must be >= 0", self.snapshot_every)
        _require(self.device in ("auto", "cpu", "cuda") or self.device.startswith("cuda:"), "device",
                 "must be 'auto', 'cpu' or 'cuda'", self.device)


# ----------------------------------------------------------------------------------------------------------
# Agent: one update = FB step -> actor step -> Polyak
# ----------------------------------------------------------------------------------------------------------


class FBAgent:
    """FBModel plus target networks and optimisers; `update` is one training step."""

    def __init__(self, cfg: FBConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):  # deterministic init, global RNG untouched
            torch.manual_seed(cfg.seed)
            self.model = FBModel(cfg.arch)
            if cfg.init == "orthogonal":
                orthogonal_init(self.model)
        if cfg.actor_ema > 0:  # the averaged actor starts as the online one (no random draw: init unchanged)
            self.model.actor_avg = copy.deepcopy(self.model.actor).requires_grad_(False)
        self.model.to(self.device)
        self._updates = 0  # F/B steps so far (the actor_every phase; `train` sets it from the checkpoint's step)
        self._last_actor_loss = torch.zeros((), device=self.device)
        self.target_forward = copy.deepcopy(self.model.forward_map).requires_grad_(False)
        self.target_backward = copy.deepcopy(self.model.backward_map).requires_grad_(False)
        fb_params = [*self.model.forward_map.parameters(), *self.model.backward_map.parameters()]
        fused = self.device.type in ("cpu", "cuda")
        self.fb_opt = torch.optim.Adam(
            [{"params": list(self.model.forward_map.parameters()), "lr": cfg.lr_f or cfg.lr},
             {"params": list(self.model.backward_map.parameters()), "lr": cfg.lr_b or cfg.lr}], lr=cfg.lr, fused=fused)
        self.actor_opt = torch.optim.Adam(self.model.actor.parameters(), lr=cfg.lr_actor or cfg.lr, fused=fused)
        self._online = fb_params
        self._target = [*self.target_forward.parameters(), *self.target_backward.parameters()]
        self._base_lrs = [g["lr"] for opt in (self.fb_opt, self.actor_opt) for g in opt.param_groups]
        for name in ("_fb_losses", "_actor_loss"):
            fn = getattr(self, f"{name}_eager")
            setattr(self, name, torch.compile(fn, dynamic=False) if cfg.compile else fn)

    def set_lr(self, step: int) -> None:
        """Learning rates for the update after `step` updates: cosine from lr to lr * lr_decay_to over
        lr_decay_steps updates, then held. A function of the step only, so a resumed run is exact."""
        cfg = self.cfg
        if cfg.lr_decay_steps <= 0:
            return
        t = min(step, cfg.lr_decay_steps) / cfg.lr_decay_steps
        factor = cfg.lr_decay_to + (1.0 - cfg.lr_decay_to) * 0.5 * (1.0 + math.cos(math.pi * t))
        # param_groups are read anew each call: Optimizer.load_state_dict (resume) replaces their dicts
        groups = [g for opt in (self.fb_opt, self.actor_opt) for g in opt.param_groups]
        for g, base in zip(groups, self._base_lrs):
            g["lr"] = base * factor

    def _autocast(self):
        if not self.cfg.bf16:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def update(self, obs: Tensor, action: Tensor, next_obs: Tensor, generator: torch.Generator) -> Tensor:
        """One training step on a batch; returns the detached losses [fb_loss, ortho_loss, actor_loss]."""
        cfg, F, pi = self.cfg, self.model.forward_map, self.model.actor
        n, act_dim = action.shape
        # every random draw of the step, in one fixed order (z, then the two smoothing noises)
        with torch.no_grad(), self._autocast():
            z = sample_train_z(self.model.backward_map, obs, cfg.z_mix_ratio, generator)  # [n, d]
        noise = cfg.policy_noise * torch.randn(n, act_dim, generator=generator, device=generator.device)  # [n, a]
        noise_pi = cfg.policy_noise * torch.randn(n, act_dim, generator=generator, device=generator.device)  # [n, a]
        # extra actor steps draw their noise after the step's usual draws, so actor_steps = 1 keeps the stream
        extra = [cfg.policy_noise * torch.randn(n, act_dim, generator=generator, device=generator.device)
                 for _ in range(cfg.actor_steps - 1)]  # each [n, a]

        # FB update: measure loss + orthonormality, one Adam step on F and B.
        fb, ortho = self._fb_losses(obs, action, next_obs, z, noise)
        self.fb_opt.zero_grad(set_to_none=True)
        (fb + cfg.ortho_coef * ortho).backward()
        if cfg.grad_clamp is not None:
            nn.utils.clip_grad_value_(self._online, cfg.grad_clamp)
        self.fb_opt.step()

        # Actor update with the just-updated F, frozen: gradients only flow through the action. With
        # actor_every = m it runs on every m-th step only (the noise is drawn anyway, so the stream is the same).
        self._updates += 1
        loss_pi = self._last_actor_loss  # a skipped actor step reports the last one's loss
        if self._updates % cfg.actor_every == 0:
            F.requires_grad_(False)
            try:
                for eps in [noise_pi, *extra]:
                    loss_pi = self._actor_loss(obs, z, eps)
                    self.actor_opt.zero_grad(set_to_none=True)
                    loss_pi.backward()
                    if cfg.grad_clamp is not None:
                        nn.utils.clip_grad_value_(list(pi.parameters()), cfg.grad_clamp)
                    self.actor_opt.step()
            finally:
                F.requires_grad_(True)
            self._last_actor_loss = loss_pi.detach()

        # Polyak update of the target F and B: target <- target + tau (online - target).
        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, cfg.tau)
            if self.model.actor_avg is not None:  # the acting copy: avg <- avg + actor_ema (online - avg)
                torch._foreach_lerp_(list(self.model.actor_avg.parameters()), list(pi.parameters()), cfg.actor_ema)
        return torch.stack([fb.detach(), ortho.detach(), loss_pi.detach()])

    # The two graph-building computations of an update: tensors in, tensors out (`compile` compiles each).
    # Each network call gets its own autocast region so that autocast's weight cache never serves weights
    # from before an optimiser step.

    def _fb_losses_eager(self, obs: Tensor, action: Tensor, next_obs: Tensor, z: Tensor,
                         noise: Tensor) -> tuple[Tensor, Tensor]:
        """(measure loss, orthonormality loss) of a batch; the TD target has no gradient."""
        cfg, F, B, pi = self.cfg, self.model.forward_map, self.model.backward_map, self.model.actor
        with torch.no_grad():
            with self._autocast():
                next_mean = pi(next_obs, z)  # [n, a]
            next_action = smooth_action(next_mean, noise, cfg.noise_clip)  # [n, a]
            with self._autocast():
                target_F = self.target_forward(next_obs, next_action, z)  # [2, n, d]
                target_B = self.target_backward(next_obs)  # [n, d]
            target_Ms = target_F @ target_B.T  # [2, n, n]
            target_M = target_Ms.amin(dim=0) if cfg.target_heads == "min" else target_Ms.mean(dim=0)  # [n, n]
        with self._autocast():
            F_out = F(obs, action, z)  # [2, n, d]
            B_next = B(next_obs)  # [n, d], computed once for both losses
        M = F_out @ B_next.T  # [2, n, n]
        return fb_measure_loss(M, target_M, cfg.discount), ortho_loss(B_next)

    def _actor_loss_eager(self, obs: Tensor, z: Tensor, noise: Tensor) -> Tensor:
        """The actor's loss through the (frozen) forward map at its smoothed action."""
        with self._autocast():
            mean = self.model.actor(obs, z)  # [n, a]
            F_pi = self.model.forward_map(obs, smooth_action(mean, noise, self.cfg.noise_clip), z)  # [2, n, d]
        return actor_loss(F_pi, z)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "target_forward": self.target_forward.state_dict(),
                "target_backward": self.target_backward.state_dict(), "fb_opt": self.fb_opt.state_dict(),
                "actor_opt": self.actor_opt.state_dict(), "last_actor_loss": self._last_actor_loss.cpu()}

    def load_state_dict(self, state: dict) -> None:
        if "last_actor_loss" in state:  # older checkpoints: 0, the logged loss of a skipped actor step only
            self._last_actor_loss = state["last_actor_loss"].to(self.device)
        self.model.load_state_dict(state["model"])
        self.target_forward.load_state_dict(state["target_forward"])
        self.target_backward.load_state_dict(state["target_backward"])
        self.fb_opt.load_state_dict(state["fb_opt"])
        self.actor_opt.load_state_dict(state["actor_opt"])


# ----------------------------------------------------------------------------------------------------------
# Training loop
# ----------------------------------------------------------------------------------------------------------


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


NEUTRAL = {"actor_ema": 0.0, "actor_every": 1, "actor_steps": 1, "arch.fourier_freqs": []}
"""settings added after runs were stored (dotted paths reach `arch`), at the value that leaves training as it
was: left out of run keys and config checks at that value, so the stored runs keep their folders and resume"""


def config_key(cfg_dict: dict, prefix: str = "") -> dict:
    """The config as it keys a run: `NEUTRAL` settings at their neutral value left out (tuples compare as the
    lists a config read back from JSON holds)."""
    out = {}
    for k, v in cfg_dict.items():
        path = prefix + k
        if isinstance(v, dict):
            out[k] = config_key(v, path + ".")
        elif not (path in NEUTRAL and (list(v) if isinstance(v, tuple) else v) == NEUTRAL[path]):
            out[k] = v
    return out


def _config_diff(saved: dict, cfg: FBConfig) -> list[str]:
    a, b = _flat(config_key(saved)), _flat(config_key(to_dict(cfg)))
    for k in EXTENDABLE_KEYS:  # a longer run continues a shorter one
        a.pop(k, None), b.pop(k, None)
    return [f"{k}: checkpoint {a.get(k, '<missing>')!r} != config {b.get(k, '<missing>')!r}"
            for k in sorted(set(a) | set(b)) if a.get(k, "<missing>") != b.get(k, "<missing>")]


def write_curve(path, curve: list[dict]) -> Path:
    """Learning curve as CSV (step, losses, then eval columns in first-seen order), atomically."""
    return common.write_curve(path, curve, ["step", *LOSS_NAMES])


def run_pieces(run_dir) -> list[dict]:
    """The training pieces of a run folder (`train_pieces`, wall times included): from its checkpoint, or
    from `PIECES_FILE` where a finished run is kept without its training state."""
    run_dir = Path(run_dir)
    if (run_dir / "checkpoint.pt").exists():
        return train_pieces(run_dir / "checkpoint.pt")
    if (run_dir / PIECES_FILE).exists():
        return [dict(p) for p in common.read_json(run_dir / PIECES_FILE)]
    raise FileNotFoundError(f"{run_dir}: neither checkpoint.pt nor {PIECES_FILE}: not an FB run folder")


def finished_run(cfg: FBConfig, out_dir) -> FBModel | None:
    """The model of a finished run kept without its checkpoint (model.pt, curve.csv, pieces.json ending at
    `cfg.num_steps`), or None where the folder holds no such run. A kept run asked for more updates is an
    error naming what is missing, never a silent restart from update 0."""
    out_dir = Path(out_dir)
    if (out_dir / "checkpoint.pt").exists() or not (out_dir / "model.pt").exists():
        return None
    if not (out_dir / PIECES_FILE).exists() or not (out_dir / "curve.csv").exists():
        return None
    done = max((p["to"] for p in run_pieces(out_dir)), default=0)
    if done == cfg.num_steps:
        return load_model(out_dir / "model.pt")
    raise FileNotFoundError(
        f"{out_dir} holds a finished run of {done} updates kept without its training state (checkpoint.pt), so it "
        f"cannot be trained to num_steps = {cfg.num_steps}: restore checkpoint.pt from the commit that stored it "
        "(docs/runs.md), or train in a fresh folder")


def data_fingerprint(data: dict[str, np.ndarray]) -> str:
    """Fingerprint of the arrays FB trains on (observation, action, next_observation as float32)."""
    return common.data_fingerprint({k: np.asarray(data[k], dtype=np.float32) for k in DATA_KEYS})


def stage_run_dir(cfg: FBConfig, data: dict[str, np.ndarray], root: str | Path = "data/checkpoints") -> Path:
    """The fb@<seed> stage's checkpoint folder: keyed on the config (`num_steps` aside) and the data's content."""
    return common.run_dir(root, f"fb_seed{cfg.seed}", config_key(to_dict(cfg)), data_fingerprint(data))


def _dataset(cfg: FBConfig, data: dict, device: torch.device) -> dict[str, Tensor]:
    dims = {"observation": cfg.arch.obs_dim, "action": cfg.arch.action_dim, "next_observation": cfg.arch.obs_dim}
    out, n = {}, None
    for key in DATA_KEYS:
        if key not in data:
            raise KeyError(f"dataset has no {key!r} array (keys: {sorted(data)})")
        arr = np.asarray(data[key], dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] != dims[key] or arr.shape[0] == 0 or (n is not None and arr.shape[0] != n):
            raise ValueError(f"dataset {key!r} has shape {arr.shape}, expected [N, {dims[key]}] with the same N >= 1")
        if not np.isfinite(arr).all():
            raise ValueError(f"dataset {key!r} holds {int((~np.isfinite(arr)).any(1).sum())} rows with NaN or inf")
        n = arr.shape[0]
        out[key] = torch.as_tensor(arr, device=device)
    return out


def train(cfg: FBConfig, data: dict[str, np.ndarray], out_dir, *, eval_fn: Callable[[FBModel, int], dict] | None = None,
          progress: bool = True, stop_after: int | None = None) -> FBModel:
    """Offline FB pre-training on `data` (observation, action, next_observation); resumes from out_dir/checkpoint.pt.

    Writes out_dir/curve.csv (every log_every and eval_every updates), out_dir/checkpoint.pt (every
    checkpoint_every updates and at the end) and out_dir/model.pt (when num_steps are done). `eval_fn(model,
    step) -> {name: value}` is called every eval_every updates. `stop_after=k` stops once k updates are done
    (counted from the start of training, not of this call), after writing a checkpoint. The checkpoint
    records the `data_fingerprint` of `data`; one made on other data is refused, never resumed (key out_dir
    on the fingerprint with `common.run_dir` to get a fresh folder instead).
    """
    out_dir = Path(out_dir)
    kept = finished_run(cfg, out_dir)
    if kept is not None:
        return kept
    device = get_device(cfg.device)
    ds = _dataset(cfg, data, device)
    fingerprint = data_fingerprint(data)
    n_data = ds["observation"].shape[0]
    agent = FBAgent(cfg, device)
    if cfg.standardize_obs:  # the networks train on z-scored observations; the model keeps the statistics
        agent.model.obs_loc.copy_(ds["observation"].mean(0))
        agent.model.obs_scale.copy_(ds["observation"].std(0).clamp_min(1e-6))
    if cfg.standardize_obs or cfg.arch.fourier_freqs:  # encoded once: the networks see model.encode(obs)
        ds["observation"] = agent.model.encode(ds["observation"])  # [N, arch.input_dim]
        ds["next_observation"] = agent.model.encode(ds["next_observation"])
    gen = torch.Generator(device=device)
    gen.manual_seed(cfg.seed)
    step, curve = 0, []
    loss_sum = torch.zeros(len(LOSS_NAMES), device=device)  # sums since the last log
    loss_count = 0

    ckpt_path = out_dir / "checkpoint.pt"
    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path, map_location="cpu")
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt_path}: not an FB checkpoint (expected format {CHECKPOINT_FORMAT!r})")
        diff = _config_diff(state["config"], cfg)
        if diff:
            raise ValueError(f"{ckpt_path} was written with a different config; delete it to start afresh. "
                             f"Differences: {'; '.join(diff)}")
        if state.get("data") != fingerprint:
            raise ValueError(f"{ckpt_path} was trained on other data (fingerprint {state.get('data')}, this data "
                             f"{fingerprint}); it is not resumed: train in a folder keyed on the data "
                             "(common.run_dir(..., fb.data_fingerprint(data)))")
        agent.load_state_dict(state["agent"])
        gen.set_state(state["generator"])
        step, curve = state["step"], list(state["curve"])
        agent._updates = step
        check_not_longer(ckpt_path, step, cfg.num_steps)
        loss_sum.copy_(state["loss_sum"])
        loss_count = state["loss_count"]
        pieces = [dict(p) for p in state.get("pieces", [])]
    else:
        pieces = []
    code = common.code_digest(TRAINING_CODE)
    if pieces and pieces[-1].get("code") != code and step < cfg.num_steps:
        warnings.warn(f"{ckpt_path}: continuing at update {step} a run whose updates up to there were made by "
                      f"other training code (digest {pieces[-1].get('code')}, now {code}); the model file lists "
                      "every piece (fb.train_pieces)", stacklevel=2)
    piece = {"from": step, "to": step, "code": code, **common.machine_info(),
             "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "seconds": 0.0}
    t_start = time.perf_counter()

    def all_pieces() -> list[dict]:
        return pieces + [piece] if piece["to"] > piece["from"] else list(pieces)

    def checkpoint() -> None:
        piece.update(to=step, seconds=round(time.perf_counter() - t_start, 1))
        save_checkpoint(ckpt_path, {"format": CHECKPOINT_FORMAT, "config": to_dict(cfg), "data": fingerprint,
                                    "step": step, "agent": agent.state_dict(), "generator": gen.get_state(),
                                    "curve": curve, "loss_sum": loss_sum.cpu(), "loss_count": loss_count,
                                    "pieces": all_pieces()})
        common.write_json(out_dir / PIECES_FILE, all_pieces())

    # Non-finite losses are tracked on the device (first bad step per loss) and checked at log time.
    bad_step = torch.full((len(LOSS_NAMES),), -1, dtype=torch.long, device=device)
    bad_value = torch.zeros(len(LOSS_NAMES), device=device)

    def check_finite() -> None:
        steps = bad_step.tolist()
        if max(steps) >= 0:
            values = bad_value.tolist()
            what = ", ".join(f"{name} = {values[i]} at step {steps[i]}"
                             for i, name in enumerate(LOSS_NAMES) if steps[i] >= 0)
            raise FloatingPointError(f"FB training diverged: non-finite loss ({what}); lower lr or check the data")

    if stop_after is not None and stop_after < 1:
        raise ValueError(f"stop_after must be >= 1, got {stop_after}")
    end = cfg.num_steps if stop_after is None else min(cfg.num_steps, stop_after)
    bar = tqdm(total=cfg.num_steps, initial=step, disable=not progress, desc="FB", dynamic_ncols=True)
    model = agent.model
    try:
        while step < end:
            idx = torch.randint(n_data, (cfg.batch_size,), generator=gen, device=device)  # [batch]
            agent.set_lr(step)
            losses = agent.update(ds["observation"][idx], ds["action"][idx], ds["next_observation"][idx], gen)
            step += 1
            new_bad = ~torch.isfinite(losses) & (bad_step < 0)
            bad_step.masked_fill_(new_bad, step)
            bad_value.copy_(torch.where(new_bad, losses, bad_value))
            loss_sum += losses
            loss_count += 1
            bar.update(1)

            row = {}
            if step % cfg.log_every == 0 or step == cfg.num_steps:
                check_finite()
                row.update(zip(LOSS_NAMES, (loss_sum / loss_count).tolist()))
                loss_sum.zero_()
                loss_count = 0
                bar.set_postfix({k[:-5]: f"{v:.3g}" for k, v in row.items()})
            if eval_fn is not None and cfg.eval_every and step % cfg.eval_every == 0:
                with torch.no_grad():
                    row.update({k: float(v) for k, v in eval_fn(model, step).items()})
            if row:
                curve.append({"step": step, **row})
                write_curve(out_dir / "curve.csv", curve)
            if cfg.snapshot_every and step % cfg.snapshot_every == 0:
                piece.update(to=step, seconds=round(time.perf_counter() - t_start, 1))
                save_model(model, out_dir / f"model_{step}.pt", all_pieces())
            if (cfg.checkpoint_every and step % cfg.checkpoint_every == 0) or step == end:
                check_finite()
                checkpoint()
    finally:
        bar.close()

    if step >= cfg.num_steps:
        if not (out_dir / "curve.csv").exists():
            write_curve(out_dir / "curve.csv", curve)
        save_model(model, out_dir / "model.pt", all_pieces())
    return model
