"""Facts of the maze environment: geometry, dynamics, spawn, rewards, contexts and errors."""

import numpy as np
import pytest

from cfb_lib import envs, planner


def run(env, action, steps):
    ts = None
    for _ in range(steps):
        ts = env.step(action)
    return ts.observation["observations"]


def test_observation_spec_and_episode_length():
    env = envs.make("train", "reach_top_left", seed=0)
    ts = env.reset()
    obs = ts.observation["observations"]
    assert obs.dtype == np.float32 and obs.shape == (4,)
    n = 0
    while not ts.last():
        ts = env.step(np.zeros(2))
        n += 1
    assert n == envs.EPISODE_STEPS == 1000
    assert env.physics.model.opt.timestep == pytest.approx(0.02)
    assert env.physics.model.body_mass[-1] == pytest.approx(0.3)
    np.testing.assert_allclose(env.physics.model.dof_damping, [1.0, 1.0])
    np.testing.assert_allclose(env.physics.model.actuator_gear[:, 0], [0.1, 0.1])


def test_spawn_range_zero_velocity_and_own_rng():
    xy = []
    np.random.seed(123)
    for seed in range(200):
        env = envs.make("train", "reach_top_left", seed=seed)
        obs = env.reset().observation["observations"]
        xy.append(obs[:2])
        assert np.all(obs[2:] == 0)
    xy = np.array(xy)
    assert xy[:, 0].min() >= -0.29 and xy[:, 0].max() <= -0.15
    assert xy[:, 1].min() >= 0.15 and xy[:, 1].max() <= 0.29
    assert xy[:, 0].max() - xy[:, 0].min() > 0.1  # spread over the square, not a constant
    np.random.seed(999)  # the global numpy RNG does not control the spawn
    again = envs.make("train", "reach_top_left", seed=0).reset().observation["observations"][:2]
    np.testing.assert_array_equal(again, xy[0])


def test_environment_is_deterministic_per_seed():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(200, 2))

    def traj(seed):
        env = envs.make("top_left", "reach_top_left", seed=seed)
        out = [env.reset().observation["observations"]]
        out += [env.step(a).observation["observations"] for a in actions]
        return np.array(out)

    np.testing.assert_array_equal(traj(3), traj(3))
    assert not np.array_equal(traj(3), traj(4))


def test_terminal_speed_is_point_one():
    env = envs.make("train", "reach_top_left", seed=0)
    env.reset()
    env.physics.data.qpos[:] = [-0.25, -0.25]  # bottom-left room, room to accelerate along +y... and x
    obs = run(env, np.array([0.0, 1.0]), 100)
    assert obs[3] == pytest.approx(0.1, abs=0.002)


def _push_from(context, start, action, steps=400):
    env = envs.make(context, "reach_top_left", seed=0)
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[:] = start
        env.physics.data.qvel[:] = 0
    return run(env, np.asarray(action, float), steps)[:2]


def test_outer_walls_and_cross_block():
    # Outer wall: pushing +x along y = 0.25 ends at the joint limit / wall.
    assert _push_from("train", [0.2, 0.25], [1, 0])[0] == pytest.approx(0.29, abs=0.002)
    # The cross's vertical arm stops the ball at x = -0.02 - 0.01.
    assert _push_from("train", [-0.1, 0.1], [1, 0])[0] == pytest.approx(-0.03, abs=0.002)
    # The horizontal arm stops a downward push at y = 0.03.
    assert _push_from("train", [-0.1, 0.1], [0, -1])[1] == pytest.approx(0.03, abs=0.002)


def test_push_through_open_doorway_passes():
    # Top doorway (x ~ 0, y in [0.19, 0.29]) is open in the train context ...
    assert _push_from("train", [-0.1, 0.24], [1, 0])[0] > 0.2
    # ... and the right doorway too.
    assert _push_from("train", [0.24, 0.1], [0, -1])[1] < -0.2


@pytest.mark.parametrize("context,start,action,check", [
    ("top_middle", [-0.1, 0.24], [1, 0], lambda xy: xy[0] == pytest.approx(-0.03, abs=0.002)),
    ("middle_right", [0.24, 0.1], [0, -1], lambda xy: xy[1] == pytest.approx(0.03, abs=0.002)),
    # top_left: the vertical bar (x = -0.17 +- 0.01) stops a +x push from inside the trap ...
    ("top_left", [-0.22, 0.24], [1, 0], lambda xy: xy[0] == pytest.approx(-0.19, abs=0.002)),
    # ... the horizontal bar (y = 0.17 +- 0.01, x in [-0.24, -0.17]) stops a downward push ...
    ("top_left", [-0.21, 0.24], [0, -1], lambda xy: xy[1] == pytest.approx(0.19, abs=0.002)),
    # ... and the gap by the left wall lets the ball out.
    ("top_left", [-0.27, 0.24], [0, -1], lambda xy: xy[1] < 0.1),
])
def test_every_obstacle_blocks(context, start, action, check):
    assert check(_push_from(context, start, action))


def test_sparse_reward_values_match_exorl():
    tx, ty = envs.TARGETS["reach_top_right"]
    zero = np.zeros((5, 2))
    d = np.array([0.0, 0.015, 0.02, 0.03, 0.045])
    obs = np.stack([tx + d, np.full(5, ty)], -1)
    r = envs.reward("reach_top_right", obs, zero, "sparse")
    np.testing.assert_allclose(r[:2], 1.0)
    assert r[2] == pytest.approx(0.774, abs=0.001)  # 0.1 ** ((0.005 / 0.015) ** 2)
    assert r[3] == pytest.approx(0.1, abs=1e-6)  # value at the margin
    assert r[4] == pytest.approx(1e-4, rel=1e-3)


def test_dense_and_linear_reward_values_and_control_factor():
    tx, ty = envs.TARGETS["reach_bottom_left"]
    obs = np.array([[tx + 0.065, ty], [tx + 0.04, ty]])
    r = envs.reward("reach_bottom_left", obs, np.zeros((2, 2)), "dense", margin=0.05)
    assert r[0] == pytest.approx(0.1)  # d - 0.015 = margin
    assert r[1] == pytest.approx(0.1 ** (0.5 ** 2))
    lin = envs.reward("reach_bottom_left", obs, np.zeros((2, 2)), "linear")
    np.testing.assert_allclose(lin, 1 - np.array([0.065, 0.04]) / envs.ARENA_DIAGONAL)
    cone = envs.reward("reach_bottom_left", np.array([[tx + 0.05, ty], [tx, ty + 0.25]]), np.zeros((2, 2)),
                       "cone", margin=0.2)
    np.testing.assert_allclose(cone, [0.75, 0.0])  # 1 - 0.05 / 0.2; beyond the radius: 0
    with pytest.raises(ValueError, match="radius"):
        envs.reward("reach_bottom_left", obs, np.zeros((2, 2)), "cone", margin=0.0)
    # control factor: u = 0 -> 1, |u| = 0.5 -> 0.95, |u| = 1 -> 0.8
    np.testing.assert_allclose(envs.control_factor(np.array([[0, 0], [0.5, -0.5], [1, -1]])), [1, 0.95, 0.8])
    at = np.array([[tx, ty]])
    assert envs.reward("reach_bottom_left", at, np.array([[1.0, 1.0]]), "dense")[0] == pytest.approx(0.8)


def test_env_reward_equals_vectorised_reward():
    env = envs.make("train", "reach_top_left", seed=1, reward="dense")
    env.reset()
    a = np.array([0.3, -0.7])
    ts = env.step(a)
    expected = envs.reward("reach_top_left", ts.observation["observations"][None], a[None], "dense")[0]
    assert ts.reward == pytest.approx(expected, rel=1e-4)  # obs is float32, physics float64


def test_custom_context_through_the_api():
    ctx = envs.Context("wall_bottom", obstacles=(envs.Box((0.0, -0.24), (0.02, 0.06)),), task="reach_bottom_right")
    env = envs.make(ctx, "reach_bottom_right", seed=0)
    env.reset()
    names = [env.physics.model.id2name(i, "geom") for i in range(env.physics.model.ngeom)]
    assert "obstacle_0" in names
    with env.physics.reset_context():
        env.physics.data.qpos[:] = [-0.1, -0.24]
    assert run(env, np.array([1.0, 0.0]), 300)[0] == pytest.approx(-0.03, abs=0.002)
    # and from a params.yaml-style mapping
    c2 = envs.context_from_dict("x", {"task": None, "obstacles": [{"center": [0, -0.24], "half_size": [0.02, 0.06]}]})
    assert c2.obstacles == ctx.obstacles


def test_spawn_redrawn_outside_obstacles():
    ctx = envs.get_context("top_left")
    xy = envs.spawn_points(300, 0, ctx)
    assert ctx.spawn_free_mask(xy).all()
    for box in ctx.obstacles:
        assert not box.contains(xy, envs.BALL_RADIUS).any()


def test_context_spawn_rectangle():
    spec = {"task": "reach_top_left", "spawn": {"low": [-0.29, 0.25], "high": [-0.25, 0.29]},
            "obstacles": [{"center": [-0.231, 0.241], "half_size": [0.01, 0.02]}]}
    ctx = envs.context_from_dict("cup", spec)
    xy = envs.spawn_points(200, 0, ctx)
    assert ((xy >= [-0.29, 0.25]) & (xy <= [-0.25, 0.29])).all()
    assert ctx.spawn_free_mask(xy).all()
    # the flood fill of free starts and of the reachability check starts from the context's own rectangle
    reach = envs.reachable_mask(ctx, 0.01)
    iy, ix = envs.cells_of(xy, 0.01)
    assert reach[iy, ix].all()
    # a context without one keeps the ExORL square and its cache key of earlier versions (no `spawn` key)
    plain = envs.get_context("top_left")
    assert plain.spawn is None and "spawn" not in plain.key() and ctx.key()["spawn"] == ((-0.29, 0.25), (-0.25, 0.29))
    np.testing.assert_array_equal(plain.spawn_box[0], envs.SPAWN_LOW)
    with pytest.raises(ValueError, match="spawn needs low < high"):
        envs.context_from_dict("bad", {**spec, "spawn": {"low": [-0.25, 0.25], "high": [-0.29, 0.29]}})
    with pytest.raises(ValueError, match="spawn needs exactly the keys low and high"):
        envs.context_from_dict("bad", {**spec, "spawn": {"low": [-0.29, 0.25]}})
    with pytest.raises(ValueError, match="obstacles cover the whole spawn area"):
        envs.context_from_dict("bad", {**spec, "obstacles": [{"center": [-0.27, 0.27], "half_size": [0.03, 0.03]}]})


def test_clear_errors():
    with pytest.raises(ValueError, match="unknown context 'nope'"):
        envs.make("nope", "reach_top_left")
    with pytest.raises(ValueError, match="unknown task 'reach_middle'"):
        envs.make("train", "reach_middle")
    with pytest.raises(ValueError, match="cover the whole spawn area"):
        envs.Context("blocked", obstacles=(envs.Box((-0.22, 0.22), (0.08, 0.08)),))
    with pytest.raises(ValueError, match="unknown reward"):
        envs.reward("reach_top_left", np.zeros((1, 4)), np.zeros((1, 2)), "quadratic")
    with pytest.raises(ValueError, match="unknown key 'obstacle'"):
        envs.context_from_dict("x", {"obstacle": []})
    with pytest.raises(ValueError, match="half_size must be positive"):
        envs.Box((0, 0), (0, 0.1))


def test_reachable_mask_respects_walls():
    train = envs.reachable_mask(envs.get_context("train"), 0.02)
    blocked = envs.reachable_mask(envs.Context("sealed", obstacles=(
        envs.Box((0.0, 0.24), (0.02, 0.06)), envs.Box((-0.24, 0.0), (0.06, 0.02)))), 0.02)
    assert blocked.sum() < 0.35 * train.sum()  # only the top-left room stays reachable


def test_straight_line_loses_half_of_planner_in_test_contexts():
    contexts = {k: v for k, v in envs.load_contexts().items() if k != "train"}
    from cfb_lib import evaluation

    for name, ctx in contexts.items():
        plan = evaluation.evaluate(planner.shortest_path(ctx, ctx.task), ctx, ctx.task, episodes=6)
        line = evaluation.evaluate(planner.straight_line(ctx.task), ctx, ctx.task, episodes=6)
        assert plan.mean() > 300, name
        assert line.mean() <= 0.5 * plan.mean(), name


def test_vector_env_equals_dm_control_environment_step():
    actions = np.random.default_rng(1).uniform(-1, 1, size=(1000, 3, 2))
    venv = envs.VectorEnv("top_left", "reach_top_left", n=3, seed=5)
    obs = [venv.reset()]
    rews, lasts = [], []
    for a in actions:
        o, r, last = venv.step(a)
        obs.append(o), rews.append(r), lasts.append(last)
    assert lasts[-1] and not any(lasts[:-1])
    for i in range(3):
        env = envs.make("top_left", "reach_top_left", seed=5 + i)
        ref = [env.reset().observation["observations"]]
        ref_r = []
        for a in actions[:, i]:
            ts = env.step(a)
            ref.append(ts.observation["observations"]), ref_r.append(ts.reward)
        assert ts.last()
        np.testing.assert_array_equal(np.array(obs)[:, i], np.array(ref))
        np.testing.assert_allclose(np.array(rews)[:, i], ref_r, rtol=1e-4, atol=1e-12)


def test_free_starts_cover_the_reachable_free_space_and_spawn_starts_are_unchanged():
    ctx = envs.get_context("top_middle")
    reach = envs.reachable_mask(ctx, envs.FREE_START_CELL)
    task = envs.MazeReach(ctx, "reach_top_right", random=3, starts="free")
    xy = np.stack([task.sample_spawn() for _ in range(400)])
    assert ctx.free_mask(xy).all()
    iy, ix = envs.cells_of(xy, envs.FREE_START_CELL)
    assert reach[iy, ix].all()
    rooms = np.bincount((xy[:, 1] < 0) * 2 + (xy[:, 0] >= 0), minlength=4) / len(xy)
    assert (rooms > 0.15).all()  # every room gets starts, not only the spawn's
    # the default stays the spawn square, drawn exactly as before (evaluation spawns do not move)
    a, b = envs.MazeReach(ctx, "reach_top_right", random=3), envs.MazeReach(ctx, "reach_top_right", random=3)
    p = np.stack([a.sample_spawn() for _ in range(20)])
    assert ((p >= envs.SPAWN_LOW) & (p <= envs.SPAWN_HIGH)).all()
    rs = np.random.RandomState(3)
    np.testing.assert_array_equal(p[0], rs.uniform(envs.SPAWN_LOW, envs.SPAWN_HIGH))
    np.testing.assert_array_equal(b.sample_spawn(), p[0])
    env = envs.make(ctx, "reach_top_right", seed=5, starts="free")
    obs = env.reset().observation["observations"]
    assert ctx.free_mask(obs[None, :2]).all() and np.all(obs[2:] == 0)
    with pytest.raises(ValueError, match="episode starts"):
        envs.make(ctx, "reach_top_right", starts="anywhere")


def test_action_repeat_holds_the_action_and_sums_the_rewards():
    k = 4
    held = envs.VectorEnv("train", "reach_top_left", n=2, seed=5, action_repeat=k)
    single = envs.VectorEnv("train", "reach_top_left", n=2, seed=5)
    o_held, o_single = held.reset(), single.reset()
    np.testing.assert_array_equal(o_held, o_single)
    rng = np.random.default_rng(0)
    for _ in range(3):
        a = rng.uniform(-1, 1, (2, 2))
        o_held, r_held, _ = held.step(a)
        total = np.zeros(2)
        for _ in range(k):
            o_single, r, _ = single.step(a)
            total += r
        np.testing.assert_array_equal(o_held, o_single)
        np.testing.assert_allclose(r_held, total)
    assert envs.decisions_per_episode(k) == 250
    steps, last = 3, False
    while not last:
        _, _, last = held.step(np.zeros((2, 2)))
        steps += 1
    assert steps == 250  # an episode is still 20 s


@pytest.mark.parametrize("k", [0, 3, 2.0, True])
def test_action_repeat_must_divide_the_episode(k):
    with pytest.raises(ValueError, match="action_repeat"):
        envs.VectorEnv("train", n=1, action_repeat=k)
