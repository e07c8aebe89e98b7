"""DARC-style context classifiers: the reward correction Δr(s, a, s') of Contextual FB.

Two MLPs tell the train context (label 0) from a test context (label 1):

    f_sa(s, a)          -> 2 logits,  q_sa    = softmax(f_sa(s, a))                       (paper Eq. 7)
    f_trans(s, a, s')   -> 2 logits,  q_trans = softmax(f_trans(s, a, s') + f_sa(s, a))   (paper Eq. 8)

The transition classifier uses DARC's residual parameterisation, so the gradients of its loss also flow
into f_sa. Both are trained together on balanced batches with L = CE(q_trans) + CE(q_sa) (Eqs. 9-10).
The reward correction is DARC's

    Δr = [log p(test|s,a,s') - log p(train|s,a,s')] - [log p(test|s,a) - log p(train|s,a)].

Eq. 6 as printed in the paper reads "- log p(train|s,a)" for the last term; that is a sign slip (with
it Δr would not be a log density ratio), so DARC's form above is used. With the residual form and the
noise off, Δr equals f_trans[:, 1] - f_trans[:, 0] exactly: the SA head cancels and only matters for
training. `ContextClassifier.delta_r` still computes it through the log-probabilities.

`delta_r_form: full` reads Δr = log q_trans(test) - log q_trans(train) instead, the log-ratio of the joint
densities p_test(s, a, s') / p_train(s, a, s') under balanced batches. The residual form subtracts the SA
log-ratio, so it is unidentified where the test data has no support for (s, a); in MuJoCo's discrete step
every transition the obstacles change starts inside the (ball-inflated) obstacle, exactly there. The full
form keeps the SA term, which is low there, but also the (s, a) density ratio of the two datasets'
behaviours; measured, it ranks the changed transitions at most slightly better and is noisier elsewhere
(docs/cfb_study.md). `trans_input: delta` feeds f_trans (s, a, s' - s).

Input noise and standardisation (a recorded deviation): the paper applies Gaussian noise with σ = 1
to the classifier inputs. In raw units σ = 1 is about three times the arena's half-width (positions lie in
±0.29 m, velocities are ≲ 0.1 m/s), so the noise would wash out the signal and leave near-chance
classifiers. We therefore z-score s, a and s' with statistics of the TRAIN-context data first (stored as
module buffers, so they are saved and loaded with the weights) and keep σ = 1 in standardised units.
Both choices are parameters (`ClassifierConfig.standardize`, `ClassifierConfig.noise_std`). As in DARC,
the noise is drawn independently for the SA input and for the SAS input, and only in training mode.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from cfb_lib.common import data_fingerprint, get_device, load_checkpoint, save_checkpoint
from cfb_lib.config import from_dict

TRAIN_LABEL = 0
"""Class index of the train context (DARC's source / simulator domain)."""
TEST_LABEL = 1
"""Class index of the test context (DARC's target / real domain)."""

_KEYS = ("observation", "action", "next_observation")
_FORMAT = "cfb_lib.classifiers/1"


@dataclass
class ClassifierConfig:
    """Context-classifier hyper-parameters; the defaults are the paper's Table 2 (the `paper` profile)."""

    hidden: int = 256
    """Hidden units per layer of both MLPs (Table 2: 256)."""
    layers: int = 2
    """Hidden layers of both MLPs, ReLU activations (Table 2: 2)."""
    lr: float = 3e-4
    """Adam learning rate for both classifiers (Table 2: 3e-4)."""
    batch_size: int = 256
    """Rows per update, balanced: half train-context, half test-context rows (Table 2: 256)."""
    num_steps: int = 10_000
    """Number of gradient updates (Table 2: 1e4 learning steps)."""
    max_train_transitions: int = 1_000_000
    """At most this many train-context rows are used, a seeded uniform subsample (Table 2: 1e6)."""
    noise_std: float = 1.0
    """Std of the Gaussian input noise, training only, in standardised units when `standardize` (B.1: 1)."""
    standardize: bool = True
    """Z-score s, a, s' with train-context statistics before the noise (our deviation, see module doc)."""
    delta_r_form: str = "residual"
    """Δr read off the classifiers: residual (Eq. 6, DARC: trans log-ratio minus SA log-ratio) or full (the
    trans log-ratio alone = log p_test(s,a,s') / p_train(s,a,s'); docs/cfb_study.md)"""
    trans_input: str = "next_state"
    """What f_trans sees besides (s, a): next_state (s', the paper) or delta (s' - s)."""
    device: str = "auto"
    """Torch device: 'auto' (CUDA when available), 'cpu' or 'cuda'."""
    seed: int = 0
    """Seed of the torch Generators behind initialisation, subsampling, hold-out split, batches and noise."""
    log_every: int = 100
    """Record the loss curve and refresh the progress bar every this many updates."""

    def __post_init__(self) -> None:
        positive = {
            "hidden": self.hidden,
            "layers": self.layers,
            "num_steps": self.num_steps,
            "max_train_transitions": self.max_train_transitions,
            "log_every": self.log_every,
        }
        for name, value in positive.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.batch_size, int) or isinstance(self.batch_size, bool) or self.batch_size < 2 \
                or self.batch_size % 2:
            raise ValueError(f"batch_size must be an even integer >= 2 (half per context), got {self.batch_size!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        if not (isinstance(self.noise_std, (int, float)) and math.isfinite(self.noise_std) and self.noise_std >= 0):
            raise ValueError(f"noise_std must be a finite number >= 0, got {self.noise_std!r}")
        if not isinstance(self.standardize, bool):
            raise ValueError(f"standardize must be true or false, got {self.standardize!r}")
        if self.device not in ("auto", "cpu", "cuda") and not str(self.device).startswith("cuda:"):
            raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {self.device!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        check_form(self.delta_r_form)
        if self.trans_input not in TRANS_INPUTS:
            raise ValueError(f"trans_input must be one of {', '.join(TRANS_INPUTS)}, got {self.trans_input!r}")


DELTA_R_FORMS = ("residual", "full")
"""Δr forms: residual = Eq. 6 (DARC); full = the transition classifier's log-ratio without the SA term"""
TRANS_INPUTS = ("next_state", "delta")


def check_form(form: str) -> str:
    """`form` if it is one of DELTA_R_FORMS, else a ValueError naming the choices."""
    if form not in DELTA_R_FORMS:
        raise ValueError(f"delta_r_form must be one of {', '.join(DELTA_R_FORMS)}, got {form!r}")
    return form


# ---------------------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------------------


def _mlp(in_dim: int, hidden: int, layers: int, out_dim: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


def _reset_linear(module: nn.Module, generator: torch.Generator) -> None:
    """PyTorch's default nn.Linear initialisation, drawn from `generator` instead of the global RNG."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
            bound = 1.0 / math.sqrt(m.in_features)
            nn.init.uniform_(m.bias, -bound, bound, generator=generator)


def _as_tensor(x: Any, device: torch.device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device=device, dtype=torch.float32)
    return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)


class ContextClassifier(nn.Module):
    """f_sa(s, a) and residual f_trans(s, a, s'), with train-context standardisation buffers.

    With `generator`, the weights are initialised from it (PyTorch's default nn.Linear scheme) and the
    global RNG is not touched; without it, PyTorch's usual global-RNG initialisation is used.

    Noise (std `noise_std`) is added to the standardised inputs only while the module is in training mode.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: ClassifierConfig | None = None, *,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else ClassifierConfig()
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        cfg = self.config
        if generator is None:  # PyTorch's default initialisation from the global RNG
            self.f_sa = _mlp(self.obs_dim + self.action_dim, cfg.hidden, cfg.layers)
            self.f_trans = _mlp(2 * self.obs_dim + self.action_dim, cfg.hidden, cfg.layers)
        else:  # the same initialisation drawn from `generator`; the global RNG is left as it was
            with torch.random.fork_rng(devices=[]):
                self.f_sa = _mlp(self.obs_dim + self.action_dim, cfg.hidden, cfg.layers)
                self.f_trans = _mlp(2 * self.obs_dim + self.action_dim, cfg.hidden, cfg.layers)
            _reset_linear(self, generator)
        self.data_fingerprint: str | None = None
        """`common.data_fingerprint` of the (train, test) data it was trained on (set by train_classifiers)"""
        # Standardisation statistics (identity until `set_standardization` is called).
        for name, dim in (("obs", self.obs_dim), ("act", self.action_dim), ("next_obs", self.obs_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    @property
    def device(self) -> torch.device:
        return self.obs_mean.device

    @property
    def noise_std(self) -> float:
        return float(self.config.noise_std)

    def trans_target(self, obs: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """What f_trans sees of the next state [n, obs]: s' or s' - s (`config.trans_input`)."""
        return next_obs - obs if self.config.trans_input == "delta" else next_obs

    @torch.no_grad()
    def set_standardization(self, obs: Any, actions: Any, next_obs: Any) -> None:
        """Set the z-score statistics from TRAIN-context data (a dimension with ~zero spread keeps std 1).
        The `next_obs` buffers hold the statistics of `trans_target` (s' or s' - s)."""
        next_obs = self.trans_target(_as_tensor(obs, self.device), _as_tensor(next_obs, self.device))
        for name, x in (("obs", obs), ("act", actions), ("next_obs", next_obs)):
            t = _as_tensor(x, self.device).double()
            mean = t.mean(0)
            std = t.std(0, unbiased=False)
            std = torch.where(std > 1e-6, std, torch.ones_like(std))
            getattr(self, f"{name}_mean").copy_(mean.float())
            getattr(self, f"{name}_std").copy_(std.float())

    def raw_logits(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, *,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(f_sa(s,a), f_trans(s,a,s')), each [n, 2]; input noise only in training mode."""
        s = (obs - self.obs_mean) / self.obs_std
        a = (actions - self.act_mean) / self.act_std
        s2 = (self.trans_target(obs, next_obs) - self.next_obs_mean) / self.next_obs_std
        x_sa = torch.cat([s, a], dim=-1)
        x_sas = torch.cat([s, a, s2], dim=-1)
        if self.training and self.noise_std > 0:
            # Independent draws for the SA input and the SAS input (DARC's two GaussianNoise layers).
            x_sa = x_sa + self.noise_std * torch.randn(x_sa.shape, generator=generator, device=x_sa.device)
            x_sas = x_sas + self.noise_std * torch.randn(x_sas.shape, generator=generator, device=x_sas.device)
        return self.f_sa(x_sa), self.f_trans(x_sas)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, *,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits of q_sa and of q_trans: (f_sa, f_trans + f_sa), each [n, 2]."""
        sa, trans = self.raw_logits(obs, actions, next_obs, generator=generator)
        return sa, trans + sa

    def _eval_batched(self, fn, obs: Any, actions: Any, next_obs: Any, batch_size: int) -> torch.Tensor:
        was_training = self.training
        self.eval()
        try:
            n = len(obs)
            if not (len(actions) == n and len(next_obs) == n):
                raise ValueError(f"obs, actions and next_obs need the same number of rows, "
                                 f"got {len(obs)}, {len(actions)}, {len(next_obs)}")
            outs = []
            with torch.no_grad():
                for i in range(0, n, batch_size):
                    s = _as_tensor(obs[i:i + batch_size], self.device)
                    a = _as_tensor(actions[i:i + batch_size], self.device)
                    s2 = _as_tensor(next_obs[i:i + batch_size], self.device)
                    outs.append(fn(s, a, s2).cpu())
            if not outs:
                return fn(*(torch.zeros(0, d, device=self.device) for d in
                            (self.obs_dim, self.action_dim, self.obs_dim))).cpu()
            return torch.cat(outs)
        finally:
            self.train(was_training)

    def delta_r(self, obs: Any, actions: Any, next_obs: Any, *, batch_size: int = 65_536,
                form: str | None = None) -> torch.Tensor:
        """Reward correction Δr(s,a,s') as a float32 CPU Tensor [n]; eval mode, no noise, batched.

        residual: Δr = [log q_trans(test) - log q_trans(train)] - [log q_sa(test) - log q_sa(train)]
                  (Eq. 6, DARC form); full: Δr = log q_trans(test) - log q_trans(train).
        `form` defaults to `config.delta_r_form`. Accepts numpy arrays or tensors of shape [n, obs_dim],
        [n, action_dim], [n, obs_dim].
        """
        residual = check_form(form or self.config.delta_r_form) == "residual"

        def fn(s, a, s2):
            sa_logits, trans_logits = self(s, a, s2)
            lp_sa = F.log_softmax(sa_logits, dim=-1)
            lp_trans = F.log_softmax(trans_logits, dim=-1)
            out = lp_trans[:, TEST_LABEL] - lp_trans[:, TRAIN_LABEL]
            return out - (lp_sa[:, TEST_LABEL] - lp_sa[:, TRAIN_LABEL]) if residual else out

        return self._eval_batched(fn, obs, actions, next_obs, batch_size)

    def predict_proba(self, obs: Any, actions: Any, next_obs: Any, *,
                      batch_size: int = 65_536) -> tuple[torch.Tensor, torch.Tensor]:
        """(q_sa, q_trans) as CPU Tensors [n, 2] (column 0 = train, 1 = test); eval mode, no noise."""

        def fn(s, a, s2):
            sa_logits, trans_logits = self(s, a, s2)
            return torch.cat([F.softmax(sa_logits, -1), F.softmax(trans_logits, -1)], dim=-1)

        p = self._eval_batched(fn, obs, actions, next_obs, batch_size)
        return p[:, :2], p[:, 2:]


# ---------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------


def _check_data(data: dict, name: str) -> dict[str, np.ndarray]:
    if not isinstance(data, dict):
        raise TypeError(f"{name}: expected a dict with keys {_KEYS}, got {type(data).__name__}")
    missing = [k for k in _KEYS if k not in data]
    if missing:
        raise KeyError(f"{name}: missing key {missing[0]!r} (needs {', '.join(_KEYS)})")
    out = {k: np.asarray(data[k], dtype=np.float32) for k in _KEYS}
    n = len(out["observation"])
    for k, v in out.items():
        if v.ndim != 2:
            raise ValueError(f"{name}[{k!r}]: expected a 2-D array, got shape {v.shape}")
        if len(v) != n:
            raise ValueError(f"{name}[{k!r}]: {len(v)} rows, but 'observation' has {n}")
        if not np.isfinite(v).all():
            raise ValueError(f"{name}[{k!r}]: contains non-finite values")
    if out["next_observation"].shape[1] != out["observation"].shape[1]:
        raise ValueError(f"{name}: observation and next_observation widths differ")
    if n < 2:
        raise ValueError(f"{name}: needs at least 2 transitions, got {n}")
    return out


def _split(n: int, fraction: float, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Seeded (train_idx, heldout_idx); at least one training row is kept."""
    perm = torch.randperm(n, generator=generator)
    n_held = min(int(math.floor(fraction * n)), n - 1)
    return perm[n_held:], perm[:n_held]


def _balanced_accuracy(p_test: torch.Tensor, labels: torch.Tensor) -> tuple[float, float, float]:
    """(balanced accuracy, accuracy on train-context rows, accuracy on test-context rows) of p(test) > 0.5."""
    pred = (p_test > 0.5).long()
    acc0 = (pred[labels == TRAIN_LABEL] == TRAIN_LABEL).float().mean().item()
    acc1 = (pred[labels == TEST_LABEL] == TEST_LABEL).float().mean().item()
    return 0.5 * (acc0 + acc1), acc0, acc1


def train_classifiers(cfg: ClassifierConfig, train_data: dict, test_data: dict, *, progress: bool = True,
                      heldout_fraction: float = 0.1) -> tuple[ContextClassifier, dict]:
    """Train f_sa and the residual f_trans to tell train-context (0) from test-context (1) transitions.

    `train_data` / `test_data` hold float32 arrays 'observation' [N, obs], 'action' [N, act] and
    'next_observation' [N, obs]. At most `cfg.max_train_transitions` train rows are used (seeded subsample);
    a seeded `heldout_fraction` of each dataset is held out for balanced accuracy. Standardisation
    statistics come from the train-context training rows. All randomness comes from seeded torch
    Generators (the global RNG is left untouched). Returns (classifier in eval mode, metrics) where
    metrics has final_loss_sa / final_loss_trans (mean over the last `log_every` updates), heldout_acc_sa /
    heldout_acc_trans (balanced, noise off; None without a hold-out), train_batch_acc_sa / _trans (on the
    noisy training batches of the last window), loss_curve [(step, loss_sa, loss_trans)], sizes and timing.
    """
    if not isinstance(cfg, ClassifierConfig):
        raise TypeError(f"cfg must be a ClassifierConfig, got {type(cfg).__name__}")
    if not (0.0 <= heldout_fraction < 1.0):
        raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction!r}")
    tr = _check_data(train_data, "train_data")
    te = _check_data(test_data, "test_data")
    fingerprint = data_fingerprint({f"{name}.{k}": v for name, d in (("train", tr), ("test", te))
                                    for k, v in d.items()})
    for k in _KEYS:
        if tr[k].shape[1] != te[k].shape[1]:
            raise ValueError(f"train_data[{k!r}] has width {tr[k].shape[1]}, test_data[{k!r}] {te[k].shape[1]}")
    obs_dim, action_dim = tr["observation"].shape[1], tr["action"].shape[1]
    device = get_device(cfg.device)
    g_cpu = torch.Generator().manual_seed(cfg.seed)

    # Seeded subsample of the train context, then seeded hold-out splits of both datasets.
    n_available = len(tr["observation"])
    if n_available > cfg.max_train_transitions:
        keep = torch.randperm(n_available, generator=g_cpu)[: cfg.max_train_transitions].sort().values.numpy()
        tr = {k: v[keep] for k, v in tr.items()}
    idx_tr, held_tr = _split(len(tr["observation"]), heldout_fraction, g_cpu)
    idx_te, held_te = _split(len(te["observation"]), heldout_fraction, g_cpu)

    def rows(d: dict, idx: torch.Tensor) -> list[torch.Tensor]:
        i = idx.numpy()
        return [torch.as_tensor(d[k][i], device=device) for k in _KEYS]

    data0, data1 = rows(tr, idx_tr), rows(te, idx_te)  # label 0 (train context), label 1 (test context)

    clf = ContextClassifier(obs_dim, action_dim, cfg, generator=g_cpu).to(device)
    clf.data_fingerprint = fingerprint
    if cfg.standardize:
        clf.set_standardization(*data0)
    opt = torch.optim.Adam(clf.parameters(), lr=cfg.lr)

    g_dev = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    half = cfg.batch_size // 2
    labels = torch.cat([torch.full((half,), TRAIN_LABEL), torch.full((half,), TEST_LABEL)]).to(device)
    n0, n1 = len(data0[0]), len(data1[0])

    curve: list[tuple[int, float, float]] = []
    acc_win = torch.zeros(4, device=device)  # sums of loss_sa, loss_trans, acc_sa, acc_trans over the window
    win = 0
    window_means = (float("nan"),) * 4
    clf.train()
    t0 = time.perf_counter()
    bar = tqdm(range(1, cfg.num_steps + 1), desc="context classifiers", disable=not progress, leave=False)
    for step in bar:
        i0 = torch.randint(n0, (half,), generator=g_dev, device=device)
        i1 = torch.randint(n1, (half,), generator=g_dev, device=device)
        s, a, s2 = (torch.cat([x0[i0], x1[i1]]) for x0, x1 in zip(data0, data1))
        sa_logits, trans_logits = clf(s, a, s2, generator=g_dev)
        loss_sa = F.cross_entropy(sa_logits, labels)
        loss_trans = F.cross_entropy(trans_logits, labels)
        opt.zero_grad(set_to_none=True)
        (loss_trans + loss_sa).backward()
        opt.step()
        with torch.no_grad():
            acc_win += torch.stack([
                loss_sa.detach(), loss_trans.detach(),
                (sa_logits.argmax(-1) == labels).float().mean(), (trans_logits.argmax(-1) == labels).float().mean(),
            ])
        win += 1
        if step % cfg.log_every == 0 or step == cfg.num_steps:
            window_means = tuple((acc_win / win).tolist())
            curve.append((step, window_means[0], window_means[1]))
            acc_win.zero_()
            win = 0
            bar.set_postfix(loss_sa=f"{window_means[0]:.4f}", loss_trans=f"{window_means[1]:.4f}")
    bar.close()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - t0
    clf.eval()

    metrics: dict[str, Any] = {
        "final_loss_sa": window_means[0],
        "final_loss_trans": window_means[1],
        "train_batch_acc_sa": window_means[2],
        "train_batch_acc_trans": window_means[3],
        "heldout_acc_sa": None,
        "heldout_acc_trans": None,
        "heldout_acc_by_context": None,
        "heldout_delta_r_mean": None,
        "loss_curve": curve,
        "train_rows_available": n_available,
        "n_train_context_rows": n0,
        "n_test_context_rows": n1,
        "n_heldout_train_context": len(held_tr),
        "n_heldout_test_context": len(held_te),
        "num_steps": cfg.num_steps,
        "seconds": seconds,
        "ms_per_update": 1000.0 * seconds / cfg.num_steps,
        "device": str(device),
        "data_fingerprint": fingerprint,
    }
    if len(held_tr) and len(held_te):
        h0, h1 = [x.cpu() for x in rows(tr, held_tr)], [x.cpu() for x in rows(te, held_te)]
        s, a, s2 = (torch.cat([x0, x1]) for x0, x1 in zip(h0, h1))
        y = torch.cat([torch.full((len(held_tr),), TRAIN_LABEL), torch.full((len(held_te),), TEST_LABEL)])
        q_sa, q_trans = clf.predict_proba(s, a, s2)
        bal_sa, sa0, sa1 = _balanced_accuracy(q_sa[:, TEST_LABEL], y)
        bal_tr, tr0, tr1 = _balanced_accuracy(q_trans[:, TEST_LABEL], y)
        dr = clf.delta_r(s, a, s2)
        metrics.update(
            heldout_acc_sa=bal_sa,
            heldout_acc_trans=bal_tr,
            heldout_acc_by_context={"sa": {"train": sa0, "test": sa1}, "trans": {"train": tr0, "test": tr1}},
            heldout_delta_r_mean={"train": dr[y == TRAIN_LABEL].mean().item(),
                                  "test": dr[y == TEST_LABEL].mean().item()},
        )
    return clf, metrics


# ---------------------------------------------------------------------------------------------------------
# Persistence
# ---------------------------------------------------------------------------------------------------------


def save_classifier(clf: ContextClassifier, path: str | Path) -> Path:
    """Save weights, standardisation buffers, sizes, the config (as a plain dict) and the fingerprint of the
    training data, atomically."""
    state = {
        "format": _FORMAT,
        "config": dataclasses.asdict(clf.config),
        "obs_dim": clf.obs_dim,
        "action_dim": clf.action_dim,
        "state_dict": {k: v.detach().cpu() for k, v in clf.state_dict().items()},
        "data": clf.data_fingerprint,
    }
    return save_checkpoint(path, state)


def load_classifier(path: str | Path, device: str | torch.device | None = None) -> ContextClassifier:
    """Load a classifier saved by `save_classifier` (weights_only=True), in eval mode.

    `device` defaults to the saved config's device setting ('auto' picks CUDA when available); a checkpoint
    saved with device 'cuda' loads on the CPU where no GPU is present.
    """
    state = load_checkpoint(path)
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise ValueError(f"{path}: not a context-classifier checkpoint (format {_FORMAT!r} expected)")
    cfg = from_dict(ClassifierConfig, state["config"], "classifier")
    clf = ContextClassifier(state["obs_dim"], state["action_dim"], cfg, generator=torch.Generator().manual_seed(0))
    clf.load_state_dict(state["state_dict"])
    clf.data_fingerprint = state.get("data")
    if device is None:
        device = get_device(cfg.device if (cfg.device == "cpu" or torch.cuda.is_available()) else "cpu")
    dev = torch.device(device)
    return clf.to(dev).eval()
