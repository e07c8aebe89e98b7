"""The shared evaluation protocol: rollouts, IQM and bootstrap CIs, Table-1 rows, configuration."""

import numpy as np
import pandas as pd
import pytest

from cfb_lib import common, config, envs, evaluation as ev, planner


def test_iqm_is_the_25_percent_trimmed_mean():
    x = np.array([0, 1, 2, 3, 4, 5, 6, 100.0])  # trims 2 from each end -> mean of 2, 3, 4, 5
    assert ev.iqm(x) == pytest.approx(3.5)


def test_iqm_ci_is_reproducible_and_brackets_the_point():
    x = np.random.default_rng(0).normal(500, 50, 50)
    a, b = ev.iqm_ci(x, reps=2000, seed=3), ev.iqm_ci(x, reps=2000, seed=3)
    assert a == b
    point, lo, hi = a
    assert lo < point < hi and hi - lo < 60


def test_probability_of_improvement_counts_negligible_differences_as_ties():
    x, y = np.full(10, 1e-60), np.full(10, 1e-80)  # both "zero" returns; raw floats would say x > y always
    p, lo, hi = ev.probability_of_improvement(x, y, reps=200, seed=0)
    assert p == lo == hi == 0.5
    p, _, _ = ev.probability_of_improvement(x + 1.0, y, reps=200, seed=0)
    assert p == 1.0
    with pytest.raises(ValueError, match="resolution"):
        ev.probability_of_improvement(x, y, resolution=0)


def test_probability_of_improvement():
    x, y = np.full(10, 10.0) + np.arange(10), np.arange(10.0)
    p, lo, hi = ev.probability_of_improvement(x, y, reps=500, seed=0)
    assert p == pytest.approx(1.0) and lo <= p <= hi
    p, _, _ = ev.probability_of_improvement(y, x, reps=500, seed=0)
    assert p == pytest.approx(0.0)


def test_summarize_rows_and_counts():
    rows = []
    for method, base in (("FB", 100.0), ("CFB", 800.0)):
        for seed in (0, 1):
            rows += ev.return_records(method, "top_left", "reach_top_left", seed, base + np.arange(10))
    table = ev.summarize(pd.DataFrame(rows), reps=500, seed=0)
    assert list(table.columns) == ev.TABLE_COLUMNS
    assert list(table.method) == ["FB", "CFB"]
    assert table.n_runs.tolist() == [20, 20] and table.n_seeds.tolist() == [2, 2]
    assert table.iqm.tolist() == pytest.approx([104.5, 804.5])


def test_rollout_returns_and_recording():
    pol = planner.shortest_path("train", "reach_top_left")
    out = ev.rollout(pol, "train", "reach_top_left", episodes=3, seed=0, record=True)
    assert out["returns"].shape == (3,) and out["obs"].shape == (3, 1001, 4) and out["actions"].shape == (3, 1000, 2)
    again = envs.reward("reach_top_left", out["obs"][:, 1:], out["actions"], "dense").sum(1)
    np.testing.assert_allclose(again, out["returns"], rtol=1e-4)
    assert out["returns"].min() > 800  # the target is in the spawn room
    rnd = np.random.default_rng(0)
    random_returns = ev.evaluate(lambda o: rnd.uniform(-1, 1, (len(o), 2)), "train", "reach_bottom_right", 3)
    assert random_returns.max() < 50


def test_configs_reject_bad_values():
    with pytest.raises(config.ConfigError, match="env.reward must be one of"):
        config.from_dict(ev.EnvConfig, {"reward": "shaped"}, "env")
    with pytest.raises(config.ConfigError, match="unknown key evaluation.rollout "):
        config.from_dict(ev.EvalConfig, {"rollout": 3}, "evaluation")
    with pytest.raises(config.ConfigError, match="runtime.threads must be >= 0"):
        config.from_dict(common.RuntimeConfig, {"threads": -1}, "runtime")
    with pytest.raises(config.ConfigError, match="no section 'fbb'"):
        config.section({"fb": {}}, "fbb")


def test_atomic_json_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "m.json"
    common.write_json(p, {"a": np.float32(1.5), "b": np.arange(2)})
    common.write_json(p, {"a": 2})
    assert common.read_json(p) == {"a": 2}
    assert [q.name for q in tmp_path.iterdir()] == ["m.json"]
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        common.load_checkpoint(tmp_path / "none.pt")
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(RuntimeError, match="bad.pt: cannot load checkpoint"):
        common.load_checkpoint(tmp_path / "bad.pt")


def test_value_map_correlation_on_maps_with_known_answers():
    xy, v = ev.true_values("top_middle", "reach_top_right")
    assert len(xy) > 100 and np.all((v > 0) & (v <= 1))
    # the true value falls with the planner's path length, not the straight-line distance
    _, dist = planner.waypoint_field(envs.get_context("top_middle"), "reach_top_right", cell=0.02)
    assert ev.value_map_correlation(lambda o: -np.hypot(o[:, 0] - 0.15, o[:, 1] - 0.15), "train",
                                    "reach_top_right") > 0.9
    grid = np.full(dist.shape, np.nan)
    grid[envs.cells_of(xy, 0.02)] = v
    exact = lambda o: grid[envs.cells_of(o[:, :2], 0.02)]
    assert ev.value_map_correlation(exact, "top_middle", "reach_top_right") == pytest.approx(1.0)
    assert ev.value_map_correlation(lambda o: -exact(o), "top_middle", "reach_top_right") == pytest.approx(-1.0)
    # in top_middle the blocked doorway makes straight-line closeness a worse ranking than in train
    straight = lambda o: -np.hypot(o[:, 0] - 0.15, o[:, 1] - 0.15)
    assert ev.value_map_correlation(straight, "top_middle", "reach_top_right") < \
        ev.value_map_correlation(straight, "train", "reach_top_right") - 0.1
    assert ev.value_map_correlation(lambda o: np.zeros(len(o)), "train", "reach_top_left") == 0.0
    with pytest.raises(ValueError, match="NaN"):
        ev.value_map_correlation(lambda o: np.full(len(o), np.nan), "train", "reach_top_left")


def test_value_map_ascent_finds_out_a_myopic_map():
    xy_all, _ = ev.true_values("train", "reach_bottom_right")
    xy, v = ev.true_values("train", "reach_bottom_right", region="detour")
    assert 20 < len(xy) < len(xy_all)
    # the top-left room (where episodes start) lies behind walls for the bottom-right target
    assert np.any((xy[:, 0] < -0.1) & (xy[:, 1] > 0.1))
    # its own room is open: no detour cell within 5 cm of the target
    assert np.hypot(xy[:, 0] - 0.15, xy[:, 1] + 0.15).min() > 0.05
    for task in ("reach_bottom_right", "reach_top_right"):
        _, dist = planner.waypoint_field(envs.get_context("train"), task, cell=0.02)
        exact = lambda o: -dist[envs.cells_of(o[:, :2], 0.02)]
        tx, ty = envs.TARGETS[task]
        straight = lambda o: -np.hypot(o[:, 0] - tx, o[:, 1] - ty)
        assert ev.value_map_ascent(exact, "train", task) == 1.0
        assert ev.value_map_ascent(exact, "train", task, region="all") == 1.0
        assert ev.value_map_ascent(straight, "train", task) < 0.8  # runs into walls behind them
        assert ev.value_map_ascent(lambda o: -exact(o), "train", task) < 0.1  # only dead ends go down
    with pytest.raises(ValueError, match="region"):
        ev.true_values("train", "reach_top_left", region="walls")


def test_window_change_hand_computed():
    steps = [10, 20, 30, 40, 50, 60]
    rets = [0, 100, 200, 300, 500, 700]
    # window 40 ending at 60: (40, 60] = {500, 700} -> 600; (20, 40] = {200, 300} -> 250
    assert ev.window_change(steps, rets, 60, 40) == (350.0, 2)
    # window 20 ending at 40: (30, 40] = {300}; (20, 30] = {200}
    assert ev.window_change(steps, rets, 40, 20) == (100.0, 1)
    change, n = ev.window_change(steps, rets, 200, 20)  # nothing in either half
    assert np.isnan(change) and n == 0
    with pytest.raises(ValueError, match="window > 0"):
        ev.window_change(steps, rets, 60, 0)


def test_flat_from_hand_computed():
    steps = [4, 8, 12, 16, 20, 24, 28, 32]
    rising = [0, 100, 200, 300, 400, 500, 600, 700]  # quarter means differ by 200 (scale 1000: 0.2) from T = 28
    assert ev.flat_from(steps, rising, scale=1000) is None
    # T = 28: (21, 28] = [500, 600] vs (14, 21] = [300, 400]; before T = 28 a quarter holds under 2 points
    assert ev.flat_from(steps, rising, scale=1000, tol=0.25) == 28
    plateau = [0, 300, 600, 900, 900, 910, 890, 905]
    # T=16: last (12,16] = [900], prev (8,12] = [600]: 1 point each, too few; T=24: (18,24] = [900, 910] vs
    # (12,18] = [900]: too few; T=28: (21,28] = [910, 890] vs (14,21] = [900, 900] -> |900 - 900| = 0: flat;
    # T=32: (24,32] = [890, 905] vs (16,24] = [900, 910] -> 7.5 <= 100: flat
    assert ev.flat_from(steps, plateau, scale=1000) == 28
    relapse = plateau[:-1] + [400]  # flat at 28, not at 32: the end decides
    assert ev.flat_from(steps, relapse, scale=1000) is None
    with pytest.raises(ValueError, match="increasing"):
        ev.flat_from([4, 4], [0, 0], scale=1)


def test_calibration_table_computes_every_reward_form_from_the_same_rollouts():
    ctx = {"top_left": envs.get_context("top_left")}
    forms = {"d5": ("dense", 0.05), "d40": ("dense", 0.4), "lin": ("linear", 0.05),
             "cone": ("cone", envs.ARENA_DIAGONAL)}
    rows = ev.calibration_table(ctx, episodes=2, seed=0, forms=forms)
    default = ev.calibration_table(ctx, episodes=2, seed=0)
    assert len(rows) == len(envs.TASKS)
    for row, base in zip(rows, default):
        assert set(base) == {"context", "task", "context_task"} | {
            f"{c}_{k}" for c in ("planner", "straight") for k in ev.CALIBRATION_REWARDS}
        for c in ("planner", "straight"):
            assert row[f"{c}_d5"] == pytest.approx(base[f"{c}_dense"])  # the same rollouts, the same reward
            assert row[f"{c}_lin"] == pytest.approx(base[f"{c}_linear"])
            assert row[f"{c}_cone"] == pytest.approx(row[f"{c}_lin"])  # a cone as wide as the arena is linear
            assert row[f"{c}_d40"] >= row[f"{c}_d5"]  # a wider margin pays at least as much on every step
    tl = next(r for r in rows if r["task"] == "reach_top_left")
    assert tl["straight_d5"] < tl["planner_d5"]  # the obstacle costs the straight line


def test_action_repeat_keeps_returns_on_the_same_scale():
    from cfb_lib import evaluation as ev_

    push = lambda o: np.tile([1.0, -0.3], (len(o), 1))  # noqa: E731  a constant action: same physics either way
    r1 = ev_.evaluate(push, "train", "reach_top_left", 2, 7)
    r4 = ev_.evaluate(push, "train", "reach_top_left", 2, 7, action_repeat=4)
    np.testing.assert_allclose(r1, r4)
    out = ev_.rollout(push, "train", "reach_top_left", 1, 7, record=True, action_repeat=4)
    assert out["obs"].shape == (1, 251, 4) and out["actions"].shape == (1, 250, 2)
    with pytest.raises(ValueError, match="action_repeat"):
        ev_.EnvConfig(action_repeat=3)
