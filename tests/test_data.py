"""Datasets: collection, save/load round trip, clear errors, the ExORL loader, sub-samples, coverage."""

import dataclasses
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
    assert len(small) == 2000  # whole episodes: 2 envs x 1 episode x 1000 steps
    assert small.meta["context"] == "top_middle" and small.meta["agent"] == "rnd"
    # env 1 starts 500 steps late; learning waits for the first finished episode (env 0's, after 1500
    # transitions taken), so only env 1's last 500 transitions are followed by updates: 500 / 8
    assert small.meta["stagger"] and small.meta["updates"] == 500 // 8
    np.testing.assert_array_equal(small.episode, np.repeat([0, 1], 1000))
    np.testing.assert_array_equal(small.step, np.tile(np.arange(1000), 2))
    # each episode is stored whole and in order: the next row starts where this one ended
    for e in (0, 1):
        rows = small.episode == e
        np.testing.assert_array_equal(small.observation[rows][1:], small.next_observation[rows][:-1])
    assert np.abs(small.action).max() <= 1.0
    assert small.timing["seconds"] > 0 and "cpu" in small.timing


def test_episode_offsets_spread_over_one_episode():
    np.testing.assert_array_equal(data.episode_offsets(4, stagger=True), [0, 250, 500, 750])
    np.testing.assert_array_equal(data.episode_offsets(4, stagger=False), [0, 0, 0, 0])


def test_staggered_envs_explore_differently_from_lock_step():
    # lock-step: both envs see the same policy at the same phase; staggered: different phases
    cfg = dataclasses.replace(TINY, seed_steps=0)
    lock = data.collect("train", 4000, n_envs=2, seed=1, rnd_cfg=cfg, progress=False, stagger=False)
    stag = data.collect("train", 4000, n_envs=2, seed=1, rnd_cfg=cfg, progress=False, stagger=True)
    assert len(lock) == len(stag) == 4000
    assert not lock.meta["stagger"] and lock.meta["updates"] != stag.meta["updates"]
    # in lock-step, episodes finish in pairs: episode 2k and 2k+1 were run side by side
    assert lock.meta["updates"] == (4000 - 2000) // 8


def test_collect_is_deterministic_to_the_byte(tmp_path):
    a = data.collect("train", 2000, n_envs=2, seed=3, rnd_cfg=TINY, progress=False)
    b = data.collect("train", 2000, n_envs=2, seed=3, rnd_cfg=TINY, progress=False)
    pa, pb = data.save_dataset(tmp_path / "a.npz", a), data.save_dataset(tmp_path / "b.npz", b)
    assert pa.read_bytes() == pb.read_bytes()  # no timestamps or timings inside the file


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
    del arrays["step"]
    np.savez(tmp_path / "keys.npz", **arrays)
    with pytest.raises(data.DatasetError, match="missing key.*step"):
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


def test_file_stores_next_observation_only_at_episode_ends_and_rebuilds_it_exactly(tmp_path, small):
    p = data.save_dataset(tmp_path / "d.npz", small, compact=False)  # the plain layout (older files)
    with np.load(p, allow_pickle=False) as f:
        assert "next_observation" not in f.files and "physics" not in f.files
        assert str(f["format"]) == data.FILE_FORMAT
        # two whole episodes stored in order: only their last rows keep a next_observation of their own
        np.testing.assert_array_equal(f["tail_index"], [999, 1999])
    # a shuffled sub-sample has (almost) no row followed by its successor: every row is a tail, still exact
    sub = small.subset(np.random.default_rng(0).permutation(len(small))[:300])
    back = data.load_dataset(data.save_dataset(tmp_path / "s.npz", sub, compact=False))
    np.testing.assert_array_equal(back.next_observation, sub.next_observation)
    # a tail index outside the rows is a clear error, not a silent wrong array
    with np.load(p, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["tail_index"] = arrays["tail_index"] + 5
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(data.DatasetError, match="bad.npz: tail_index"):
        data.load_dataset(tmp_path / "bad.npz")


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
        loss = agent.rnd(seen).mean()
        agent.rnd_opt.step(torch.autograd.grad(loss, agent.rnd_opt.params))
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


def test_collect_learns_only_from_finished_episodes():
    # one environment, no seed steps: the replay is empty until the first episode ends (URLB adds an
    # episode once finished), then one update per 8 transitions
    ds = data.collect("train", 2000, n_envs=1, seed=0, rnd_cfg=dataclasses.replace(TINY, seed_steps=0),
                      progress=False)
    assert ds.meta["updates"] == 1001 // TINY.update_every


def test_room_share_and_target_room_on_hand_made_points():
    xy = np.array([[-0.2, 0.2], [-0.1, 0.1], [0.2, 0.2], [-0.2, -0.2], [0.2, -0.2], [0.1, -0.01], [0.0, 0.0]])
    # the origin counts as top right (x >= 0, y >= 0)
    assert data.room_share(xy) == pytest.approx(
        {"top_left": 2 / 7, "top_right": 2 / 7, "bottom_left": 1 / 7, "bottom_right": 2 / 7})
    assert [data.target_room(t) for t in envs.TASKS] == ["top_left", "top_right", "bottom_left", "bottom_right"]
    assert sum(data.room_share(np.random.default_rng(0).uniform(-0.29, 0.29, (100, 2))).values()) == pytest.approx(1)


def test_dense_coverage_counts_cells_with_five_visits():
    ctx = envs.get_context("train")
    reach = envs.reachable_mask(ctx, 0.02)
    xs, ys = envs.grid_centers(0.02)
    X, Y = np.meshgrid(xs, ys)
    every = np.stack([X[reach], Y[reach]], -1)  # one point per reachable cell centre
    assert data.dense_coverage(every, ctx) == 0.0
    assert data.dense_coverage(np.repeat(every, 5, axis=0), ctx) == pytest.approx(1.0)
    half = len(every) // 2
    pts = np.concatenate([np.repeat(every[:half], 5, axis=0), np.repeat(every[half:], 4, axis=0)])
    assert data.dense_coverage(pts, ctx) == pytest.approx(half / len(every))
    assert data.coverage(pts, ctx) == pytest.approx(1.0)


def test_cached_collection_is_reused_and_a_changed_setting_invalidates_it(tmp_path):
    cfg = data.DataConfig(n_envs=1, seed=0, rnd=TINY)
    ctx = envs.get_context("train")
    first = data.collect_cached(ctx, 1000, cfg, tmp_path, progress=False)
    assert len(list(tmp_path.glob("*.npz"))) == 1 and len(list(tmp_path.glob("*.json"))) == 1
    again = data.collect_cached(ctx, 1000, cfg, tmp_path, progress=False)
    np.testing.assert_array_equal(first.observation, again.observation)
    assert again.timing["seconds"] == first.timing["seconds"]  # read back from the cache, not re-measured
    assert again.timing["from_cache"] and "from_cache" not in first.timing
    lock = data.collect_cached(ctx, 1000, dataclasses.replace(cfg, stagger=False), tmp_path, progress=False)
    assert len(list(tmp_path.glob("*.npz"))) == 2 and len(lock) == 1000


def test_cached_collection_is_recollected_after_a_change_to_the_code_it_runs(tmp_path, scratch_lib):
    """The cache key holds the digest of data.py and what it imports: an edit of a function the collection
    runs (in a scratch copy of the package) collects afresh; an edit of a module it does not import does not."""
    cfg = data.DataConfig(n_envs=2, seed=0, agent="random")
    ctx = envs.get_context("train")
    assert "from_cache" not in data.collect_cached(ctx, 500, cfg, tmp_path, progress=False).timing
    scratch_lib.edit("td7/nets", "    return x / x.abs()", "    return 2 * x / x.abs()")
    assert data.collect_cached(ctx, 500, cfg, tmp_path, progress=False).timing["from_cache"]
    scratch_lib.edit("envs", "\ndef ", "\ndef _new_helper():\n    return 1\n\n\ndef ")
    again = data.collect_cached(ctx, 500, cfg, tmp_path, progress=False)
    assert "from_cache" not in again.timing and len(list(tmp_path.glob("train-random-*.npz"))) == 2


def test_collect_many_in_workers_equals_serial(tmp_path):
    cfg = data.DataConfig(n_envs=2, seed=0, rnd=TINY, workers=2)
    jobs = [(envs.get_context("train"), 2000, None), (envs.get_context("top_left"), 2000, None),
            (envs.get_context("train"), 2000, "random")]
    torch.set_num_threads(1)
    serial = data.collect_many(jobs, dataclasses.replace(cfg, workers=1), tmp_path / "a", progress=False)
    parallel = data.collect_many(jobs, cfg, tmp_path / "b", progress=False)
    for s, p in zip(serial, parallel):
        for k in data.SCHEMA:
            np.testing.assert_array_equal(getattr(s, k), getattr(p, k))
        assert p.timing["torch_threads"] == 1
    assert serial[2].meta["agent"] == "random" and serial[1].meta["context"] == "top_left"


def test_test_starts_apply_to_test_contexts_only_and_keep_spawn_collections_unchanged(tmp_path):
    spawn_cfg = data.DataConfig(n_envs=2, seed=0, agent="random")
    free_cfg = dataclasses.replace(spawn_cfg, test_starts="free")
    train, top_left = envs.get_context("train"), envs.get_context("top_left")
    assert free_cfg.starts_of(train) == "spawn" and free_cfg.starts_of(top_left) == "free"
    a = data.collect_cached(train, 2000, spawn_cfg, tmp_path, progress=False)
    b = data.collect_cached(train, 2000, free_cfg, tmp_path, progress=False)  # the train context: same file
    assert len(list(tmp_path.glob("train-*.npz"))) == 1 and a.meta == b.meta and "starts" not in a.meta
    spawn = data.collect_cached(top_left, 2000, spawn_cfg, tmp_path, progress=False)
    free = data.collect_cached(top_left, 2000, free_cfg, tmp_path, progress=False)
    assert len(list(tmp_path.glob("top_left-*.npz"))) == 2 and free.meta["starts"] == "free"
    first = free.observation[free.step == 0][:, :2]  # episode starts
    assert ((spawn.observation[spawn.step == 0][:, :2] >= envs.SPAWN_LOW).all())
    assert not ((first >= envs.SPAWN_LOW) & (first <= envs.SPAWN_HIGH)).all(axis=1).all()
    with pytest.raises(ValueError, match="test_starts"):
        data.DataConfig(test_starts="random")


def test_collect_with_action_repeat_records_decisions(tmp_path):
    from cfb_lib import envs as envs_

    ds = data.collect("train", 1000, n_envs=2, seed=0, agent="random", progress=False, action_repeat=2)
    assert len(ds) == 1000 and ds.step.max() == 499 and ds.meta["action_repeat"] == 2
    same_ep = ds.episode[1:] == ds.episode[:-1]
    np.testing.assert_array_equal(ds.next_observation[:-1][same_ep], ds.observation[1:][same_ep])
    env = envs_.make("train", seed=0)
    physics = env.physics
    for i in (0, 10, 700):  # each transition is two physics steps with the action held
        with physics.reset_context():
            physics.set_state(ds.observation[i].astype(np.float64))
        physics.set_control(ds.action[i].astype(np.float64))
        physics.step()
        physics.step()
        np.testing.assert_allclose(physics.get_state(), ds.next_observation[i], atol=1e-6)
    assert "action_repeat" not in data.collect("train", 1000, n_envs=1, agent="random", progress=False).meta
