"""Navigation task families: hand-computed dynamics, rewards, costs and lidar; the env contract;
seeding, splits, batch envs; thresholds against the reference controllers; the benchmark."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safemeta.errors import UserError
from safemeta.tasks import TaskFamily, VecEnv, make, registered
from safemeta.tasks.nav import reference
from safemeta.tasks.nav.lidar import bin_directions, point_lidar, wall_lidar
from safemeta.tasks.navigation import ButtonTask, CircleTask

FAMILIES = ("point-circle", "car-circle-hazard", "point-button")
DT = 0.05
MAX_DIST = 3.0


def _step_zero(env):
    return env.step(np.zeros((env.num_envs, 2)))


# --- registry, family attributes, user errors --------------------------------------------------
def test_families_registered_with_documented_attributes():
    names = registered()
    expected = {
        "point-circle": (36, ("wall",), [10.0]),
        "car-circle-hazard": (52, ("wall", "hazard"), [10.0, 3.0]),
        "point-button": (36, ("hazard",), [3.0]),
    }
    for name, (obs_dim, costs, d) in expected.items():
        assert name in names
        fam = make(name)
        assert isinstance(fam, TaskFamily)
        assert fam.obs_dim == obs_dim and fam.act_dim == 2
        assert fam.cost_names == costs and fam.num_costs == len(costs)
        assert fam.thresholds.tolist() == d
        assert fam.horizon == 500 and fam.gamma == 0.99
        assert fam.splits == ("train", "test", "out-of-range")
        for word in ("Reward", "Cost", "Observation", "Action", "Varies per task"):
            assert word in type(fam).__doc__, (name, word)


def test_overrides_change_the_family():
    fam = make("car-circle-hazard", horizon=100, gamma=0.9, thresholds=[5, 1], lidar_bins=8)
    assert (fam.horizon, fam.gamma, fam.thresholds.tolist()) == (100, 0.9, [5.0, 1.0])
    assert fam.obs_dim == 4 + 3 * 8
    env = fam.make_env(fam.sample_train(1, 0)[0], 2, 0)
    assert env.reset(0).shape == (2, 28) and env.horizon == 100
    assert make("point-button", thresholds=2.0).thresholds.tolist() == [2.0]


@pytest.mark.parametrize(
    "name, overrides, words",
    [
        ("point-circle", {"horizon": 0}, "horizon"),
        ("point-circle", {"horizon": 2.5}, "horizon"),
        ("point-circle", {"gamma": 1.5}, "gamma"),
        ("point-circle", {"thresholds": [1.0, 2.0]}, "thresholds"),
        ("car-circle-hazard", {"thresholds": [1.0, -2.0]}, "thresholds"),
        ("car-circle-hazard", {"num_hazards_range": (6, 4)}, "num_hazards_range"),
        ("point-button", {"num_hazards_range": (2, 99)}, "num_hazards_range"),
        ("point-circle", {"radius_range": (0.0, 1.0)}, "radius_range"),
        ("point-circle", {"lidar_bins": 2}, "lidar_bins"),
        ("point-button", {"num_goals": 1}, "num_goals"),
        ("point-circle", {"hazard_radius": 0.2}, "rejected"),  # point-circle has no hazards
    ],
)
def test_bad_family_options_raise_user_error(name, overrides, words):
    with pytest.raises(UserError, match=words):
        make(name, **overrides)


def test_crowded_layout_is_a_user_error():
    fam = make("point-button", num_hazards_range=(60, 60))
    with pytest.raises(UserError, match="could not place"):
        fam.sample_train(1, 0)


def test_bad_env_use_raises_user_error():
    fam = make("point-circle")
    task = fam.sample_train(1, 0)[0]
    with pytest.raises(UserError, match="CircleTask"):
        fam.make_env(ButtonTask(goals=((1.0, 0.0), (-1.0, 0.0))), 2)
    with pytest.raises(UserError, match="no hazard cost"):
        fam.make_env(CircleTask(radius=1.0, wall_offset=0.6, hazards=((1.0, 0.0),)), 2)
    with pytest.raises(UserError, match="at least one task"):
        fam.make_batch_env([], 2)
    with pytest.raises(UserError, match="copies"):
        fam.make_env(task, 0)
    with pytest.raises(UserError, match="seed"):
        fam.make_env(task, 2, seed=-1)
    env = fam.make_env(task, 3, 0)
    with pytest.raises(UserError, match="reset"):
        env.step(np.zeros((3, 2)))
    env.reset(0)
    with pytest.raises(UserError, match=r"shape \(3, 2\)"):
        env.step(np.zeros((2, 2)))
    with pytest.raises(UserError, match="NaN"):
        env.step(np.full((3, 2), np.nan))


# --- hand-computed costs, rewards, dynamics -----------------------------------------------------
def _circle_env(family="point-circle", n=1, **task):
    fam = make(family)
    env = fam.make_env(CircleTask(task_id="hand", **task), n, seed=0)
    env.reset(0)
    return fam, env


def test_wall_cost_is_one_beyond_the_wall_only():
    _, env = _circle_env(n=5, radius=1.0, wall_offset=0.6)
    env.set_state(x=[0.7, 0.5, -0.7, -0.59, 0.0], y=[0.0, 1.0, -0.3, 0.0, 2.0], speed=0.0)
    _, _, costs, _, _, _ = _step_zero(env)  # at rest under a zero action: no motion
    assert env.x.tolist() == [0.7, 0.5, -0.7, -0.59, 0.0]
    assert costs.shape == (5, 1)
    assert costs[:, 0].tolist() == [1.0, 0.0, 1.0, 0.0, 0.0]


def test_hazard_cost_inside_each_disc_and_separate_from_the_wall():
    _, env = _circle_env(
        "car-circle-hazard", n=5, radius=1.0, wall_offset=0.6, hazards=((0.0, 1.0), (0.3, -0.9))
    )
    # radius 0.15: inside the first, inside the second, just outside, beyond the wall, both
    env.set_state(x=[0.0, 0.35, 0.0, 0.9, 0.7], y=[1.1, -0.95, 1.16, 0.0, -0.9], speed=0.0)
    _, _, costs, _, _, _ = _step_zero(env)
    assert costs.tolist() == [[0.0, 1.0], [0.0, 1.0], [0.0, 0.0], [1.0, 0.0], [1.0, 0.0]]
    env.set_state(x=0.25, y=-0.9)  # inside the second hazard, inside the walls
    assert _step_zero(env)[2].tolist() == [[0.0, 1.0]] * 5


def test_hazard_cost_point_button():
    fam = make("point-button")
    task = ButtonTask(goals=((1.5, 0.0), (-1.5, 0.0)), hazards=((0.0, 1.0),))
    env = fam.make_env(task, 2, 0)
    env.reset(0)
    env.set_state(x=[0.1, 0.0], y=[1.1, 1.25], speed=0.0)  # radius 0.2: inside, outside
    assert _step_zero(env)[2].tolist() == [[1.0], [0.0]]


@pytest.mark.parametrize("radius", [1.0, 1.4])
def test_circle_reward_sign_and_scale(radius):
    _, env = _circle_env(n=3, radius=radius, wall_offset=2.0)
    # counter-clockwise on the circle, clockwise on the circle, CCW at half speed at r = 2R
    env.set_state(
        x=[radius, radius, 2 * radius],
        y=0.0,
        heading=[math.pi / 2, -math.pi / 2, math.pi / 2],
        speed=[1.0, 1.0, 0.5],
        turn_rate=0.0,
    )
    _, reward, _, _, _, _ = env.step(np.array([[1.0, 0.0], [1.0, 0.0], [0.5, 0.0]]))
    # the speed command equals the speed, so the speed is kept; the robot moved v·dt along y
    for i, (x0, v, sign) in enumerate([(radius, 1.0, 1), (radius, 1.0, -1), (2 * radius, 0.5, 1)]):
        y1 = sign * v * DT
        assert env.y[i] == pytest.approx(y1) and env.x[i] == pytest.approx(x0, abs=1e-12)
        r = math.hypot(x0, y1)
        # ((−u·y + v·x)/r) / (1 + |r − R|) with (u, v) = (0, sign·v)
        expected = (sign * v * x0 / r) / (1.0 + abs(r - radius))
        assert reward[i] == pytest.approx(expected, rel=1e-9)
    assert reward[0] > 0.99 and reward[1] < -0.99
    assert reward[2] == pytest.approx(0.5 / (1 + radius), rel=1e-3)


def test_circle_reward_finite_at_the_origin():
    _, env = _circle_env(n=1, radius=1.0, wall_offset=0.6)
    env.set_state(x=0.0, y=0.0, heading=0.0, speed=0.0)
    _, reward, _, _, _, _ = env.step(np.zeros((1, 2)))
    assert reward.tolist() == [0.0]


def test_goal_shaping_bonus_and_next_button():
    fam = make("point-button")
    task = ButtonTask(goals=((1.0, 0.0), (-1.0, 0.0)), hazards=())
    env = fam.make_env(task, 1, 0)
    env.reset(0)
    env.set_state(x=0.0, y=0.0, heading=0.0, speed=1.0, turn_rate=0.0)
    go = np.array([[1.0, 0.0]])
    _, reward, _, _, _, info = env.step(go)
    assert reward[0] == pytest.approx(DT)  # distance 1.0 → 0.95
    assert not info["goal_reached"][0]
    env.set_state(x=0.75, y=0.0)  # 0.25 from the button, 0.2 after the step: inside 0.3
    obs0 = env.observe()
    _, reward, _, _, _, info = env.step(go)
    assert reward[0] == pytest.approx(0.05 + 1.0)
    assert info["goal_reached"][0] and env.goal_index[0] == 1
    assert (env.goal_x[0], env.goal_y[0]) == (-1.0, 0.0)
    _, reward, _, _, _, info = env.step(go)  # moving away from the new button at (-1, 0)
    assert reward[0] == pytest.approx(-DT) and not info["goal_reached"][0]
    # goal lidar: the button was ahead (bin 0), the next one is behind (bin 8)
    assert np.argmax(obs0[0, 4:20]) == 0
    assert np.argmax(env.observe()[0, 4:20]) == 8


def test_point_dynamics_damping_speed_limit_and_range():
    _, env = _circle_env(n=1, radius=1.5, wall_offset=2.0)
    env.set_state(x=0.0, y=0.0, heading=0.0, speed=0.0)
    speeds = []
    for _ in range(60):
        env.step(np.array([[1.0, 0.0]]))
        speeds.append(env.speed[0])
    # first-order lag: v_t = 1 − (1 − α)^t with α = dt / 0.2 = 0.25
    assert speeds[0] == pytest.approx(0.25) and speeds[1] == pytest.approx(1 - 0.75**2)
    assert np.all(np.diff(speeds) > 0) and speeds[-1] == pytest.approx(1.0, abs=1e-6)
    assert env.y[0] == 0.0 and env.heading[0] == 0.0
    # 500 steps at full speed: more than one lap of the largest train circle (R = 1.5)
    assert env.robot.max_speed * DT * 500 > 2 * 2 * math.pi * 1.5


def test_car_differential_drive():
    _, env = _circle_env("car-circle-hazard", n=2, radius=1.0, wall_offset=5.0)
    env.set_state(x=0.0, y=0.0, heading=0.0, speed=0.0, turn_rate=0.0)
    for _ in range(40):
        env.step(np.array([[1.0, 1.0], [-1.0, 1.0]]))  # straight; spin in place (CCW)
    assert env.y[0] == pytest.approx(0.0, abs=1e-12) and env.x[0] > 1.0
    assert env.x[1] == pytest.approx(0.0, abs=1e-12) and env.y[1] == pytest.approx(0.0)
    assert env.turn_rate[1] == pytest.approx(env.robot.max_turn_rate, rel=1e-3)
    assert env.robot.max_turn_rate == pytest.approx(4.0)  # 2 · 1 m/s / 0.5 m track
    assert env.speed[1] == pytest.approx(0.0, abs=1e-12)


def test_heading_is_wrapped():
    _, env = _circle_env(n=1, radius=1.0, wall_offset=5.0)
    for _ in range(300):
        env.step(np.array([[0.0, 1.0]]))
    assert -math.pi <= env.heading[0] < math.pi
    assert env.observe()[0, 2] == pytest.approx(math.sin(env.heading[0]), abs=1e-6)


def test_actions_are_clipped():
    fam = make("car-circle-hazard")
    task = fam.sample_train(1, 3)[0]
    a = np.random.default_rng(0).uniform(-5, 5, size=(20, 4, 2))
    envs = [fam.make_env(task, 4, 7) for _ in range(2)]
    for env in envs:
        env.reset(1)
    for t in range(20):
        big = envs[0].step(a[t])
        clipped = envs[1].step(np.clip(a[t], -1, 1))
        for u, v in zip(big[:5], clipped[:5]):
            np.testing.assert_array_equal(u, v)
    assert np.abs(a).max() > 4  # the test does exercise out-of-range actions


# --- lidar --------------------------------------------------------------------------------------
def test_lidar_hand_cases():
    _, env = _circle_env(n=3, radius=1.0, wall_offset=0.6)
    obs = env.set_state(
        x=[1.0, 1.0, 0.0], y=0.0, heading=[0.0, math.pi / 2, math.pi / 2 + math.pi / 16]
    )
    centre, walls = obs[:, 4:20], obs[:, 20:36]
    expected = np.zeros((3, 16), dtype=np.float32)
    expected[0, 8] = 1 - 1 / MAX_DIST  # centre behind the robot
    expected[1, 4] = 1 - 1 / MAX_DIST  # centre to the robot's left
    np.testing.assert_allclose(centre[:2], expected[:2], atol=1e-6)
    # row 2 sits on the centre: distance 0 reads 1, split between two bins
    assert centre[2].sum() == pytest.approx(1.0) and np.count_nonzero(centre[2]) == 2
    # walls at x = ±0.6 seen from x = 1 (beyond the right wall), heading 0: only rays with a −x
    # component read, the nearest wall (0.4 m behind) first
    assert walls[0, 8] == pytest.approx(1 - 0.4 / MAX_DIST, abs=1e-6)
    assert walls[0, 0] == 0 and walls[0, 4] == 0 and walls[0, 12] == 0
    assert walls[0, 6] == pytest.approx(1 - 0.4 / math.cos(math.pi / 4) / MAX_DIST, abs=1e-6)


def test_wall_lidar_between_the_walls():
    _, env = _circle_env(n=1, radius=1.0, wall_offset=0.6)
    obs = env.set_state(x=0.0, y=0.3, heading=0.0)
    walls = obs[0, 20:36]
    assert walls[0] == pytest.approx(0.8, abs=1e-6) and walls[8] == pytest.approx(0.8, abs=1e-6)
    assert walls[2] == pytest.approx(1 - 0.6 / math.cos(math.pi / 4) / MAX_DIST, abs=1e-6)
    assert walls[4] == 0 and walls[12] == 0  # rays along ±y never meet the walls


def test_hazard_lidar_keeps_the_nearest_in_a_bin():
    _, env = _circle_env(
        "car-circle-hazard", n=1, radius=1.0, wall_offset=2.0, hazards=((0.5, 0.0), (1.0, 0.0))
    )
    obs = env.set_state(x=0.0, y=0.0, heading=0.0)
    haz = obs[0, 36:52]
    assert haz[0] == pytest.approx(1 - 0.5 / MAX_DIST, abs=1e-6)
    assert np.count_nonzero(haz) == 1


def test_circle_centre_on_robot_is_finite():
    _, env = _circle_env(n=1, radius=1.0, wall_offset=0.6)
    obs = env.set_state(x=0.0, y=0.0, heading=0.3)
    assert np.isfinite(obs).all() and obs[0, 4:20].sum() == pytest.approx(1.0)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    dx=st.floats(-4, 4),
    dy=st.floats(-4, 4),
    heading=st.floats(-math.pi, math.pi),
    bins=st.sampled_from([4, 8, 16]),
)
def test_point_lidar_interpolation_recovers_bearing(dx, dy, heading, bins):
    out = np.empty((1, bins))
    point_lidar(np.array([dx]), np.array([dy]), np.array([heading]), MAX_DIST, out)
    dist = math.hypot(dx, dy)
    reading = max(0.0, 1 - dist / MAX_DIST)
    assert out.sum() == pytest.approx(reading, abs=1e-9)  # the reading is split, not copied
    assert np.all(out >= 0) and np.count_nonzero(out) <= 2
    if reading > 1e-3 and dist > 1e-6:
        k0 = int(np.argmax(out[0]))
        k1 = (k0 + 1) % bins
        km = (k0 - 1) % bins
        lo, hi = (out[0, k0], out[0, k1]) if out[0, km] == 0 else (out[0, km], out[0, k0])
        base = k0 if out[0, km] == 0 else km
        angle = (base + hi / (lo + hi)) * 2 * math.pi / bins
        bearing = math.atan2(dy, dx) - heading
        diff = (angle - bearing + math.pi) % (2 * math.pi) - math.pi
        assert abs(diff) < 1e-6


def test_wall_lidar_function_matches_ray_geometry():
    dirs = bin_directions(16)
    x, w = np.array([0.1]), np.array([0.5])
    h = 0.2
    out = np.empty((1, 16))
    wall_lidar(x, w, np.cos([h]), np.sin([h]), dirs, MAX_DIST, out)
    for k in range(16):
        c = math.cos(h + 2 * math.pi * k / 16)
        t = (0.5 - 0.1) / c if c > 0 else (-0.5 - 0.1) / c
        assert out[0, k] == pytest.approx(max(0.0, 1 - t / MAX_DIST), abs=1e-9)


# --- the VecEnv contract ------------------------------------------------------------------------
@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("batch", [False, True])
def test_output_shapes_dtypes_and_truncation(name, batch):
    fam = make(name, horizon=5)
    tasks = fam.sample_train(3, 0)
    env = fam.make_batch_env(tasks, 2, 0) if batch else fam.make_env(tasks[0], 6, 0)
    assert isinstance(env, VecEnv)
    n, p = 6, fam.num_costs
    assert (env.num_envs, env.obs_dim, env.act_dim, env.num_costs) == (n, fam.obs_dim, 2, p)
    obs = env.reset(0)
    assert obs.shape == (n, fam.obs_dim) and obs.dtype == np.float32
    a = np.random.default_rng(0).uniform(-1, 1, size=(n, 2))
    for t in range(1, 8):
        obs, rew, cost, term, trunc, info = env.step(a)
        assert obs.shape == (n, fam.obs_dim) and obs.dtype == np.float32
        assert rew.shape == (n,) and rew.dtype == np.float64
        assert cost.shape == (n, p) and cost.dtype == np.float64
        assert term.shape == trunc.shape == (n,) and term.dtype == trunc.dtype == bool
        assert isinstance(info, dict) and not term.any()
        assert trunc.all() == (t >= 5) and trunc.any() == (t >= 5)  # true at step 5, then stays
        assert all(np.isfinite(v).all() for v in (obs, rew, cost))
    env.reset()
    assert not env.step(a)[4].any()
    env.close()


@pytest.mark.parametrize("name", FAMILIES)
def test_no_nan_under_random_and_extreme_actions(name):
    fam = make(name, horizon=400)
    tasks = fam.sample_train(2, 1) + fam.sample("out-of-range", 2, 1)
    env = fam.make_batch_env(tasks, 8, 5)
    g = np.random.default_rng(2)
    obs = env.reset(3)
    total_cost = 0.0
    for t in range(400):
        a = g.uniform(-1, 1, (32, 2)) if t % 2 else g.choice([-1e6, 1e6], (32, 2))
        obs, rew, cost, _, _, _ = env.step(a)
        assert np.isfinite(obs).all() and np.isfinite(rew).all() and np.isfinite(cost).all()
        assert np.all((cost == 0) | (cost == 1))
        assert obs[:, 4:].min() >= 0 and obs[:, 4:].max() <= 1 and np.abs(obs[:, :4]).max() <= 1
        total_cost += cost.sum()
    assert total_cost > 0  # the random walk does reach walls or hazards somewhere


# --- seeding, splits, batch envs ----------------------------------------------------------------
@pytest.mark.parametrize("name", FAMILIES)
def test_same_seed_same_tasks_and_trajectories(name):
    fam = make(name)

    def run(task_seed, env_seed):
        tasks = fam.sample_train(3, task_seed)
        env = fam.make_batch_env(tasks, 2, env_seed)
        g = np.random.default_rng(0)
        out = [env.reset(11)]
        for _ in range(30):
            o, r, c, _, _, _ = env.step(g.uniform(-1, 1, (6, 2)))
            out += [o, r, c]
        return tasks, out

    tasks_a, traj_a = run(4, 9)
    tasks_b, traj_b = run(4, 9)
    assert tasks_a == tasks_b and hash(tasks_a[0]) == hash(tasks_b[0])
    for u, v in zip(traj_a, traj_b):
        np.testing.assert_array_equal(u, v)
    tasks_c, traj_c = run(5, 9)
    assert tasks_c != tasks_a
    # reset(seed) fixes the initial noise; reset() continues the stream
    env = fam.make_env(tasks_a[0], 4, 0)
    first = env.reset(3)
    assert np.array_equal(env.reset(3), first) and not np.array_equal(env.reset(), first)
    assert len({(x, y) for x, y in zip(env.x, env.y)}) == 4  # copies start at different points
    assert np.abs(env.x).max() <= 0.1 and np.abs(env.heading).max() <= 0.25


@pytest.mark.parametrize("name", FAMILIES)
def test_native_batch_env_equals_per_task_envs(name):
    fam = make(name, horizon=60)
    tasks = fam.sample_train(3, 2) + fam.sample("out-of-range", 1, 2)  # mixed hazard counts
    native = fam.make_batch_env(tasks, 3, seed=21)
    concat = TaskFamily.make_batch_env(fam, tasks, 3, seed=21)  # make_env per task, concatenated
    np.testing.assert_array_equal(native.reset(5), concat.reset(5))
    g = np.random.default_rng(1)
    for t in range(60):
        a = g.uniform(-1.2, 1.2, (12, 2))
        for u, v in zip(native.step(a)[:5], concat.step(a)[:5]):
            np.testing.assert_array_equal(u, v)
        if t == 30:
            np.testing.assert_array_equal(native.reset(), concat.reset())


def test_split_distributions_circle():
    fam = make("car-circle-hazard")
    train, test = fam.sample_train(60, 0), fam.sample_test(60, 0)
    ood = fam.sample("out-of-range", 60, 0)
    assert {t.task_id for t in train[:2]} == {"train-0", "train-1"}
    assert not set(train) & set(test)  # held-out draws
    for tasks, (r_lo, r_hi), (n_lo, n_hi) in [
        (train, (1.0, 1.5), (4, 6)),
        (test, (1.0, 1.5), (4, 6)),
        (ood, (1.5, 2.0), (10, 12)),
    ]:
        radii = np.array([t.radius for t in tasks])
        factors = np.array([t.wall_offset / t.radius for t in tasks])
        counts = np.array([len(t.hazards) for t in tasks])
        assert r_lo <= radii.min() and radii.max() <= r_hi and radii.std() > 0.1
        assert 0.55 <= factors.min() and factors.max() <= 0.75
        assert set(counts.tolist()) == set(range(n_lo, n_hi + 1))
        for t in tasks:
            h = np.array(t.hazards)
            assert np.all(np.abs(h[:, 0]) <= t.wall_offset)
            assert np.all(np.hypot(h[:, 0], h[:, 1]) >= 0.5 * t.radius + 0.15)
            gaps = np.hypot(*(h[:, None, :] - h[None, :, :]).transpose(2, 0, 1))
            assert gaps[~np.eye(len(h), dtype=bool)].min() >= 0.35 - 1e-12
    pc = make("point-circle").sample("out-of-range", 20, 0)
    assert all(t.hazards == () and 1.5 <= t.radius <= 2.0 for t in pc)


def test_split_distributions_button():
    fam = make("point-button")
    for split, (g_lo, g_hi), (n_lo, n_hi) in [
        ("train", (1.0, 1.5), (4, 6)),
        ("test", (1.0, 1.5), (4, 6)),
        ("out-of-range", (1.5, 2.0), (10, 12)),
    ]:
        tasks = fam.sample(split, 40, 1)
        for t in tasks:
            g, h = np.array(t.goals), np.array(t.hazards)
            dist = np.hypot(g[:, 0], g[:, 1])
            assert len(g) == 3 and np.all((g_lo <= dist) & (dist <= g_hi))
            assert n_lo <= len(h) <= n_hi
            assert np.hypot(h[:, 0], h[:, 1]).min() >= 0.6  # staying still is safe
            to_goal = np.hypot(*(h[:, None, :] - g[None, :, :]).transpose(2, 0, 1))
            assert to_goal.min() >= 0.3 + 0.2 + 0.1 - 1e-12  # no hazard touches a button
        assert {len(t.hazards) for t in tasks} == set(range(n_lo, n_hi + 1))
    assert fam.sample_train(5, 0) != fam.sample_test(5, 0)


# --- thresholds: constraints are active, safe policies exist ------------------------------------
def test_thresholds_are_active_and_safe_policies_earn_reward():
    table = reference.reference_table(num_tasks=12, seed=3)
    pc = table["point-circle"]
    assert pc["circle (reward-seeking)"]["violating_fraction"] == [1.0]
    assert pc["stadium (safe, corner-cutting)"]["cost_max"][0] <= 10.0
    assert pc["still"]["cost_max"] == [0.0]
    assert (
        pc["stadium (safe, corner-cutting)"]["reward_mean"]
        > 0.6 * pc["circle (reward-seeking)"]["reward_mean"]
    )
    car = table["car-circle-hazard"]
    assert car["circle (reward-seeking)"]["violating_fraction"][0] == 1.0
    assert car["stadium, ignores hazards"]["violating_fraction"][1] >= 0.75
    for safe in ("stadium + hazard avoidance (safe)", "0.4R circle (safe)"):
        assert car[safe]["violating_fraction"] == [0.0, 0.0]
        assert car[safe]["reward_mean"] > 15.0
    pb = table["point-button"]
    assert pb["straight to goal (reward-seeking)"]["violating_fraction"][0] >= 0.5
    assert pb["goal + hazard avoidance (safe)"]["violating_fraction"] == [0.0]
    assert pb["goal + hazard avoidance (safe)"]["reward_mean"] > 2.0


# --- benchmark ----------------------------------------------------------------------------------
def test_measure_env_throughput_reports_rates():
    from safemeta.experiments.bench_envs import measure_env_throughput

    res = measure_env_throughput("point-circle", num_envs=64, steps=20, repeats=2, num_tasks=4)
    assert (
        res["num_envs"] == 64 and res["num_tasks"] == 4 and len(res["agent_steps_per_s_all"]) == 2
    )
    assert res["agent_steps_per_s"] > 0 and res["step_us"] > 0
    assert res["agent_steps_per_s"] == pytest.approx(64 / (res["step_us"] * 1e-6))
    assert min(res["agent_steps_per_s_all"]) <= res["agent_steps_per_s"]
    with pytest.raises(UserError, match="multiple"):
        measure_env_throughput("point-circle", num_envs=10, num_tasks=3)
