"""Tests of the DARC-style context classifiers (cfb_lib.classifiers) on small synthetic problems."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from cfb_lib.classifiers import (
    TEST_LABEL,
    TRAIN_LABEL,
    ClassifierConfig,
    ContextClassifier,
    load_classifier,
    save_classifier,
    train_classifiers,
)
from cfb_lib.config import ConfigError, from_dict

FAST = dict(hidden=64, num_steps=400, lr=1e-3, device="cpu", log_every=50)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny matrices: one thread is faster and steadier on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def trans_toy(n: int, rng: np.random.Generator, moves: bool) -> dict:
    """Same (s, a) distribution in both contexts; s' = s + 0.5·a (train context) or s' = s (blocked)."""
    s = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    a = (rng.choice([-1.0, 1.0], (n, 2)) * rng.uniform(0.5, 1.0, (n, 2))).astype(np.float32)
    s2 = s.copy()
    if moves:
        s2[:, :2] += 0.5 * a
    return {"observation": s, "action": a, "next_observation": s2}


def sa_toy(n: int, rng: np.random.Generator, region: bool) -> dict:
    """Same dynamics s' = s + 0.1·a; the test context only visits x >= 0.5 (so (s, a) distributions differ)."""
    s = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    if region:
        s[:, 0] = rng.uniform(0.5, 1.0, n)
    a = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
    s2 = s.copy()
    s2[:, :2] += 0.1 * a
    return {"observation": s, "action": a, "next_observation": s2}


@pytest.fixture(scope="module")
def trans_data():
    rng = np.random.default_rng(0)
    return trans_toy(3000, rng, True), trans_toy(3000, rng, False)


@pytest.fixture(scope="module")
def trans_clf(trans_data):
    """Classifiers trained without input noise on the transition toy."""
    return train_classifiers(ClassifierConfig(**FAST, noise_std=0.0), *trans_data, progress=False)


def _rows(d: dict, n: int | None = None):
    return tuple(d[k][:n] for k in ("observation", "action", "next_observation"))


# ------------------------------------------------------------------------------------------------ Δr


def test_delta_r_equals_residual_logit_difference(trans_clf, trans_data):
    clf, _ = trans_clf
    s, a, s2 = _rows(trans_data[0], 500)
    dr = clf.delta_r(s, a, s2)
    with torch.no_grad():
        _, f_trans = clf.raw_logits(*(torch.as_tensor(x) for x in (s, a, s2)))
    assert dr.shape == (500,)
    assert dr.dtype == torch.float32
    # The identity is only informative where Δr is far from 0: the test must be able to fail.
    assert dr.abs().mean() > 1.0
    assert torch.allclose(dr, f_trans[:, TEST_LABEL] - f_trans[:, TRAIN_LABEL], atol=1e-4, rtol=1e-5)


def test_delta_r_is_batched_and_accepts_tensors(trans_clf, trans_data):
    clf, _ = trans_clf
    s, a, s2 = _rows(trans_data[0], 300)
    full = clf.delta_r(s, a, s2)
    chunked = clf.delta_r(torch.as_tensor(s), torch.as_tensor(a), torch.as_tensor(s2), batch_size=7)
    assert torch.allclose(full, chunked, atol=1e-6)
    assert clf.delta_r(s[:0], a[:0], s2[:0]).shape == (0,)
    with pytest.raises(ValueError, match="same number of rows"):
        clf.delta_r(s, a[:10], s2)


# ------------------------------------------------------------------------------------------------ learning


def test_trans_classifier_learns_blocked_transitions(trans_clf, trans_data):
    clf, m = trans_clf
    assert m["heldout_acc_trans"] > 0.95
    # (s, a) have the same distribution in both contexts: the SA classifier must stay near chance.
    assert abs(m["heldout_acc_sa"] - 0.5) < 0.1
    # Train-context transitions that the test context forbids get a strongly negative correction.
    assert m["heldout_delta_r_mean"]["train"] < -2.0
    assert m["heldout_delta_r_mean"]["test"] > 2.0
    assert m["loss_curve"][-1][2] < m["loss_curve"][0][2]


def test_sa_classifier_learns_state_distribution_shift():
    rng = np.random.default_rng(1)
    train, test = sa_toy(3000, rng, False), sa_toy(3000, rng, True)
    _, m = train_classifiers(ClassifierConfig(**FAST, noise_std=0.0), train, test, progress=False)
    # Bayes-optimal balanced accuracy is 0.875 (x < 0.5 is train-only; x >= 0.5 is 4:1 test in a balanced mix).
    assert m["heldout_acc_sa"] > 0.8
    assert m["heldout_acc_by_context"]["sa"]["train"] > 0.65
    assert m["heldout_acc_by_context"]["sa"]["test"] > 0.9


def test_delta_r_near_zero_for_same_distribution(trans_clf):
    rng = np.random.default_rng(2)
    train, test = sa_toy(3000, rng, False), sa_toy(3000, rng, False)
    clf, m = train_classifiers(ClassifierConfig(**FAST, noise_std=0.0), train, test, progress=False)
    shifted = abs(trans_clf[1]["heldout_delta_r_mean"]["train"])
    same = clf.delta_r(*_rows(train))
    assert abs(same.mean().item()) < 0.05 * shifted
    assert abs(m["heldout_delta_r_mean"]["train"]) < 0.05 * shifted
    assert abs(m["heldout_acc_trans"] - 0.5) < 0.1


# ------------------------------------------------------------------------------------------------ noise


def test_noise_only_in_training(trans_clf, trans_data):
    clf, _ = trans_clf
    s, a, s2 = (torch.as_tensor(x) for x in _rows(trans_data[0], 200))
    noisy = ContextClassifier(4, 2, dataclasses.replace(clf.config, noise_std=5.0))
    noisy.load_state_dict(clf.state_dict())
    noisy.train()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        first, second = noisy.raw_logits(s, a, s2, generator=g), noisy.raw_logits(s, a, s2, generator=g)
    # Training mode: both the SA input and the SAS input are perturbed.
    assert not torch.allclose(first[0], second[0])
    assert not torch.allclose(first[1], second[1])
    # delta_r: eval mode, no noise -> deterministic and independent of noise_std; the mode is restored.
    d1, d2 = noisy.delta_r(s, a, s2), noisy.delta_r(s, a, s2)
    assert noisy.training
    assert torch.equal(d1, d2)
    assert torch.allclose(d1, clf.delta_r(s, a, s2), atol=1e-6)
    noisy.eval()
    with torch.no_grad():
        assert torch.equal(noisy(s, a, s2)[1], noisy(s, a, s2)[1])


def test_huge_noise_collapses_training_accuracy(trans_clf, trans_data):
    _, clean = trans_clf
    _, m = train_classifiers(ClassifierConfig(**FAST, noise_std=50.0), *trans_data, progress=False)
    assert clean["train_batch_acc_trans"] > 0.95
    assert abs(m["train_batch_acc_trans"] - 0.5) < 0.08
    assert abs(m["train_batch_acc_sa"] - 0.5) < 0.08
    assert abs(m["heldout_acc_trans"] - 0.5) < 0.15


# ------------------------------------------------------------------------------------ standardisation, save/load


def _gauss(n, rng, mean, std):
    return {
        "observation": rng.normal(mean, std, (n, 4)).astype(np.float32),
        "action": rng.normal(mean / 2, std, (n, 2)).astype(np.float32),
        "next_observation": rng.normal(mean + 1, std * 2, (n, 4)).astype(np.float32),
    }


def test_standardisation_uses_train_context_and_survives_save_load(tmp_path):
    rng = np.random.default_rng(3)
    train, test = _gauss(1000, rng, 3.0, 2.0), _gauss(1000, rng, -1.0, 0.5)
    cfg = ClassifierConfig(hidden=16, num_steps=5, device="cpu", log_every=5)
    clf, m = train_classifiers(cfg, train, test, progress=False, heldout_fraction=0.0)
    assert m["heldout_acc_trans"] is None and m["n_train_context_rows"] == 1000
    for buf, key in (("obs", "observation"), ("act", "action"), ("next_obs", "next_observation")):
        x = train[key].astype(np.float64)
        np.testing.assert_allclose(getattr(clf, f"{buf}_mean").numpy(), x.mean(0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(getattr(clf, f"{buf}_std").numpy(), x.std(0), rtol=1e-5, atol=1e-5)
        pooled = np.concatenate([x, test[key]])
        assert not np.allclose(getattr(clf, f"{buf}_mean").numpy(), pooled.mean(0), atol=0.1)

    path = save_classifier(clf, tmp_path / "clf.pt")
    loaded = load_classifier(path)
    assert not loaded.training
    assert loaded.config == clf.config
    for name, buf in clf.named_buffers():
        assert torch.equal(buf, dict(loaded.named_buffers())[name])
    rows = _rows(test)
    assert torch.equal(clf.delta_r(*rows), loaded.delta_r(*rows))
    assert torch.load(path, weights_only=True)["config"] == dataclasses.asdict(clf.config)

    raw, _ = train_classifiers(dataclasses.replace(cfg, standardize=False), train, test, progress=False)
    assert torch.equal(raw.obs_mean, torch.zeros(4)) and torch.equal(raw.next_obs_std, torch.ones(4))


def test_load_rejects_foreign_checkpoint(tmp_path):
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a context-classifier checkpoint"):
        load_classifier(tmp_path / "other.pt")


def test_saved_classifier_records_its_data_and_is_byte_identical(tmp_path):
    """Issues 10.1 and 10.9: the file names the data it was trained on; identical runs, identical bytes."""
    rng = np.random.default_rng(4)
    train, test = sa_toy(300, rng, False), sa_toy(300, rng, True)
    cfg = ClassifierConfig(hidden=16, num_steps=10, device="cpu", log_every=5, seed=7)
    c1, m1 = train_classifiers(cfg, train, test, progress=False)
    c2, _ = train_classifiers(cfg, train, test, progress=False)
    c3, m3 = train_classifiers(cfg, train, sa_toy(300, rng, True), progress=False)
    assert m1["data_fingerprint"] == c1.data_fingerprint and m3["data_fingerprint"] != m1["data_fingerprint"]
    save_classifier(c1, tmp_path / "a" / "top_left.pt")
    save_classifier(c2, tmp_path / "b" / "other_name.pt")
    assert (tmp_path / "a" / "top_left.pt").read_bytes() == (tmp_path / "b" / "other_name.pt").read_bytes()
    assert load_classifier(tmp_path / "a" / "top_left.pt").data_fingerprint == m1["data_fingerprint"]


# ------------------------------------------------------------------------------------------------ seeding, sizes


def test_seeded_and_leaves_global_rng_alone():
    rng = np.random.default_rng(4)
    train, test = sa_toy(600, rng, False), sa_toy(600, rng, True)
    cfg = ClassifierConfig(hidden=16, num_steps=20, device="cpu", log_every=10, seed=7)
    state = torch.get_rng_state()
    c1, m1 = train_classifiers(cfg, train, test, progress=False)
    assert torch.equal(state, torch.get_rng_state())
    c2, m2 = train_classifiers(cfg, train, test, progress=False)
    c3, _ = train_classifiers(dataclasses.replace(cfg, seed=8), train, test, progress=False)
    rows = _rows(test)
    assert torch.equal(c1.delta_r(*rows), c2.delta_r(*rows))
    assert m1["loss_curve"] == m2["loss_curve"]
    assert not torch.allclose(c1.delta_r(*rows), c3.delta_r(*rows))
    assert [step for step, _, _ in m1["loss_curve"]] == [10, 20]


def test_subsamples_train_context_and_holds_out():
    rng = np.random.default_rng(5)
    train, test = sa_toy(2000, rng, False), sa_toy(300, rng, True)
    cfg = ClassifierConfig(hidden=16, num_steps=3, device="cpu", log_every=100, max_train_transitions=500)
    _, m = train_classifiers(cfg, train, test, progress=False, heldout_fraction=0.2)
    assert m["train_rows_available"] == 2000
    assert (m["n_train_context_rows"], m["n_heldout_train_context"]) == (400, 100)
    assert (m["n_test_context_rows"], m["n_heldout_test_context"]) == (240, 60)
    assert m["loss_curve"] == [(3, m["final_loss_sa"], m["final_loss_trans"])]
    with pytest.raises(KeyError, match="next_observation"):
        train_classifiers(cfg, {"observation": train["observation"], "action": train["action"]}, test)
    with pytest.raises(ValueError, match="heldout_fraction"):
        train_classifiers(cfg, train, test, heldout_fraction=1.0)


# ------------------------------------------------------------------------------------------------ config


def test_config_defaults_are_table_2():
    cfg = ClassifierConfig()
    assert (cfg.hidden, cfg.layers, cfg.lr, cfg.batch_size, cfg.num_steps, cfg.max_train_transitions) == (
        256, 2, 3e-4, 256, 10_000, 1_000_000)
    assert cfg.noise_std == 1.0 and cfg.standardize is True
    clf = ContextClassifier(4, 2, cfg)
    linears = [m for m in clf.f_trans if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(10, 256), (256, 256), (256, 2)]
    assert clf.f_sa[0].in_features == 6


def test_config_unknown_key_and_bad_values():
    with pytest.raises(ConfigError, match="noise_sdt"):
        from_dict(ClassifierConfig, {"noise_sdt": 1.0}, "classifier")
    with pytest.raises(ConfigError, match="batch_size"):
        from_dict(ClassifierConfig, {"batch_size": 255}, "classifier")
    with pytest.raises(ConfigError, match="hidden"):
        from_dict(ClassifierConfig, {"hidden": "wide"}, "classifier")
    with pytest.raises(ValueError, match="noise_std"):
        ClassifierConfig(noise_std=-1.0)
    with pytest.raises(ValueError, match="lr"):
        ClassifierConfig(lr=0.0)
    cfg = from_dict(ClassifierConfig, {"num_steps": 1e4, "lr": 1e-3}, "classifier")
    assert cfg.num_steps == 10_000 and cfg.lr == 1e-3


def test_full_form_is_the_transition_log_ratio_and_residual_subtracts_the_sa_term(trans_clf, trans_data):
    clf, _ = trans_clf
    s, a, s2 = _rows(trans_data[1], 400)
    with torch.no_grad():
        f_sa, f_trans = clf.raw_logits(*(torch.as_tensor(x) for x in (s, a, s2)))
    sa_ratio = f_sa[:, TEST_LABEL] - f_sa[:, TRAIN_LABEL]
    full = clf.delta_r(s, a, s2, form="full")
    residual = clf.delta_r(s, a, s2, form="residual")
    assert torch.allclose(full, f_trans[:, TEST_LABEL] - f_trans[:, TRAIN_LABEL] + sa_ratio, atol=1e-4)
    assert torch.allclose(full - residual, sa_ratio, atol=1e-4)
    assert sa_ratio.abs().max() > 1e-3  # the two forms differ, so the identities can fail
    assert torch.equal(clf.delta_r(s, a, s2), residual)  # the config's default form is the paper's
    with pytest.raises(ValueError, match="delta_r_form"):
        clf.delta_r(s, a, s2, form="joint")


def test_full_form_marks_states_the_test_data_never_visits():
    """Same dynamics everywhere, but the test context never visits x < 0 (an obstacle's region): the full Δr
    marks those (s, a) as unlikely; the residual Δr is a transition ratio, unidentified there (whatever the
    networks extrapolate), and much less negative."""
    rng = np.random.default_rng(1)
    train, test = sa_toy(4000, rng, False), sa_toy(4000, rng, False)
    keep = test["observation"][:, 0] >= 0
    test = {k: v[keep] for k, v in test.items()}
    clf, _ = train_classifiers(ClassifierConfig(**FAST, noise_std=0.0), train, test, progress=False)
    probe = sa_toy(1000, np.random.default_rng(2), False)
    outside = probe["observation"][:, 0] < -0.2
    full, residual = (clf.delta_r(*_rows(probe), form=f).numpy() for f in ("full", "residual"))
    assert full[outside].mean() < -8.0 and abs(np.median(full[~outside])) < 1.0
    assert full[outside].mean() < residual[outside].mean() - 5.0


def test_delta_trans_input_standardises_the_displacement(trans_data):
    cfg = ClassifierConfig(**{**FAST, "num_steps": 50}, noise_std=0.0, trans_input="delta")
    clf, _ = train_classifiers(cfg, *trans_data, progress=False, heldout_fraction=0.0)
    s, a, s2 = _rows(trans_data[0])
    np.testing.assert_allclose(clf.next_obs_mean.numpy(), (s2 - s).mean(0), atol=1e-5)
    np.testing.assert_allclose(clf.next_obs_std.numpy()[:2], (s2 - s)[:, :2].std(0), rtol=1e-4)
    # f_trans sees (s, a, s' - s): shifting s and s' together leaves its standardised displacement input alone
    with torch.no_grad():
        x = [torch.as_tensor(v) for v in (s[:5], a[:5], s2[:5])]
        seen = (clf.trans_target(x[0], x[2]) - clf.next_obs_mean) / clf.next_obs_std
        shifted = (clf.trans_target(x[0] + 1, x[2] + 1) - clf.next_obs_mean) / clf.next_obs_std
    assert torch.allclose(seen, shifted, atol=1e-5)
    with pytest.raises(ValueError, match="trans_input"):
        ClassifierConfig(trans_input="s_prime")
