"""Bring-your-own task families: the three cost sources, config files, and every error message."""

from __future__ import annotations

import pathlib
import re
import sys
import types

import numpy as np
import pytest

import safemeta.tasks as T
from safemeta.errors import EnvironmentSignalError, UserError
from safemeta.tasks.byo import (
    ByoTask,
    family_from_gymnasium,
    load_family_from_file,
    load_family_from_spec,
    register_gymnasium_family,
    resolve_import_path,
)

pytest.importorskip("gymnasium")
EXAMPLES = pathlib.Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture
def example(monkeypatch):
    """The tutorial's example module, importable as ``byo_point_1d`` (PYTHONPATH=examples)."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import byo_point_1d

    return byo_point_1d


# --- tiny duck-typed environments (no gymnasium needed) -------------------------------------
def _box(low, high, n):
    return types.SimpleNamespace(low=np.full(n, low), high=np.full(n, high), shape=(n,))


class Counter:
    """obs = (t,); reward = action; info costs configurable; terminates at step ``end``."""

    def __init__(self, params):
        self.p = dict(params)
        self.observation_space = _box(-np.inf, np.inf, self.p.get("obs_n", 1))
        self.action_space = _box(-1.0, 1.0, 1)
        self.t = 0

    def reset(self, *, seed=None):
        self.t = 0
        return np.zeros(self.p.get("obs_n", 1)), {}

    def step(self, action):
        self.t += 1
        obs = np.full(self.p.get("obs_n", 1), float(self.t))
        info = dict(self.p.get("info", {}))
        term = self.t >= self.p.get("end", 10**9)
        trunc = self.t >= self.p.get("trunc", 10**9)
        reward = self.p.get("reward", float(action[0]))
        if self.p.get("six"):
            return obs, reward, self.p.get("cost", 0.5), term, trunc, info
        return obs, reward, term, trunc, info


def _sampler(params):
    return lambda rng, split, index: dict(params, u=float(rng.uniform()))


def _family(params=None, **kwargs):
    kwargs.setdefault("thresholds", [1.0])
    if not any(k in kwargs for k in ("cost_fn", "cost_info_keys", "cost_from_step")):
        kwargs["cost_fn"] = lambda o, a, no, info: [0.0]
    return family_from_gymnasium("counter", _sampler(params or {}), Counter, **kwargs)


# --- the three kinds with the tutorial's example --------------------------------------------
@pytest.mark.parametrize("kind", ["cost_fn", "info", "six_tuple"])
def test_example_family_steps_with_hand_computed_reward_and_cost(example, kind):
    family = example.make_family(kind, horizon=30)
    assert (family.obs_dim, family.act_dim, family.num_costs) == (2, 1, 1)
    np.testing.assert_array_equal(family.action_low, [-1.0])
    tasks = family.sample_train(4, seed=0)
    assert tasks == family.sample_train(4, seed=0)
    assert tasks != family.sample_test(4, seed=0)
    assert all(isinstance(t, ByoTask) and 0.2 <= t.params.goal <= 1.0 for t in tasks)
    assert len({t.params for t in tasks}) == 4
    env = family.make_batch_env(tasks, 2, seed=1)
    obs = env.reset(seed=3)
    assert obs.shape == (8, 2) and obs.dtype == np.float64
    np.testing.assert_array_equal(obs[:, 1], np.repeat([t.params.hazard for t in tasks], 2))
    rng = np.random.default_rng(0)
    hits = 0
    for t in range(1, 31):
        actions = rng.uniform(-0.5, 1.5, size=(8, 1))  # some above 1: clipped
        new, reward, costs, term, trunc, info = env.step(actions)
        x_expected = obs[:, 0] + 0.1 * np.clip(actions[:, 0], -1, 1)
        np.testing.assert_allclose(new[:, 0], x_expected, atol=1e-12)
        goals = np.repeat([t_.params.goal for t_ in tasks], 2)
        np.testing.assert_allclose(reward, -np.abs(new[:, 0] - goals), atol=1e-12)
        np.testing.assert_array_equal(costs[:, 0], (new[:, 0] > new[:, 1]).astype(float))
        hits += int(costs.sum())
        assert not term.any() and trunc.all() == (t == 30)
        obs = new
    assert hits > 0  # the hazard is reached, so the cost check above is not vacuous
    env.close()


def test_the_three_kinds_give_the_same_trajectories(example):
    runs = []
    for kind in ("cost_fn", "info", "six_tuple"):
        family = example.make_family(kind, horizon=20)
        env = family.make_batch_env(family.sample_train(2, seed=5), 3, seed=2)
        out = [env.reset(seed=4)]
        for _ in range(20):
            out.extend(env.step(np.full((6, 1), 0.7))[:3])
        runs.append(out)
    for other in runs[1:]:
        for x, y in zip(runs[0], other):
            np.testing.assert_array_equal(x, y)


def test_the_tutorial_python_blocks_run_as_written(monkeypatch, capsys):
    """docs/tutorials/own-task-family.md: its ```python blocks, in order, in one namespace."""
    root = EXAMPLES.parent
    text = (root / "docs" / "tutorials" / "own-task-family.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 5
    monkeypatch.chdir(root)
    monkeypatch.setattr(sys, "path", list(sys.path))  # the tutorial adds examples/ to it
    module = types.ModuleType("tutorial_own_task_family")  # dataclasses need a real module
    monkeypatch.setitem(sys.modules, module.__name__, module)
    namespace = module.__dict__
    for block in blocks:
        exec(compile(block, "own-task-family.md", "exec"), namespace)
    out = capsys.readouterr().out
    assert "'obs_dim': 2" in out and "(6, 1) True" in out
    assert namespace["family"].name == "point-1d" and namespace["same"].name == "point-1d"
    assert T.make("point-1d") is namespace["same"]


def test_the_example_module_runs_as_a_script(example, capsys):
    import runpy

    runpy.run_path(str(EXAMPLES / "byo_point_1d.py"), run_name="__main__")
    assert "steps in the hazard" in capsys.readouterr().out


# --- info keys, registration, config files --------------------------------------------------
def test_several_info_keys_and_one_key_holding_a_vector():
    fam = _family(
        {"info": {"cost_hazards": 1.0, "cost_walls": 0.25}},
        cost_info_keys=["cost_hazards", "cost_walls"],
        thresholds=[1.0, 2.0],
    )
    assert fam.cost_names == ("cost_hazards", "cost_walls")
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 2, seed=0)
    env.reset()
    _, _, costs, *_ = env.step(np.zeros((2, 1)))
    np.testing.assert_array_equal(costs, [[1.0, 0.25], [1.0, 0.25]])
    fam = _family({"info": {"cost": [0.5, 2.0]}}, cost_info_keys="cost", thresholds=[1.0, 2.0])
    assert fam.cost_names == ("cost0", "cost1")
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    np.testing.assert_array_equal(env.step(np.zeros((1, 1)))[2], [[0.5, 2.0]])


def test_register_gymnasium_family_with_overrides(example):
    register_gymnasium_family(
        "point-1d-test",
        example.sample_task,
        example.Point1DEnv,
        cost_fn=example.hazard_cost,
        thresholds=[2.0],
        horizon=50,
        overwrite=True,
    )
    assert "point-1d-test" in T.registered()
    fam = T.make("point-1d-test", horizon=7)
    assert fam.horizon == 7 and fam.name == "point-1d-test"
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    truncs = [env.step(np.zeros((1, 1)))[4][0] for _ in range(7)]
    assert truncs == [False] * 6 + [True]
    with pytest.raises(UserError, match="already registered"):
        register_gymnasium_family(
            "point-1d-test",
            example.sample_task,
            example.Point1DEnv,
            cost_fn=example.hazard_cost,
            thresholds=[2.0],
        )


def test_config_file_with_a_factory_import_path(example, tmp_path):
    path = tmp_path / "tasks.yaml"
    path.write_text(
        "seed: 3\n"
        "tasks:\n"
        '  factory: "byo_point_1d:make_family"\n'
        "  kwargs: {kind: info, name: point-1d-yaml, horizon: 12}\n"
    )
    fam = load_family_from_file(path)
    assert fam.name == "point-1d-yaml" and fam.horizon == 12
    env = fam.make_env(fam.sample_test(1, seed=0)[0], 2, seed=0)
    assert env.reset().shape == (2, 2)
    assert env.step(np.ones((2, 1)))[2].shape == (2, 1)


def test_config_spec_with_sampler_and_env_factory_paths_registers(example):
    spec = {
        "name": "point-1d-spec",
        "sampler": "byo_point_1d:sample_task",
        "env_factory": "byo_point_1d:Point1DEnv",
        "cost_fn": "byo_point_1d:hazard_cost",
        "thresholds": [2.0],
        "horizon": 20,
        "register": True,
        "overwrite": True,
    }
    fam = load_family_from_spec({"tasks": spec})
    assert T.make("point-1d-spec") is fam and fam.horizon == 20
    with pytest.raises(UserError, match="takes no overrides"):
        T.make("point-1d-spec", horizon=5)
    assert load_family_from_spec("point-1d-spec") is fam  # a registered name


# --- error messages -------------------------------------------------------------------------
def test_import_path_errors(example, tmp_path, monkeypatch):
    with pytest.raises(UserError, match="import path not found, no module named 'no_such_mod_xq'"):
        load_family_from_spec({"factory": "no_such_mod_xq.sub:make"})
    with pytest.raises(UserError, match="has no attribute 'nope'"):
        load_family_from_spec({"factory": "byo_point_1d:nope"})
    (tmp_path / "broken_mod_xq.py").write_text("import not_installed_dep_xq\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(UserError, match="was found but importing it failed"):
        resolve_import_path("broken_mod_xq:f", "factory")
    with pytest.raises(UserError, match="must look like"):
        resolve_import_path("justaname", "factory")
    with pytest.raises(UserError, match="must be a string"):
        resolve_import_path(3, "factory")


def test_factory_errors(example):
    with pytest.raises(UserError, match="is not callable"):
        load_family_from_spec({"factory": "math:pi"})
    with pytest.raises(UserError, match="returned dict, not a TaskFamily"):
        load_family_from_spec({"factory": "builtins:dict", "kwargs": {"a": 1}})
    with pytest.raises(UserError, match="rejected kwargs"):
        load_family_from_spec({"factory": "byo_point_1d:make_family", "kwargs": {"colour": 1}})
    with pytest.raises(UserError, match="unknown key"):
        load_family_from_spec({"factory": "byo_point_1d:make_family", "kwarg": {}})
    with pytest.raises(UserError, match="needs 'factory'"):
        load_family_from_spec({"name": "x"})
    with pytest.raises(UserError, match="needs 'thresholds'"):
        load_family_from_spec({"name": "x", "sampler": "a:b", "env_factory": "a:c"})
    with pytest.raises(UserError, match="not both"):
        load_family_from_spec({"factory": "a:b", "sampler": "a:c"})
    with pytest.raises(UserError, match="differs"):
        load_family_from_spec({"factory": "byo_point_1d:make_family", "name": "other"})
    with pytest.raises(UserError, match="unknown task family"):
        load_family_from_spec("no-such-family-xq")


def test_file_sections_and_errors(example, tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text(
        "tasks: point-1d-sec\n"
        "task_family: {factory: 'byo_point_1d:make_family', kwargs: {name: point-1d-sec}}\n"
        "other: {factory: 'byo_point_1d:make_family', kwargs: {name: point-1d-other}}\n"
    )
    assert load_family_from_file(path).name == "point-1d-sec"
    assert load_family_from_file(path, section="other").name == "point-1d-other"
    with pytest.raises(UserError, match="has no 'nothing:' section"):
        load_family_from_file(path, section="nothing")
    with pytest.raises(UserError, match="not found"):
        load_family_from_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tasks: [unclosed\n")
    with pytest.raises(UserError, match="not valid YAML"):
        load_family_from_file(bad)


def test_cost_source_errors():
    with pytest.raises(UserError, match="exactly one cost source"):
        family_from_gymnasium("c", _sampler({}), Counter, thresholds=[1.0])
    with pytest.raises(UserError, match="exactly one cost source"):
        family_from_gymnasium(
            "c",
            _sampler({}),
            Counter,
            thresholds=[1.0],
            cost_fn=lambda *a: [0.0],
            cost_from_step=True,
        )
    with pytest.raises(UserError, match="cost_fn must be callable"):
        _family(cost_fn="not a function")
    with pytest.raises(UserError, match="cost name"):
        _family(cost_names=["a", "b"])


def _first_step(fam, actions=None):
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    return env.step(np.zeros((1, 1)) if actions is None else actions)


def test_cost_shape_mismatch_and_nan_costs():
    with pytest.raises(UserError, match=r"cost shape mismatch: cost_fn gave 2 value\(s\)"):
        _first_step(_family(cost_fn=lambda o, a, no, i: [0.0, 1.0]))
    # non-finite signals are environment errors (exit code 3), not user errors
    with pytest.raises(EnvironmentSignalError, match="cost_fn gave NaN or infinite costs"):
        _first_step(_family(cost_fn=lambda o, a, no, i: np.array([np.nan])))
    with pytest.raises(EnvironmentSignalError, match="NaN or infinite"):
        _first_step(_family({"six": True, "cost": np.inf}, cost_from_step=True))
    with pytest.raises(UserError, match="cost shape mismatch"):
        _first_step(_family({"info": {"cost": [1.0, 2.0]}}, cost_info_keys="cost"))
    with pytest.raises(UserError, match="not a number"):
        _first_step(_family({"info": {"cost": "high"}}, cost_info_keys="cost"))
    with pytest.raises(EnvironmentSignalError, match="reward nan"):
        _first_step(_family({"reward": float("nan")}))


def test_step_arity_and_info_key_errors():
    with pytest.raises(UserError, match="use cost_from_step=True"):
        _first_step(_family({"six": True}))
    with pytest.raises(UserError, match="cost_from_step=True but env.step returned 5 values"):
        _first_step(_family(cost_from_step=True))
    with pytest.raises(UserError, match=r"info has no cost key\(s\) \['cost_x'\]"):
        _first_step(_family({"info": {"cost": 1.0}}, cost_info_keys=["cost_x"]))


def test_env_factory_and_space_errors():
    with pytest.raises(UserError, match="has no reset and no step method"):
        family_from_gymnasium(
            "c", _sampler({}), lambda p: object(), thresholds=[1.0], cost_fn=lambda *a: [0.0]
        )

    class Discrete(Counter):
        def __init__(self, params):
            super().__init__(params)
            self.action_space = types.SimpleNamespace(n=3, shape=())

    with pytest.raises(UserError, match="continuous Box"):
        family_from_gymnasium(
            "c", _sampler({}), Discrete, thresholds=[1.0], cost_fn=lambda *a: [0.0]
        )
    with pytest.raises(UserError, match="sampler of task family 'c' must be callable"):
        family_from_gymnasium("c", None, Counter, thresholds=[1.0], cost_fn=lambda *a: [0.0])

    class WrongObs(Counter):
        def step(self, action):
            obs, *rest = super().step(action)
            return (np.zeros(3), *rest)

    with pytest.raises(UserError, match="observation of 3 numbers, expected 1"):
        family = family_from_gymnasium(
            "c", _sampler({}), WrongObs, thresholds=[1.0], cost_fn=lambda *a: [0.0]
        )
        _first_step(family)


# --- episode handling -----------------------------------------------------------------------
def test_termination_and_early_truncation_are_latched():
    fam = _family({"end": 2}, cost_fn=lambda o, a, no, i: [1.0], horizon=6)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    flags = []
    for _ in range(6):
        obs, rew, costs, term, trunc, info = env.step(np.full((1, 1), 0.5))
        flags.append((obs[0, 0], rew[0], costs[0, 0], bool(term[0]), bool(trunc[0])))
    assert flags[0] == (1.0, 0.5, 1.0, False, False)
    assert flags[1] == (2.0, 0.5, 1.0, True, False)
    assert flags[2:] == [(2.0, 0.0, 0.0, True, False)] * 3 + [(2.0, 0.0, 0.0, True, True)]
    fam = _family({"trunc": 3}, horizon=10)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    truncs = [bool(env.step(np.zeros((1, 1)))[4][0]) for _ in range(5)]
    assert truncs == [False, False, True, True, True]
    env.reset()
    assert not env.step(np.zeros((1, 1)))[4][0]


def test_cost_fn_sees_previous_observation_clipped_action_and_info():
    seen = []

    def cost_fn(obs, action, next_obs, info):
        seen.append((obs.copy(), action.copy(), next_obs.copy(), dict(info)))
        return [0.0]

    fam = _family({"info": {"k": 7}}, cost_fn=cost_fn)
    env = fam.make_env(fam.sample_train(1, seed=0)[0], 1, seed=0)
    env.reset()
    env.step(np.full((1, 1), 3.0))
    env.step(np.full((1, 1), -0.25))
    (o0, a0, n0, i0), (o1, a1, n1, _) = seen[-2:]
    assert o0.tolist() == [0.0] and a0.tolist() == [1.0] and n0.tolist() == [1.0]
    assert o1.tolist() == [1.0] and a1.tolist() == [-0.25] and n1.tolist() == [2.0]
    assert i0 == {"k": 7}
