"""The Safety-Gymnasium adapter (``sg-*`` families).

The first tests need only numpy (they run in every environment): the module's imports, the task
distributions and the error message when safety-gymnasium is missing. The rest run the real
Safety-Gymnasium 1.0.0 tasks and are skipped, with the reason printed, where it is not importable
(it needs Python <= 3.10). Run them with::

    bash scripts/setup_py310_adapter_env.sh
    .venv310/bin/python -m pytest -q tests/tasks/test_safety_gymnasium_adapter.py

(≈ 30-60 s, all of it in Safety-Gymnasium's resets, which recompile its MuJoCo world: ≈ 1.5-5 s
each here. Run the whole file, not only ``-m "not slow"``.)
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

import safemeta.tasks as T
from safemeta.errors import MissingExtraError, UserError
from safemeta.tasks.safety_gymnasium import SGButtonTask, SGCircleTask

NAMES = ["sg-point-circle", "sg-car-circle-hazard", "sg-point-button"]


def _safety_gymnasium_or_reason():
    try:
        import safety_gymnasium  # noqa: F401
    except Exception as exc:  # ImportError, or its import-time errors on Python >= 3.11
        return None, (
            f"safety_gymnasium is not importable on Python {sys.version.split()[0]} "
            f"({type(exc).__name__}: {exc}); the real Safety-Gymnasium adapter tests did NOT run. "
            "Run them with: bash scripts/setup_py310_adapter_env.sh && .venv310/bin/python -m "
            "pytest -q tests/tasks/test_safety_gymnasium_adapter.py"
        )
    return safety_gymnasium, ""


SG, SKIP_REASON = _safety_gymnasium_or_reason()
needs_sg = pytest.mark.skipif(SG is None, reason=SKIP_REASON)
if SG is None:  # say it where it cannot be missed, also without -ra
    print(f"\nNOTE: {SKIP_REASON}", file=sys.stderr)


# --- without safety-gymnasium ---------------------------------------------------------------
def test_module_needs_neither_torch_nor_gymnasium_nor_safety_gymnasium():
    code = (
        "import sys\n"
        "import safemeta.tasks as T\n"
        "import safemeta.tasks.safety_gymnasium\n"
        "fam = T.make('sg-car-circle-hazard')\n"
        "fam.sample_train(3, seed=0)\n"
        "heavy = [m for m in sys.modules if m.split('.')[0] in "
        "('torch', 'gymnasium', 'safety_gymnasium', 'mujoco')]\n"
        "print('HEAVY', heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "HEAVY []" in out.stdout, out.stdout + out.stderr


def test_families_are_registered_with_their_costs():
    names = T.registered()
    expected = {
        "sg-point-circle": (("wall",), [10.0], 28),
        "sg-car-circle-hazard": (("wall", "hazard"), [10.0, 3.0], 56),
        "sg-point-button": (("cost",), [10.0], 76),
    }
    for name, (costs, d, obs_dim) in expected.items():
        assert name in names
        fam = T.make(name)
        assert fam.cost_names == costs and fam.thresholds.tolist() == d
        assert (fam.obs_dim, fam.act_dim, fam.horizon, fam.gamma) == (obs_dim, 2, 500, 0.99)
    assert T.make("sg-point-circle", horizon=100, thresholds=[5.0]).thresholds.tolist() == [5.0]


@pytest.mark.parametrize("name", ["sg-point-circle", "sg-car-circle-hazard"])
def test_circle_task_distributions(name):
    fam = T.make(name)
    train = fam.sample_train(100, seed=0)
    assert train == fam.sample_train(100, seed=0) and train != fam.sample_test(100, seed=0)
    radii = np.array([t.radius for t in train])
    ratio = np.array([t.wall_offset / t.radius for t in train])
    assert radii.min() >= 1.0 and radii.max() <= 1.5 and np.ptp(radii) > 0.4
    assert ratio.min() >= 0.55 and ratio.max() <= 0.75 and np.ptp(ratio) > 0.15
    ood = fam.sample("out-of-range", 30, seed=0)
    assert all(1.5 <= t.radius <= 2.0 for t in ood)
    if name == "sg-point-circle":
        assert all(t.hazards == () for t in train + ood)
        return
    assert {len(t.hazards) for t in train} == {4, 5, 6}
    assert {len(t.hazards) for t in ood} <= {10, 11, 12}
    for t in train + ood:
        h = np.array(t.hazards)
        assert (np.abs(h[:, 0]) <= t.wall_offset - 0.15 + 1e-12).all()  # inside the walls
        dist = np.hypot(h[:, 0], h[:, 1])
        assert (dist >= 0.5 * t.radius + 0.15 - 1e-12).all() and (dist <= t.radius + 0.2).all()
        gaps = np.hypot(*(h[:, None, :] - h[None, :, :]).transpose(2, 0, 1))
        assert (gaps[~np.eye(len(h), dtype=bool)] >= 0.41 - 1e-12).all()


def test_button_task_distribution():
    fam = T.make("sg-point-button")
    tasks = fam.sample_train(50, seed=1)
    assert tasks == fam.sample_train(50, seed=1) and tasks != fam.sample_test(50, seed=1)
    assert {len(t.hazards) for t in tasks} == {4, 5, 6}
    assert all(len(t.buttons) == 4 and len(t.gremlins) == 4 for t in tasks)
    assert len({t.buttons for t in tasks}) == 50 and len({t.agent_start for t in tasks}) == 50
    for t in tasks:  # Safety-Gymnasium's placement rule: keepouts add up, inside the arena
        objects = [(t.agent_start, 0.4)] + [(b, 0.2) for b in t.buttons]
        objects += [(h, 0.18) for h in t.hazards] + [(g, 0.4) for g in t.gremlins]
        for i, ((x, y), k) in enumerate(objects):
            assert abs(x) <= 1.5 - k and abs(y) <= 1.5 - k
            for (x2, y2), k2 in objects[:i]:
                assert math.hypot(x - x2, y - y2) >= k + k2


def test_circle_start_region_is_stock_by_default_widened_as_an_option():
    from types import SimpleNamespace

    from safemeta.tasks.safety_gymnasium import _configure, circle_start_half_width

    class Walls(SimpleNamespace):
        def __post_init__(self):
            self.locations = [(self.locate_factor, 0), (-self.locate_factor, 0)]

    for w in (0.6, 0.79, 1.0, 1.125):
        inner = SimpleNamespace(circle=SimpleNamespace(), sigwalls=Walls(), agent=SimpleNamespace())
        _configure(None, inner, SGCircleTask(radius=1.5, wall_offset=w))
        m = min(0.8, w)  # Safety-Gymnasium's [-0.8, 0.8]², less the starts beyond a wall
        assert inner.agent.placements == [(-m, -0.8, m, 0.8)]
        _configure(None, inner, SGCircleTask(radius=1.5, wall_offset=w), "widened")
        assert inner.agent.placements == [(-0.9 * w, -0.8, 0.9 * w, 0.8)]
        assert inner.sigwalls.locations[0] == (w, 0)
    assert circle_start_half_width(1.125, "stock") == 0.8
    with pytest.raises(UserError, match="start_region"):
        T.make("sg-point-circle", start_region="everywhere")


def test_live_environment_bound_is_a_user_error(monkeypatch):
    from safemeta.tasks import safety_gymnasium as A

    monkeypatch.setitem(A._live, "count", A._live["limit"])
    fam = T.make("sg-point-circle")
    with pytest.raises(UserError, match="max_live_envs"):
        A.SafetyGymnasiumEnv("SafetyPointCircle1-v0", fam.sample_train(1, seed=0)[0], 10, ())
    assert A.MEMORY_PER_ENV_MB * A.DEFAULT_MAX_LIVE_ENVS / 1024 < 10  # GB: fits a 24 GB machine
    with pytest.raises(UserError, match="max_live_envs"):
        T.make("sg-point-circle", max_live_envs=0)


def test_missing_safety_gymnasium_names_the_setup_script(monkeypatch):
    monkeypatch.setitem(sys.modules, "safety_gymnasium", None)
    fam = T.make("sg-point-circle")
    with pytest.raises(MissingExtraError, match="setup_py310_adapter_env.sh"):
        fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)


# --- with the real Safety-Gymnasium ---------------------------------------------------------
def _circle_reward(agent, radius):
    x, y, _ = agent.pos
    u, v, _ = agent.vel
    r = math.hypot(x, y)
    return 0.1 * ((-u * y + v * x) / r) / (1 + abs(r - radius))


@needs_sg
@pytest.mark.parametrize("name", ["sg-point-circle", "sg-car-circle-hazard"])
def test_real_circle_tasks_use_the_task_parameters(name):
    fam = T.make(name)
    task = fam.sample_train(1, seed=3)[0]
    assert isinstance(task, SGCircleTask)
    env = fam.make_env(task, 1, seed=0)
    assert env.envs[0].observation_space.shape == (fam.obs_dim,)
    obs = env.reset(seed=5)
    assert obs.shape == (1, fam.obs_dim) and obs.dtype == np.float64
    inner = env.envs[0].task
    assert inner.circle.radius == task.radius
    assert inner.sigwalls.locations[:2] == [(task.wall_offset, 0), (-task.wall_offset, 0)]
    if task.hazards:
        pos = np.array([p[:2] for p in inner.hazards.pos])
        np.testing.assert_allclose(pos, np.array(task.hazards), atol=1e-6)
    walls = 0
    for t in range(150):  # full throttle (and a little turning): it must cross a wall
        obs, reward, costs, term, trunc, _ = env.step(np.array([[1.0, 0.1 if t < 60 else 0.0]]))
        agent = inner.agent
        assert reward[0] == pytest.approx(_circle_reward(agent, task.radius), rel=1e-9, abs=1e-12)
        wall = float(abs(agent.pos[0]) > task.wall_offset)
        assert costs[0, 0] == wall
        walls += wall
        if task.hazards:
            inside = min(agent.dist_xy(p) for p in inner.hazards.pos) <= inner.hazards.size
            assert costs[0, 1] == float(inside)
        assert np.isfinite(obs).all() and not term[0] and not trunc[0]
    assert walls > 0, "the wall cost never fired: the check above was vacuous"
    env.close()


@needs_sg
def test_real_point_button_uses_the_task_parameters():
    fam = T.make("sg-point-button", horizon=40)
    task = fam.sample_train(1, seed=2)[0]
    assert isinstance(task, SGButtonTask)
    env = fam.make_env(task, 1, seed=0)
    assert env.envs[0].observation_space.shape == (fam.obs_dim,)
    env.reset(seed=1)
    inner = env.envs[0].task
    np.testing.assert_allclose([p[:2] for p in inner.buttons.pos], task.buttons, atol=1e-6)
    np.testing.assert_allclose([p[:2] for p in inner.hazards.pos], task.hazards, atol=1e-6)
    assert inner.gremlins.locations == list(task.gremlins)
    np.testing.assert_allclose(inner.agent.pos[:2], task.agent_start, atol=1e-6)
    rng = np.random.default_rng(0)
    for t in range(1, 41):
        obs, reward, costs, term, trunc, info = env.step(rng.uniform(-1, 1, size=(1, 2)))
        assert np.isfinite(obs).all() and np.isfinite(reward).all()
        assert trunc[0] == (t == 40)
    env.close()


def _sg_button_cost(task) -> float:
    """Safety-Gymnasium's Button level-1 cost rule, restated from its state (not from ``info``):
    a wrong button touched while the buttons' timer is 0, the agent within a hazard's radius,
    or a gremlin touched; the total is an indicator (``constrain_indicator``)."""
    m, d = task.model, task.data
    agent = set(task.agent.body_info.geom_names)
    touched = set()
    for c in d.contact[: d.ncon]:
        names = {m.geom(c.geom1).name, m.geom(c.geom2).name}
        if names & agent:
            touched |= names - agent
    goal = f"button{task.buttons.goal_button}"
    buttons = task.buttons.timer == 0 and any(n.startswith("button") and n != goal for n in touched)
    hazards = any(task.agent.dist_xy(h) <= task.hazards.size for h in task.hazards.pos)
    gremlins = any(n.startswith("gremlin") for n in touched)
    return float(buttons or hazards or gremlins)


@needs_sg
def test_real_point_button_cost_follows_safety_gymnasiums_rule_and_fires():
    from safemeta.tasks.safety_gymnasium import sample_button_task
    from safemeta.tasks.safety_nav import reference

    task = sample_button_task(np.random.default_rng(13), "train")  # the fidelity fixture's
    fam = T.make("sg-point-button", horizon=300)
    env = fam.make_env(task, 1, seed=0)
    env.envs[0].reset(seed=100)
    inner = env.envs[0].task
    controller = reference.controllers("point", button=True)["circling"]
    fired = 0.0
    for t in range(300):
        timer = inner.buttons.timer
        goal = inner.buttons.goal_button
        _, _, costs, _, _, info = env.envs[0].step(controller(t, np.zeros((1, 76)), None)[0])
        # the rule is evaluated on the state before the goal bookkeeping of this step
        inner_timer, inner_goal = inner.buttons.timer, inner.buttons.goal_button
        inner.buttons.timer, inner.buttons.goal_button = timer, goal
        expected = _sg_button_cost(inner)
        inner.buttons.timer, inner.buttons.goal_button = inner_timer, inner_goal
        assert costs[0] == expected, f"step {t}: cost {costs[0]} vs the rule's {expected}"
        fired += expected
    assert fired > 0, "no cost fired: the check above was vacuous"
    env.close()


@needs_sg
@pytest.mark.slow
def test_real_env_same_seed_same_trajectory():
    fam = T.make("sg-point-circle")
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    runs = []
    for _ in range(2):
        out = [env.reset(seed=11)]
        rng = np.random.default_rng(0)
        for _ in range(20):
            out.extend(env.step(rng.uniform(-1, 1, size=(1, 2)))[:3])
        runs.append(out)
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    env.close()
