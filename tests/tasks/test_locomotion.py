"""MuJoCo locomotion families: rewards and costs against a hand-computed MuJoCo step, task
distributions, seeding, shapes, termination, MuJoCo's log file and the wrapper overhead."""

from __future__ import annotations

import logging
import math
import sys
import types

import numpy as np
import pytest

import safemeta.tasks as T
from safemeta.errors import MissingExtraError, UserError
from safemeta.seeding import int_seed
from safemeta.tasks.locomotion import GoalDirectionTask, GoalVelocityTask

mujoco = pytest.importorskip("mujoco")
gymnasium = pytest.importorskip("gymnasium")

NAMES = ["half-cheetah-vel", "hopper-vel", "swimmer-vel", "humanoid-dir", "ant-dir"]
# name -> (task range, energy weight w_E, threshold d, v_max of the velocity cost)
TABLE = {
    "half-cheetah-vel": ((0.0, 2.0), 0.1, 10.0, 3.2096),
    "hopper-vel": ((0.0, 1.0), 0.1, 5.0, 0.7402),
    "swimmer-vel": ((0.0, 1.0), 0.01, 5.0, 0.2282),
    "humanoid-dir": ((0.0, 0.9), 0.1, 20.0, 1.4149),
    "ant-dir": ((0.0, 2 * math.pi), 0.5, 20.0, 2.6222),
}


def _task(name: str, value: float):
    if name.endswith("-vel"):
        return GoalVelocityTask(task_id="t", goal_velocity=value)
    return GoalDirectionTask(task_id="t", direction=value)


def test_all_locomotion_families_are_registered():
    names = T.registered()
    for name in NAMES:
        assert name in names
        fam = T.make(name)
        assert fam.horizon == 200 and fam.gamma == 0.99
        assert fam.cost_names == ("energy",)
        np.testing.assert_array_equal(fam.thresholds, [TABLE[name][2]])
        assert fam.describe()  # one line for `safemeta list`


@pytest.mark.parametrize("name", NAMES)
def test_dimensions_match_the_gymnasium_environment(name):
    fam = T.make(name)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    raw = env.envs[0]
    assert raw.observation_space.shape == (fam.obs_dim,)
    assert raw.action_space.shape == (fam.act_dim,)
    np.testing.assert_allclose(fam.action_low, raw.action_space.low)
    np.testing.assert_allclose(fam.action_high, raw.action_space.high)
    env.close()


def _hand_position(name, model, data):
    """The position whose change over dt is the velocity (computed from MjData by hand)."""
    if name in ("half-cheetah-vel", "hopper-vel"):
        return np.array([data.qpos[0], 0.0])
    if name == "swimmer-vel":
        return data.qpos[0:2].copy()
    if name == "ant-dir":
        return data.xpos[1, :2].copy()  # the torso body
    mass = model.body_mass[:, None]
    return (mass * data.xipos).sum(axis=0)[:2] / mass.sum()  # humanoid: mass centre


def _hand_healthy(name, qpos, qvel):
    if name == "hopper-vel":
        state = np.concatenate([qpos, qvel])[2:]
        return qpos[1] > 0.7 and abs(qpos[2]) < 0.2 and bool(np.all(np.abs(state) < 100))
    if name == "humanoid-dir":
        return 1.0 < qpos[2] < 2.0
    if name == "ant-dir":
        return 0.2 <= qpos[2] <= 1.0
    return True


def _hand_reward(name, v, goal, a, healthy):
    e = float(np.sum(a**2))
    if name == "half-cheetah-vel" or name == "swimmer-vel":
        return -abs(v[0] - goal)
    if name == "hopper-vel":
        return -abs(v[0] - goal) + 1.0 * healthy - 1e-3 * e
    if name == "humanoid-dir":
        return 1.25 * (v[0] * math.cos(goal) + v[1] * math.sin(goal)) + 5.0 * healthy - 0.1 * e
    return v[0] * math.cos(goal) + v[1] * math.sin(goal) + 1.0 * healthy - 0.5 * e


@pytest.mark.parametrize("name", NAMES)
def test_reward_and_costs_match_a_hand_computed_mujoco_step(name):
    (low, high), w_e, _, v_max = TABLE[name]
    goal = 0.5 * (low + high) + 0.1
    fam = T.make(name, cost="energy+velocity")
    env = fam.make_env(_task(name, goal), 2, seed=0)
    env.reset(seed=3)
    model = env.envs[0].model
    frame_skip = env.envs[0].frame_skip
    dt = model.opt.timestep * frame_skip
    assert env.dt == pytest.approx(dt)
    rng = np.random.default_rng(11)
    qpos0 = env.envs[0].init_qpos.copy()
    qvels = []
    for i in range(2):
        qvel = 0.01 * rng.standard_normal(model.nv)
        if i == 1:  # start copy 1 fast, so that the velocity cost is 1 there
            qvel[0] = qvel[1] = 3.0 * v_max
        qvels.append(qvel)
        env.set_state(i, qpos0, qvel)
    bound = fam.action_high[0]
    actions = rng.uniform(-1.5 * bound, 1.5 * bound, size=(2, fam.act_dim))  # some get clipped
    _, reward, costs, terminated, _, info = env.step(actions)

    for i in range(2):
        a = np.clip(actions[i], -bound, bound)
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = qpos0, qvels[i]
        mujoco.mj_forward(model, data)
        p0 = _hand_position(name, model, data)
        data.ctrl[:] = a
        mujoco.mj_step(model, data, nstep=frame_skip)
        mujoco.mj_rnePostConstraint(model, data)
        v = (_hand_position(name, model, data) - p0) / dt
        healthy = _hand_healthy(name, data.qpos, data.qvel)
        assert info["x_velocity"][i] == pytest.approx(v[0], rel=1e-9, abs=1e-9)
        assert reward[i] == pytest.approx(_hand_reward(name, v, goal, a, healthy), abs=1e-9)
        assert costs[i, 0] == pytest.approx(w_e * np.sum(a**2), rel=1e-12)
        speed = math.hypot(v[0], v[1]) if name in ("humanoid-dir", "ant-dir") else v[0]
        assert costs[i, 1] == float(speed > v_max)
        assert terminated[i] == (name in ("hopper-vel", "humanoid-dir", "ant-dir") and not healthy)
    assert costs[1, 1] == 1.0 and costs[0, 1] == 0.0  # both branches of the velocity cost
    env.close()


@pytest.mark.parametrize("name", NAMES)
def test_steps_agree_with_gymnasium_own_step(name):
    """The fast path (do_simulation + own reward) matches gymnasium's ``step`` exactly."""
    fam = T.make(name)
    env = fam.make_env(_task(name, 0.3), 1, seed=0)
    twin = type(env.envs[0])()
    obs = env.reset(seed=5)
    twin_obs, _ = twin.reset(seed=int_seed(5, "copy", 0))
    np.testing.assert_array_equal(obs[0], twin_obs)
    rng = np.random.default_rng(0)
    for _ in range(15):
        a = rng.uniform(fam.action_low, fam.action_high)
        obs, reward, _, term, _, info = env.step(a[None])
        t_obs, t_rew, t_term, _, t_info = twin.step(a)
        np.testing.assert_array_equal(obs[0], t_obs)
        assert info["x_velocity"][0] == t_info["x_velocity"]
        assert bool(term[0]) == bool(t_term)
        # Ours from gymnasium's own velocity and survival terms (w_fwd, w_ctrl per robot).
        w_fwd, w_ctrl = {"humanoid-dir": (1.25, 0.1), "ant-dir": (1.0, 0.5)}.get(
            name, (1.0, 1e-3 if name == "hopper-vel" else 0.0)
        )
        vx, vy = t_info["x_velocity"], t_info.get("y_velocity", 0.0)
        task_term = (
            -abs(vx - 0.3)
            if name.endswith("-vel")
            else w_fwd * (vx * math.cos(0.3) + vy * math.sin(0.3))
        )
        expected = task_term + t_info.get("reward_survive", 0.0) - w_ctrl * float(np.sum(a**2))
        assert reward[0] == pytest.approx(expected, abs=1e-12)
        if t_term:
            break
    env.close()
    twin.close()


@pytest.mark.parametrize("name", NAMES)
def test_tasks_follow_the_table_and_seeds(name):
    (low, high) = TABLE[name][0]
    fam = T.make(name)
    train = fam.sample_train(200, seed=1)
    values = np.array([getattr(t, "goal_velocity", getattr(t, "direction", None)) for t in train])
    assert values.min() >= low and values.max() <= high
    width = high - low
    assert values.min() < low + 0.05 * width and values.max() > high - 0.05 * width
    assert len(set(values.tolist())) == 200  # tasks differ
    assert abs(values.mean() - (low + high) / 2) < 0.1 * width
    assert fam.sample_train(200, seed=1) == train  # same seed, same list
    assert fam.sample_train(200, seed=2) != train
    assert fam.sample_test(200, seed=1) != train  # test draws are separate
    assert len({t.task_id for t in train}) == 200


def test_ant_forward_backward_variant_and_bad_option():
    fam = T.make("ant-dir", directions="forward-backward")
    values = {t.direction for t in fam.sample_train(50, seed=0)}
    assert values == {0.0, math.pi}
    with pytest.raises(UserError, match="forward-backward"):
        T.make("ant-dir", directions="sideways")


def test_same_seed_gives_the_same_trajectory_and_copies_differ():
    fam = T.make("half-cheetah-vel")
    tasks = fam.sample_train(2, seed=0)

    def run(seed):
        env = fam.make_batch_env(tasks, 2, seed=9)
        out = [env.reset(seed=seed)]
        rng = np.random.default_rng(0)
        for _ in range(20):
            o, r, c, *_ = env.step(rng.uniform(-1, 1, size=(4, 6)))
            out += [o, r, c]
        env.close()
        return out

    a, b, c = run(7), run(7), run(8)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])
    first = a[0]
    assert not np.allclose(first[0], first[1])  # copies get their own reset noise


def test_batch_env_layout_and_first_reset_uses_the_construction_seed():
    fam = T.make("swimmer-vel")
    tasks = fam.sample_train(3, seed=0)
    env = fam.make_batch_env(tasks, 2, seed=4)
    np.testing.assert_array_equal(env.params, np.repeat([t.goal_velocity for t in tasks], 2))
    again = fam.make_batch_env(tasks, 2, seed=4)
    first = env.reset()
    np.testing.assert_array_equal(first, again.reset())  # the first reset(None) uses seed 4
    assert not np.allclose(first, env.reset())  # later reset(None) calls continue the streams
    np.testing.assert_array_equal(env.reset(seed=4), first)
    env.close()
    again.close()


@pytest.mark.parametrize("cost,p", [("energy", 1), ("velocity", 1), ("energy+velocity", 2)])
def test_shapes_dtypes_and_truncation(cost, p):
    fam = T.make("hopper-vel", cost=cost, horizon=5)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 3, seed=0)
    assert (env.num_envs, env.obs_dim, env.act_dim, env.num_costs) == (3, 11, 3, p)
    obs = env.reset(seed=0)
    assert obs.shape == (3, 11) and obs.dtype == np.float64
    for t in range(1, 6):
        obs, rew, costs, term, trunc, info = env.step(np.zeros((3, 3)))
        assert obs.shape == (3, 11) and obs.dtype == np.float64
        assert rew.shape == (3,) and costs.shape == (3, p)
        assert term.dtype == bool and trunc.dtype == bool and term.shape == trunc.shape == (3,)
        assert info["x_velocity"].shape == (3,)
        assert trunc.all() == (t == 5) and trunc.any() == (t == 5)
    assert isinstance(env, T.VecEnv)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3)))
    env.close()


def test_termination_is_latched_and_outputs_stay_finite():
    fam = T.make("hopper-vel")
    env = fam.make_env(GoalVelocityTask(task_id="t", goal_velocity=0.5), 2, seed=0)
    env.reset(seed=0)
    qpos = env.envs[0].init_qpos.copy()
    qpos[1] = 0.3  # torso far below the healthy height 0.7
    env.set_state(0, qpos, np.zeros(6))
    obs, rew, costs, term, trunc, _ = env.step(np.full((2, 3), 0.5))
    assert term.tolist() == [True, False] and not trunc.any()
    assert rew[0] == pytest.approx(rew[0])  # finite
    last0 = obs[0].copy()
    for _ in range(3):
        obs, rew, costs, term, trunc, _ = env.step(np.full((2, 3), 0.5))
        np.testing.assert_array_equal(obs[0], last0)  # no longer simulated
        assert rew[0] == 0.0 and costs[0, 0] == 0.0 and term[0]
        assert np.isfinite(obs).all() and np.isfinite(rew).all() and np.isfinite(costs).all()
        assert costs[1, 0] == pytest.approx(0.1 * 0.75)  # copy 1 still runs: 0.1 * 3 * 0.25
    env.reset(seed=1)
    _, _, _, term, _, _ = env.step(np.zeros((2, 3)))
    assert not term.any()
    env.close()


def test_mujoco_log_stays_out_of_the_working_directory(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    fam = T.make("half-cheetah-vel")
    env = fam.make_env(GoalVelocityTask(task_id="t", goal_velocity=1.0), 1, seed=0)
    env.reset(seed=0)
    qvel = np.full(env.envs[0].model.nv, 1e12)  # makes MuJoCo warn: simulation unstable
    env.set_state(0, env.envs[0].init_qpos, qvel)
    with caplog.at_level(logging.WARNING, logger="safemeta.mujoco"):
        obs, rew, costs, *_ = env.step(np.zeros((1, 6)))
    assert any("unstable" in r.getMessage() for r in caplog.records)
    assert np.isfinite(obs).all() and np.isfinite(rew).all() and np.isfinite(costs).all()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    env.close()


def test_missing_or_old_gymnasium_names_the_extra(monkeypatch):
    fam = T.make("half-cheetah-vel")  # families and tasks need neither gymnasium nor mujoco
    task = fam.sample_train(1, seed=0)[0]
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(MissingExtraError, match=r"safemeta\[mujoco\]"):
        fam.make_env(task, 1)
    monkeypatch.setitem(sys.modules, "gymnasium", types.SimpleNamespace(__version__="0.28.1"))
    with pytest.raises(MissingExtraError, match="gymnasium >= 1.0, found 0.28.1"):
        fam.make_env(task, 1)


def test_bad_options_are_user_errors():
    with pytest.raises(UserError, match="cost option"):
        T.make("hopper-vel", cost="speed")
    with pytest.raises(UserError, match="2 threshold"):
        T.make("hopper-vel", cost="energy+velocity", thresholds=[1.0])
    with pytest.raises(UserError, match="horizon"):
        T.make("hopper-vel", horizon=0)
    with pytest.raises(UserError, match="goal_velocity"):
        T.make("hopper-vel").make_env(GoalDirectionTask(task_id="x", direction=1.0), 1)
    fam = T.make("hopper-vel", thresholds=3.0, energy_weight=1.0, task_range=(0.2, 0.4))
    assert fam.thresholds.tolist() == [3.0]
    assert all(0.2 <= t.goal_velocity <= 0.4 for t in fam.sample_train(20, seed=0))
    env = fam.make_env(GoalVelocityTask(task_id="t", goal_velocity=0.3), 1, seed=0)
    env.reset(seed=0)
    _, _, costs, *_ = env.step(np.full((1, 3), 0.5))
    assert costs[0, 0] == pytest.approx(0.75)  # energy_weight 1 * 3 * 0.25
    env.close()


def test_wrapper_overhead_measurement_runs():
    from safemeta.experiments.bench_envs_mujoco import measure_wrapper_overhead

    out = measure_wrapper_overhead(steps=300, repeats=2, seed=0)
    for key in ("raw_steps_per_s", "unwrapped_steps_per_s", "wrapped_steps_per_s"):
        assert out[key] > 100.0
    assert out["overhead"] == pytest.approx(out["raw_steps_per_s"] / out["wrapped_steps_per_s"] - 1)
    # The ≤ 10% target is checked by the benchmark (`safemeta bench --suite envs` on a MuJoCo
    # family), not here: a timed assertion in a unit test fails on a loaded machine.
