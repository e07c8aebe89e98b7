"""The compact dataset encoding (`cfb_lib.codec`, `data.COMPACT_FORMAT`): exact round trips, clear errors."""

import numpy as np
import pytest
import torch

from cfb_lib import codec, data
from cfb_lib.rnd import RNDConfig

TINY = RNDConfig(hidden=32, rnd_hidden=32, rnd_rep_dim=16, batch_size=32, update_every=8, seed_steps=500)


@pytest.fixture(scope="module")
def sub():
    """A uniform sub-sample of a small collection: most rows are not followed by their successor."""
    torch.set_num_threads(1)
    full = data.collect("train", 4000, n_envs=2, seed=0, rnd_cfg=TINY, progress=False)
    keep = np.sort(np.random.default_rng(0).choice(len(full), 1500, replace=False))
    return full.subset(keep)


def test_byte_planes_round_trip_and_group_bytes_by_position():
    a = np.array([[1.0, -2.0], [3.0, 4.5], [np.float32(1e-7), -0.0]], np.float32)  # [N=3, C=2]
    p = codec.to_planes(a)
    assert p.shape == (2, 4, 3) and p.dtype == np.uint8
    # plane [c, b] holds byte b of column c for every row
    np.testing.assert_array_equal(p[1, 3], np.ascontiguousarray(a[:, 1]).view(np.uint8).reshape(3, 4)[:, 3])
    back = codec.from_planes(p, np.float32, a.shape)
    assert back.view(np.uint32).tolist() == a.view(np.uint32).tolist()  # -0.0 kept, bit for bit
    ints = np.arange(-3, 7, dtype=np.int64)
    np.testing.assert_array_equal(codec.from_planes(codec.to_planes(ints), np.int64, ints.shape), ints)
    with pytest.raises(ValueError, match="do not hold"):
        codec.from_planes(p, np.float32, (4, 2))


def test_residual_is_exact_for_any_pair_and_small_for_close_values():
    rng = np.random.default_rng(1)
    target = rng.standard_normal((500, 4)).astype(np.float32)
    pred = rng.standard_normal((500, 4)).astype(np.float32)  # unrelated, sign flips included
    back = codec.decode_residual(codec.encode_residual(target, pred), pred)
    assert back.view(np.uint32).tolist() == target.view(np.uint32).tolist()
    # one ulp apart, either sign: the zig-zagged difference is 1 or 2
    up = np.nextafter(target, np.float32(np.inf))
    assert codec.encode_residual(up, target).max() <= 2


def test_predictor_is_fitted_rounded_and_identity_on_few_rows():
    rng = np.random.default_rng(2)
    obs, act = rng.standard_normal((200, 4)).astype(np.float32), rng.standard_normal((200, 2)).astype(np.float32)
    true = np.zeros((7, 4), np.float32)
    true[:4, :4] = np.eye(4) * 0.5
    true[4, 2], true[6, 0] = 0.25, 0.125
    nxt = codec.predict_next(obs, act, true)  # an exactly linear next observation
    p = codec.fit_predictor(obs, act, nxt)
    np.testing.assert_allclose(p, true, atol=1e-4)
    np.testing.assert_array_equal(p, np.round(p, 4).astype(np.float32))
    ident = codec.fit_predictor(obs[:10], act[:10], nxt[:10])
    np.testing.assert_array_equal(codec.predict_next(obs[:10], act[:10], ident), obs[:10])


def test_compact_file_round_trips_exactly_is_deterministic_and_smaller(tmp_path, sub):
    plain = data.save_dataset(tmp_path / "plain.npz", sub, compact=False)
    a = data.save_dataset(tmp_path / "a.npz", sub)  # the default encoding
    b = data.save_dataset(tmp_path / "b.npz", data.load_dataset(a), compact=True)
    assert a.read_bytes() == b.read_bytes()  # decoding and re-encoding gives the same bytes
    back = data.load_dataset(a)
    for k in data.SCHEMA:
        x, y = getattr(back, k), getattr(sub, k)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes(), k
    assert back.meta == data.load_dataset(plain).meta
    with np.load(a, allow_pickle=False) as f:
        assert str(f["format"]) == data.COMPACT_FORMAT and "observation" not in f.files
    assert a.stat().st_size < 0.9 * plain.stat().st_size


def test_corrupt_compact_file_fails_naming_the_file_and_the_entry(tmp_path, sub):
    good = data.save_dataset(tmp_path / "good.npz", sub, compact=True)
    with np.load(good, allow_pickle=False) as f:
        entries = {k: f[k] for k in f.files}
    for name, change, message in [
        ("nopred.npz", lambda e: e.pop("tail_predictor"), "tail_predictor is missing"),
        ("shape.npz", lambda e: e.update(observation__shape=np.array([7, 4])), "do not hold"),
        ("pred.npz", lambda e: e.update(tail_predictor=np.zeros((3, 4), np.float32)), "tail_predictor has shape"),
        ("index.npz", lambda e: e.update({"tail_index__planes": codec.to_planes(
            np.full(len(e["tail_residual__planes"][0, 0]), 10**6, np.int64))}), "outside"),
    ]:
        bad = dict(entries)
        change(bad)
        np.savez(tmp_path / name, **bad)
        with pytest.raises(data.DatasetError, match=f"{name}: a corrupt compact dataset.*{message}"):
            data.load_dataset(tmp_path / name)
