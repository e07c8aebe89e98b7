"""Datasets: collection, save/load round trip, clear errors, the ExORL loader, sub-samples, coverage."""

import json
import zipfile

import numpy as np
import pytest
import torch

from cfb_lib import config, data, envs
from cfb_lib.rnd import RNDAgent, RNDConfig, RunningStd

TINY = RNDConfig(hidden=32, rnd_hidden=32, rnd_rep_dim=16, batch_size=32, update_every=8, seed_steps=500)


@pytest.fixture(scope="module")
def small():
    torch.set_num_threads(1)
    return data.collect("top_middle", 2000, n_envs=2, seed=0, rnd_cfg=TINY, progress=False)


def test_collect_shapes_episodes_and_transition_consistency(small):
    assert len(small) == 2000  # whole episodes: 1 round x 2 envs x 1000 steps
    assert small.meta["context"] == "top_middle" and small.meta["agent"] == "rnd"
    assert small.meta["updates"] == pytest.approx((2000 - 500) / 8, abs=2)
    assert set(np.unique(small.episode)) == {0, 1}
    # rows are (step, env) ordered: the next row of the same env starts where this one ended
    n = small.meta["n_envs"]
    np.testing.assert_array_equal(small.observation[n:], small.next_observation[:-n])
    # the physics state is the state at `observation`
    np.testing.assert_allclose(small.physics.astype(np.float32), small.observation, atol=1e-6)
    assert np.abs(small.action).max() <= 1.0
    assert np.all(small.step[:n] == 0) and small.step.max() == 999


def test_collect_is_deterministic():
    a = data.collect("train", 1000, n_envs=1, seed=3, rnd_cfg=TINY, progress=False)
    b = data.collect("train", 1000, n_envs=1, seed=3, rnd_cfg=TINY, progress=False)
    np.testing.assert_array_equal(a.observation, b.observation)
    np.testing.assert_array_equal(a.action, b.action)


def test_save_load_round_trip(tmp_path, small):
    p = data.save_dataset(tmp_path / "d.npz", small)
    back = data.load_dataset(p)
    for k in data.SCHEMA:
        np.testing.assert_array_equal(getattr(back, k), getattr(small, k))
        assert getattr(back, k).dtype == getattr(small, k).dtype
    assert back.meta == json.loads(json.dumps(small.meta))
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file


def test_corrupt_and_mismatched_files_fail_naming_the_file(tmp_path, small):
    p = tmp_path / "bad.npz"
    p.write_bytes(b"not a zip file at all")
    with pytest.raises(data.DatasetError, match="bad.npz: not a readable"):
        data.load_dataset(p)
    good = data.save_dataset(tmp_path / "good.npz", small)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:2000])
    with pytest.raises(data.DatasetError, match="trunc.npz"):
        data.load_dataset(trunc)
    arrays = small.arrays()
    arrays["action"] = arrays["action"][:, :1]
    np.savez(tmp_path / "shape.npz", **arrays)
    with pytest.raises(data.DatasetError, match="shape.npz: action has shape"):
        data.load_dataset(tmp_path / "shape.npz")
    arrays = small.arrays()
    del arrays["physics"]
    np.savez(tmp_path / "keys.npz", **arrays)
    with pytest.raises(data.DatasetError, match="missing key.*physics"):
        data.load_dataset(tmp_path / "keys.npz")
    arrays = small.arrays()
    arrays["observation"] = arrays["observation"].copy()
    arrays["observation"][5, 0] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(data.DatasetError, match="observation contains NaN"):
        data.load_dataset(tmp_path / "nan.npz")
    with pytest.raises(data.DatasetError, match="not found"):
        data.load_dataset(tmp_path / "absent.npz")
    assert zipfile.is_zipfile(good)


def test_exorl_loader_on_synthetic_folder(tmp_path):
    rng = np.random.default_rng(0)
    T = 5
    for ep in range(3):
        obs = rng.uniform(-0.2, 0.2, (T + 1, 4)).astype(np.float32)
        act = rng.uniform(-1, 1, (T + 1, 2)).astype(np.float32)
        act[0] = 0  # dummy first row
        np.savez(tmp_path / f"20220101T000000_{ep}_{T}.npz", observation=obs, action=act,
                 reward=np.zeros((T + 1, 1), np.float32), discount=np.ones((T + 1, 1), np.float32),
                 physics=obs.astype(np.float64))
    ds = data.load_exorl(tmp_path)
    assert len(ds) == 3 * T
    first = np.load(tmp_path / f"20220101T000000_0_{T}.npz")
    np.testing.assert_array_equal(ds.observation[:T], first["observation"][:-1])
    np.testing.assert_array_equal(ds.action[:T], first["action"][1:])  # row 0 is the dummy
    np.testing.assert_array_equal(ds.next_observation[:T], first["observation"][1:])
    assert list(np.unique(ds.episode)) == [0, 1, 2]
    (tmp_path / "20220101T000000_3_5.npz").write_bytes(b"junk")
    with pytest.raises(data.DatasetError, match="_3_5.npz"):
        data.load_exorl(tmp_path)
    with pytest.raises(data.DatasetError, match="no ExORL episode"):
        data.load_exorl(tmp_path / "empty")


def test_subsample_is_seeded_uniform(small):
    a, b = data.subsample(small, 300, seed=1), data.subsample(small, 300, seed=1)
    np.testing.assert_array_equal(a.observation, b.observation)
    assert len(a) == 300 and len(np.unique(a.observation, axis=0)) == 300
    assert not np.array_equal(a.observation, data.subsample(small, 300, seed=2).observation)
    with pytest.raises(ValueError, match="cannot sub-sample"):
        data.subsample(small, 10**6, seed=0)


def test_coverage_counts_reachable_cells():
    ctx = envs.get_context("train")
    reach = envs.reachable_mask(ctx, 0.02)
    xs, ys = envs.grid_centers(0.02)
    X, Y = np.meshgrid(xs, ys)
    every = np.stack([X[reach], Y[reach]], -1)
    assert data.coverage(every, ctx) == pytest.approx(1.0)
    assert data.coverage(every[: len(every) // 4], ctx) == pytest.approx(len(every[: len(every) // 4]) / len(every))


def test_running_std_matches_numpy():
    rs = RunningStd(torch.device("cpu"))
    xs = [torch.randn(64, 1) * 3 + 1 for _ in range(10)]
    for x in xs:
        std = rs.update(x)
    assert float(std) == pytest.approx(float(torch.cat(xs).std(unbiased=False)), rel=1e-3)


def test_rnd_intrinsic_reward_is_larger_on_novel_states():
    torch.manual_seed(0)
    agent = RNDAgent(TINY, 4, 2, torch.device("cpu"), seed=0)
    seen = torch.randn(256, 4) * 0.05
    for _ in range(300):
        agent.rnd_opt.zero_grad()
        agent.rnd(seen).mean().backward()
        agent.rnd_opt.step()
    agent.rnd.eval()
    assert agent.rnd(seen).mean() < agent.rnd(torch.randn(256, 4) * 0.05 + 0.2).mean()


def test_data_config_rejects_unknown_and_invalid_keys():
    with pytest.raises(config.ConfigError, match="unknown key data.train_step "):
        config.from_dict(data.DataConfig, {"train_step": 10}, "data")
    with pytest.raises(config.ConfigError, match="data.rnd.hidden: expected an integer"):
        config.from_dict(data.DataConfig, {"rnd": {"hidden": "big"}}, "data")
    with pytest.raises(config.ConfigError, match="agent must be"):
        config.from_dict(data.DataConfig, {"agent": "ppo"}, "data")
    with pytest.raises(config.ConfigError, match="unknown key data.rnd.hiden"):
        config.from_dict(data.DataConfig, {"rnd": {"hiden": 3}}, "data")


def test_collect_without_seed_steps_starts_learning_once_nstep_is_possible():
    import dataclasses

    ds = data.collect("train", 1000, n_envs=1, seed=0, rnd_cfg=dataclasses.replace(TINY, seed_steps=0),
                      progress=False)
    assert ds.meta["updates"] == pytest.approx((1000 - (TINY.nstep + 1)) / TINY.update_every, abs=1)
