"""The long-run collector: its sub-sample is `data.subsample` of the whole run, a stopped run resumes to the
same bytes, its chunk statistics add up, and the RND update's fused Adam is torch's Adam bit for bit."""

import dataclasses

import numpy as np
import pytest
import torch

from cfb_lib import data, envs, long_run
from cfb_lib.rnd import FusedAdam, RNDConfig

TINY = RNDConfig(hidden=32, rnd_hidden=32, rnd_rep_dim=16, batch_size=32, update_every=4, seed_steps=500,
                 replay_size=2000)  # a ring smaller than the run: rows are overwritten and still sampled right
CFG = data.DataConfig(n_envs=3, seed=2, rnd=TINY, coverage_cell=0.02)
RUN = dict(context="train", run_steps=8000, sample_size=1500, cfg=CFG, action_repeat=2, sample_seed=5,
           chunk_steps=2000, progress=False)


def _assert_same(a: data.Dataset, b: data.Dataset) -> None:
    for k, v in a.arrays().items():
        np.testing.assert_array_equal(v, b.arrays()[k], err_msg=k)
    assert a.meta == b.meta


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    torch.set_num_threads(1)
    return long_run.run(tmp_path_factory.mktemp("whole"), **RUN)


def test_sample_is_the_uniform_subsample_of_the_whole_run(whole):
    ds, metrics = whole
    # the same settings collected in full by the plain collector, then sub-sampled as the authors' loader does
    full = data.collect("train", 4000, CFG.n_envs, CFG.seed, "rnd", TINY, progress=False, action_repeat=2)
    _assert_same(ds, data.subsample(full, 1500, seed=5))
    assert metrics["run_transitions"] == 4500 and metrics["run_physics_steps"] == 9000  # whole episodes
    assert metrics["action_repeat"] == 2 and metrics["sample_size"] == 1500 and metrics["sample_seed"] == 5
    assert ds.meta["action_repeat"] == 2 and ds.meta["subsample_of"] == 4500


def test_chunk_statistics_add_up(whole):
    ds, m = whole
    assert [c["physics_steps"] for c in m["chunks"]] == [[0, 2000], [2000, 4000], [4000, 6000], [6000, 8000],
                                                          [8000, 9000]]
    assert sum(c["transitions"] for c in m["chunks"]) == 4500
    for part in m["chunks"] + [m["sample"]]:
        assert sum(part["room_share"].values()) == pytest.approx(1.0, abs=1e-3)
        assert 0 <= part["dense_coverage"] <= 1
    assert m["sample"]["room_share"] == pytest.approx(data.room_share(ds), abs=1e-4)
    assert m["sample"]["dense_coverage"] == pytest.approx(
        data.dense_coverage(ds, envs.get_context("train"), 0.02), abs=1e-4)
    # doorway crossings of the sample, counted by hand
    r0, r1 = data.rooms_of(ds.observation[:, :2]), data.rooms_of(ds.next_observation[:, :2])
    assert sum(m["sample"]["doorway_crossings"].values()) == int((r0 != r1).sum())
    assert "first" not in m  # 1500 is not a whole number of 1000-transition chunks


def test_stopped_run_resumes_to_the_same_bytes(whole, tmp_path):
    assert long_run.run(tmp_path, **RUN, stop_after_chunks=1) is None
    assert (tmp_path / "checkpoint.pt").exists()
    assert long_run.run(tmp_path, **RUN, stop_after_chunks=2) is None  # resumed once, stopped again
    ds, metrics = long_run.run(tmp_path, **RUN)
    _assert_same(ds, whole[0])
    assert metrics["chunks"] == whole[1]["chunks"] and metrics["sample"] == whole[1]["sample"]
    assert len(metrics["pieces"]) == 3 and metrics["pieces"][-1]["to"] == 4500
    long_run.finish(ds, metrics, tmp_path, tmp_path / "m.json")
    assert not (tmp_path / "checkpoint.pt").exists()
    _assert_same(data.load_dataset(tmp_path / "train.npz"), whole[0])


def test_finished_run_is_taken_not_collected_again(whole, tmp_path, monkeypatch):
    """A folder with a finished run's sub-sample and record (`finish`) is returned as it is by a later call of
    the same settings (no collector is built), and not for other settings; `find_finished` finds it by key."""
    ds, metrics = whole
    long_run.finish(ds, metrics, tmp_path / "k2", None)
    key = metrics["key"]
    assert key["action_repeat"] == 2 and key["sample_seed"] == 5 and key["run_steps"] == 8000

    def no_collector(*a, **k):
        raise AssertionError("a finished run was collected again")

    monkeypatch.setattr(data, "Collector", no_collector)
    again, m = long_run.run(tmp_path / "k2", **RUN)
    _assert_same(again, ds)
    assert m == metrics and again.timing["seconds"] == metrics["seconds"]
    assert long_run.finished(tmp_path / "k2", {**key, "sample_seed": 6}) is None  # other settings: not this run
    with pytest.raises(AssertionError, match="collected again"):  # and run() would collect them
        long_run.run(tmp_path / "k2", **{**RUN, "sample_seed": 6})
    (tmp_path / "other").mkdir()
    found = long_run.find_finished(tmp_path, key)
    assert found is not None and found[0] == tmp_path / "k2"
    assert long_run.find_finished(tmp_path, {**key, "seed": 9}) is None


def test_checkpoint_of_other_settings_is_refused(tmp_path):
    long_run.run(tmp_path, **RUN, stop_after_chunks=1)
    with pytest.raises(ValueError, match="other settings.*sample_seed"):
        long_run.run(tmp_path, **{**RUN, "sample_seed": 6})
    with pytest.raises(ValueError, match="cannot sub-sample"):
        long_run.run(tmp_path / "b", **{**RUN, "sample_size": 10**6})


def test_vector_env_state_round_trip():
    """A VectorEnv restored from `state_dict` mid-episode steps on bit for bit, resets included."""
    a = envs.VectorEnv("top_left", n=2, seed=3, starts="free")
    a.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        a.step_some([0, 1], rng.uniform(-1, 1, (2, 2)))
    b = envs.VectorEnv("top_left", n=2, seed=99, starts="free")
    b.load_state_dict(a.state_dict())
    acts = rng.uniform(-1, 1, (30, 2, 2))
    for x in acts:
        np.testing.assert_array_equal(a.step_some([0, 1], x), b.step_some([0, 1], x))
    np.testing.assert_array_equal(a.reset_some([1]), b.reset_some([1]))  # the spawn generator too
    with pytest.raises(ValueError, match="3 environments"):
        b.load_state_dict(a.state_dict() + a.state_dict()[:1])


def test_fused_adam_is_torch_adam_bit_for_bit():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.ReLU(), torch.nn.Linear(16, 3))
    twin = [p.detach().clone() for p in net.parameters()]
    ref = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    ours = FusedAdam(twin, lr=1e-3)
    for _ in range(5):
        x = torch.randn(8, 4)
        loss = net(x).square().mean()
        ref.zero_grad()
        loss.backward()
        grads = [p.grad.clone() for p in net.parameters()]
        ref.step()
        ours.step(grads)
    for p, q in zip(net.parameters(), twin):
        assert torch.equal(p.detach(), q)
    state = ours.state_dict()
    again = FusedAdam([t.clone() for t in twin], lr=1e-3)
    again.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(again.exp_avg_sq, ours.exp_avg_sq))


def test_config_rejects_bad_long_run_settings():
    with pytest.raises(ValueError, match="train_run_steps"):
        dataclasses.replace(CFG, train_run_steps=0)
    with pytest.raises(ValueError, match="chunk_steps"):
        dataclasses.replace(CFG, chunk_steps=0)


def _stage_params(tmp_path, **data_overrides) -> "Path":
    import yaml

    from cfb_lib import config

    p = config.load_params("params.yaml")
    p["data"].update(agent="rnd", random_baseline_steps=0, workers=1, n_envs=3, inference_size=100, seed=2,
                     rnd=dataclasses.asdict(TINY), **data_overrides)
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(p))
    return tmp_path / "params.yaml"


def test_collect_stage_subsamples_a_long_run(tmp_path, whole):
    """With data.train_run_steps the train dataset is the long run's sub-sample, with its chunk statistics in
    the stage's metrics; the same settings give the same file as `long_run.run` (here at k = 2)."""
    from cfb_lib import collect, config

    path = _stage_params(tmp_path, train_run_steps=8000, train_steps=1500, train_sample_seed=5, chunk_steps=2000)
    p = config.load_params(path)
    p["env"]["action_repeat"] = 2
    import yaml

    path.write_text(yaml.safe_dump(p))
    m = collect.run("train", path, tmp_path, progress=False)
    _assert_same(data.load_dataset(tmp_path / "data/datasets/train.npz"), whole[0])
    assert m["subsample_of"] == 4500 and m["subsample_seed"] == 5 and m["run"]["chunks"] == whole[1]["chunks"]
    assert not list((tmp_path / "data/cache").glob("train_run-*/checkpoint.pt"))  # dropped once written
    # a finished named run of the same settings (`python -m cfb_lib.long_run`) is taken instead of collecting
    import shutil

    shutil.rmtree(tmp_path / "data/cache")
    long_run.finish(*whole, tmp_path / long_run.DATA_DIR / "k2", None)
    (tmp_path / "data/datasets/train.npz").unlink()
    m2 = collect.run("train", path, tmp_path, progress=False)
    _assert_same(data.load_dataset(tmp_path / "data/datasets/train.npz"), whole[0])
    assert not list((tmp_path / "data/cache").glob("train_run-*"))  # nothing collected
    assert m2["run"]["chunks"] == whole[1]["chunks"] and m2["collection_seconds"] == round(whole[1]["seconds"], 1)


def test_exorl_buffer_is_subsampled_to_train_steps(tmp_path):
    """ExORL's buffer under data.exorl_dir is sub-sampled uniformly to data.train_steps (the authors' loader),
    not loaded whole; a buffer no larger than train_steps is kept whole."""
    from cfb_lib import collect

    rng = np.random.default_rng(0)
    folder = tmp_path / "data/exorl/buffer"
    folder.mkdir(parents=True)
    T = 50
    for ep in range(4):
        obs = rng.uniform(-0.2, 0.2, (T + 1, 4)).astype(np.float32)
        act = rng.uniform(-1, 1, (T + 1, 2)).astype(np.float32)
        np.savez(folder / f"ep_{ep:03d}.npz", observation=obs, action=act)
    path = _stage_params(tmp_path, exorl_dir="data/exorl/buffer", train_steps=120, train_sample_seed=7)
    m = collect.run("train", path, tmp_path, progress=False)
    ds = data.load_dataset(tmp_path / "data/datasets/train.npz")
    want = data.subsample(data.load_exorl(folder), 120, 7)
    _assert_same(ds, want)
    assert m["source"] == "exorl" and m["transitions"] == 120 and m["subsample_of"] == 200
    path = _stage_params(tmp_path, exorl_dir="data/exorl/buffer", train_steps=500)
    assert collect.run("train", path, tmp_path, progress=False)["transitions"] == 200


def test_paper_profile_subsamples_one_10m_step_run():
    from cfb_lib import config

    merged = config.merge(config.load_params("params.yaml"), config.load_yaml("profiles/paper.yaml"))
    cfg = config.from_dict(data.DataConfig, merged["data"], "data")
    assert cfg.train_run_steps == 10_000_000 and cfg.train_steps == 1_000_000 and cfg.train_sample_seed == 42
    default = config.from_dict(data.DataConfig, config.load_params("params.yaml")["data"], "data")
    assert default.train_run_steps is None  # the committed data stage: the first 1M of a run (until adopted)
