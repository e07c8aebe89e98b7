"""Tests of Contextual FB task inference (cfb_lib.cfb) against a stand-in FB model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from cfb_lib import cfb
from cfb_lib.cfb import infer_task, relabel
from cfb_lib.classifiers import ClassifierConfig, ContextClassifier

D = 8


class StandInFB(nn.Module):
    """Fixed random linear B(s') = sqrt(d)·normalize(W s'); infer_z as FB's Eq. 3."""

    def __init__(self, obs_dim: int = 4, d: int = D, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.W = nn.Parameter(torch.randn(d, obs_dim, generator=g), requires_grad=False)
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def B(self, next_obs: torch.Tensor) -> torch.Tensor:
        return math.sqrt(self.W.shape[0]) * nn.functional.normalize(next_obs @ self.W.T, dim=-1)

    def infer_z(self, next_obs: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        assert isinstance(next_obs, torch.Tensor) and isinstance(rewards, torch.Tensor)
        assert next_obs.device == self.W.device and rewards.device == self.W.device
        assert next_obs.dtype == torch.float32 and rewards.dtype == torch.float32
        self.calls.append((next_obs, rewards))
        z = (rewards[:, None] * self.B(next_obs)).mean(0)
        return math.sqrt(z.shape[0]) * nn.functional.normalize(z, dim=0)


class ParameterFreeFB:
    """An infer_z provider without parameters (its inputs must land on the CPU)."""

    def __init__(self) -> None:
        self.inner = StandInFB()

    def infer_z(self, next_obs: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        assert next_obs.device.type == "cpu"
        return self.inner.infer_z(next_obs, rewards)


class FixedDeltaR:
    """Stub classifier returning a given Δr, recording its inputs."""

    def __init__(self, values: np.ndarray) -> None:
        self.values = np.asarray(values, dtype=np.float32)
        self.seen = None

    def delta_r(self, obs, actions, next_obs) -> torch.Tensor:
        self.seen = (obs, actions, next_obs)
        return torch.as_tensor(self.values)


@pytest.fixture()
def batch():
    rng = np.random.default_rng(0)
    k = 400
    return {
        "obs": rng.normal(size=(k, 4)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (k, 2)).astype(np.float32),
        "next_obs": rng.normal(size=(k, 4)).astype(np.float32),
        "rewards": rng.uniform(0, 1, k).astype(np.float32),
    }


def test_relabel_adds_scaled_delta_r():
    r = np.array([0.0, 1.0, 0.5], dtype=np.float32)
    dr = np.array([-2.0, 0.25, 0.0], dtype=np.float32)
    np.testing.assert_array_equal(relabel(r, dr), r + dr)
    np.testing.assert_allclose(relabel(r, dr, scale=0.5), r + 0.5 * dr)
    assert relabel(r, dr).dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        relabel(r, dr[:2])
    with pytest.raises(ValueError, match="non-finite"):
        relabel(r, np.array([np.nan, 0.0, 0.0]))


def test_cfb_without_classifier_is_vanilla_fb(batch):
    model = StandInFB()
    z, used = infer_task(model, batch["next_obs"], batch["rewards"])
    np.testing.assert_array_equal(used, batch["rewards"])
    direct = model.infer_z(torch.as_tensor(batch["next_obs"]), torch.as_tensor(batch["rewards"]))
    assert torch.equal(z, direct)
    assert z.shape == (D,)
    assert torch.isclose(z.norm(), torch.tensor(math.sqrt(D)), atol=1e-5)


def test_cfb_with_classifier_relabels_exactly(batch):
    model = StandInFB()
    clf = ContextClassifier(4, 2, ClassifierConfig(hidden=16), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # a non-trivial correction: shift the test-logit bias of the transition head
        clf.f_trans[-1].bias.copy_(torch.tensor([0.0, -0.7]))
    z_cfb, used = infer_task(model, batch["next_obs"], batch["rewards"], classifier=clf,
                             obs=batch["obs"], actions=batch["actions"])
    dr = clf.delta_r(batch["obs"], batch["actions"], batch["next_obs"]).numpy()
    assert np.abs(dr).mean() > 0.1
    np.testing.assert_array_equal(used, relabel(batch["rewards"], dr))
    _, sent = model.calls[-1]
    np.testing.assert_array_equal(sent.numpy(), used)
    z_fb, _ = infer_task(model, batch["next_obs"], batch["rewards"])
    assert torch.isclose(z_cfb.norm(), torch.tensor(math.sqrt(D)), atol=1e-5)
    assert not torch.allclose(z_cfb, z_fb)
    # delta_r_scale scales the correction.
    _, half = infer_task(model, batch["next_obs"], batch["rewards"], classifier=clf,
                         obs=batch["obs"], actions=batch["actions"], delta_r_scale=0.5)
    np.testing.assert_allclose(half, batch["rewards"] + 0.5 * dr, rtol=1e-6, atol=1e-6)


def test_negative_delta_r_moves_z_away_from_blocked_transitions(batch):
    model = StandInFB()
    k = len(batch["rewards"])
    rewards = np.ones(k, dtype=np.float32)
    blocked = np.zeros(k, dtype=bool)
    blocked[: k // 4] = True
    dr = np.where(blocked, -10.0, 0.0).astype(np.float32)
    stub = FixedDeltaR(dr)
    z_fb, _ = infer_task(model, batch["next_obs"], rewards)
    z_cfb, used = infer_task(model, batch["next_obs"], rewards, classifier=stub, obs=batch["obs"],
                             actions=batch["actions"])
    assert stub.seen is not None
    np.testing.assert_array_equal(stub.seen[2], batch["next_obs"])
    np.testing.assert_array_equal(used, rewards + dr)
    with torch.no_grad():
        b_blocked = model.B(torch.as_tensor(batch["next_obs"][blocked])).mean(0)
    cos = nn.functional.cosine_similarity
    assert cos(z_cfb, b_blocked, dim=0) < cos(z_fb, b_blocked, dim=0) - 0.5
    assert cos(z_cfb, b_blocked, dim=0) < 0


def test_parameter_free_model_gets_cpu_tensors(batch):
    z, used = infer_task(ParameterFreeFB(), batch["next_obs"], batch["rewards"].astype(np.float64))
    assert used.dtype == np.float32
    assert torch.isclose(z.norm(), torch.tensor(math.sqrt(D)), atol=1e-5)


def test_infer_task_input_checks(batch):
    model = StandInFB()
    with pytest.raises(ValueError, match="obs and actions"):
        infer_task(model, batch["next_obs"], batch["rewards"], classifier=FixedDeltaR(batch["rewards"]))
    with pytest.raises(ValueError, match="rewards"):
        infer_task(model, batch["next_obs"], batch["rewards"][:10])
    with pytest.raises(ValueError, match="same K"):
        infer_task(model, batch["next_obs"], batch["rewards"], classifier=FixedDeltaR(batch["rewards"]),
                   obs=batch["obs"][:10], actions=batch["actions"])


def test_inputs_go_to_the_model_device(batch):
    """Tensors are created on the device of the model's parameters ('meta' stands in for a GPU here)."""
    model = StandInFB().to("meta")
    z, _ = infer_task(model, batch["next_obs"], batch["rewards"])
    assert z.device.type == "meta" and z.shape == (D,)


def _train_transition(xy, vel, action):
    """(s, a, s') of one step of the unmodified maze from position xy with velocity vel."""
    from cfb_lib import envs

    physics = envs.make("train", "reach_top_left").physics
    with physics.reset_context():
        physics.set_state(np.array([*xy, *vel], dtype=float))
    s = physics.get_state().copy()
    physics.set_control(np.asarray(action, dtype=float))
    physics.step()
    return s, np.asarray(action, dtype=float), physics.get_state().copy()


def test_dynamics_oracle_flags_only_transitions_the_obstacle_changes():
    from cfb_lib import envs

    top_left = envs.get_context("top_left")  # vertical bar x in [-0.18, -0.16], y in [0.17, 0.30]
    blocked = _train_transition((-0.1895, 0.25), (0.1, 0.0), (1.0, 0.0))  # the ball touches the bar
    free = _train_transition((0.1, -0.1), (0.05, -0.02), (0.3, -1.0))  # far from every obstacle
    inside = _train_transition((-0.17, 0.24), (0.0, 0.0), (0.0, 0.0))  # a train state inside the bar
    s, a, s2 = (np.stack(x) for x in zip(blocked, free, inside))
    oracle = cfb.DynamicsOracle(top_left, penalty=2.0)
    assert oracle.changed(s, a, s2).tolist() == [True, False, True]
    assert oracle.delta_r(s, a, s2).tolist() == [-2.0, 0.0, -2.0]
    # in the train context itself every train transition is possible: Δr = 0
    assert not cfb.DynamicsOracle(envs.get_context("train")).changed(s, a, s2).any()
    with pytest.raises(ValueError, match="penalty"):
        cfb.DynamicsOracle(top_left, penalty=0.0)
    with pytest.raises(ValueError, match="obs"):
        oracle.changed(s[:, :2], a, s2)


def test_delta_r_check_on_hand_made_cases():
    from cfb_lib.cfb import delta_r_check

    dr = np.arange(20, dtype=float)  # 0 (lowest) .. 19
    bad = np.zeros(20, bool)
    bad[[0, 1]] = True  # the two lowest Δr: found perfectly
    out = delta_r_check(dr, bad)
    assert out["n_impossible"] == 2 and out["share_lowest_decile"] == 1.0 and out["auc"] == 1.0
    bad = np.zeros(20, bool)
    bad[[18, 19]] = True  # the two highest: the classifiers point the wrong way
    out = delta_r_check(dr, bad)
    assert out["share_lowest_decile"] == 0.0 and out["auc"] == 0.0
    out = delta_r_check(np.zeros(20), bad)  # a constant Δr ranks nothing: every label ties
    assert out["auc"] == 0.5 and out["share_lowest_decile"] == pytest.approx(0.1)  # ties: chance, not 1
    assert np.isnan(delta_r_check(dr, np.zeros(20, bool))["share_lowest_decile"])
    with pytest.raises(ValueError, match="same length"):
        delta_r_check(dr, np.zeros(5, bool))


class _Labels:
    """The Dataset surface `delta_r_weight` uses: arrays and a reward per task."""

    def __init__(self, batch):
        self.observation, self.action, self.next_observation = batch["obs"], batch["actions"], batch["next_obs"]
        self._r = batch["rewards"]

    def rewards(self, task, reward, margin):
        return self._r


def test_delta_r_weight_on_hand_made_cases(batch):
    from cfb_lib import evaluation as ev
    from cfb_lib.fb import FBArch, FBModel

    model = FBModel(FBArch(preprocessor_hidden_dim=8, preprocessor_output_dim=8, f_hidden_dim=8, b_hidden_dim=8,
                           actor_hidden_dim=8, z_dim=D))
    labels, env_cfg, r = _Labels(batch), ev.EnvConfig(), batch["rewards"]
    out = cfb.delta_r_weight(model, labels, "reach_top_left", env_cfg, FixedDeltaR(np.zeros_like(r)))
    assert out["ratio"] == 0.0 and out["cos_fb_cfb"] == pytest.approx(1.0) and out["mean_delta_r"] == 0.0
    out = cfb.delta_r_weight(model, labels, "reach_top_left", env_cfg, FixedDeltaR(2 * r))  # same direction
    assert out["ratio"] == pytest.approx(2.0, rel=1e-5) and out["cos_fb_cfb"] == pytest.approx(1.0, abs=1e-5)
    out = cfb.delta_r_weight(model, labels, "reach_top_left", env_cfg, FixedDeltaR(-3 * r))  # flips z
    assert out["ratio"] == pytest.approx(3.0, rel=1e-5) and out["cos_fb_cfb"] == pytest.approx(-1.0, abs=1e-5)
    assert out["mean_r"] == pytest.approx(float(r.mean()), rel=1e-6)
    # infer_z is the direction of the same embedding
    e = model.reward_embedding(batch["next_obs"], r)
    z = model.infer_z(batch["next_obs"], r)
    assert torch.allclose(z, math.sqrt(D) * e / e.norm(), atol=1e-5)


def test_actor_saturation_tells_a_corner_actor_from_a_graded_one():
    class Const:
        def __init__(self, a):
            self.a = a

        def act(self, obs, z):
            return torch.full((len(obs), 2), self.a)

    class Graded:
        def act(self, obs, z):
            return torch.as_tensor(obs[:, :2]) * 3.0  # |a| <= 0.87 on the arena

    zs = [torch.zeros(D)] * 2
    assert cfb.actor_saturation(Const(-1.0), zs) == 1.0
    assert cfb.actor_saturation(Const(0.5), zs) == 0.0
    assert cfb.actor_saturation(Graded(), zs) == 0.0


def test_starts_inside_obstacle_and_delta_r_report_split():
    from cfb_lib import envs

    top_left = envs.get_context("top_left")  # vertical bar x in [-0.18, -0.16], y in [0.17, 0.30]
    obs = np.array([[-0.17, 0.24, 0, 0], [-0.1895, 0.25, 0, 0], [-0.195, 0.25, 0, 0], [0.1, -0.1, 0, 0]])
    # inside the bar; 0.95 cm from it (< ball radius); 1.5 cm away; far away
    assert cfb.starts_inside_obstacle(top_left, obs).tolist() == [True, True, False, False]
    assert not cfb.starts_inside_obstacle(envs.get_context("train"), obs).any()
    dr = np.array([-5.0, -4.0, 0.0, 0.1, 0.2, 0.3, -0.2, 0.0])
    bad = np.array([True, True, True, False, False, False, False, False])
    inside = np.array([True, True, False, False, False, False, False, False])
    out = cfb.delta_r_report(dr, bad, inside)
    assert out["inside_n"] == 2 and out["inside_auc"] == 1.0  # both rank below every unchanged label
    assert out["outside_n"] == 1 and out["outside_auc"] == pytest.approx((3 + 0.5) / 5)  # 0.0 beats 0.1-0.3, ties 0.0
    assert out["auc"] == pytest.approx((5 + 5 + 3.5) / 15)
    assert out["mean_abs_delta_r_unchanged"] == pytest.approx(0.16)
    assert out["mean_delta_r_unchanged"] == pytest.approx(0.08)
    assert out["mean_delta_r_changed"] == pytest.approx(-3.0)
    with pytest.raises(ValueError, match="one length"):
        cfb.delta_r_report(dr, bad, inside[:3])


def test_cfb_config_needs_positive_oracle_penalties():
    assert cfb.CFBConfig().oracle_penalties == [1.0, 10.0, 100.0]
    for bad in ([], [1.0, 0.0]):
        with pytest.raises(ValueError, match="oracle_penalties"):
            cfb.CFBConfig(oracle_penalties=bad)


def test_dynamics_oracle_replays_the_held_action():
    from cfb_lib import data as data_

    ds = data_.collect("train", 500, n_envs=1, seed=1, agent="random", progress=False, action_repeat=4)
    args = (ds.observation[:50], ds.action[:50], ds.next_observation[:50])
    assert not cfb.DynamicsOracle("train", action_repeat=4).changed(*args).any()
    assert cfb.DynamicsOracle("train").changed(*args).mean() > 0.9  # one physics step does not reach s'
