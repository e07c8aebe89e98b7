"""Contextual FB (CFB): relabel train-context rewards with the classifiers' Δr, then infer z as FB does.

For a task with reward r and K reward-labelled train-context transitions (s_k, a_k, s'_k, r_k):

    vanilla FB:  z = sqrt(d) · normalize( mean_k  r_k            · B(s'_k) )                 (paper Eq. 3)
    CFB:         z = sqrt(d) · normalize( mean_k (r_k + Δr_k)    · B(s'_k) ),  Δr_k = Δr(s_k, a_k, s'_k)

with Δr from the context classifiers (`cfb_lib.classifiers`, Eq. 6 in DARC's form). A large negative Δr
marks a transition that is possible in the train context but not in the test context, so its B(s') is
pushed out of z and the policy π(·, z) avoids it.

Train context: there Δr = 0 by definition (both "datasets" come from the same dynamics), so FB and CFB
are identical (the paper's note under Table 1). Callers pass `classifier=None` for the train context,
which is exactly vanilla FB; no classifier is trained against the train context itself.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

if TYPE_CHECKING:
    from cfb_lib.data import Dataset


class TaskInferenceModel(Protocol):
    """What `infer_task` needs of an FB model."""

    def infer_z(self, next_obs: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        """z = sqrt(d) · normalize(mean_k r_k B(s'_k)) from next_obs [K, obs] and rewards [K]; returns [d]."""
        ...


class DeltaRClassifier(Protocol):
    """What `infer_task` needs of a context classifier (`cfb_lib.classifiers.ContextClassifier`)."""

    def delta_r(self, obs: Any, actions: Any, next_obs: Any) -> torch.Tensor:
        """Δr(s, a, s') for n transitions; returns [n]."""
        ...


def relabel(rewards: np.ndarray, delta_r: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """CFB rewards r + scale · Δr, float32 [K] (DARC's delta_r_scale; the paper uses 1)."""
    r = np.asarray(rewards, dtype=np.float32)
    d = np.asarray(delta_r, dtype=np.float32)
    if r.ndim != 1 or d.shape != r.shape:
        raise ValueError(f"rewards and delta_r must both have shape [K], got {r.shape} and {d.shape}")
    if not np.isfinite(d).all():
        raise ValueError("delta_r contains non-finite values")
    return (r + np.float32(scale) * d).astype(np.float32)


def _model_device(model: Any) -> torch.device:
    """Device of the model's first parameter; CPU for a model without parameters."""
    params = getattr(model, "parameters", None)
    if callable(params):
        try:
            return next(iter(params())).device
        except StopIteration:
            pass
    return torch.device("cpu")


def delta_r_values(classifier: DeltaRClassifier, obs: Any, actions: Any, next_obs: Any) -> np.ndarray:
    """Δr(s, a, s') of n transitions as a numpy array [n], whatever the classifier returns."""
    dr = classifier.delta_r(obs, actions, next_obs)
    return (dr.detach().cpu().numpy() if isinstance(dr, torch.Tensor) else np.asarray(dr)).reshape(-1)


def infer_task(model: TaskInferenceModel, next_obs: np.ndarray, rewards: np.ndarray, *,
               classifier: DeltaRClassifier | None = None, obs: np.ndarray | None = None,
               actions: np.ndarray | None = None, delta_r_scale: float = 1.0) -> tuple[torch.Tensor, np.ndarray]:
    """Infer the task vector z from K reward-labelled train-context transitions.

    Vanilla FB when `classifier` is None (rewards used unchanged; use this for the train context, where
    Δr = 0); CFB otherwise, with rewards r + delta_r_scale · Δr(s, a, s') (needs `obs` and `actions`).
    Arrays are numpy: next_obs [K, obs], rewards [K], obs [K, obs], actions [K, act]. They are sent to the
    model's device. Returns (z [d] from `model.infer_z`, the rewards used as a float32 numpy array [K]).
    """
    s2 = np.asarray(next_obs, dtype=np.float32)
    r = np.asarray(rewards, dtype=np.float32)
    if s2.ndim != 2 or r.ndim != 1 or len(r) != len(s2):
        raise ValueError(f"next_obs must be [K, obs] and rewards [K], got {s2.shape} and {r.shape}")
    if len(r) == 0:
        raise ValueError("infer_task needs at least one reward-labelled transition")
    if not np.isfinite(r).all():
        raise ValueError("rewards contain non-finite values")
    if classifier is None:
        used = r.copy()
    else:
        if obs is None or actions is None:
            raise ValueError("CFB (classifier given) needs obs and actions to compute Δr(s, a, s')")
        s = np.asarray(obs, dtype=np.float32)
        a = np.asarray(actions, dtype=np.float32)
        if len(s) != len(r) or len(a) != len(r):
            raise ValueError(f"obs ({len(s)}), actions ({len(a)}) and rewards ({len(r)}) need the same K")
        used = relabel(r, delta_r_values(classifier, s, a, s2), delta_r_scale)
    device = _model_device(model)
    with torch.no_grad():
        z = model.infer_z(torch.as_tensor(s2, device=device), torch.as_tensor(used, device=device))
    return z, used


@dataclasses.dataclass
class CFBConfig:
    """The CFB evaluation stage: which tasks, and the ablation on one test context."""

    delta_r_scale: float = 1.0
    """weight of Δr in r + scale * Δr (the paper: 1)"""
    ablation_context: str = "top_left"
    """test context of the ablation"""
    ablation_noise: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.1, 1.0])
    """classifier input-noise stds of the ablation"""
    ablation_steps: int = 10_000
    """classifier updates of each ablation run"""
    ablation_labels: list[int] = dataclasses.field(default_factory=lambda: [1_000, 10_000, 100_000])
    """numbers of labelled transitions K of the ablation"""
    oracle_penalties: list[float] = dataclasses.field(default_factory=lambda: [1.0, 10.0, 100.0])
    """diagnostic ceiling: Δr = -penalty on labels the test context's true dynamics forbid (DynamicsOracle),
    one CFB evaluation per penalty; the largest one also draws the trajectories"""
    scale_ablation: list[float] = dataclasses.field(default_factory=lambda: [0.1, 0.3, 1.0, 3.0])
    """delta_r_scale values of the Δr-weight ablation in every test context (the paper's method: 1)"""
    dataset_sizes: list[int] = dataclasses.field(default_factory=lambda: [1_000, 3_000, 10_000, 30_000, 100_000])
    """sizes |d_c| of the test-context data the classifiers train on, in the dataset-size study"""
    workers: int = 1
    """processes side by side for the dataset-size study's points (one torch thread each; results do not change)"""

    def __post_init__(self) -> None:
        if self.ablation_steps <= 0 or any(k <= 0 for k in self.ablation_labels):
            raise ValueError("cfb.ablation_steps and cfb.ablation_labels must be positive")
        if not self.dataset_sizes or not all(n >= 2 for n in self.dataset_sizes):
            raise ValueError(f"cfb.dataset_sizes: need sizes >= 2, got {self.dataset_sizes!r}")
        if not all(v >= 0 for v in self.scale_ablation):
            raise ValueError(f"cfb.scale_ablation: every scale must be >= 0, got {self.scale_ablation!r}")
        if self.workers < 1:
            raise ValueError(f"cfb.workers must be >= 1, got {self.workers!r}")
        if not self.oracle_penalties or not all(p > 0 for p in self.oracle_penalties):
            raise ValueError(f"cfb.oracle_penalties: need one or more penalties > 0, got {self.oracle_penalties!r}")


def ablation_context(contexts: dict, name: str):
    """The test context named by `cfb.ablation_context`; ConfigError where `contexts` has no such test context."""
    from cfb_lib.config import ConfigError

    tests = [n for n in contexts if n != "train"]
    if name not in tests:
        raise ConfigError(f"cfb.ablation_context: {name!r} is not a test context of params.yaml "
                          f"(test contexts: {', '.join(tests) or 'none'})")
    return contexts[name]


def inference_labels(train: "Dataset", k: int, seed: int) -> "Dataset":
    """The K train-context transitions labelled for z inference: a seeded uniform sample per FB seed."""
    from cfb_lib import data

    return data.subsample(train, min(k, len(train)), seed=seed)


def task_z(model, labels: "Dataset", task: str, env_cfg, classifier=None, delta_r_scale: float = 1.0):
    """z for `task` [d]: inferred from `labels` with the task reward (FB) or reward + Δr (CFB, with a classifier)."""
    z, _ = infer_task(model, labels.next_observation, labels.rewards(task, env_cfg.reward, env_cfg.dense_margin),
                      classifier=classifier, obs=labels.observation, actions=labels.action,
                      delta_r_scale=delta_r_scale)
    return z


def delta_r_weight(model, labels: "Dataset", task: str, env_cfg, classifier) -> dict:
    """How much of CFB's z comes from Δr rather than the task reward (the Eq. 3 check of the FB study).

    With e_r = mean_k r_k B(s'_k) and e_Δ = mean_k Δr_k B(s'_k) (CFB's z is the direction of e_r + e_Δ):
    `ratio` = ‖e_Δ‖ / ‖e_r‖ (> 1: Δr dominates z), `cos_fb_cfb` = cos(z_FB, z_CFB) (1: Δr changes nothing),
    and the mean of r and Δr over the labels. `model` needs `reward_embedding`.
    """
    r = labels.rewards(task, env_cfg.reward, env_cfg.dense_margin).astype(np.float32)  # [K]
    dr = delta_r_values(classifier, labels.observation, labels.action, labels.next_observation)  # [K]
    e_r = model.reward_embedding(labels.next_observation, r)  # [d]
    e_d = model.reward_embedding(labels.next_observation, dr.astype(np.float32))  # [d]
    cos = torch.nn.functional.cosine_similarity(e_r, e_r + e_d, dim=0)
    return {"norm_r_B": float(e_r.norm()), "norm_delta_r_B": float(e_d.norm()),
            "ratio": float(e_d.norm() / e_r.norm().clamp_min(1e-12)), "cos_fb_cfb": float(cos),
            "mean_r": float(r.mean()), "mean_delta_r": float(dr.mean())}


def actor_saturation(model, zs: list, n: int = 512, seed: int = 0) -> float:
    """Share of action components with |a| > 0.99 for `n` random free states (zero velocity) and each z.

    A DDPG-style actor can collapse onto a corner of the action box, the same action everywhere (tanh
    saturated, so its gradient vanishes); this is how that failure shows before any return does."""
    from cfb_lib import envs

    rng = np.random.default_rng(seed)
    xy = rng.uniform(-envs.JOINT_RANGE, envs.JOINT_RANGE, (4 * n, 2))
    xy = xy[envs.get_context("train").free_mask(xy, envs.BALL_RADIUS)][:n]
    obs = np.concatenate([xy, np.zeros_like(xy)], -1).astype(np.float32)  # [n, 4]
    sat = [(model.act(obs, z).abs() > 0.99).float().mean().item() for z in zs]
    return float(np.mean(sat))


def train_context_returns(model, labels: "Dataset", env_cfg, episodes: int, seed: int,
                          action: str | None = None) -> tuple[dict, dict]:
    """({task: z}, {task: returns [episodes]}) in the train context, z from `labels` with each task's reward (Eq. 3);
    `action` as in `fb.FBModel.act` (evaluation.fb_action)."""
    from cfb_lib import envs, evaluation, fb

    zs = {t: task_z(model, labels, t, env_cfg) for t in envs.TASKS}
    rets = evaluation.evaluate_tasks(lambda t: fb.make_policy(model, zs[t], action), "train", envs.TASKS, episodes,
                                     seed, env_cfg)
    return zs, rets


def train_context_eval(model, labels: "Dataset", env_cfg, episodes: int, seed: int, discount: float) -> dict:
    """The learning-curve evaluation of an FB model in the train context, per task: the mean return over
    `episodes` rollouts (z from `labels`, Eq. 3), the value-map Spearman ρ (`evaluation.value_map_correlation`)
    and the share of detour cells where greedy ascent on the value map goes the right way (`value_map_ascent`);
    plus `actor_saturation` (share of saturated action components over states and the four z)."""
    from cfb_lib import envs, evaluation

    zs, rets = train_context_returns(model, labels, env_cfg, episodes, seed)
    out = {f"return_{t}": float(np.mean(r)) for t, r in rets.items()}
    out["actor_saturation"] = actor_saturation(model, list(zs.values()))
    for t in envs.TASKS:
        value_fn = lambda o, t=t: model.value(o, zs[t]).cpu().numpy()  # noqa: E731
        out[f"corr_{t}"] = evaluation.value_map_correlation(value_fn, "train", t, discount=discount)
        out[f"ascent_{t}"] = evaluation.value_map_ascent(value_fn, "train", t)
    return out


def fb_curve_eval(labels: "Dataset", env_cfg, eval_cfg, discount: float):
    """The fb stage's learning-curve evaluation, eval_fn(model, step) -> `train_context_eval` over
    `curve_rollouts` episodes on the curve spawns (seed `eval_seed` + 1,000,000, apart from the final ones)."""
    return lambda model, step: train_context_eval(model, labels, env_cfg, eval_cfg.curve_rollouts,
                                                  eval_cfg.eval_seed + 1_000_000, discount)


def task_policy(model, labels: "Dataset", task: str, env_cfg, classifier=None, delta_r_scale: float = 1.0,
                action: str | None = None):
    """π_z for `task`, z from `task_z`; `action` as in `fb.FBModel.act` (evaluation.fb_action: FB and CFB alike)."""
    from cfb_lib import fb

    return fb.make_policy(model, task_z(model, labels, task, env_cfg, classifier, delta_r_scale), action)


class DynamicsOracle:
    """Ground-truth stand-in for the classifiers (a diagnostic beyond the paper, not CFB itself).

    Replays each train-context transition (s, a) in the test context's own physics and returns
    Δr = -penalty where the test context does not reach the recorded s' (the obstacle changes or forbids
    the transition), 0 where it does. With deterministic dynamics the true log-ratio of an impossible
    transition is -inf; a finite penalty keeps Eq. 3's mean finite. Comparing CFB with this Δr and with
    the classifiers' separates classifier error from what the FB model itself can express.
    """

    def __init__(self, context, penalty: float = 1.0, tol: float = 1e-4, action_repeat: int = 1):
        from cfb_lib import envs

        if not penalty > 0:
            raise ValueError(f"penalty must be > 0, got {penalty!r}")
        self.context, self.penalty, self.tol = context, float(penalty), float(tol)
        self.action_repeat = envs.check_action_repeat(action_repeat)  # physics steps per transition
        self._physics = envs.make(context, "reach_top_left").physics

    def changed(self, obs: Any, actions: Any, next_obs: Any) -> np.ndarray:
        """[n] True where (s, a) in this context does not lead to s' (positions or velocities differ by > tol)."""
        s, a, s2 = (np.asarray(x, dtype=np.float64) for x in (obs, actions, next_obs))
        if s.ndim != 2 or s.shape[1] != 4 or a.shape != (len(s), 2) or s2.shape != s.shape:
            raise ValueError(f"need obs [n, 4], actions [n, 2], next_obs [n, 4]; got {s.shape}, {a.shape}, {s2.shape}")
        physics, out = self._physics, np.zeros(len(s), dtype=bool)
        for i in range(len(s)):
            with physics.reset_context():
                physics.set_state(s[i])
            physics.set_control(a[i])
            for _ in range(self.action_repeat):
                physics.step()
            out[i] = np.abs(physics.get_state() - s2[i]).max() > self.tol
        return out

    def delta_r(self, obs: Any, actions: Any, next_obs: Any) -> torch.Tensor:
        """Δr [n]: -penalty where the transition is not what this context's physics does, else 0."""
        return torch.as_tensor(-self.penalty * self.changed(obs, actions, next_obs), dtype=torch.float32)


def delta_r_check(delta_r: np.ndarray, impossible: np.ndarray, decile: float = 0.1) -> dict:
    """Do the classifiers find the changed transitions? Compares Δr [n] with the truth `impossible` [n] (bool).

    share_lowest_decile: the share of the impossible transitions whose Δr lies in the lowest `decile` of all
    n (chance = decile); auc: the probability that an impossible transition gets a lower Δr than a possible
    one (ties count half; chance 0.5). NaN where there is no impossible or no possible transition.
    """
    from scipy.stats import rankdata

    dr, bad = np.asarray(delta_r, dtype=np.float64).reshape(-1), np.asarray(impossible, dtype=bool).reshape(-1)
    if dr.shape != bad.shape:
        raise ValueError(f"delta_r {dr.shape} and impossible {bad.shape} must have the same length")
    n_bad, n_ok = int(bad.sum()), int((~bad).sum())
    out = {"n": int(dr.size), "n_impossible": n_bad, "chance_share": decile, "share_lowest_decile": float("nan"),
           "auc": float("nan")}
    if n_bad == 0:
        return out
    # membership of the lowest k = decile * n labels; labels tied at the boundary share the remaining places
    k = decile * dr.size
    q = np.sort(dr)[max(int(np.ceil(k)) - 1, 0)]
    below, at = dr < q, dr == q
    weight = below.astype(float) + at * max(k - below.sum(), 0.0) / at.sum()
    out["share_lowest_decile"] = float(weight[bad].mean())
    if n_ok:
        ranks = rankdata(-dr)  # rank 1 = the largest Δr; an impossible transition should rank high (low Δr)
        out["auc"] = float((ranks[bad].sum() - n_bad * (n_bad + 1) / 2) / (n_bad * n_ok))
    return out



def starts_inside_obstacle(context, obs: Any) -> np.ndarray:
    """[n] True where a transition's start state obs [n, >=2] lies inside one of `context`'s obstacles
    inflated by the ball radius: a state the test context cannot be in. With MuJoCo's discrete step the
    contact acts one step after the ball touches a wall, so the transitions an obstacle changes start there."""
    from cfb_lib import envs

    xy = np.asarray(obs, dtype=np.float64)[:, :2]
    inside = np.zeros(len(xy), dtype=bool)
    for box in context.obstacles:
        inside |= box.contains(xy, envs.BALL_RADIUS)
    return inside


def delta_r_report(delta_r: np.ndarray, impossible: np.ndarray, inside: np.ndarray) -> dict:
    """`delta_r_check` over all changed labels and split by where they start (inside an obstacle or not),
    each subset ranked against every unchanged label; plus the mean Δr and mean |Δr| over the unchanged
    labels (how much Δr moves z where nothing changed) and the mean Δr over the changed ones."""
    dr = np.asarray(delta_r, dtype=np.float64).reshape(-1)
    bad, ins = np.asarray(impossible, dtype=bool).reshape(-1), np.asarray(inside, dtype=bool).reshape(-1)
    if not (dr.shape == bad.shape == ins.shape):
        raise ValueError(f"delta_r {dr.shape}, impossible {bad.shape} and inside {ins.shape} must have one length")
    out = dict(delta_r_check(dr, bad))
    for name, subset in (("inside", bad & ins), ("outside", bad & ~ins)):
        keep = subset | ~bad  # this subset of the changed labels against every unchanged one
        sub = delta_r_check(dr[keep], subset[keep])
        out.update({f"{name}_n": sub["n_impossible"], f"{name}_auc": sub["auc"],
                    f"{name}_share_lowest_decile": sub["share_lowest_decile"]})
    ok = dr[~bad]
    out.update(mean_delta_r_unchanged=float(ok.mean()) if ok.size else float("nan"),
               mean_abs_delta_r_unchanged=float(np.abs(ok).mean()) if ok.size else float("nan"),
               mean_delta_r_changed=float(dr[bad].mean()) if bad.any() else float("nan"))
    return out
