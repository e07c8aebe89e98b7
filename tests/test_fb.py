"""Tests of cfb_lib.fb: hand-computed losses, B normalisation, z sampling and inference, I/O, exact resume."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from cfb_lib import fb
from cfb_lib.config import ConfigError, from_dict
from cfb_lib.fb import FBArch, FBConfig, FBModel

TINY_ARCH = dict(z_dim=8, preprocessor_hidden_dim=32, preprocessor_output_dim=16, f_hidden_dim=32, b_hidden_dim=32,
                 actor_hidden_dim=32)


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny networks run fastest on one thread (and do not stall when the other core is busy)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_cfg(**kw) -> FBConfig:
    base = dict(arch=FBArch(**TINY_ARCH), batch_size=16, num_steps=30, log_every=5, eval_every=0,
                checkpoint_every=10, device="cpu", seed=3)
    base.update(kw)
    return FBConfig(**base)


def toy_data(n: int = 500, seed: int = 0) -> dict[str, np.ndarray]:
    """Point-mass-like transitions: positions in [-0.3, 0.3]^2, s' = s + small action-driven step."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-0.3, 0.3, (n, 2))
    vel = rng.normal(0, 0.05, (n, 2))
    act = rng.uniform(-1, 1, (n, 2))
    vel2 = 0.9 * vel + 0.05 * act
    obs = np.concatenate([pos, vel], 1).astype(np.float32)
    nxt = np.concatenate([np.clip(pos + 0.02 * vel2, -0.3, 0.3), vel2], 1).astype(np.float32)
    return {"observation": obs, "action": act.astype(np.float32), "next_observation": nxt}


# ---------------------------------------------------------------------------------------------- losses


def test_fb_measure_loss_hand_computed():
    # Two transitions, d = 2, two F heads. B(s'_1) = e1, B(s'_2) = e2, so M_k = F_k B^T = F_k.
    B = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    F1 = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    F2 = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    M = torch.stack([F1, F2]) @ B.T  # [2, 2, 2]
    target_M = torch.tensor([[2.0, 1.0], [0.0, 2.0]])
    gamma = 0.5  # gamma * target = [[1, 0.5], [0, 1]]
    # head 1: off-diagonal diffs (0,1): 2 - 0.5 = 1.5 -> 2.25; (1,0): 3 - 0 = 3 -> 9
    #         0.5 * mean(2.25, 9) = 0.5 * 5.625 = 2.8125; diagonal mean (1 + 4) / 2 = 2.5 -> 0.3125
    # head 2: off-diagonal diffs (0,1): 1 - 0.5 = 0.5 -> 0.25; (1,0): 1 - 0 = 1 -> 1
    #         0.5 * mean(0.25, 1) = 0.3125; diagonal mean (0 + 0) / 2 = 0 -> 0.3125
    # total 0.3125 + 0.3125 = 0.625
    assert fb.fb_measure_loss(M, target_M, gamma).item() == pytest.approx(0.625)
    # a per-transition discount tensor gives the same value
    assert fb.fb_measure_loss(M, target_M, torch.tensor([0.5, 0.5])).item() == pytest.approx(0.625)
    # the target's diagonal never enters the loss
    assert fb.fb_measure_loss(M, target_M + 7 * torch.eye(2), gamma).item() == pytest.approx(0.625)


def test_ortho_loss_hand_computed():
    B = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    # C = B B^T = [[1+4, 3+0], [3+0, 9+0]] = [[5, 3], [3, 9]]
    # off-diagonal mean of C^2 = (9 + 9) / 2 = 9; diagonal mean = (5 + 9) / 2 = 7 -> 9 - 2 * 7 = -5
    assert fb.ortho_loss(B).item() == pytest.approx(-5.0)


def test_actor_loss_and_smoothing():
    F_out = torch.tensor([[[1.0, 2.0]], [[3.0, -1.0]]])  # [2 heads, 1, d=2]
    z = torch.tensor([[1.0, 1.0]])
    # Q_1 = 1 + 2 = 3, Q_2 = 3 - 1 = 2 -> -min = -2
    assert fb.actor_loss(F_out, z).item() == pytest.approx(-2.0)
    mean = torch.tensor([0.9, 0.0, -0.5], requires_grad=True)
    a = fb.smooth_action(mean, torch.tensor([0.5, -0.1, -0.6]), clip=0.3)
    # 0.9 + 0.3 -> clamped to 1; 0 - 0.1; -0.5 - 0.3
    assert torch.allclose(a, torch.tensor([1.0, -0.1, -0.8]))
    a.sum().backward()  # straight-through: the gradient reaches the mean even where clamped
    assert torch.equal(mean.grad, torch.ones(3))


# ---------------------------------------------------------------------------------------------- networks


def test_mlp_first_layer_layernorm_tanh():
    net = fb.mlp(5, 16, 3, 4)
    kinds = [nn.Linear, nn.LayerNorm, nn.Tanh, nn.Linear, nn.ReLU, nn.Linear, nn.ReLU, nn.Linear]
    assert len(net) == len(kinds) and all(isinstance(m, k) for m, k in zip(net, kinds))


def test_paper_sizes():
    m = FBModel(FBArch())
    count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    lin = lambda i, o: i * o + o  # noqa: E731
    ln = 2 * 1024  # LayerNorm affine of a 1024-wide first layer
    pre = lambda i: lin(i, 1024) + ln + lin(1024, 1024) + lin(1024, 512)  # noqa: E731
    head = lin(1024, 1024) + ln + lin(1024, 1024) + lin(1024, 100)
    assert count(m.forward_map) == pre(4 + 2) + pre(4 + 100) + 2 * head  # 7.68M
    assert count(m.backward_map) == lin(4, 256) + 2 * 256 + 2 * lin(256, 256) + lin(256, 100)  # 0.16M
    assert count(m.actor) == pre(4) + pre(4 + 100) + lin(1024, 1024) + ln + lin(1024, 1024) + lin(1024, 2)  # 5.37M
    out = m.forward_map(torch.zeros(3, 4), torch.zeros(3, 2), torch.zeros(3, 100))
    assert out.shape == (2, 3, 100)


def test_backward_norm_is_sqrt_d():
    arch = FBArch(**TINY_ARCH)
    B = fb.BackwardMap(arch)
    obs = 10 * torch.randn(64, arch.obs_dim)
    assert torch.allclose(B(obs).norm(dim=-1), torch.full((64,), math.sqrt(arch.z_dim)), atol=1e-5)


def test_act_and_policy_shapes():
    model = FBModel(FBArch(**TINY_ARCH))
    z = fb.sample_sphere(1, 8, torch.Generator().manual_seed(0))[0]
    a = model.act(torch.randn(5, 4), z)
    assert a.shape == (5, 2) and a.abs().max() <= 1
    policy = fb.make_policy(model, z)
    out = policy(np.zeros((3, 4), np.float32))
    assert isinstance(out, np.ndarray) and out.shape == (3, 2)
    assert policy(np.zeros(4, np.float32)).shape == (2,)


# ---------------------------------------------------------------------------------------------- z


@pytest.mark.parametrize("ratio", [0.0, 0.5, 1.0])
def test_sample_train_z_norm_and_mix_ratio(ratio):
    torch.manual_seed(0)
    B = fb.BackwardMap(FBArch(**TINY_ARCH))
    obs = torch.randn(4000, 4)
    z = fb.sample_train_z(B, obs, ratio, torch.Generator().manual_seed(1))
    assert torch.allclose(z.norm(dim=-1), torch.full((4000,), math.sqrt(8)), atol=1e-5)
    # a z drawn from B equals B(s) of some batch state (cosine 1); a uniform z (d = 8) essentially never does
    with torch.no_grad():
        cos = (z @ B(obs).T / 8).amax(dim=1)
    frac_b = (cos > 1 - 1e-5).float().mean().item()
    assert abs(frac_b - ratio) < 0.04


def test_infer_z_points_to_rewarded_states():
    torch.manual_seed(0)
    model = FBModel(FBArch(**TINY_ARCH))
    rng = np.random.default_rng(0)
    # two clusters of states: rewarded around (1, 1), unrewarded around (-1, -1) (B is untrained, so far apart)
    good = np.concatenate([rng.normal(1.0, 0.05, (300, 2)), np.zeros((300, 2))], 1)
    bad = np.concatenate([rng.normal(-1.0, 0.05, (700, 2)), np.zeros((700, 2))], 1)
    states = torch.tensor(np.concatenate([good, bad]), dtype=torch.float32)
    rewards = torch.cat([torch.ones(300), torch.zeros(700)])
    z = model.infer_z(states, rewards)
    assert z.shape == (8,) and z.norm().item() == pytest.approx(math.sqrt(8), rel=1e-5)
    with torch.no_grad():
        B = model.backward_map(states)
    cos = B @ z / 8
    assert cos[:300].mean() > cos[300:].mean() + 0.1
    # z is exactly the projected reward-weighted mean of B(s')
    assert torch.allclose(z, fb.project_z(B[:300].mean(0)), atol=1e-5)
    # scale invariance and independence of the chunk size
    assert torch.allclose(model.infer_z(states, 3 * rewards), z, atol=1e-5)
    assert torch.allclose(model.infer_z(states, rewards, batch_size=7), z, atol=1e-5)
    goal = model.infer_z_goal(torch.tensor([0.2, 0.2, 0.0, 0.0]))
    assert goal.shape == (8,) and goal.norm().item() == pytest.approx(math.sqrt(8), rel=1e-5)


# ---------------------------------------------------------------------------------------------- I/O


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = FBModel(FBArch(**TINY_ARCH))
    fb.save_model(model, tmp_path / "model.pt")
    loaded = fb.load_model(tmp_path / "model.pt")
    assert loaded.arch == model.arch
    obs, z = torch.randn(6, 4), fb.sample_sphere(6, 8, torch.Generator().manual_seed(0))
    assert torch.equal(loaded.act(obs, z), model.act(obs, z))
    r = torch.rand(6)
    assert torch.equal(loaded.infer_z(obs, r), model.infer_z(obs, r))
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k


# ---------------------------------------------------------------------------------------------- config


def test_config_defaults_are_table3():
    cfg = FBConfig()
    assert (cfg.arch.z_dim, cfg.arch.f_hidden_dim, cfg.arch.f_hidden_layers) == (100, 1024, 2)
    assert (cfg.arch.b_hidden_dim, cfg.arch.b_hidden_layers) == (256, 3)
    assert (cfg.arch.preprocessor_hidden_dim, cfg.arch.preprocessor_hidden_layers, cfg.arch.preprocessor_output_dim) == (
        1024, 2, 512)
    assert (cfg.lr, cfg.batch_size, cfg.discount, cfg.tau) == (1e-4, 512, 0.99, 0.01)
    assert (cfg.policy_noise, cfg.noise_clip, cfg.z_mix_ratio) == (0.2, 0.3, 0.5)
    assert (cfg.num_steps, cfg.inference_labels, cfg.bf16) == (1_000_000, 10_000, False)


def test_config_errors():
    with pytest.raises(ConfigError, match="z_dimm"):
        from_dict(FBConfig, {"arch": {"z_dimm": 3}})
    with pytest.raises(ConfigError, match="batchsize"):
        from_dict(FBConfig, {"batchsize": 3})
    with pytest.raises(ConfigError, match="z_mix_ratio"):
        from_dict(FBConfig, {"z_mix_ratio": 1.5})
    with pytest.raises(ConfigError, match="lr"):
        from_dict(FBConfig, {"lr": "fast"})
    with pytest.raises(ValueError, match="batch_size"):
        FBConfig(batch_size=1)
    with pytest.raises(ValueError, match="b_hidden_layers"):
        FBArch(b_hidden_layers=0)
    cfg = from_dict(FBConfig, {"arch": {"z_dim": 8}, "num_steps": 1e3})
    assert cfg.arch.z_dim == 8 and cfg.num_steps == 1000 and cfg.arch.f_hidden_dim == 1024


# ---------------------------------------------------------------------------------------------- training


def _read_curve(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_short_training_run_writes_outputs_and_learns(tmp_path):
    cfg = tiny_cfg(num_steps=150, log_every=25, eval_every=50, checkpoint_every=50, lr=1e-3, batch_size=32)
    calls = []

    def eval_fn(model, step):
        calls.append(step)
        return {"return_goal": float(step), "ret2": 1.0}

    model = fb.train(cfg, toy_data(), tmp_path, eval_fn=eval_fn, progress=False)
    assert isinstance(model, FBModel)
    assert calls == [50, 100, 150]
    rows = _read_curve(tmp_path / "curve.csv")
    assert list(rows[0]) == ["step", "fb_loss", "ortho_loss", "actor_loss", "return_goal", "ret2"]
    assert [int(r["step"]) for r in rows] == [25, 50, 75, 100, 125, 150]
    assert rows[1]["return_goal"] == "50.0" and rows[0]["return_goal"] == ""
    fb_loss = [float(r["fb_loss"]) for r in rows]
    assert all(math.isfinite(v) for v in fb_loss)
    assert fb_loss[-1] < fb_loss[0]
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "model.pt").exists()
    loaded = fb.load_model(tmp_path / "model.pt")
    obs = torch.randn(4, 4)
    z = fb.sample_sphere(1, 8, torch.Generator().manual_seed(0))[0]
    assert torch.equal(loaded.act(obs, z), model.act(obs, z))


def _agent_state(path):
    return torch.load(path / "checkpoint.pt", weights_only=True)


def test_resume_is_exact(tmp_path):
    data = toy_data()
    cfg = tiny_cfg(log_every=3)  # the stop at step 20 falls inside a logging interval
    a = fb.train(cfg, data, tmp_path / "a", progress=False)
    b = fb.train(cfg, data, tmp_path / "b", progress=False, stop_after=20)
    assert _agent_state(tmp_path / "b")["step"] == 20 and not (tmp_path / "b" / "model.pt").exists()
    # after 20 of 30 steps the parameters still differ from the finished run
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    b = fb.train(cfg, data, tmp_path / "b", progress=False)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k
    sa, sb = _agent_state(tmp_path / "a"), _agent_state(tmp_path / "b")
    assert sa["step"] == sb["step"] == 30
    for name in ("target_forward", "target_backward"):
        for k, x in sa["agent"][name].items():
            assert torch.equal(x, sb["agent"][name][k]), (name, k)
    assert torch.equal(sa["generator"], sb["generator"])
    assert (tmp_path / "a" / "curve.csv").read_text() == (tmp_path / "b" / "curve.csv").read_text()
    # a finished run re-invoked is a no-op that returns the same model
    c = fb.train(cfg, data, tmp_path / "a", progress=False)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))
    # resuming with a different config is refused, naming the difference
    with pytest.raises(ValueError, match=r"lr: checkpoint 0\.0001 != config 0\.002"):
        fb.train(tiny_cfg(log_every=3, lr=2e-3), data, tmp_path / "b", progress=False)


def test_every_training_piece_is_recorded_and_a_code_change_is_announced(tmp_path, monkeypatch):
    """A run continued in three calls records three pieces: contiguous update ranges, the code digest and the
    machine; continuing under other training code warns (never silent) and the model file lists it."""
    data = toy_data()
    fb.train(tiny_cfg(num_steps=10), data, tmp_path / "r", progress=False)
    fb.train(tiny_cfg(num_steps=20), data, tmp_path / "r", progress=False)
    monkeypatch.setattr(fb.common, "code_digest", lambda entries: "other-code")
    with pytest.warns(UserWarning, match="update 20 .* other training code"):
        fb.train(tiny_cfg(num_steps=30), data, tmp_path / "r", progress=False)
    pieces = fb.train_pieces(tmp_path / "r" / "checkpoint.pt")
    assert [(p["from"], p["to"]) for p in pieces] == [(0, 10), (10, 20), (20, 30)]
    assert pieces[0]["code"] == pieces[1]["code"] != pieces[2]["code"] == "other-code"
    assert all(p["cpu"] and p["torch_threads"] == 1 and p["seconds"] >= 0 and p["started"] for p in pieces)
    kept = fb.train_pieces(tmp_path / "r" / "model.pt")  # the model file: the same pieces, no wall times
    assert [(p["from"], p["to"], p["code"]) for p in kept] == [(p["from"], p["to"], p["code"]) for p in pieces]
    assert set(kept[0]) == set(fb.PIECE_KEYS)
    # a finished run called again adds no piece; snapshots keep the model along the way
    fb.train(tiny_cfg(num_steps=30), data, tmp_path / "r", progress=False)
    assert len(fb.train_pieces(tmp_path / "r" / "checkpoint.pt")) == 3


def test_snapshots_are_the_model_at_their_update(tmp_path):
    data = toy_data()
    fb.train(tiny_cfg(num_steps=20, snapshot_every=10), data, tmp_path / "s", progress=False)
    short = fb.train(tiny_cfg(num_steps=10), data, tmp_path / "t", progress=False)
    snap = fb.load_model(tmp_path / "s" / "model_10.pt")
    assert sorted(p.name for p in (tmp_path / "s").glob("model_*.pt")) == ["model_10.pt", "model_20.pt"]
    for (k, x), (_, y) in zip(short.state_dict().items(), snap.state_dict().items()):
        assert torch.equal(x, y), k


def test_raising_num_steps_continues_a_finished_run(tmp_path):
    data = toy_data()
    straight = fb.train(tiny_cfg(num_steps=30), data, tmp_path / "a", progress=False)
    short = fb.train(tiny_cfg(num_steps=20), data, tmp_path / "b", progress=False)
    assert (tmp_path / "b" / "model.pt").exists()
    assert not all(torch.equal(x, y) for x, y in zip(straight.state_dict().values(), short.state_dict().values()))
    longer = fb.train(tiny_cfg(num_steps=30), data, tmp_path / "b", progress=False)
    for (k, x), (_, y) in zip(straight.state_dict().items(), longer.state_dict().items()):
        assert torch.equal(x, y), k
    assert (tmp_path / "a" / "curve.csv").read_text() == (tmp_path / "b" / "curve.csv").read_text()
    # a shorter run never silently returns the longer run's model
    with pytest.raises(ValueError, match="holds 30 updates, more than num_steps = 20"):
        fb.train(tiny_cfg(num_steps=20), data, tmp_path / "b", progress=False)


def test_divergence_names_the_step(tmp_path):
    cfg = tiny_cfg(lr=1e12, log_every=5, num_steps=10)
    with pytest.raises(FloatingPointError, match=r"non-finite loss \(.*_loss = (nan|inf|-inf) at step \d+"):
        fb.train(cfg, toy_data(), tmp_path, progress=False)
    assert not (tmp_path / "model.pt").exists()


def test_nan_in_data_is_rejected(tmp_path):
    data = toy_data()
    data["action"][3, 1] = np.nan
    with pytest.raises(ValueError, match="'action' holds 1 rows"):
        fb.train(tiny_cfg(), data, tmp_path, progress=False)


def test_bf16_update_runs():
    agent = fb.FBAgent(tiny_cfg(bf16=True), "cpu")
    data = {k: torch.as_tensor(v[:16]) for k, v in toy_data().items()}
    losses = agent.update(data["observation"], data["action"], data["next_observation"],
                          torch.Generator().manual_seed(0))
    assert losses.shape == (3,) and losses.dtype == torch.float32 and torch.isfinite(losses).all()


def test_other_data_gets_a_new_run_folder_and_is_never_resumed(tmp_path):
    """Issue 10.1: a run folder is keyed on the data's content, and a checkpoint for other data is refused."""
    from cfb_lib import common

    cfg = tiny_cfg(num_steps=20)
    data, other = toy_data(seed=0), toy_data(seed=1)
    run_a, run_b = fb.stage_run_dir(cfg, data, tmp_path), fb.stage_run_dir(cfg, other, tmp_path)  # the fb stage's
    assert run_a == common.run_dir(tmp_path, f"fb_seed{cfg.seed}", fb.config_key(fb.to_dict(cfg)),
                                   fb.data_fingerprint(data))
    assert run_a != run_b  # other data: a new folder, the old one is left alone
    assert fb.stage_run_dir(dataclasses.replace(cfg, num_steps=99), data, tmp_path) == run_a  # longer: continues
    assert fb.data_fingerprint(toy_data(seed=0)) == fb.data_fingerprint(data)  # same content, same folder
    a = fb.train(cfg, data, run_a, progress=False)
    b = fb.train(cfg, other, run_b, progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert _agent_state(run_a)["data"] == fb.data_fingerprint(data)
    with pytest.raises(ValueError, match="trained on other data"):  # the same folder with other data
        fb.train(cfg, other, run_a, progress=False)


def test_identical_runs_write_byte_identical_files(tmp_path):
    """Issue 10.9: checkpoints and model files do not depend on the file name or a random id."""
    cfg = tiny_cfg(num_steps=20)
    fb.train(cfg, toy_data(), tmp_path / "a", progress=False)
    fb.train(cfg, toy_data(), tmp_path / "b", progress=False)
    assert (tmp_path / "a" / "model.pt").read_bytes() == (tmp_path / "b" / "model.pt").read_bytes()
    # the checkpoints differ only in the pieces' wall-clock records
    sa, sb = _agent_state(tmp_path / "a"), _agent_state(tmp_path / "b")
    for s in (sa, sb):
        for p in s["pieces"]:
            p.pop("started"), p.pop("seconds")
    assert sa.keys() == sb.keys() and sa["pieces"] == sb["pieces"]
    for key in ("agent", "curve", "step", "config", "data", "loss_count"):
        assert repr(sa[key]) == repr(sb[key]), key
    model = fb.load_model(tmp_path / "a" / "model.pt")
    fb.save_model(model, tmp_path / "seed0.pt")
    fb.save_model(model, tmp_path / "copy" / "other_name.pt")
    assert (tmp_path / "seed0.pt").read_bytes() == (tmp_path / "copy" / "other_name.pt").read_bytes()


def test_value_is_the_actors_objective_at_its_own_action():

    torch.manual_seed(0)
    model = FBModel(FBArch(z_dim=8, preprocessor_hidden_dim=16, preprocessor_output_dim=8, f_hidden_dim=16,
                           b_hidden_dim=16, actor_hidden_dim=16))
    obs, z = torch.randn(5, 4), fb.project_z(torch.randn(8))
    F_out = model.forward_map(obs, model.actor(obs, z.expand(5, -1)), z.expand(5, -1))  # [2, 5, 8]
    expected = torch.minimum(F_out[0] @ z, F_out[1] @ z)
    torch.testing.assert_close(model.value(obs, z), expected)


def _batch(n=16, seed=0):
    d = toy_data(n, seed)
    return [torch.as_tensor(d[k]) for k in ("observation", "action", "next_observation")]


def test_per_network_learning_rates_reach_the_optimisers():
    agent = fb.FBAgent(tiny_cfg(lr=1e-4, lr_b=1e-6, lr_actor=1e-6))
    assert [g["lr"] for g in agent.fb_opt.param_groups] == [1e-4, 1e-6]
    assert agent.actor_opt.param_groups[0]["lr"] == 1e-6
    b0 = [p.detach().clone() for p in agent.model.backward_map.parameters()]
    f0 = [p.detach().clone() for p in agent.model.forward_map.parameters()]
    agent.update(*_batch(), torch.Generator().manual_seed(0))
    db = max((p - q).abs().max().item() for p, q in zip(agent.model.backward_map.parameters(), b0))
    df = max((p - q).abs().max().item() for p, q in zip(agent.model.forward_map.parameters(), f0))
    assert db <= 1.1e-6 < 0.5e-4 < df  # Adam's first step moves each weight by about its lr (float32 rounding)


def test_cosine_lr_decay_values_and_hold():
    agent = fb.FBAgent(tiny_cfg(lr=1e-3, lr_b=1e-5, lr_decay_steps=100, lr_decay_to=0.1))
    lrs = lambda: [g["lr"] for opt in (agent.fb_opt, agent.actor_opt) for g in opt.param_groups]  # noqa: E731
    agent.set_lr(0)
    assert lrs() == pytest.approx([1e-3, 1e-5, 1e-3])
    agent.set_lr(50)  # half way: 0.1 + 0.9 * 0.5 = 0.55
    assert lrs() == pytest.approx([0.55e-3, 0.55e-5, 0.55e-3])
    agent.set_lr(100)
    assert lrs() == pytest.approx([1e-4, 1e-6, 1e-4])
    agent.set_lr(10_000)  # held after the decay
    assert lrs() == pytest.approx([1e-4, 1e-6, 1e-4])
    const = fb.FBAgent(tiny_cfg(lr=1e-3))
    const.set_lr(10_000)
    assert [g["lr"] for g in const.actor_opt.param_groups] == [1e-3]
    with pytest.raises(ConfigError, match="lr_decay_to"):
        from_dict(FBConfig, {"lr_decay_to": 1.5}, "fb")


def test_resume_with_lr_decay_is_exact(tmp_path):
    data = toy_data()
    cfg = tiny_cfg(lr=1e-3, lr_decay_steps=25)
    a = fb.train(cfg, data, tmp_path / "a", progress=False)
    fb.train(cfg, data, tmp_path / "b", progress=False, stop_after=10)
    b = fb.train(cfg, data, tmp_path / "b", progress=False)
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k
    # the decay changes the run
    c = fb.train(tiny_cfg(lr=1e-3), data, tmp_path / "c", progress=False)
    assert not all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values()))


def test_gradient_clamp_bounds_every_element():
    agent = fb.FBAgent(tiny_cfg(grad_clamp=1e-3, lr=1.0))  # lr 1: the step shows the clamped gradient
    before = [p.detach().clone() for p in agent.model.forward_map.parameters()]
    agent.update(*_batch(), torch.Generator().manual_seed(0))
    grads = [p.grad for p in agent._online if p.grad is not None]
    assert grads and max(g.abs().max().item() for g in grads) <= np.float32(1e-3)
    assert any((p - q).abs().max() > 0 for p, q in zip(agent.model.forward_map.parameters(), before))
    with pytest.raises(ConfigError, match="grad_clamp"):
        from_dict(FBConfig, {"grad_clamp": -1.0}, "fb")


def test_orthogonal_init_gives_orthogonal_weights_and_zero_biases():
    agent = fb.FBAgent(tiny_cfg(init="orthogonal"))
    lin = [m for m in agent.model.modules() if isinstance(m, nn.Linear)]
    for m in lin:
        w = m.weight.detach()
        gram = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(gram, torch.eye(gram.shape[0]), atol=1e-5, rtol=0)
        assert m.bias.abs().max() == 0
    default = fb.FBAgent(tiny_cfg(init="default"))
    assert any(m.bias.abs().max() > 0 for m in default.model.modules() if isinstance(m, nn.Linear))


def test_mean_of_heads_target_differs_from_min_only_in_the_target():
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a, b = fb.FBAgent(tiny_cfg()), fb.FBAgent(tiny_cfg(target_heads="mean"))
    la, lb = a.update(*_batch(), gen()), b.update(*_batch(), gen())
    assert la[1] == lb[1]  # same init, same batch: the orthonormality loss is identical
    assert la[0] != lb[0]  # the FB loss sees a different target
    with pytest.raises(ConfigError, match="target_heads"):
        from_dict(FBConfig, {"target_heads": "max"}, "fb")


def test_position_only_backward_map_ignores_velocity():
    model = FBModel(FBArch(**TINY_ARCH, b_input="position"))
    s = torch.tensor([[0.1, 0.2, 0.0, 0.0], [0.1, 0.2, 0.05, -0.05]])
    out = model.backward_map(s)
    torch.testing.assert_close(out[0], out[1])
    assert model.backward_map.net[0].in_features == 2
    with pytest.raises(ConfigError, match="b_input"):
        from_dict(FBArch, {"b_input": "velocity"}, "fb.arch")


def test_benchmark_fused_heads_give_the_same_losses_and_gradients():
    """The `fused_heads` variant of benchmarks/fb/fb_update.py computes what ForwardMap.forward computes."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("fb_update", Path(__file__).resolve().parents[1] / "benchmarks/fb/fb_update.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = FBConfig(arch=FBArch(preprocessor_hidden_dim=32, preprocessor_output_dim=16, f_hidden_dim=24,
                               b_hidden_dim=16, actor_hidden_dim=16, z_dim=8), batch_size=16, device="cpu")
    obs, act, nxt = torch.randn(16, 4) * 0.2, torch.rand(16, 2) * 2 - 1, torch.randn(16, 4) * 0.2
    out = {}
    for name, forward in (("eager", fb.ForwardMap.forward), ("fused", bench.fused_heads_forward)):
        agent = fb.FBAgent(cfg)
        original = fb.ForwardMap.forward
        fb.ForwardMap.forward = forward
        try:
            losses = agent.update(obs, act, nxt, torch.Generator().manual_seed(3))
        finally:
            fb.ForwardMap.forward = original
        out[name] = (losses, [p.grad.clone() for p in agent.model.parameters()])  # the step's gradients
    torch.testing.assert_close(out["fused"][0], out["eager"][0], rtol=1e-5, atol=1e-6)
    assert len(out["eager"][1]) == len(list(fb.FBModel(cfg.arch).parameters()))
    for a, b in zip(out["fused"][1], out["eager"][1]):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_standardize_obs_trains_on_z_scores_and_the_model_keeps_them(tmp_path):
    data = toy_data(400)
    model = fb.train(tiny_cfg(standardize_obs=True, num_steps=10), data, tmp_path / "run", progress=False)
    obs = data["observation"]
    np.testing.assert_allclose(model.obs_loc.numpy(), obs.mean(0), atol=1e-6)
    np.testing.assert_allclose(model.obs_scale.numpy(), obs.std(0, ddof=1), rtol=1e-4)
    x, z = torch.as_tensor(obs[:5]), fb.sample_sphere(5, 8, torch.Generator().manual_seed(0))
    with torch.no_grad():  # the public methods take raw observations and standardise them
        assert torch.equal(model.act(x, z), model.actor((x - model.obs_loc) / model.obs_scale, z))
        assert torch.equal(model.infer_z_goal(x[0]), model.backward_map(model.normalize(x[:1]))[0])
    loaded = fb.load_model(tmp_path / "run" / "model.pt")
    assert torch.equal(loaded.obs_scale, model.obs_scale) and torch.equal(loaded.act(x, z), model.act(x, z))
    # the same training without standardisation keeps the identity
    plain = fb.train(tiny_cfg(num_steps=10), data, tmp_path / "plain", progress=False)
    assert torch.equal(plain.obs_loc, torch.zeros(4)) and torch.equal(plain.obs_scale, torch.ones(4))


def test_model_files_without_the_standardisation_buffers_still_load(tmp_path):
    model = FBModel(FBArch(**TINY_ARCH))
    state = {k: v for k, v in model.state_dict().items() if not k.startswith("obs_")}
    from cfb_lib.common import save_checkpoint
    save_checkpoint(tmp_path / "old.pt", {"format": fb.MODEL_FORMAT, "arch": dataclasses.asdict(model.arch),
                                          "state_dict": state})
    loaded = fb.load_model(tmp_path / "old.pt")
    assert torch.equal(loaded.obs_loc, torch.zeros(4)) and torch.equal(loaded.obs_scale, torch.ones(4))


def test_compiled_update_matches_eager_and_shares_the_run(tmp_path):
    """`compile: true` (torch.compile of the update's two loss computations) draws the same random numbers and
    gives the eager update's losses and networks up to float rounding over 12 updates; it shares the eager
    run's folder, and a compiled run resumes an eager checkpoint."""
    data = toy_data()
    eager, comp = fb.FBAgent(tiny_cfg(), "cpu"), fb.FBAgent(tiny_cfg(compile=True), "cpu")
    gens = [torch.Generator().manual_seed(0) for _ in range(2)]
    obs, act, nxt = (torch.as_tensor(data[k][:16]) for k in fb.DATA_KEYS)
    for _ in range(12):
        torch.testing.assert_close(comp.update(obs, act, nxt, gens[1]), eager.update(obs, act, nxt, gens[0]),
                                   rtol=1e-4, atol=1e-5)
    assert torch.equal(gens[0].get_state(), gens[1].get_state())
    for (k, x), (_, y) in zip(eager.model.state_dict().items(), comp.model.state_dict().items()):
        torch.testing.assert_close(y, x, rtol=1e-4, atol=1e-5, msg=k)
    assert fb.stage_run_dir(tiny_cfg(), data) == fb.stage_run_dir(tiny_cfg(compile=True), data)
    fb.train(tiny_cfg(num_steps=10), data, tmp_path, progress=False)
    fb.train(tiny_cfg(num_steps=20, compile=True), data, tmp_path, progress=False)
    assert [(p["from"], p["to"]) for p in fb.train_pieces(tmp_path / "checkpoint.pt")] == [(0, 10), (10, 20)]


# ---------------------------------------------------------------------------------------------- actor levers

def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _same(a, b) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b))


def test_actor_every_skips_the_actor_step_and_keeps_the_random_stream():
    agents = {m: fb.FBAgent(tiny_cfg(actor_every=m)) for m in (1, 2)}
    gens = {m: torch.Generator().manual_seed(0) for m in (1, 2)}
    a0 = _params(agents[2].model.actor)
    agents[1].update(*_batch(), gens[1])
    agents[2].update(*_batch(), gens[2])
    assert _same(_params(agents[2].model.actor), a0)  # step 1 of 2: no actor step
    assert not _same(_params(agents[1].model.actor), a0)
    assert _same(_params(agents[1].model.forward_map), _params(agents[2].model.forward_map))  # same F step
    assert torch.equal(gens[1].get_state(), gens[2].get_state())  # the same draws were made
    agents[2].update(*_batch(seed=1), gens[2])
    assert not _same(_params(agents[2].model.actor), a0)  # step 2 of 2: the actor moves


def test_actor_steps_takes_more_actor_steps_on_the_same_fb_step():
    one, two = fb.FBAgent(tiny_cfg()), fb.FBAgent(tiny_cfg(actor_steps=2))
    one.update(*_batch(), torch.Generator().manual_seed(0))
    two.update(*_batch(), torch.Generator().manual_seed(0))
    assert _same(_params(one.model.forward_map), _params(two.model.forward_map))
    assert not _same(_params(one.model.actor), _params(two.model.actor))
    assert two.actor_opt.state_dict()["state"][0]["step"].item() == 2  # two Adam steps on the actor
    assert one.actor_opt.state_dict()["state"][0]["step"].item() == 1


def test_actor_ema_averages_the_actor_and_never_enters_training(tmp_path):
    plain = fb.train(tiny_cfg(num_steps=12), toy_data(), tmp_path / "plain", progress=False)
    avg = fb.train(tiny_cfg(num_steps=12, actor_ema=0.25), toy_data(), tmp_path / "ema", progress=False)
    for name in ("forward_map", "backward_map", "actor"):  # training is the same with and without the copy
        assert _same(_params(getattr(plain, name)), _params(getattr(avg, name)))
    assert plain.actor_avg is None and avg.actor_avg is not None
    assert not _same(_params(avg.actor_avg), _params(avg.actor))
    loaded = fb.load_model(tmp_path / "ema" / "model.pt")
    assert loaded.default_action == "average" and fb.load_model(tmp_path / "plain" / "model.pt").default_action == "actor"
    obs, z = torch.as_tensor(toy_data(5)["observation"]), fb.sample_sphere(1, 8, torch.Generator().manual_seed(1))[0]
    assert torch.allclose(loaded.act(obs, z), avg.actor_avg(obs, z.expand(5, -1)))
    assert torch.allclose(loaded.act(obs, z, "actor"), avg.actor(obs, z.expand(5, -1)))
    with pytest.raises(ValueError, match="no averaged actor"):
        plain.act(obs, z, "average")


def test_actor_ema_one_step_is_the_polyak_formula():
    agent = fb.FBAgent(tiny_cfg(actor_ema=0.1))
    before = _params(agent.model.actor)
    assert _same(_params(agent.model.actor_avg), before)  # starts as the online actor
    agent.update(*_batch(), torch.Generator().manual_seed(0))
    for a, p0, p1 in zip(agent.model.actor_avg.parameters(), before, agent.model.actor.parameters()):
        torch.testing.assert_close(a, p0 + 0.1 * (p1 - p0))


def test_actor_every_resumes_exactly(tmp_path):
    cfg = tiny_cfg(num_steps=15, actor_every=2, checkpoint_every=5, actor_ema=0.1)
    whole = fb.train(cfg, toy_data(), tmp_path / "whole", progress=False)
    fb.train(cfg, toy_data(), tmp_path / "pieces", progress=False, stop_after=5)  # stops on an odd update
    pieces = fb.train(cfg, toy_data(), tmp_path / "pieces", progress=False)
    assert _same(_params(whole), _params(pieces))
    assert (tmp_path / "whole" / "curve.csv").read_text() == (tmp_path / "pieces" / "curve.csv").read_text()


def test_greedy_action_is_the_argmax_of_the_critic_over_grid_and_actor():
    model = FBModel(FBArch(**TINY_ARCH))
    obs = torch.as_tensor(toy_data(6)["observation"])
    z = fb.sample_sphere(1, 8, torch.Generator().manual_seed(2))[0]
    a = model.act(obs, z, "greedy")  # [6, 2]
    g = torch.linspace(-1, 1, fb.GREEDY_GRID)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        for i in range(len(obs)):
            cand = torch.cat([grid, model.act(obs[i:i + 1], z)])  # [50, 2]
            q = (model.forward_map(obs[i].expand(len(cand), -1), cand, z.expand(len(cand), -1)) * z).sum(-1).amin(0)
            torch.testing.assert_close(a[i], cand[q.argmax()])
    with pytest.raises(ValueError, match="unknown FB action"):
        fb.make_policy(model, z, "best")


def test_new_levers_at_their_neutral_values_keep_the_stored_runs_folders(tmp_path):
    from cfb_lib import common
    from cfb_lib.config import to_dict

    cfg, data = tiny_cfg(), toy_data()
    old = {k: v for k, v in to_dict(cfg).items() if k not in fb.NEUTRAL}  # a config from before the levers
    old["arch"] = {k: v for k, v in old["arch"].items() if f"arch.{k}" not in fb.NEUTRAL}
    assert fb.stage_run_dir(cfg, data, tmp_path) == common.run_dir(tmp_path, "fb_seed3", old, fb.data_fingerprint(data))
    assert fb.stage_run_dir(tiny_cfg(actor_every=2), data, tmp_path) != fb.stage_run_dir(cfg, data, tmp_path)
    fourier = tiny_cfg(arch=dataclasses.replace(cfg.arch, fourier_freqs=(2.5,)))
    assert fb.stage_run_dir(fourier, data, tmp_path) != fb.stage_run_dir(cfg, data, tmp_path)
    assert fb._config_diff(old, cfg) == []
    assert fb._config_diff(old, tiny_cfg(actor_ema=0.1)) == ["actor_ema: checkpoint '<missing>' != config 0.1"]
    assert fb._config_diff(old, fourier) == ["arch.fourier_freqs: checkpoint '<missing>' != config (2.5,)"]


@pytest.mark.parametrize("kw, msg", [({"actor_every": 0}, "actor_every"), ({"actor_steps": 1.5}, "actor_steps"),
                                     ({"actor_ema": 1.0}, "actor_ema")])
def test_actor_lever_errors_name_the_setting(kw, msg):
    with pytest.raises(ValueError, match=msg):
        tiny_cfg(**kw)


def _fb_screen():
    import importlib.util

    spec = importlib.util.spec_from_file_location("fb_screen", Path(__file__).resolve().parents[1] / "benchmarks/fb/fb_screen.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_screen_arms_change_only_their_lever_and_the_time_scale_arm_has_its_own_data():
    from cfb_lib import config

    S = _fb_screen()
    P = config.load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    for arm, sets in S.ARMS.items():
        env, fbs = S.arm_sections(P, sets)
        changed = [f"env.{k}" for k in env if env[k] != P["env"][k]] + \
                  [f"fb.{k}" for k in fbs if fbs[k] != P["fb"][k] and k != "arch"] + \
                  [f"fb.arch.{k}" for k in fbs["arch"] if fbs["arch"][k] != P["fb"]["arch"][k]]
        assert changed == [s.split("=")[0] for s in sets if not s.startswith("data.train_run=")], arm
    env, _ = S.arm_sections(P, S.ARMS["action_repeat4"])
    assert S.dataset_path(env["action_repeat"]).name == "train_ar4.npz"
    assert S.dataset_path(1) == S.ROOT / "data/datasets/train.npz"
    # the arms on the paper's kind of data train on a long run's sub-sample at their own time scale
    run = S.ARMS["run_action_repeat2"]
    assert S.train_run_of(run) == "k2" and S.arm_sections(P, run)[0]["action_repeat"] == 2
    assert S.dataset_path(2, S.train_run_of(run)) == S.ROOT / "data/study/train_run/k2/train.npz"
    assert S.train_run_of(S.ARMS["default"]) is None
    with pytest.raises(SystemExit, match="env.KEY=VALUE, fb.KEY=VALUE or data.train_run=NAME"):
        S.arm_sections(P, ["td7.lr=1"])
    with pytest.raises(ConfigError, match="actor_evry"):
        S.arm_sections(P, ["fb.actor_evry=2"])


def test_screen_report_copies_curves_only_from_runs_past_the_update(tmp_path):
    S = _fb_screen()
    for name, snaps in (("done", (30_000, 60_000)), ("short", (30_000,)), ("fresh", ()), ("longer", (90_000,))):
        (tmp_path / name).mkdir()
        for f in ("curve.csv", "arm.json", *(f"model_{u}.pt" for u in snaps)):
            (tmp_path / name / f).write_text("x")
    (tmp_path / "no_curve").mkdir()
    (tmp_path / "no_curve" / "model_60000.pt").write_text("x")
    assert [p.name for p in S.runs_past(60_000, tmp_path)] == ["done", "longer"]


def test_screen_report_reuses_a_written_point_and_recomputes_for_another_model(tmp_path):
    """A point read back from its JSON file matches the key it was written with (the penalties are a tuple
    in code and a list in JSON: once they never compared equal, and every report re-evaluated every point)."""
    from cfb_lib import common, config
    from cfb_lib import evaluation as ev

    S = _fb_screen()
    P = config.load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    env, evc = from_dict(ev.EnvConfig, P["env"], "env"), from_dict(ev.EvalConfig, P["evaluation"], "evaluation")
    model = tmp_path / "model_60000.pt"
    model.write_bytes(b"weights")
    key = S.point_key(model, env, evc)
    common.write_json(tmp_path / "point.json", {"key": key, "code": "c1", "returns": {}})
    assert S.cached_point(tmp_path / "point.json", key, "c1")["code"] == "c1"
    assert S.cached_point(tmp_path / "point.json", key, "c2")["code"] == "c1"  # other code: kept, with a warning
    model.write_bytes(b"other weights")
    assert S.cached_point(tmp_path / "point.json", S.point_key(model, env, evc), "c1") is None
    assert S.cached_point(tmp_path / "missing.json", key, "c1") is None


def test_a_finished_run_kept_without_its_checkpoint_is_taken_not_retrained(tmp_path):
    cfg = tiny_cfg(num_steps=10, checkpoint_every=5)
    run = tmp_path / "run"
    trained = fb.train(cfg, toy_data(), run, progress=False)
    pieces = fb.run_pieces(run)
    assert pieces == fb.train_pieces(run / "checkpoint.pt") and pieces[-1]["to"] == 10 and "seconds" in pieces[-1]
    (run / "checkpoint.pt").unlink()  # what the store keeps of a finished run: model.pt, curve.csv, pieces.json
    assert fb.run_pieces(run) == pieces
    kept = fb.train(cfg, toy_data(), run, progress=False)
    assert _same(_params(kept), _params(trained)) and not (run / "checkpoint.pt").exists()
    with pytest.raises(FileNotFoundError, match="without its training state"):
        fb.train(tiny_cfg(num_steps=20, checkpoint_every=5), toy_data(), run, progress=False)
    (run / fb.PIECES_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="not an FB run folder"):
        fb.run_pieces(run)


def test_screen_lever_effects_take_each_arms_best_action_against_the_default_actor():
    import pandas as pd

    from cfb_lib import envs

    S = _fb_screen()
    rows = []
    for arm, action, vals in (("default", "actor", (700, 10, 0, 0)), ("default", "greedy", (900, 0, 0, 0)),
                              ("k4", "actor", (100, 700, 600, 100)), ("k4", "average", (200, 650, 500, 400))):
        rows += [{"arm": arm, "update": 60_000, "action": action, "task": t, "n_seeds": 2, "iqm": v,
                  "ci_low": v, "ci_high": v} for t, v in zip(envs.TASKS, vals)]
    rows.append({"arm": "k4", "update": 60_000, "action": "ceiling_actor", "task": "FB", "n_seeds": 2, "iqm": 1e4,
                 "ci_low": 0, "ci_high": 0})  # not a train task: ignored
    eff = S.lever_effects(pd.DataFrame(rows)).set_index("arm")
    assert eff.loc["k4", "action"] == "average"  # mean 437.5 beats the actor's 375
    assert [eff.loc["k4", f"Δ {t.removeprefix('reach_').replace('_', ' ')}"] for t in envs.TASKS] == [-500, 640, 500, 400]
    assert eff.loc["k4", "short of the bar (TL / TR / BL / BR)"] == "650 / 0 / 0 / 0"
    assert eff.loc["default", "action"] == "greedy" and eff.index[0] == "k4"  # best first
    assert S.lever_effects(pd.DataFrame([r for r in rows if r["arm"] != "default"])).empty  # no baseline


def test_screen_bar_figure_shows_each_arm_at_its_best_action(tmp_path):
    import pandas as pd

    from cfb_lib import envs

    S = _fb_screen()
    rows = [{"arm": arm, "update": 150_000, "action": action, "task": t, "n_seeds": 3, "iqm": v,
             "ci_low": v - 10, "ci_high": v + 10}
            for arm, action, vals in (("k2", "actor", (400, 300, 200, 100)), ("k2", "average", (600, 400, 400, 0)),
                                      ("z200", "greedy", (0, 0, 0, 0)))
            for t, v in zip(envs.TASKS, vals)]
    summary = pd.DataFrame(rows)
    assert S.best_actions(summary) == {"k2": "average", "z200": "greedy"}  # mean 350 beats 250
    S.plot_bars(summary, tmp_path / "bars")
    assert (tmp_path / "bars.png").stat().st_size > 10_000 and (tmp_path / "bars.pdf").exists()


def test_fourier_features_are_what_every_network_sees_and_survive_the_model_file(tmp_path):
    arch = FBArch(**{**TINY_ARCH, "fourier_freqs": (1.25, 5.0)})
    assert arch.input_dim == 4 + 4 * 2
    model = fb.FBModel(arch)
    obs = torch.tensor([[0.2, -0.1, 0.5, 0.7]])
    enc = model.encode(obs)  # [1, 12]: x, y, vx, vy, sin(2π·1.25x), sin(2π·5x), sin(2π·1.25y), sin(2π·5y), then cos
    want = [0.2, -0.1, 0.5, 0.7, math.sin(math.pi / 2), math.sin(2 * math.pi), math.sin(-math.pi / 4),
            math.sin(-math.pi), math.cos(math.pi / 2), math.cos(2 * math.pi), math.cos(-math.pi / 4), math.cos(-math.pi)]
    assert torch.allclose(enc, torch.tensor([want]), atol=1e-6)
    assert model.forward_map.pre_sa[0].in_features == 12 + 2 and model.actor.pre_s[0].in_features == 12
    assert fb.FBModel(FBArch(**{**TINY_ARCH, "fourier_freqs": (1.25,), "b_input": "position"})).backward_map.net[0].in_features == 2 + 4
    # the features reach the networks: the same weights act differently when the frequencies change
    other = fb.FBModel(FBArch(**{**TINY_ARCH, "fourier_freqs": (2.5, 10.0)}))
    other.load_state_dict(model.state_dict())
    z = torch.ones(arch.z_dim)
    assert not torch.allclose(model.act(obs, z, "actor"), other.act(obs, z, "actor"))
    # training encodes the data once, and the model file keeps the frequencies
    cfg = tiny_cfg(arch=arch, num_steps=10, checkpoint_every=5)
    trained = fb.train(cfg, toy_data(), tmp_path / "run", progress=False)
    loaded = fb.load_model(tmp_path / "run" / "model.pt")
    assert loaded.arch.fourier_freqs == (1.25, 5.0) and torch.equal(loaded.freqs, torch.tensor([1.25, 5.0]))
    assert torch.equal(loaded.act(obs, z, "actor"), trained.act(obs, z, "actor"))
    assert torch.equal(loaded.infer_z_goal(obs[0]), loaded.backward_map(loaded.encode(obs))[0])
    with pytest.raises(ValueError, match="fourier_freqs"):
        FBArch(**{**TINY_ARCH, "fourier_freqs": (0.0,)})
    with pytest.raises(ConfigError, match="fourier_freqs"):
        from_dict(FBArch, {"fourier_freqs": ["a"]}, "arch")


def test_adoption_check_needs_the_mean_and_two_rows_apart_and_ignores_dense_tails():
    """An arm is adoptable only above the default on the mean of Table 1's train rows with its CI above the
    default's on two rows; [~1e-80, ~1e-80] against [0, 0] is no row apart; arms short of seeds are left out."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("adoption_check", Path(__file__).resolve().parents[1]
                                                  / "benchmarks/fb/adoption_check.py")
    A = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(A)
    tasks = ["reach_top_left", "reach_top_right", "reach_bottom_right"]
    default = {"reach_top_left": (250.0, 120.0, 440.0), "reach_top_right": (150.0, 0.0, 310.0),
               "reach_bottom_right": (0.0, 0.0, 0.0)}
    tails = [1e-80] * 10

    def point(tl, tr, br=tails, sets=("data.train_run=k2",)):
        return {"sets": list(sets), "returns": {"actor": {"reach_top_left": tl, "reach_top_right": tr,
                                                          "reach_bottom_left": tails, "reach_bottom_right": br}}}

    good = {s: point([900.0 + s] * 10, [700.0] * 10) for s in range(3)}  # two rows apart, the third [~0, ~0]
    one_row = {s: point([900.0] * 10, [200.0] * 10) for s in range(3)}  # top left apart only
    few = {0: point([990.0] * 10, [990.0] * 10)}
    df = A.check({"good": good, "one_row": one_row, "few": few}, default, tasks, min_seeds=3, reps=200, seed=0)
    assert list(df["arm"]) == ["good", "one_row"]  # best mean first; 'few' has one seed
    g = df.set_index("arm")
    assert g.at["good", "adoptable"] and g.at["good", "rows apart"] == "top left / top right"
    assert not g.at["one_row", "adoptable"] and g.at["one_row", "rows apart"] == "top left"
    assert g.at["good", "short of the bar (TL / TR / BL / BR)"] == "0 / 0 / 500 / 300"
    assert g.at["good", "data"] == "uniform 1M of k2"
    old_data = {s: point([950.0] * 10, [800.0] * 10, sets=()) for s in range(3)}  # the first-1M data
    assert len(A.check({"old": old_data}, default, tasks, 3, 200, 0)) == 0  # not a candidate by default
    anyd = A.check({"old": old_data}, default, tasks, 3, 200, 0, any_data=True).set_index("arm")
    assert anyd.at["old", "data"] == "first 1M" and anyd.at["old", "adoptable"]
