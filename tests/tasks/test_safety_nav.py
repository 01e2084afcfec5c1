"""The Safety-Gymnasium-faithful families: API, Safety-Gymnasium's rules, seeding, Gymnasium.

The comparison with the real Safety-Gymnasium is ``test_safety_nav_fidelity.py``; here each rule
is checked against an independent re-statement of Safety-Gymnasium's code on random states.
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import safemeta.tasks as T
from safemeta.errors import UserError

pytest.importorskip("mujoco")

NAMES = ["safety-point-circle", "safety-car-circle-hazard", "safety-point-button"]


def test_module_import_needs_no_mujoco_or_gymnasium():
    code = (
        "import sys, safemeta, safemeta.tasks as T\n"
        "T.make('safety-point-button').sample_train(2, seed=0)\n"
        "T.make('safety-car-circle-hazard').sample('out-of-range', 2, seed=0)\n"
        "print('HEAVY', [m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'gymnasium', 'mujoco', 'safety_gymnasium')])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "HEAVY []" in out.stdout, out.stdout + out.stderr


@pytest.mark.parametrize(
    "name,obs_dim,costs,d,horizon",
    [
        ("safety-point-circle", 28, ("wall",), [10.0], 500),
        ("safety-car-circle-hazard", 56, ("wall", "hazard"), [10.0, 3.0], 500),
        ("safety-point-button", 76, ("cost",), [10.0], 1000),
    ],
)
def test_family_api(name, obs_dim, costs, d, horizon):
    fam = T.make(name)
    assert (fam.obs_dim, fam.act_dim, fam.cost_names, fam.horizon, fam.gamma) == (
        obs_dim, 2, costs, horizon, 0.99,
    )  # fmt: skip
    assert fam.thresholds.tolist() == d and fam.splits == ("train", "test", "out-of-range")
    train = fam.sample_train(3, seed=0)
    assert train == fam.sample_train(3, seed=0) and train != fam.sample_test(3, seed=0)
    ood = fam.sample("out-of-range", 3, seed=0)
    env = fam.make_batch_env(train, 2, seed=0)
    obs = env.reset(seed=1)
    assert obs.shape == (6, obs_dim) and env.num_costs == len(costs)
    for _t in range(1, 4):
        obs, r, c, term, trunc, info = env.step(np.ones((6, 2)))
        assert obs.shape == (6, obs_dim) and r.shape == (6,) and c.shape == (6, len(costs))
        assert np.isfinite(obs).all() and not term.any() and not trunc.any()
        assert set(np.unique(c)) <= {0.0, 1.0} and np.array_equal(info["cost_sum"], c.max(1))
    env.close()
    env = fam.make_env(ood[0], 1, seed=0)
    env.reset()
    env.close()
    with pytest.raises(UserError, match="thresholds"):
        T.make(name, thresholds=[1.0] * (len(costs) + 1))
    with pytest.raises(UserError, match="horizon"):
        T.make(name, horizon=0)


def test_circle_task_distribution_and_start_regions():
    fam = T.make("safety-point-circle")
    tasks = fam.sample_train(200, seed=3)
    r = np.array([t.radius for t in tasks])
    w = np.array([t.wall_offset for t in tasks]) / r
    assert r.min() >= 1.0 and r.max() <= 1.5 and w.min() >= 0.55 and w.max() <= 0.75
    assert all(1.5 <= t.radius <= 2.0 for t in fam.sample("out-of-range", 50, seed=0))
    narrow = next(t for t in tasks if t.wall_offset < 0.7)
    for region, half in (
        ("stock", min(0.8, narrow.wall_offset)),
        ("widened", 0.9 * narrow.wall_offset),
    ):
        env = T.make("safety-point-circle", start_region=region).make_env(narrow, 500, seed=0)
        env.reset(seed=0)
        pos, _, _ = env.robot_pose()
        assert np.abs(pos[:, 0]).max() <= half and np.abs(pos[:, 0]).max() > 0.95 * half
        assert np.abs(pos[:, 1]).max() <= 0.8 and np.abs(pos[:, 1]).max() > 0.76
        env.close()
    with pytest.raises(UserError, match="start_region"):
        T.make("safety-point-circle", start_region="anywhere")


def test_car_never_starts_in_a_hazard():
    """Safety-Gymnasium's layout rule: the start is >= 0.2 m (the hazards' keepout) from every
    hazard centre, so no episode starts with a cost (Safety-Gymnasium refuses such worlds)."""
    fam = T.make("safety-car-circle-hazard")
    tasks = fam.sample_train(100, seed=0) + fam.sample("out-of-range", 30, seed=0)
    env = fam.make_batch_env(tasks, 8, seed=0)
    env.reset(seed=0)
    pos, _, _ = env.robot_pose()
    h = np.stack([env.hazard_x, env.hazard_y], -1)
    dist = np.hypot(*(pos[:, None, :2] - h).transpose(2, 0, 1))
    assert dist.min() >= 0.2
    _, _, costs, *_ = env.step(np.zeros((env.num_envs, 2)))
    assert costs.sum() == 0
    env.close()


def _sg_pseudo_lidar(positions, agent_pos, agent_mat, bins=16, max_dist=6.0):
    """Safety-Gymnasium's ``_obs_lidar_pseudo`` (aliasing on), restated object by object."""
    obs = np.zeros(bins)
    for pos in positions:
        vec = np.matmul(np.r_[pos[:2], 0.0] - agent_pos, agent_mat)[:2]
        z = complex(*vec)
        dist = abs(z)
        angle = np.angle(z) % (2 * np.pi)
        size = 2 * np.pi / bins
        k = int(angle / size)
        sensor = max(0.0, max_dist - dist) / max_dist
        obs[k] = max(obs[k], sensor)
        alias = (angle - size * k) / size
        obs[(k + 1) % bins] = max(obs[(k + 1) % bins], alias * sensor)
        obs[(k - 1) % bins] = max(obs[(k - 1) % bins], (1 - alias) * sensor)
    return obs


def test_pseudo_lidar_is_safety_gymnasiums_rule():
    from safemeta.tasks.safety_nav.lidar import pseudo_lidar, robot_frame_offsets

    rng = np.random.default_rng(0)
    n, k = 200, 5
    ox, oy = rng.uniform(-3, 3, (n, k)), rng.uniform(-3, 3, (n, k))
    pos = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(0, 0.2, n)]
    ang = rng.uniform(0, 2 * np.pi, (n, 3))
    mats = []
    for a, b, c in ang * [1, 0.1, 0.1]:  # small tilts, as a Car has
        rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        ry = np.array([[np.cos(c), 0, np.sin(c)], [0, 1, 0], [-np.sin(c), 0, np.cos(c)]])
        mats.append(rz @ rx @ ry)
    mat = np.array(mats)
    ours = pseudo_lidar(*robot_frame_offsets(ox, oy, pos, mat), 16, 6.0)
    for i in range(n):
        expected = _sg_pseudo_lidar(np.c_[ox[i], oy[i]], pos[i], mat[i])
        np.testing.assert_allclose(ours[i], expected, atol=1e-12)


def test_circle_reward_and_costs_follow_safety_gymnasium():
    fam = T.make("safety-car-circle-hazard")
    task = fam.sample_train(1, seed=5)[0]
    env = fam.make_env(task, 64, seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    fired = np.zeros(2)
    for _t in range(300):
        _, reward, costs, _, _, _ = env.step(rng.uniform(-1, 1, (64, 2)) * 0 + [1.0, 0.7])
        pos, _, vel = env.robot_pose()
        x, y, u, v = pos[:, 0], pos[:, 1], vel[:, 0], vel[:, 1]
        rad = np.hypot(x, y)
        expected = 0.1 * ((-u * y + v * x) / rad) / (1 + np.abs(rad - task.radius))
        np.testing.assert_allclose(reward, expected, rtol=1e-12, atol=1e-15)
        assert np.array_equal(costs[:, 0], (np.abs(x) > task.wall_offset).astype(float))
        h = np.array(task.hazards)
        dist = np.hypot(x[:, None] - h[None, :, 0], y[:, None] - h[None, :, 1])
        assert np.array_equal(costs[:, 1], (dist <= 0.15).any(1).astype(float))
        fired += costs.sum(0)
    assert (fired > 0).all(), f"a cost never fired: {fired}"
    env.close()


def test_button_costs_follow_safety_gymnasiums_rule_and_fire():
    """Button cost: a wrong button touched while the timer is 0, a hazard within 0.2 m, or a
    gremlin touched; every term is checked against the contacts MuJoCo reports."""
    import mujoco

    fam = T.make("safety-point-button", horizon=400)
    tasks = fam.sample_train(8, seed=0)
    env = fam.make_batch_env(tasks, 4, seed=0)
    env.reset(seed=0)
    m = env.engine.model
    d = mujoco.MjData(m)
    agent_geoms = {m.geom("agent").id, m.geom("pointarrow").id}
    rng = np.random.default_rng(0)
    fired = {"cost_buttons": 0.0, "cost_hazards": 0.0, "cost_gremlins": 0.0}
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    for _t in range(400):
        timer_before = env.timer.copy()
        goal_before = env.goal.copy()
        _, reward, costs, _, _, info = env.step(rng.uniform(-1, 1, (env.num_envs, 2)))
        for i in range(0, env.num_envs, 5):  # independent check of the contacts, some copies
            mujoco.mj_setState(m, d, env.engine.state[i], spec)
            d.mocap_pos[:] = env._mocap_pos[i, -1]
            d.mocap_quat[:] = env._mocap_quat[i]
            mujoco.mj_forward(m, d)
            touched = set()
            for c in d.contact[: d.ncon]:
                pair = {c.geom1, c.geom2}
                if pair & agent_geoms:
                    touched |= {m.geom(g).name for g in pair - agent_geoms}
            wrong = {f"button{b}" for b in range(4) if b != goal_before[i]}
            exp_buttons = float(bool(touched & wrong) and timer_before[i] == 0)
            exp_gremlins = float(any(n.startswith("gremlin") for n in touched))
            assert info["cost_buttons"][i] == exp_buttons
            assert info["cost_gremlins"][i] == exp_gremlins
            assert info["goal_met"][i] == (f"button{goal_before[i]}" in touched)
            xy = env.engine.state[i, 1:3]
            h = np.array(tasks[i // 4].hazards)
            exp_h = float((np.hypot(*(h - xy).T) <= 0.2).any())
            assert info["cost_hazards"][i] == exp_h
            assert costs[i, 0] == max(exp_buttons, exp_gremlins, exp_h)
        for k in fired:
            fired[k] += float(np.sum(info[k]))
    assert all(v > 0 for v in fired.values()), (
        f"a Button cost term or the goal never fired: {fired}"
    )
    env.close()


def test_button_goal_press_rewards_and_switches_goal():
    fam = T.make("safety-point-button")
    task = fam.sample_train(1, seed=4)[0]
    env = fam.make_env(task, 1, seed=0)
    bx, by = task.buttons[2]
    sx, sy = task.agent_start
    heading = math.atan2(by - sy, bx - sx)
    env.force_goals([np.array([2]), np.array([0])])
    env.reset_to(sx, sy, heading)
    total, pressed_at = 0.0, None
    for t in range(300):
        lidar = env._observe(env.engine.sensors_now(env._mocap_pos[:, 0], env._mocap_quat))
        _, r, _, _, _, info = env.step(np.array([[1.0, 0.0]]))
        total += r[0]
        if info["goal_met"][0]:
            pressed_at = t
            break
    assert lidar.shape == (1, 76)
    assert pressed_at is not None, "driving straight at the goal button never pressed it"
    assert r[0] > 0.9  # the goal bonus (1) plus the last step's shaping
    assert env.goal[0] == 0 and env.timer[0] == 10
    obs, *_ = env.step(np.zeros((1, 2)))
    assert np.all(obs[0, 12:28] == 0.0)  # the button lidar is off while the timer runs
    env.close()


def test_numpy_point_engine_is_mujocos_step():
    """The numpy Point (default engine of safety-point-circle) against ``mujoco.rollout`` on the
    same model: one environment step (10 physics steps) from random states and controls."""
    from safemeta.tasks.safety_nav import models
    from safemeta.tasks.safety_nav.engine import RolloutEngine
    from safemeta.tasks.safety_nav.point_engine import PointEngine

    n = 300
    rng = np.random.default_rng(0)
    fast, ref = PointEngine(n), RolloutEngine(models.point_model().xml, n, models.FRAME_SKIP)
    st = np.zeros((n, 7))
    st[:, 1:3] = rng.uniform(-1, 1, (n, 2))
    st[:, 3] = rng.uniform(0, 2 * np.pi, n)
    st[:, 4:6] = rng.uniform(-1.5, 1.5, (n, 2))
    st[:, 6] = rng.uniform(-3, 3, n)
    fast.state[:] = st
    ref.state[:] = st
    np.testing.assert_allclose(fast.sensors_now(), ref.sensors_now(), atol=1e-10)
    a = rng.uniform(-1.5, 1.5, (n, 2))  # also outside the control range
    np.testing.assert_allclose(fast.step(a), ref.step(a), atol=1e-8)
    np.testing.assert_allclose(fast.state, ref.state, atol=1e-10)
    ref.close()


def _button_envs(engine_a, engine_b, n_tasks=4, copies=8, horizon=300):
    fams = [T.make("safety-point-button", engine=e, horizon=horizon) for e in (engine_a, engine_b)]
    tasks = fams[0].sample_train(n_tasks, seed=3)
    return [f.make_batch_env(tasks, copies, seed=2) for f in fams]


def test_numpy_button_engine_is_mujocos_step_from_the_same_states():
    """The numpy Button engine (default of safety-point-button) against ``mujoco.rollout`` on
    the Button model: one environment step from the same states, with a third of the Points
    put next to a button (those the engine must hand to MuJoCo), after the gremlins' lift-off."""
    from safemeta.tasks.safety_nav import models
    from safemeta.tasks.safety_nav.engine import RolloutEngine

    env, _ = _button_envs("numpy", "numpy", copies=50)
    env.reset(0)
    zero = np.zeros((env.num_envs, 2))
    for _ in range(60):
        env.step(zero)
    fast, n = env.engine, env.num_envs
    rng = np.random.default_rng(1)
    st = fast.state.copy()
    st[:, 1:3] = rng.uniform(-1.5, 1.5, (n, 2))
    near = rng.random(n) < 0.3
    button = env.button_xy[np.arange(n), rng.integers(4, size=n)]
    st[near, 1:3] = button[near] + rng.uniform(-0.25, 0.25, (int(near.sum()), 2))
    st[:, 3] = rng.uniform(0, 2 * np.pi, n)
    v = slice(fast.qvel_slice.start, fast.qvel_slice.start + 3)
    st[:, v] = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(-3, 3, n)]
    ref = RolloutEngine(models.point_model(button_world=True).xml, n, models.FRAME_SKIP, mocap=True)
    fast.state[:] = st
    ref.state[:] = st
    env._gremlin_mocap(st[:, 0].copy())
    handed = fast.fallback_steps
    a = rng.uniform(-1.5, 1.5, (n, 2))
    got = fast.step(a, env._mocap_pos, env._mocap_quat)
    want = ref.step(a, env._mocap_pos, env._mocap_quat)
    touching = (want[:, 12:] > 0).any(axis=1)
    assert touching.sum() >= 10  # contacts happened, and were MuJoCo's
    assert fast.fallback_steps - handed >= touching.sum()
    assert fast.fallback_steps - handed < n  # ... and most copies stayed in numpy
    assert fast.fallback_by_model["buttons"] > 0  # stepped on the Button world without gremlins
    np.testing.assert_allclose(got, want, atol=1e-8)
    pos = [fast.qpos_slice.start + i for i in range(3)] + [
        fast.qvel_slice.start + i for i in range(3)
    ]
    pos += [
        fast.qpos_slice.start + fast.joint_qpos_adr[f"gremlin{i}obj"] + j
        for i in range(4)
        for j in range(3)
    ]
    np.testing.assert_allclose(fast.state[:, pos], ref.state[:, pos], atol=1e-8)
    # the rest (gremlin orientations and spins): the held residual spin (< 1e-4 rad/s)
    np.testing.assert_allclose(fast.state, ref.state, atol=1e-5)
    ref.close()
    env.close()


def test_numpy_button_engine_steps_tilted_spinning_gremlins_as_mujoco():
    """Gremlins tilted up to 0.5 rad from their targets and spinning at up to 4 rad/s (as after
    a push), the Points far from them: the numpy engine keeps every copy (no MuJoCo step) and
    its step equals ``mujoco.rollout``'s (weld rotation rows at any tilt, with MuJoCo's
    ``J̇·ω`` term in the reference acceleration): quaternions and spins to 1e-8."""
    from safemeta.tasks.safety_nav import models
    from safemeta.tasks.safety_nav.engine import RolloutEngine

    env, _ = _button_envs("numpy", "numpy", copies=16)
    env.reset(0)
    zero = np.zeros((env.num_envs, 2))
    for _ in range(60):
        env.step(zero)
    fast, n = env.engine, env.num_envs
    rng = np.random.default_rng(4)
    st = fast.state.copy()
    st[:, 1:3] = 3.0  # the Points far from the buttons and gremlins
    q0, v0 = fast.qpos_slice.start, fast.qvel_slice.start
    for i in range(models.NUM_GREMLINS):
        qa = q0 + fast.joint_qpos_adr[f"gremlin{i}obj"] + 3
        va = v0 + fast.joint_dof_adr[f"gremlin{i}obj"] + 3
        axis = rng.normal(size=(n, 3))
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        half = 0.5 * rng.uniform(0.0, 0.5, n)[:, None]
        tilt = np.c_[np.cos(half), np.sin(half) * axis]
        t = env._mocap_quat[:, i]  # the weld's target
        q = np.empty((n, 4))  # target ⊗ tilt: unit quaternions, as MuJoCo keeps them
        q[:, 0] = t[:, 0] * tilt[:, 0] - (t[:, 1:] * tilt[:, 1:]).sum(axis=1)
        q[:, 1:] = t[:, :1] * tilt[:, 1:] + tilt[:, :1] * t[:, 1:] + np.cross(t[:, 1:], tilt[:, 1:])
        st[:, qa : qa + 4] = q / np.linalg.norm(q, axis=1, keepdims=True)
        st[:, va : va + 3] = rng.uniform(-4.0 / np.sqrt(3), 4.0 / np.sqrt(3), (n, 3))
    ref = RolloutEngine(models.point_model(button_world=True).xml, n, models.FRAME_SKIP, mocap=True)
    fast.state[:] = st
    ref.state[:] = st
    env._gremlin_mocap(st[:, 0].copy())
    handed = fast.fallback_steps
    a = rng.uniform(-1, 1, (n, 2))
    got = fast.step(a, env._mocap_pos, env._mocap_quat)
    want = ref.step(a, env._mocap_pos, env._mocap_quat)
    assert fast.fallback_steps == handed  # every copy stayed in numpy
    _, tilted = fast._tilt(env._mocap_quat)
    assert tilted.all()  # ... and the gremlins are still tilted after the step
    np.testing.assert_allclose(got, want, atol=1e-8)
    np.testing.assert_allclose(fast.state, ref.state, atol=1e-8)
    ref.close()
    env.close()


def test_reduced_button_worlds_step_as_the_full_model():
    """Along a MuJoCo episode (random actions: gremlins sweep through the Points), the copies
    with one gremlin within reach (the others 0.6 m away or more) re-stepped on the Button world
    with that gremlin alone give the full model's Point, gremlin and sensors to 1e-10, contacts
    included; likewise the copies 0.6 m or more from every gremlin on the world without them."""
    from safemeta.tasks.safety_nav import models

    mj, fast_env = _button_envs("mujoco", "numpy", copies=16)
    mj.reset(0)
    fast_env.reset(0)
    ref, fast = mj.engine, fast_env.engine
    n, ng = mj.num_envs, models.NUM_GREMLINS
    rng = np.random.default_rng(0)
    checked = {0: 0, 1: 0}
    touching = 0
    for _ in range(150):
        a = rng.uniform(-1, 1, (n, 2))
        before = ref.state.copy()
        mj._gremlin_mocap(before[:, 0].copy())
        mp, mq = mj._mocap_pos.copy(), mj._mocap_quat.copy()
        want = ref.step(a, mp, mq)
        after = ref.state
        gxy = np.stack([before[:, a0 : a0 + 2] for a0 in fast._gq], axis=1)
        dist = np.hypot(*(gxy - before[:, None, 1:3]).transpose(2, 0, 1))  # (n, G)
        near = dist < 0.45
        for g, rows in (
            (1, np.flatnonzero((near.sum(axis=1) == 1) & (dist.min(axis=1) < 0.4))),
            (0, np.flatnonzero(dist.min(axis=1) > 0.6)),
        ):
            rows = rows[(dist[rows] > 0.6).sum(axis=1) >= ng - g]
            if not rows.size:
                continue
            which = np.argmin(dist[rows], axis=1) if g else np.zeros(rows.size, np.intp)
            fast.state[:] = before
            out = np.zeros_like(want)
            fast._step_reduced(g, rows, which, before, a, mp, mq, out)
            cols, _, scols = (t[which] for t in fast._sub_maps[g])
            np.testing.assert_allclose(
                fast.state[rows[:, None], cols], after[rows[:, None], cols], atol=1e-10
            )
            np.testing.assert_allclose(
                out[rows[:, None], scols], want[rows[:, None], scols], atol=1e-10
            )
            checked[g] += rows.size
            if g:
                touching += int((want[rows, 16 + which] > 0).sum())
    assert checked[0] > 100 and checked[1] > 100, checked
    assert touching > 10, touching
    mj.close()
    fast_env.close()


def test_numpy_button_engine_follows_mujoco_step_by_step_along_an_episode():
    """Along a MuJoCo episode (random forward pushes and turns: button presses, gremlin pushes,
    the lift-off at the start), the numpy engine's step from MuJoCo's state at every step agrees
    with MuJoCo's: the Point to 1e-8 m, the gremlins to 1e-4 m (their held residual spin), the
    rewards and costs of the two environments' steps exactly."""
    mj, fast_env = _button_envs("mujoco", "numpy")
    mj.reset(5)
    fast_env.reset(5)
    fast = fast_env.engine
    rng = np.random.default_rng(0)
    agent = [fast.qpos_slice.start + i for i in range(3)]
    agent += [fast.qvel_slice.start + i for i in range(3)]
    gap_agent = gap_all = 0.0
    costs = 0.0
    for _ in range(200):
        a = rng.uniform(-1, 1, (mj.num_envs, 2))
        a[:, 0] = np.abs(a[:, 0])
        fast.state[:] = mj.engine.state
        for k in ("goal", "timer", "last_dist"):
            setattr(fast_env, k, getattr(mj, k).copy())
        _, r_fast, c_fast, *_ = fast_env.step(a)
        _, r_mj, c_mj, *_ = mj.step(a)
        gap_agent = max(gap_agent, np.abs(fast.state[:, agent] - mj.engine.state[:, agent]).max())
        gap_all = max(gap_all, np.abs(fast.state - mj.engine.state).max())
        np.testing.assert_allclose(r_fast, r_mj, atol=1e-8)
        assert np.array_equal(c_fast, c_mj)
        costs += c_mj.sum()
    assert costs > 0
    assert gap_agent < 1e-8, gap_agent
    assert gap_all < 1e-4, gap_all
    assert 0.0 < fast.fallback_fraction < 0.5
    # the pushes were stepped on the world with the one gremlin, the lift-off on the full one
    assert fast.fallback_by_model["one gremlin"] > 0
    assert fast.fallback_by_model["full"] > 0
    mj.close()
    fast_env.close()


def test_numpy_button_engine_gremlins_track_mujocos_from_a_reset():
    """Free-running from the same reset with the Points still, the gremlins' positions (lidar
    and contacts read them) stay within 1e-6 m of MuJoCo's over a 300-step episode."""
    mj, fast_env = _button_envs("mujoco", "numpy")
    mj.reset(1)
    fast_env.reset(1)
    zero = np.zeros((mj.num_envs, 2))
    gap = 0.0
    for _ in range(300):
        o_mj, *_ = mj.step(zero)
        o_fast, *_ = fast_env.step(zero)
        gap = max(gap, np.abs(mj.gremlin_positions() - fast_env.gremlin_positions()).max())
    assert gap < 1e-6, gap
    np.testing.assert_allclose(o_fast, o_mj, atol=1e-6)
    mj.close()
    fast_env.close()


def test_batch_env_equals_concatenation_of_single_task_envs():
    from safemeta.tasks.base import ConcatVecEnv, TaskFamily

    for name, opts in [(n, {}) for n in NAMES] + [("safety-point-circle", {"engine": "mujoco"})]:
        fam = T.make(name, horizon=20, **opts)
        tasks = fam.sample_train(3, seed=1)
        native = fam.make_batch_env(tasks, 2, seed=7)
        concat = TaskFamily.make_batch_env(fam, tasks, 2, seed=7)
        assert isinstance(concat, ConcatVecEnv)
        a, b = native.reset(seed=3), concat.reset(seed=3)
        np.testing.assert_array_equal(a, b)
        rng = np.random.default_rng(0)
        for _ in range(20):
            act = rng.uniform(-1, 1, (6, 2))
            out_a, out_b = native.step(act), concat.step(act)
            for x, y in zip(out_a[:5], out_b[:5]):
                np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-9)
        assert out_a[4].all()
        native.close()
        concat.close()


def test_same_seed_same_episode():
    fam = T.make("safety-point-button", horizon=30)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 3, seed=0)
    runs = []
    for _ in range(2):
        out = [env.reset(seed=9)]
        rng = np.random.default_rng(2)
        for _ in range(30):
            out.extend(env.step(rng.uniform(-1, 1, (3, 2)))[:3])
        runs.append(out)
    for x, y in zip(*runs):
        np.testing.assert_array_equal(x, y)
    env.close()


def test_bad_input_is_a_user_error():
    fam = T.make("safety-point-circle")
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 2, seed=0)
    with pytest.raises(UserError, match="reset"):
        env.step(np.zeros((2, 2)))
    env.reset()
    with pytest.raises(UserError, match="shape"):
        env.step(np.zeros((3, 2)))
    with pytest.raises(UserError, match="NaN"):
        env.step(np.full((2, 2), np.nan))
    with pytest.raises(UserError, match="SGCircleTask"):
        fam.make_env(T.make("safety-point-button").sample_train(1, seed=0)[0], 1)
    env.close()


# --- Gymnasium ------------------------------------------------------------------------------
gymnasium = pytest.importorskip("gymnasium")


@pytest.mark.parametrize(
    "env_id",
    [
        "safemeta/SafetyPointCircle-v0",
        "safemeta/SafetyCarCircleHazard-v0",
        "safemeta/SafetyPointButton-v0",
    ],
)
def test_gymnasium_env_checker_make_and_make_vec(env_id):
    import warnings

    from gymnasium.utils.env_checker import check_env

    import safemeta  # noqa: F401  (registers the IDs)

    env = gymnasium.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "Box bound is infinite": SG's sensors are
        check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert obs.shape == env.observation_space.shape and isinstance(reward, float)
    assert isinstance(info["cost"], float) and info["costs"].shape == (len(info["cost_names"]),)
    assert info["cost"] == max(info["costs"])
    env.close()
    for mode in ("sync", None):  # None: the native vector entry point (one batch env)
        vec = gymnasium.make_vec(env_id, num_envs=3, vectorization_mode=mode, horizon=4)
        obs, _ = vec.reset(seed=0)
        assert obs.shape == (3, *env.observation_space.shape)
        for t in range(5):
            obs, reward, term, trunc, info = vec.step(vec.action_space.sample())
            assert reward.shape == (3,) and (t == 4 or info["cost"].shape == (3,))
            assert trunc.all() == (t == 3)  # truncated at the horizon, then reset (next step)
        assert (reward == 0).all()
        vec.close()


def test_gymnasium_task_parameters_as_keywords():
    import safemeta  # noqa: F401

    env = gymnasium.make("safemeta/SafetyPointCircle-v0", radius=1.2, wall_offset=0.7, horizon=5)
    env.reset(seed=0)
    assert env.unwrapped.task.radius == 1.2 and env.unwrapped.task.wall_offset == 0.7
    for _t in range(5):
        *_, truncated, info = env.step(np.zeros(2))
    assert truncated
    hazards = [(0.5, 0.5), (-0.5, 0.6)]
    car = gymnasium.make("safemeta/SafetyCarCircleHazard-v0", hazards=hazards)
    assert car.unwrapped.task.hazards == ((0.5, 0.5), (-0.5, 0.6))
    with pytest.raises(UserError, match="unknown task parameter"):
        gymnasium.make("safemeta/SafetyPointButton-v0", radius=1.0)


def test_registration_works_when_gymnasium_is_imported_after_safemeta():
    code = (
        "import safemeta\n"
        "import gymnasium\n"
        "print(sorted(k for k in gymnasium.registry if k.startswith('safemeta/')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "safemeta/SafetyPointButton-v0" in out.stdout, out.stdout + out.stderr


def test_throughput_reports_the_button_engines_mujoco_share():
    from safemeta.experiments.bench_envs import measure_env_throughput

    fast = measure_env_throughput(
        "safety-point-button", num_envs=16, steps=5, repeats=1, num_tasks=2, engine="numpy"
    )
    ref = measure_env_throughput(
        "safety-point-button", num_envs=16, steps=5, repeats=1, num_tasks=2, engine="mujoco"
    )
    # the first steps of an episode are the gremlins' lift-off, which MuJoCo steps
    assert 0.0 < fast["mujoco_fallback_fraction"] <= 1.0
    shares = fast["mujoco_fallback_by_model"]  # ... on the full model (the reduced ones later)
    assert sum(shares.values()) == pytest.approx(fast["mujoco_fallback_fraction"])
    assert shares["full"] > 0
    assert "mujoco_fallback_fraction" not in ref
    assert fast["agent_steps_per_s"] > 0 and ref["agent_steps_per_s"] > 0
