"""Tests of cfb_lib.td7 (offline TD7, the oracle baseline). CPU, small sizes, about half a minute in all."""

from __future__ import annotations

import copy
import csv
import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cfb_lib import td7
from cfb_lib.td7 import agent as td7_agent
from cfb_lib.config import ConfigError, from_dict


@pytest.fixture(autouse=True)
def _one_thread():
    """Tiny networks run fastest (and most reproducibly) on one intra-op thread."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_cfg(**kw) -> td7.TD7Config:
    base = dict(batch_size=32, zs_dim=8, enc_hidden=16, critic_hidden=16, actor_hidden=16, num_steps=30,
                target_update_every=5, log_every=4, eval_every=10, checkpoint_every=10, device="cpu",
                seed=3)
    base.update(kw)
    return td7.TD7Config(**base)


def reach_data(n: int = 2000, seed: int = 0) -> dict[str, np.ndarray]:
    """1-D reach task: x in [-1, 1], x' = clip(x + 0.1·a), reward 1 - |x'|, uniform random actions."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    a = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
    x2 = np.clip(x + 0.1 * a, -1, 1).astype(np.float32)
    return {"observation": x, "action": a, "reward": (1 - np.abs(x2[:, 0])).astype(np.float32),
            "next_observation": x2}


def random_data(n: int = 200, obs_dim: int = 4, act_dim: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"observation": rng.normal(size=(n, obs_dim)).astype(np.float32),
            "action": rng.uniform(-1, 1, (n, act_dim)).astype(np.float32),
            "reward": rng.normal(size=n).astype(np.float32),
            "next_observation": rng.normal(size=(n, obs_dim)).astype(np.float32)}


# -- pure functions ----------------------------------------------------------------------------


def test_avg_l1_norm_hand_computed():
    x = torch.tensor([[1.0, -3.0, 2.0, -2.0], [0.0, 0.0, 0.0, 0.0], [4.0, 4.0, -4.0, 0.0]])
    out = td7.avg_l1_norm(x)
    # mean |x| per row: 2, 0 (-> eps, stays 0), 3
    expected = torch.tensor([[0.5, -1.5, 1.0, -1.0], [0.0, 0.0, 0.0, 0.0], [4 / 3, 4 / 3, -4 / 3, 0.0]])
    torch.testing.assert_close(out, expected)


def test_lap_huber_hand_computed():
    td = torch.tensor([[0.5, 2.0], [0.0, 1.0], [0.9, 3.0]])
    # min_priority 1: rows 0.125 + 2 = 2.125; 0 + 1 = 1 (x = 1 is not < 1); 0.405 + 3 = 3.405
    assert td7.lap_huber(td, 1.0).item() == pytest.approx((2.125 + 1.0 + 3.405) / 3)
    # min_priority 2: rows 0.125 + 4 = 4.125; 0 + 0.5 = 0.5; 0.405 + 6 = 6.405
    assert td7.lap_huber(td, 2.0).item() == pytest.approx((4.125 + 0.5 + 6.405) / 3)


def test_lap_priority_hand_computed():
    td = torch.tensor([[0.5, 0.2], [2.0, 1.0], [0.1, 5.0]])
    expected = torch.tensor([1.0, 2.0 ** 0.4, 5.0 ** 0.4])
    torch.testing.assert_close(td7.lap_priority(td, 0.4, 1.0), expected)


def test_bc_actor_loss_hand_computed():
    q = torch.tensor([[1.0, 3.0], [-2.0, 2.0]], requires_grad=True)
    pi = torch.tensor([[0.5], [0.0]])
    a = torch.tensor([[0.0], [1.0]])
    # mean Q = 1, mean |Q| = 2, MSE = (0.25 + 1) / 2 = 0.625 -> -1 + 0.1 * 2 * 0.625 = -0.875
    loss = td7.td3_bc_actor_loss(q, pi, a, 0.1)
    assert loss.item() == pytest.approx(-0.875)
    loss.backward()  # mean|Q| is detached: dL/dQ = -1/4 everywhere
    torch.testing.assert_close(q.grad, torch.full((2, 2), -0.25))
    assert td7.td3_bc_actor_loss(q, pi, a, 0.0).item() == pytest.approx(-1.0)


def test_value_clip_range_updates_only_at_target_updates():
    vc = td7.ValueClip()
    q = torch.tensor([-10.0, 2.0, 10.0])
    torch.testing.assert_close(vc.clip(q), torch.zeros(3))  # the reference starts at [0, 0]
    vc.observe(torch.tensor([[-3.0], [5.0]]))
    torch.testing.assert_close(vc.clip(q), torch.zeros(3))  # observed, but no target update yet
    vc.on_target_update()
    torch.testing.assert_close(vc.clip(q), torch.tensor([-3.0, 2.0, 5.0]))
    vc.observe(torch.tensor([[7.0]]))
    torch.testing.assert_close(vc.clip(q), torch.tensor([-3.0, 2.0, 5.0]))
    vc.on_target_update()  # running range over all targets: min stays -3, max becomes 7
    torch.testing.assert_close(vc.clip(q), torch.tensor([-3.0, 2.0, 7.0]))
    torch.testing.assert_close(td7.clip_value(q, -1.0, 1.0), torch.tensor([-1.0, 1.0, 1.0]))


def test_agent_clip_range_changes_only_at_target_update():
    cfg = tiny_cfg(target_update_every=5)
    buf = td7.LAPBuffer(random_data(), torch.device("cpu"), cfg.alpha, cfg.min_priority)
    agent = td7.TD7Agent(cfg, buf.obs_dim, buf.act_dim, device="cpu")
    ranges = []
    for _ in range(10):
        agent.update(buf)
        ranges.append((agent.value_clip.lo.item(), agent.value_clip.hi.item()))
    assert all(r == (0.0, 0.0) for r in ranges[:4])
    assert ranges[4] != (0.0, 0.0) and all(r == ranges[4] for r in ranges[4:9])


# -- LAP sampling --------------------------------------------------------------------------------


@pytest.mark.parametrize("block", [None, 2, 4])  # default (1 row per block here), 2 blocks, 1 block
def test_lap_sampling_follows_priority_power_alpha(block):
    data = random_data(n=4)
    buf = td7.LAPBuffer(data, torch.device("cpu"), alpha=0.4, min_priority=1.0, block=block)
    assert torch.equal(buf.priority[:4], torch.ones(4))  # all start at 1
    td = torch.tensor([[0.5, 0.2], [2.0, 1.0], [5.0, 4.0], [0.0, 10.0]])  # |δ| per head
    buf.update_priority(torch.arange(4), td)
    p = np.array([1.0, 2.0, 5.0, 10.0]) ** 0.4
    g = torch.Generator().manual_seed(0)
    idx = buf.sample_indices(200_000, g).numpy()
    freq = np.bincount(idx, minlength=4) / idx.size
    np.testing.assert_allclose(freq, p / p.sum(), atol=0.005)
    assert buf.max_priority.item() == pytest.approx(10.0 ** 0.4)


def test_lap_sampling_many_blocks_with_padding():
    n = 50  # blocks of 8 rows, the last one padded with zero mass
    buf = td7.LAPBuffer(random_data(n=n), torch.device("cpu"), alpha=0.4, min_priority=1.0, block=8)
    assert buf.n_blocks == 7
    td = torch.rand(n, 2, generator=torch.Generator().manual_seed(1)) * 20
    buf.update_priority(torch.arange(n), td)
    p = td7.lap_priority(td, 0.4, 1.0).numpy().astype(np.float64)
    idx = buf.sample_indices(200_000, torch.Generator().manual_seed(2)).numpy()
    assert idx.max() < n
    freq = np.bincount(idx, minlength=n) / idx.size
    np.testing.assert_allclose(freq, p / p.sum(), atol=0.0025)
    buf.reset_max_priority()
    assert buf.max_priority.item() == pytest.approx(p.max(), rel=1e-6)


# -- learning --------------------------------------------------------------------------------------


def test_td7_solves_1d_reach(tmp_path):
    cfg = tiny_cfg(batch_size=64, zs_dim=16, enc_hidden=32, critic_hidden=32, actor_hidden=32,
                   num_steps=1500, target_update_every=50, log_every=500, eval_every=500,
                   checkpoint_every=1500, discount=0.9, seed=0)
    agent = td7.train(cfg, reach_data(), tmp_path, progress=False)
    act = agent.act(torch.tensor([[-0.5], [0.5], [-0.9], [0.9]]))[:, 0]
    assert act[0] > 0.15 and act[2] > 0.15, act  # left of the goal: move right
    assert act[1] < -0.15 and act[3] < -0.15, act  # right of the goal: move left
    obs = torch.tensor([[0.0], [-0.9], [0.9]])
    v = agent.q_values(obs)  # V(s) = min Q(s, pi(s))
    assert v.shape == (3,) and v[0] > v[1] + 0.5 and v[0] > v[2] + 0.5, v  # the goal is worth more
    assert torch.equal(agent.q_values(obs, agent.act(obs)), v)
    assert agent.q_values(obs[:1], torch.tensor([[1.0]])) < v[0]  # leaving the goal at full speed costs
    rows = list(csv.DictReader(open(tmp_path / "curve.csv")))
    assert [int(r["step"]) for r in rows] == [500, 1000, 1500]
    assert float(rows[-1]["critic_loss"]) < float(rows[0]["critic_loss"]) * 2


# -- the fast update keeps the numerics -------------------------------------------------------------


def _plain_norm(x):
    return x / x.abs().mean(-1, keepdim=True).clamp(min=1e-8)


def _plain_update(ag: td7.TD7Agent, buf: td7.LAPBuffer, optims: list) -> torch.Tensor:
    """One TD7 update written plainly, as before the speed-up: one product per layer over concatenated
    inputs, autograd through the composite AvgL1Norm, F.elu (expm1) everywhere, and per-network
    torch.optim.Adam (non-fused) steps. Uses the networks, generator and value clip of `ag`."""
    cfg = ag.cfg
    elu, cat = F.elu, torch.cat

    def zs(enc, s):
        return _plain_norm(enc.zs3(elu(enc.zs2(elu(enc.zs1(s))))))

    def zsa(enc, z, a):
        return enc.zsa3(elu(enc.zsa2(elu(enc.zsa1(cat([z, a], 1))))))

    def q(critic, s, a, z_sa, z_s):
        sa, emb = cat([s, a], 1), cat([z_sa, z_s], 1)
        return cat([h.l3(elu(h.l2(elu(h.l1(cat([_plain_norm(h.embed(sa)), emb], 1))))))
                    for h in (critic.q1, critic.q2)], 1)

    def pi(actor, s, z):
        return torch.tanh(actor.l3(F.relu(actor.l2(F.relu(actor.l1(cat([_plain_norm(actor.l0(s)), z], 1)))))))

    def step(opt, loss, inputs=None):
        opt.zero_grad()
        loss.backward(inputs=inputs)
        opt.step()

    ag.step += 1
    idx, s, a, r, s2, not_done = buf.sample(cfg.batch_size, ag.generator)
    with torch.no_grad():
        next_zs = zs(ag.encoder, s2)
    encoder_loss = F.mse_loss(zsa(ag.encoder, zs(ag.encoder, s), a), next_zs)
    step(optims[0], encoder_loss)
    with torch.no_grad():
        fe, fet = ag.fixed_encoder, ag.fixed_encoder_target
        t_zs = zs(fet, s2)
        noise = torch.randn(a.shape, generator=ag.generator) * cfg.target_policy_noise
        a2 = (pi(ag.actor_target, s2, t_zs) + noise.clamp(-cfg.noise_clip, cfg.noise_clip)).clamp(-1, 1)
        q_next = q(ag.critic_target, s2, a2, zsa(fet, t_zs, a2), t_zs).amin(1, keepdim=True)
        y = r + not_done * cfg.discount * q_next.clamp(ag.value_clip.lo, ag.value_clip.hi)
        ag.value_clip.observe(y)
        f_zs = zs(fe, s)
        f_zsa = zsa(fe, f_zs, a)
    td = (q(ag.critic, s, a, f_zsa, f_zs) - y).abs()
    critic_loss = td7.lap_huber(td, cfg.min_priority)
    step(optims[1], critic_loss)
    buf.update_priority(idx, td)
    if ag.step % cfg.policy_freq == 0:
        p = pi(ag.actor, s, f_zs)
        actor_loss = td7.td3_bc_actor_loss(q(ag.critic, s, p, zsa(fe, f_zs, p), f_zs), p, a, cfg.bc_lambda)
        step(optims[2], actor_loss, list(ag.actor.parameters()))
        ag.last_actor_loss = actor_loss.detach()
    if ag.step % cfg.target_update_every == 0:
        for target, source in (("actor_target", "actor"), ("critic_target", "critic"),
                               ("fixed_encoder_target", "fixed_encoder"), ("fixed_encoder", "encoder")):
            getattr(ag, target).load_state_dict(getattr(ag, source).state_dict())
        buf.reset_max_priority()
        ag.value_clip.on_target_update()
    return torch.stack([critic_loss.detach(), ag.last_actor_loss, encoder_loss.detach()])


def test_update_matches_plain_reference():
    """12 updates (2 target updates, 6 actor updates) of TD7Agent.update equal the plain reference: losses,
    every network tensor, the Adam moments (the gradients' running averages: these show a change of the
    gradients by 1e-5 relative), the priorities and the clip range, up to float rounding."""
    cfg = tiny_cfg()
    data = random_data()
    fast, ref = (td7.TD7Agent(cfg, 4, 2, device="cpu") for _ in range(2))
    bufs = [td7.LAPBuffer(data, torch.device("cpu"), cfg.alpha, cfg.min_priority) for _ in range(2)]
    optims = [torch.optim.Adam(getattr(ref, k).parameters(), lr=cfg.lr) for k in ("encoder", "critic", "actor")]
    for _ in range(12):
        got, want = fast.update(bufs[0]), _plain_update(ref, bufs[1], optims)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6, equal_nan=True)
    a, b = fast.tensors(), ref.tensors()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    for k, opt in zip(("encoder_optim", "critic_optim", "actor_optim"), optims):
        fast_opt = getattr(fast, k)
        for p, q in zip(fast_opt.param_groups[0]["params"], opt.param_groups[0]["params"]):
            for m in ("exp_avg", "exp_avg_sq"):
                want = opt.state[q][m]
                torch.testing.assert_close(fast_opt.state[p][m], want, rtol=0, atol=1e-5 * float(want.abs().max()))
    torch.testing.assert_close(bufs[0].priority, bufs[1].priority, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(torch.stack([fast.value_clip.lo, fast.value_clip.hi]),
                               torch.stack([ref.value_clip.lo, ref.value_clip.hi]), rtol=1e-5, atol=1e-6)


# Losses [critic, actor, encoder] of the first 12 updates of tiny_cfg() on random_data(), and per network the
# sum and the sum of |.| of its parameters afterwards, recorded once from the implementation before the
# speed-up (commit 38ba351, Intel Xeon / AVX-512). rtol 1e-4 leaves room for other CPUs' rounding.
_GOLDEN_LOSSES = [
    [1.1709551811, float("nan"), 1.5240912437], [1.7887727022, -0.0952966213, 1.5415630341],
    [1.0985674858, -0.0952966213, 1.5023870468], [1.7444788218, -0.1214139611, 1.4343966246],
    [1.6928752661, -0.1214139611, 1.460935235], [1.4131282568, -0.1149209142, 1.4882878065],
    [1.868311882, -0.1149209142, 1.4796961546], [1.6515551805, -0.1114813164, 1.3914808035],
    [1.2468640804, -0.1114813164, 1.412140131], [2.1480765343, -0.1187960729, 1.3897447586],
    [1.6454689503, -0.1187960729, 1.363593936], [1.6607379913, -0.1123886555, 1.4158824682]]
_GOLDEN_SUMS = {
    "encoder": (-3.259632786, 149.299256803), "fixed_encoder": (-3.269071081, 149.312359124),
    "fixed_encoder_target": (-3.286307607, 149.368923252), "actor": (-7.350664379, 100.123107687),
    "actor_target": (-7.343594005, 100.125025712), "critic": (4.465627344, 208.412360118),
    "critic_target": (4.489102605, 208.434191227)}


def test_update_matches_golden_values_of_the_previous_implementation():
    cfg = tiny_cfg()
    buf = td7.LAPBuffer(random_data(), torch.device("cpu"), cfg.alpha, cfg.min_priority)
    agent = td7.TD7Agent(cfg, buf.obs_dim, buf.act_dim, device="cpu")
    losses = torch.stack([agent.update(buf) for _ in range(12)]).double()
    torch.testing.assert_close(losses, torch.tensor(_GOLDEN_LOSSES, dtype=torch.float64), rtol=1e-4, atol=1e-6,
                               equal_nan=True)
    for k, (total, l1) in _GOLDEN_SUMS.items():
        ps = [p.detach().double() for p in getattr(agent, k).parameters()]
        assert sum(float(p.sum()) for p in ps) == pytest.approx(total, rel=1e-4, abs=1e-4), k
        assert sum(float(p.abs().sum()) for p in ps) == pytest.approx(l1, rel=1e-4), k


def test_compiled_update_matches_eager(tmp_path):
    """`compile: true` (torch.compile of the two graph-building parts of the update) gives the eager update's
    losses, networks and priorities up to float rounding, over 12 updates (2 target updates, 6 actor updates);
    it shares the eager run's folder, and a compiled run resumes an eager checkpoint."""
    eager_cfg, comp_cfg = tiny_cfg(), tiny_cfg(compile=True)
    data = random_data()
    bufs = [td7.LAPBuffer(data, torch.device("cpu"), eager_cfg.alpha, eager_cfg.min_priority) for _ in range(2)]
    eager, comp = td7.TD7Agent(eager_cfg, 4, 2, device="cpu"), td7.TD7Agent(comp_cfg, 4, 2, device="cpu")
    for _ in range(12):
        torch.testing.assert_close(comp.update(bufs[1]), eager.update(bufs[0]), rtol=1e-5, atol=1e-6,
                                   equal_nan=True)
    a, b = comp.tensors(), eager.tensors()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    torch.testing.assert_close(bufs[1].priority, bufs[0].priority, rtol=1e-5, atol=1e-6)
    assert td7.stage_run_dir(eager_cfg, "c", "t", data) == td7.stage_run_dir(comp_cfg, "c", "t", data)
    cfg = dict(num_steps=8, checkpoint_every=4, log_every=4)
    td7.train(tiny_cfg(**cfg), data, tmp_path, progress=False, stop_after=4)
    assert td7.train(tiny_cfg(**cfg, compile=True), data, tmp_path, progress=False).step == 8


def test_avg_l1_norm_backward_matches_autograd():
    """The hand-written backward of AvgL1Norm against autograd of the composite (and gradcheck in float64),
    including a row at the eps clamp."""
    x = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(td7.avg_l1_norm, (x,))
    x = torch.randn(64, 32)
    x[3] *= 1e-10  # mean |x| < eps: the clamp is active (no gradient through the mean)
    x.requires_grad_(True)
    g = torch.randn(64, 32)
    (got,), (want,) = (torch.autograd.grad(f(x), x, g) for f in (td7.avg_l1_norm, _plain_norm))
    torch.testing.assert_close(td7.avg_l1_norm(x), _plain_norm(x), rtol=0, atol=0)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def test_no_grad_elu_equals_elu():
    x = torch.cat([torch.linspace(-30, 30, 10001), torch.linspace(-1e-3, 1e-3, 10001), torch.tensor([0.0])])
    with torch.no_grad():
        fast = td7._elu(x.clone())
    torch.testing.assert_close(fast, F.elu(x), rtol=0, atol=1.2e-7)
    assert torch.equal(fast[x > 0], x[x > 0])


def test_adam_step_equals_torch_adam():
    """One fused call for two optimisers = each optimiser's own (non-fused) step, and the state it leaves
    is a torch.optim.Adam state_dict that plain Adam loads and continues."""
    torch.manual_seed(0)
    nets = [torch.nn.Linear(5, 4), torch.nn.Linear(3, 2)]
    copies = [copy.deepcopy(n) for n in nets]
    fast = [torch.optim.Adam(n.parameters(), lr=1e-2, fused=True) for n in nets]
    plain = [torch.optim.Adam(n.parameters(), lr=1e-2) for n in copies]
    for _ in range(5):
        grads = [torch.randn_like(p) for n in nets for p in n.parameters()]
        td7.adam_step(fast, grads)
        for p, gr in zip([p for n in copies for p in n.parameters()], grads):
            p.grad = gr.clone()
        for opt in plain:
            opt.step()
    for n, c in zip(nets, copies):
        for p, q in zip(n.parameters(), c.parameters()):
            torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)
    for f, p in zip(fast, plain):
        fs, ps = f.state_dict(), p.state_dict()
        assert fs["state"].keys() == ps["state"].keys()
        assert all(fs["state"][i].keys() == ps["state"][i].keys() and fs["state"][i]["step"] == 5
                   for i in fs["state"])
        p.load_state_dict(fs)  # plain Adam reads the fused one's state


def test_resume_from_a_checkpoint_of_non_fused_adam(tmp_path):
    """Checkpoints written before the switch to fused Adam (param_groups with fused=None) load and continue
    exactly like an uninterrupted run."""
    cfg = tiny_cfg(target_update_every=4)
    data = random_data()
    bufs = [td7.LAPBuffer(data, torch.device("cpu"), cfg.alpha, cfg.min_priority) for _ in range(2)]
    full, resumed = (td7.TD7Agent(cfg, 4, 2, device="cpu") for _ in range(2))
    for _ in range(6):
        full.update(bufs[0])
    state = copy.deepcopy(full.state_dict())
    for opt_state in state["optims"].values():
        opt_state["param_groups"][0]["fused"] = None  # as torch.optim.Adam(params, lr) saved it
    resumed.load_state_dict(state)
    bufs[1].load_state_dict(bufs[0].state_dict())
    assert all(getattr(resumed, k).param_groups[0]["fused"] for k in td7._OPTIMS)
    for _ in range(5):
        torch.testing.assert_close(full.update(bufs[0]), resumed.update(bufs[1]), rtol=0, atol=0,
                                   equal_nan=True)
    a, b = full.tensors(), resumed.tensors()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_network_parameters_keep_their_names_and_shapes():
    """Checkpoints of earlier versions load (strict load_state_dict): same parameter names and shapes."""
    agent = td7.TD7Agent(tiny_cfg(), 4, 2, device="cpu")  # obs 4, act 2, zs 8, hidden 16
    lin = lambda name, o, i: {f"{name}.weight": (o, i), f"{name}.bias": (o,)}  # noqa: E731
    enc = {**lin("zs1", 16, 4), **lin("zs2", 16, 16), **lin("zs3", 8, 16),
           **lin("zsa1", 16, 10), **lin("zsa2", 16, 16), **lin("zsa3", 8, 16)}
    head = {**lin("embed", 16, 6), **lin("l1", 16, 32), **lin("l2", 16, 16), **lin("l3", 1, 16)}
    critic = {f"{q}.{k}": v for q in ("q1", "q2") for k, v in head.items()}
    actor = {**lin("l0", 16, 4), **lin("l1", 16, 24), **lin("l2", 16, 16), **lin("l3", 2, 16)}
    expected = {"encoder": enc, "fixed_encoder": enc, "fixed_encoder_target": enc, "actor": actor,
                "actor_target": actor, "critic": critic, "critic_target": critic}
    for net, shapes in expected.items():
        assert {k: tuple(v.shape) for k, v in getattr(agent, net).state_dict().items()} == shapes, net


# -- persistence -------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path):
    cfg = tiny_cfg(num_steps=12)
    agent = td7.train(cfg, random_data(), tmp_path / "run", progress=False)
    td7.save_agent(agent, tmp_path / "agent.pt")
    loaded = td7.load_agent(tmp_path / "agent.pt", device="cpu")
    assert loaded.cfg == cfg and loaded.step == 12
    # the networks that act and value are saved; the rest (current encoder, target copies) are set from them
    for k in ("fixed_encoder", "actor", "critic"):
        a, b = getattr(agent, k).state_dict(), getattr(loaded, k).state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[n], b[n]) for n in a), k
    assert set(td7.load_checkpoint(tmp_path / "agent.pt")["nets"]) == {"fixed_encoder", "actor", "critic"}
    obs = torch.randn(5, 4)
    assert torch.equal(agent.act(obs), loaded.act(obs))
    assert torch.equal(agent.q_values(obs), loaded.q_values(obs))
    act = torch.rand(5, 2) * 2 - 1
    assert torch.equal(agent.q_values(obs, act), loaded.q_values(obs, act))
    out = td7.make_policy(loaded)(obs.numpy())
    assert out.shape == (5, 2) and out.dtype == np.float32
    np.testing.assert_array_equal(out, agent.act(obs).numpy())
    # the key a stage reuses a finished oracle by: recorded when given, None otherwise or when unreadable
    assert td7.agent_key(tmp_path / "agent.pt") is None
    td7.save_agent(agent, tmp_path / "keyed.pt", key="td7_a_b_seed0_1234/abcd")
    assert td7.agent_key(tmp_path / "keyed.pt") == "td7_a_b_seed0_1234/abcd"
    assert td7.load_agent(tmp_path / "keyed.pt").step == 12
    assert td7.agent_key(tmp_path / "missing.pt") is None
    key = td7.oracle_key(tmp_path / "td7_a_b_seed0_1234")
    assert key.startswith("td7_a_b_seed0_1234/") and key == td7.oracle_key("elsewhere/td7_a_b_seed0_1234")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert td7.agent_key(tmp_path / "bad.pt") is None


def test_agent_files_hold_float16_weights_and_older_float32_files_still_load(tmp_path):
    """Format 3 stores the weights rounded to float16 (half the store's bytes per oracle) and loads them into
    float32 networks; a format 2 file (float32) loads exactly; weights beyond float16's range are refused."""
    agent = td7.TD7Agent(tiny_cfg(), 4, 2, device="cpu")  # fresh float32 weights, not yet rounded
    td7.save_agent(agent, tmp_path / "a.pt", key="td7_x_seed0_1/abc")
    state = td7.load_checkpoint(tmp_path / "a.pt")
    assert state["format"] == "cfb_lib.td7.agent/3"
    assert all(t.dtype == torch.float16 for net in state["nets"].values() for t in net.values()
               if t.is_floating_point())
    loaded = td7.load_agent(tmp_path / "a.pt")
    for k in ("fixed_encoder", "actor", "critic"):
        a, b = getattr(agent, k).state_dict(), getattr(loaded, k).state_dict()
        for n in a:
            assert b[n].dtype == torch.float32 and torch.equal(b[n], a[n].half().float()), (k, n)
            assert torch.allclose(b[n], a[n], rtol=2 ** -10, atol=1e-7), (k, n)
    # rounding is done once: a loaded agent saved again holds the same weights
    td7.save_agent(loaded, tmp_path / "b.pt", key="td7_x_seed0_1/abc")
    again = td7.load_agent(tmp_path / "b.pt")
    assert all(torch.equal(again.tensors()[k], loaded.tensors()[k]) for k in loaded.tensors())
    # a format 2 file (float32 weights) loads bit for bit
    old = {**state, "format": "cfb_lib.td7.agent/2",
           "nets": {k: getattr(agent, k).state_dict() for k in ("fixed_encoder", "actor", "critic")}}
    td7.save_checkpoint(tmp_path / "v2.pt", old)
    v2 = td7.load_agent(tmp_path / "v2.pt")
    obs = torch.randn(5, 4)
    assert torch.equal(v2.act(obs), agent.act(obs)) and td7.agent_key(tmp_path / "v2.pt") == "td7_x_seed0_1/abc"
    with torch.no_grad():
        agent.actor.state_dict()[next(iter(agent.actor.state_dict()))].view(-1)[0] = 1e6
    with pytest.raises(OverflowError, match="actor.*float16"):
        td7.save_agent(agent, tmp_path / "c.pt")
    assert not (tmp_path / "c.pt").exists()


def test_the_oracle_key_does_not_cover_the_evaluation_code():
    """The digest that keys a stored oracle covers the training code only: an evaluation change (the curve
    evaluation lives in cfb_lib.evaluation) does not make every stored oracle "other training code"."""
    from cfb_lib import common

    closure = common.module_closure(td7.TRAINING_CODE)
    assert "td7/__init__" in closure and "td7/training" in closure and "evaluation" not in closure \
        and "planner" not in closure


def assert_same(a, b, where="checkpoint"):
    """Recursive exact equality of checkpoint contents (tensors, dicts, lists, NaN-aware floats)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape, where
        assert torch.equal(a, b) or (torch.isnan(a).all() and torch.isnan(b).all()), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and np.isnan(a):
        assert isinstance(b, float) and np.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_resume_equals_uninterrupted(tmp_path):
    # Stops at an even step (the next row's actor loss is the restored one), then in the last target
    # period (the restored max priority survives to the end); logs every update.
    cfg = tiny_cfg(num_steps=30, checkpoint_every=10, target_update_every=7, log_every=1)
    data = random_data()
    evals = lambda agent, step: {"mean_action": float(agent.act(torch.ones(3, 4)).mean())}  # noqa: E731
    full = td7.train(cfg, data, tmp_path / "full", eval_fn=evals, progress=False)
    part = td7.train(cfg, data, tmp_path / "part", eval_fn=evals, progress=False, stop_after=12)
    assert part.step == 12
    assert td7.train(cfg, data, tmp_path / "part", eval_fn=evals, progress=False, stop_after=29).step == 29
    resumed = td7.train(cfg, data, tmp_path / "part", eval_fn=evals, progress=False)
    assert resumed.step == 30
    a, b = full.tensors(), resumed.tensors()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    ca, cb = (td7.load_checkpoint(tmp_path / d / "checkpoint.pt") for d in ("full", "part"))
    assert_same(ca, cb)  # networks, optimisers, priorities, clip range, generator, curve
    assert (tmp_path / "full" / "curve.csv").read_text() == (tmp_path / "part" / "curve.csv").read_text()
    # Resuming with another config is refused, naming the field.
    with pytest.raises(ValueError, match="bc_lambda"):
        td7.train(tiny_cfg(num_steps=30, checkpoint_every=10, target_update_every=7, log_every=1,
                           bc_lambda=0.5), data, tmp_path / "part", progress=False)


def test_raising_num_steps_continues_a_finished_run(tmp_path):
    data = random_data()
    kw = dict(checkpoint_every=10, target_update_every=7, log_every=5, eval_every=10)
    straight = td7.train(tiny_cfg(num_steps=30, **kw), data, tmp_path / "a", progress=False)
    assert td7.train(tiny_cfg(num_steps=20, **kw), data, tmp_path / "b", progress=False).step == 20
    longer = td7.train(tiny_cfg(num_steps=30, **kw), data, tmp_path / "b", progress=False)
    assert longer.step == 30
    a, b = straight.tensors(), longer.tensors()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]
    with pytest.raises(ValueError, match="holds 30 updates, more than num_steps = 20"):
        td7.train(tiny_cfg(num_steps=20, **kw), data, tmp_path / "b", progress=False)


def test_a_stored_finished_oracle_is_reused_without_its_checkpoint(tmp_path, monkeypatch):
    """The store keeps an oracle's model.pt and curve.csv, not checkpoint.pt: a restored folder is loaded,
    not retrained; a model of another folder, config or length is not taken."""
    data = random_data()
    kw = dict(checkpoint_every=10, target_update_every=7, log_every=5, eval_every=10)
    run = tmp_path / "td7_run"
    trained = td7.train(tiny_cfg(num_steps=20, **kw), data, run, progress=False)
    assert td7.agent_key(run / "model.pt") == td7.oracle_key(run)
    (run / "checkpoint.pt").unlink()
    curve = (run / "curve.csv").read_text()

    def no_update(self, buffer):
        raise AssertionError("a finished, stored oracle was retrained")

    with monkeypatch.context() as m:
        m.setattr(td7.TD7Agent, "update", no_update)
        reused = td7.train(tiny_cfg(num_steps=20, **kw), data, run, progress=False)
        obs = torch.randn(7, 4)
        assert reused.step == 20 and torch.equal(trained.act(obs), reused.act(obs))
        assert torch.equal(trained.q_values(obs), reused.q_values(obs))
        assert (run / "curve.csv").read_text() == curve
        # another config, the same folder: not this oracle
        assert td7.finished_oracle(tiny_cfg(num_steps=20, **{**kw, "bc_lambda": 0.5}), run) is None
        # the same file in another folder (other settings or data): its key does not match
        other = tmp_path / "td7_other"
        other.mkdir()
        (other / "model.pt").write_bytes((run / "model.pt").read_bytes())
        assert td7.finished_oracle(tiny_cfg(num_steps=20, **kw), other) is None
        with pytest.raises(AssertionError, match="retrained"):
            td7.train(tiny_cfg(num_steps=20, **kw), data, other, progress=False)
        # trained under other training code: still taken, never silently
        m.setattr(td7.common, "code_digest", lambda entries: "0123456789abcdef")
        with pytest.warns(UserWarning, match="other training code"):
            assert td7.finished_oracle(tiny_cfg(num_steps=20, **kw), run).step == 20
    # Beside its checkpoint, a finished model is loaded too, never rewritten under a new code digest.
    done = tmp_path / "td7_done"
    td7.train(tiny_cfg(num_steps=20, **kw), data, done, progress=False)
    before = (done / "model.pt").read_bytes()
    with monkeypatch.context() as m:
        m.setattr(td7.TD7Agent, "update", no_update)
        m.setattr(td7.common, "code_digest", lambda entries: "0123456789abcdef")
        with pytest.warns(UserWarning, match="other training code"):
            assert td7.train(tiny_cfg(num_steps=20, **kw), data, done, progress=False).step == 20
    assert (done / "model.pt").read_bytes() == before and (done / "checkpoint.pt").exists()
    # Raising num_steps without the training state trains afresh, as a straight run of that length.
    longer = td7.train(tiny_cfg(num_steps=30, **kw), data, run, progress=False)
    straight = td7.train(tiny_cfg(num_steps=30, **kw), data, tmp_path / "straight", progress=False)
    a, b = straight.tensors(), longer.tensors()
    assert longer.step == 30 and all(torch.equal(a[k], b[k]) for k in a)
    assert td7.load_agent(run / "model.pt").step == 30


def test_nonfinite_loss_names_step(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = td7.lap_huber

    def nan_on_third(td, min_priority=1.0):
        calls["n"] += 1
        loss = real(td, min_priority)
        return loss * float("nan") if calls["n"] == 3 else loss

    monkeypatch.setattr(td7_agent, "lap_huber", nan_on_third)  # where TD7Agent looks it up
    with pytest.raises(FloatingPointError, match=r"critic_loss at step 3"):
        td7.train(tiny_cfg(log_every=5, checkpoint_every=100), random_data(), tmp_path, progress=False)
    assert not (tmp_path / "checkpoint.pt").exists()  # nothing non-finite was saved


# -- configuration -------------------------------------------------------------------------------


def test_config_defaults_are_table4():
    c = td7.TD7Config()
    assert (c.batch_size, c.discount, c.target_update_every, c.target_policy_noise, c.noise_clip,
            c.policy_freq, c.alpha, c.min_priority, c.bc_lambda, c.zs_dim, c.enc_hidden,
            c.critic_hidden, c.actor_hidden, c.lr, c.num_steps) == (
        256, 0.99, 250, 0.2, 0.5, 2, 0.4, 1.0, 0.1, 256, 256, 256, 256, 3e-4, 1_000_000)


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="polcy_freq"):
        from_dict(td7.TD7Config, {"polcy_freq": 2}, "td7")
    with pytest.raises(ConfigError, match="discount"):
        from_dict(td7.TD7Config, {"discount": 1.5}, "td7")
    with pytest.raises(ValueError, match="batch_size"):
        td7.TD7Config(batch_size=0)
    with pytest.raises(ValueError, match="unknown key"):
        td7.train(tiny_cfg(), {**random_data(), "rewards": np.zeros(200)}, tmp_path, progress=False)


def test_other_data_gets_a_new_run_folder_and_is_never_resumed(tmp_path):
    """Issue 10.1: TD7 runs are keyed on the labelled data's content; no folder has to be deleted by hand."""
    from cfb_lib import common

    cfg = tiny_cfg(num_steps=10)
    data = random_data()
    relabelled = {**data, "reward": data["reward"] + 1.0}  # same transitions, another task's rewards
    dirs = [common.run_dir(tmp_path, "td7", dataclasses.asdict(cfg), td7.data_fingerprint(d))
            for d in (data, relabelled)]
    assert dirs[0] != dirs[1]
    td7.train(cfg, data, dirs[0], progress=False)
    assert td7.train(cfg, relabelled, dirs[1], progress=False).step == 10  # trained afresh, old run untouched
    assert td7.load_checkpoint(dirs[0] / "checkpoint.pt")["data"]["sha"] == td7.data_fingerprint(data)
    with pytest.raises(ValueError, match="trained on other data"):
        td7.train(cfg, relabelled, dirs[0], progress=False)


def test_identical_runs_write_byte_identical_files(tmp_path):
    """Issue 10.9: the same training gives the same checkpoint and agent bytes, whatever the file name."""
    cfg = tiny_cfg(num_steps=10)
    agents = [td7.train(cfg, random_data(), tmp_path / d, progress=False) for d in ("a", "b")]
    assert (tmp_path / "a" / "checkpoint.pt").read_bytes() == (tmp_path / "b" / "checkpoint.pt").read_bytes()
    td7.save_agent(agents[0], tmp_path / "x.pt")
    td7.save_agent(agents[1], tmp_path / "other_name.pt")
    assert (tmp_path / "x.pt").read_bytes() == (tmp_path / "other_name.pt").read_bytes()


def test_stage_runs_and_their_folders():
    """The td7 stage and td7_probe --stage-run share these: test contexts with their own task, then train."""
    from cfb_lib import envs

    contexts = {n: envs.Context(n, task=t) for n, t in (("train", None), ("a", "reach_top_left"),
                                                          ("b", "reach_top_right"))}
    assert td7.stage_runs(contexts, ["reach_bottom_left"]) == [("a", "reach_top_left"), ("b", "reach_top_right"),
                                                                 ("train", "reach_bottom_left")]
    data = random_data()
    cfg = tiny_cfg(num_steps=10, seed=3)
    d = td7.stage_run_dir(cfg, "a", "reach_top_left", data, "ckpt")
    assert d.parent.name == "ckpt" and d.name.startswith("td7_a_reach_top_left_seed3_")
    assert td7.stage_run_dir(dataclasses.replace(cfg, num_steps=99), "a", "reach_top_left", data, "ckpt") == d
    assert td7.stage_run_dir(dataclasses.replace(cfg, seed=4), "a", "reach_top_left", data, "ckpt") != d
    assert td7.stage_run_dir(cfg, "a", "reach_top_left", {**data, "reward": data["reward"] * 2}, "ckpt") != d


def test_labelled_arrays_use_the_task_reward():
    from cfb_lib import data as data_lib, envs, evaluation as ev

    rng = np.random.default_rng(0)
    n = 50
    obs = rng.uniform(-0.29, 0.29, (n, 4)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    ds = data_lib.Dataset(observation=obs, action=act, next_observation=obs,
                          episode=np.zeros(n, np.int32), step=np.arange(n, dtype=np.int32))
    env = ev.EnvConfig()
    out = td7.labelled_arrays(ds, "reach_top_left", env)
    assert sorted(out) == ["action", "next_observation", "observation", "reward"]
    expected = envs.reward("reach_top_left", obs, act, env.reward, env.dense_margin).astype(np.float32)
    assert expected.max() > 0  # some labels near the target, so the check sees non-zero rewards
    np.testing.assert_array_equal(out["reward"], expected)


def test_probe_trains_other_settings_only_outside_the_stage_folders(tmp_path):
    """`td7_probe.py --stage-run --set` would put a longer run in the committed oracles' folders (their key leaves
    out num_steps): it must name --root and refuse; --root without --stage-run is refused too. Run in an
    empty folder with the repository's params.yaml, so that a broken check fails on the missing data, not by
    training in the repository's folders."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    shutil.copy(repo / "params.yaml", tmp_path / "params.yaml")
    env = {**os.environ, "PYTHONPATH": str(repo)}
    for args, words in ((["--stage-run", "--set", "num_steps=192000"], "--root other than data/checkpoints"),
                        (["--stage-run", "--set", "num_steps=10", "--root", "./data/checkpoints"], "--root other"),
                        (["--root", "elsewhere", "--out", "x.json"], "--root applies only with --stage-run")):
        p = subprocess.run([sys.executable, str(repo / "benchmarks/td7/td7_probe.py"), *args], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and words in p.stderr, (args, p.stderr)


def _td7_column():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "td7_column", Path(__file__).resolve().parents[1] / "benchmarks" / "td7" / "td7_column.py")
    col = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(col)
    return col


def test_column_summary_counts_only_finished_runs_hand_computed():
    import pandas as pd

    df = pd.DataFrame({"seed": [0, 0, 1, 1], "ratio_96k": [0.9, 0.5, 0.7, 0.81],
                       "ratio_192k": [0.85, 0.8, 0.6, None]})  # seed 1's second run is still training
    s = _td7_column().summary(df).set_index("seed")
    assert s.loc[0, "cells"] == 2 and s.loc[0, "at_0.8_96k"] == 1 and s.loc[0, "at_0.8_192k"] == 2
    assert s.loc[1, "cells"] == 1 and s.loc[1, "at_0.8_96k"] == 0 and s.loc[1, "mean_ratio_96k"] == 0.7
    assert s.loc["all", "cells"] == 3 and s.loc["all", "mean_ratio_192k"] == 0.75


def test_column_minutes_keep_the_previous_tables_cost_where_this_machines_logs_are_silent(tmp_path):
    import pandas as pd

    csv = tmp_path / "t.csv"
    pd.DataFrame({"folder": ["a", "b", "c"], "minutes": [50.0, 40.0, None]}).to_csv(csv, index=False)
    m = _td7_column().known_minutes({"b": 12.5, "d": 3.0}, csv)
    assert m == {"a": 50.0, "b": 12.5, "d": 3.0}  # a log wins; an empty cell is not a cost
    assert _td7_column().known_minutes({"d": 3.0}, tmp_path / "none.csv") == {"d": 3.0}


def test_an_unfinished_column_run_travels_as_its_state_and_continues_to_the_same_oracle(tmp_path):
    """`td7_column.py --save-unfinished` / `--load-unfinished`: a run cut off by the end of a sitting is carried
    as its checkpoint (the finished folders are stored without one), put back on the next machine and continued
    to the oracle an uninterrupted run gives; a finished run's carried state is dropped, and a folder that
    already has a checkpoint is never overwritten."""
    col = _td7_column()
    data = random_data()
    cfg = tiny_cfg(num_steps=30, checkpoint_every=10, target_update_every=7, log_every=5, eval_every=10)
    straight = td7.train(cfg, data, tmp_path / "straight" / "td7_a", progress=False)
    run, state = tmp_path / "column" / "td7_a", tmp_path / "state"
    td7.train(cfg, data, run, progress=False, stop_after=20)
    saved, dropped = col.save_unfinished([(cfg, run)], state)
    assert saved == [state / "td7_a"] and dropped == []
    assert (state / "td7_a" / "checkpoint.pt").read_bytes() == (run / "checkpoint.pt").read_bytes()
    # the next machine: only what was stored
    (run / "checkpoint.pt").unlink()
    assert col.load_unfinished([(cfg, run)], state) == [run]
    before = (state / "td7_a" / "checkpoint.pt").read_bytes()
    (state / "td7_a" / "checkpoint.pt").write_bytes(b"not this")  # a local checkpoint wins: nothing is put back
    assert col.load_unfinished([(cfg, run)], state) == []
    (state / "td7_a" / "checkpoint.pt").write_bytes(before)
    resumed = td7.train(cfg, data, run, progress=False)
    a, b = straight.tensors(), resumed.tensors()
    assert resumed.step == 30 and all(torch.equal(a[k], b[k]) for k in a)
    # finished now: its carried state (and the .dvc file that stored it) goes
    (state / "td7_a.dvc").write_text("outs: []\n")
    assert col.save_unfinished([(cfg, run)], state) == ([], [state / "td7_a"])
    assert not (state / "td7_a").exists() and not (state / "td7_a.dvc").exists()
    assert col.load_unfinished([(cfg, run)], state) == []
