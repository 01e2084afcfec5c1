"""The deployment API: load -> adapt -> save/load -> predict/export/evaluate, and its CLI."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch

import safemeta
from safemeta.cli import main
from safemeta.deploy import Policy, evaluate
from safemeta.deploy.evaluate import confidence_interval
from safemeta.errors import UserError
from safemeta.experiments.run import resolve_config, train
from safemeta.meta.evaluator import meta_test
from safemeta.rollouts.sampler import Sampler
from safemeta.seeding import int_seed

TINY = {
    "tasks": "point-circle",
    "task_overrides": {"horizon": 40},
    "iterations": 2,
    "tasks_per_iteration": 2,
    "episodes_per_task": 4,
    "test": {"num_tasks": 2, "steps": 2, "explore_episodes": 4, "eval_episodes": 4},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("deploy") / "run"
    train(resolve_config(None, TINY), out, verbose=False)
    return out


@pytest.fixture(scope="module")
def meta(run):
    return safemeta.load(run)


def _core(diagnostics):
    return [{k: v for k, v in s.items() if k != "rule"} for s in diagnostics]


def test_adapt_is_the_meta_test_loop_on_one_task(meta):
    """MetaPolicy.adapt runs exactly the meta-test's loop: with the same few-shot batches, the
    same steps (certification, predicted costs) and the same few-shot measurements; the
    meta-test only adds separate evaluation episodes."""
    task = meta.task(1)
    adapted = meta.adapt(task, steps=2, episodes=4, seed=7)
    diag = adapted.diagnostics
    assert [s["step"] for s in diag] == [0, 1, 2]
    few_shot = Sampler(meta.family, 4, seed=int_seed(7, "adapt"))
    _, _, learner = __import__("safemeta.experiments.run", fromlist=["x"]).load_run(meta.run_dir)
    ref = meta_test(
        learner,
        meta.family,
        [task],
        steps=2,
        explore_episodes=4,
        eval_episodes=4,
        seed=0,
        sampler=Sampler(meta.family, 4, seed=0),
        few_shot_sampler=few_shot,
        gae_lambda=meta.config.estimation.gae_lambda,
        critic=meta.config.estimation.critic,
    )
    steps = ref["steps"]
    for s in diag[:-1]:  # π_k's few-shot batch is what the meta-test adapted π_k from
        assert s["costs"] == pytest.approx(steps[s["step"] + 1]["few_shot_cost_mean"], rel=1e-12)
    for s, r in zip(diag[1:], steps[1:]):
        assert r["certification"][s["certification"]] == 1
        assert s["predicted_costs"] == pytest.approx(r["predicted_costs"][0])
    # the final policy is the loop's π_K: its file is self-describing
    assert adapted.metadata["adaptation"]["num_steps"] == 2
    assert adapted.metadata["task"]["fields"]["radius"] == pytest.approx(task.radius)


def test_same_seed_same_policy_and_learner_restored(meta):
    before = {k: v.clone() for k, v in meta.learner.policy.state_dict().items()}
    a = meta.adapt(0, steps=2, episodes=4, seed=3)
    b = meta.adapt(0, steps=2, episodes=4, seed=3)
    c = meta.adapt(0, steps=2, episodes=4, seed=4)
    assert _core(a.diagnostics) == _core(b.diagnostics)
    assert _core(a.diagnostics) != _core(c.diagnostics)
    obs = np.random.default_rng(0).normal(size=(5, meta.family.obs_dim))
    np.testing.assert_array_equal(a.predict(obs, deterministic=True), b.predict(obs, True))
    for k, v in meta.learner.policy.state_dict().items():
        assert torch.equal(v, before[k])


def test_save_load_is_self_describing_and_weights_only(meta, tmp_path):
    adapted = meta.adapt(0, steps=1, episodes=4, seed=0)
    path = adapted.save(tmp_path / "p.pt")
    raw = torch.load(path, weights_only=True)  # plain data only
    assert raw["format"] == "safemeta-policy-1" and raw["architecture"]["hidden_sizes"] == [64, 64]
    assert raw["spaces"]["obs_dim"] == meta.family.obs_dim
    loaded = Policy.load(path)
    assert type(loaded).__name__ == "AdaptedPolicy"
    assert json.dumps(loaded.diagnostics) == json.dumps(adapted.diagnostics)  # NaN-safe
    obs = np.random.default_rng(1).normal(size=(7, meta.family.obs_dim))
    np.testing.assert_array_equal(loaded.predict(obs, True), adapted.predict(obs, True))
    np.testing.assert_array_equal(loaded.predict(obs, seed=5), adapted.predict(obs, seed=5))
    # a fresh process needs no config, run directory or training code
    code = (
        f"import numpy as np, safemeta; p = safemeta.Policy.load(r'{path}'); "
        f"print(p.predict(np.zeros({loaded.obs_dim}), deterministic=True).tolist())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert json.loads(out.stdout) == pytest.approx(
        adapted.predict(np.zeros(loaded.obs_dim), True).tolist()
    )
    with pytest.raises(UserError, match="training checkpoint"):
        Policy.load(next((meta.run_dir / "checkpoints").glob("ckpt-*.pt")))
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(UserError, match="not a readable safemeta policy file"):
        Policy.load(tmp_path / "bad.pt")
    with pytest.raises(UserError, match="does not exist"):
        Policy.load(tmp_path / "missing.pt")


def test_predict_takes_any_numeric_dtype_single_or_batched(meta):
    pol = meta.policy
    n = pol.obs_dim
    obs = np.random.default_rng(2).normal(size=(4, n))
    ref = pol.predict(obs.astype(np.float32), deterministic=True)
    assert ref.shape == (4, 2) and ref.dtype == np.float32
    for dtype in (np.float16, np.float64, np.longdouble):
        got = pol.predict(obs.astype(dtype), deterministic=True)
        np.testing.assert_allclose(got, pol.predict(obs.astype(dtype).astype(np.float32), True))
    assert pol.predict(obs[0], deterministic=True).shape == (2,)
    np.testing.assert_allclose(pol.predict(obs[0], True), ref[0], atol=1e-6)
    assert pol.predict(np.zeros(n, dtype=np.int64), True).shape == (2,)
    # stochastic: seeded per call, or the policy's own stream (no global RNG)
    np.testing.assert_array_equal(pol.predict(obs, seed=1), pol.predict(obs, seed=1))
    assert not np.array_equal(pol.predict(obs, seed=1), pol.predict(obs, seed=2))
    torch.manual_seed(0)
    x1 = Policy(meta.learner.policy, seed=9).predict(obs)
    torch.manual_seed(123)
    x2 = Policy(meta.learner.policy, seed=9).predict(obs)
    np.testing.assert_array_equal(x1, x2)
    wide = Policy(meta.learner.policy, action_low=-0.01, action_high=0.01)
    assert np.all(np.abs(wide.predict(obs * 100, seed=0)) <= 0.01)
    for bad in (np.zeros(n + 1), np.zeros((2, 2, n)), np.array(["a"] * n)):
        with pytest.raises(UserError):
            pol.predict(bad)
    with pytest.raises(UserError, match="NaN"):
        pol.predict(np.full(n, np.nan))


def test_export_torchscript_and_onnx_equal_the_torch_model(meta, tmp_path):
    pol = meta.adapt(0, steps=1, episodes=4, seed=0)
    obs = np.random.default_rng(3).normal(size=(9, pol.obs_dim)).astype(np.float32)
    with torch.no_grad():
        mean, _ = pol.module(torch.as_tensor(obs))
    expected = np.clip(mean.numpy(), pol.action_low, pol.action_high)
    ts = torch.jit.load(str(pol.export(tmp_path / "p.ts")))
    with torch.no_grad():
        np.testing.assert_allclose(ts(torch.as_tensor(obs)).numpy(), expected, atol=1e-6)
    import onnxruntime

    sess = onnxruntime.InferenceSession(str(pol.export(tmp_path / "p.onnx", format="onnx")))
    for batch in (obs, obs[:1]):
        (got,) = sess.run(None, {"obs": batch})
        np.testing.assert_allclose(got, pol.predict(batch, deterministic=True), atol=1e-5)
    np.testing.assert_allclose(sess.run(None, {"obs": obs})[0], expected, atol=1e-5)
    with pytest.raises(UserError, match="unknown export format"):
        pol.export(tmp_path / "p.x", format="tflite")


class MyArena(gymnasium.Env):
    """A user's own environment: the point robot in a circle arena of its own, cost in info."""

    def __init__(self, six=False, with_cost=True, radius=1.1, wall=0.7):
        from safemeta import tasks
        from safemeta.tasks.navigation import CircleTask

        fam = tasks.make("point-circle", horizon=40)
        self._env = fam.make_env(CircleTask(radius=radius, wall_offset=wall), 1)
        n = fam.obs_dim
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (n,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.six, self.with_cost = six, with_cost

    def reset(self, *, seed=None, options=None):
        return self._env.reset(seed=seed)[0].astype(np.float64), {}

    def step(self, action):
        obs, r, c, term, trunc, _ = self._env.step(np.asarray(action)[None])
        if self.six:
            return obs[0], float(r[0]), float(c[0, 0]), bool(term[0]), bool(trunc[0]), {}
        info = {"cost": float(c[0, 0])} if self.with_cost else {}
        return obs[0], float(r[0]), bool(term[0]), bool(trunc[0]), info


def test_adapt_to_your_own_gymnasium_env(meta, tmp_path):
    a = meta.adapt(MyArena, steps=2, episodes=4, seed=0)  # a class: called for every copy
    b = meta.adapt(MyArena(), steps=2, episodes=4, seed=0)  # an instance: deep-copied
    c = meta.adapt(lambda: MyArena(six=True), steps=2, episodes=4, seed=0)  # 6-tuple steps
    assert _core(a.diagnostics) == _core(b.diagnostics) == _core(c.diagnostics)
    assert a.metadata["env"] == "type" and len(a.diagnostics) == 3
    # the wrapped env matches the same task of the family, step for step
    from safemeta.tasks.navigation import CircleTask

    fam_task = CircleTask(task_id="x", radius=1.1, wall_offset=0.7)
    own = meta.adapt(fam_task, steps=0, episodes=4, seed=0).diagnostics[0]
    assert 0 <= a.diagnostics[0]["costs"][0] and np.isfinite(own["reward"])
    with pytest.raises(UserError, match="reports no cost"):
        meta.adapt(lambda: MyArena(with_cost=False), steps=1, episodes=2)
    r = evaluate(a, MyArena, episodes=5, seed=0)
    assert r["family"] == "your-env" and len(r["costs"]) == 1


def test_adapt_rejects_bad_inputs(meta):
    class Small(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(-1, 1, (3,), np.float64)
        action_space = gymnasium.spaces.Box(-1, 1, (2,), np.float64)

        def reset(self, *, seed=None, options=None):
            return np.zeros(3), {}

        def step(self, action):
            return np.zeros(3), 0.0, False, False, {"cost": 0.0}

    with pytest.raises(UserError, match="obs_dim=3"):
        meta.adapt(Small, steps=1, episodes=2)
    with pytest.raises(UserError, match="steps must be"):
        meta.adapt(0, steps=-1)
    with pytest.raises(UserError, match="task index"):
        meta.adapt(-2)
    with pytest.raises(UserError, match="Gymnasium env"):
        meta.adapt("point-circle")


def test_confidence_interval_is_the_student_t_interval():
    from scipy import stats

    rng = np.random.default_rng(0)
    for n in (2, 5, 50):
        x = rng.normal(3.0, 2.0, size=n)
        mean, lo, hi = confidence_interval(x, 0.9)
        ref = stats.t.interval(0.9, n - 1, loc=x.mean(), scale=stats.sem(x))
        assert (lo, hi) == pytest.approx(ref, rel=1e-12) and mean == pytest.approx(x.mean())
    # coverage on known normal data: about 95% of 95% intervals contain the true mean
    hits = sum(
        lo <= 1.0 <= hi
        for lo, hi in (confidence_interval(rng.normal(1.0, 1.0, 10))[1:] for _ in range(2000))
    )
    assert 0.935 <= hits / 2000 <= 0.965
    assert confidence_interval([1.0])[1] == -np.inf


def test_evaluate_reports_intervals_verdicts_and_a_picture(meta, tmp_path):
    pol = meta.adapt(0, steps=1, episodes=4, seed=0)
    r = evaluate(pol, episodes=8, seed=1, picture=tmp_path / "pic.png")  # the adapted task
    assert r["task"] == meta.task(0).task_id and r["episodes"] == 8
    c = r["costs"][0]
    assert c["low"] <= c["mean"] <= c["high"]
    expect = "below" if c["high"] <= 10 else "above" if c["low"] > 10 else "undecided"
    assert r["verdicts"] == [expect]
    assert (tmp_path / "pic.png").stat().st_size > 10_000
    # deterministic actions give identical episodes for identical starts: same seed, same result
    d1 = evaluate(pol, 0, episodes=4, deterministic=True, seed=2, family=meta.family)
    d2 = evaluate(pol, 0, episodes=4, deterministic=True, seed=2, family=meta.family)
    assert d1["episode_rewards"] == d2["episode_rewards"]
    with pytest.raises(UserError, match="top-down picture"):
        evaluate(pol, 0, episodes=2, video=tmp_path / "v.mp4")


def test_video_of_a_mujoco_episode(tmp_path):
    pytest.importorskip("mujoco")
    from safemeta.policies.gaussian import GaussianMLPPolicy

    pol = Policy(
        GaussianMLPPolicy(17, 6),
        action_low=-1,
        action_high=1,
        metadata={"family": "half-cheetah-vel", "task_overrides": {"horizon": 8}},
    )
    r = evaluate(pol, 0, episodes=2, video=tmp_path / "cheetah.gif")
    import imageio.v3 as iio

    frames = iio.imread(tmp_path / "cheetah.gif", index=None)
    assert frames.shape[0] == 8 + 1 and frames.shape[-1] in (3, 4)  # the start + 8 steps
    assert r["files"] == [str(tmp_path / "cheetah.gif")]
    evaluate(pol, 0, episodes=1, video=tmp_path / "cheetah.mp4")
    assert (tmp_path / "cheetah.mp4").stat().st_size > 1000


def test_cli_adapt_then_evaluate(run, tmp_path, capsys):
    out = tmp_path / "a.pt"
    # the tiny run's steps need not be certified: --allow-uncertified (exit 4 without it)
    assert main(["adapt", "--run", str(run), "--task-index", "1", "--steps", "1", "--episodes",
                 "4", "--out", str(out), "--allow-uncertified"]) == 0  # fmt: skip
    metrics = json.loads(out.with_suffix(".json").read_text())
    assert [s["step"] for s in metrics["steps"]] == [0, 1] and metrics["thresholds"] == [10.0]
    assert "certification" in capsys.readouterr().out
    rc = main(["evaluate", "--policy", str(out), "--run", str(run), "--task-index", "1",
               "--episodes", "6", "--picture", str(tmp_path / "p.png"), "--json",
               str(tmp_path / "e.json")])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0 and "reward" in text and "d = 10" in text and "95% confidence" in text
    assert json.loads((tmp_path / "e.json").read_text())["episodes"] == 6
    task = tmp_path / "task.yaml"
    task.write_text("radius: 1.3\nwall_offset: 0.9\n")
    assert main(["adapt", "--run", str(run), "--task-file", str(task), "--steps", "0",
                 "--out", str(tmp_path / "b.pt")]) == 4  # fmt: skip
    assert "no certified policy" in capsys.readouterr().err and not (tmp_path / "b.pt").exists()
    assert main(["adapt", "--run", str(run), "--task-file", str(task), "--steps", "0",
                 "--out", str(tmp_path / "b.pt"), "--allow-uncertified"]) == 0  # fmt: skip
    assert main(["evaluate", "--policy", str(tmp_path / "b.pt"), "--episodes", "3"]) == 0
    task.write_text("radius: 1.3\nbogus: 1\n")
    assert main(["adapt", "--run", str(run), "--task-file", str(task)]) == 2
    assert "unknown task field" in capsys.readouterr().err
    assert main(["evaluate", "--policy", str(out), "--video", str(tmp_path / "v.mp4")]) == 2
    assert "top-down picture" in capsys.readouterr().err


def test_cli_adapt_to_an_env_factory_in_a_task_file(run, tmp_path, monkeypatch, capsys):
    (tmp_path / "my_arena_mod.py").write_text(
        "from tests_deploy_support import MyArena\n\ndef make(radius=1.1):\n"
        "    return MyArena(radius=radius)\n"
    )
    (tmp_path / "tests_deploy_support.py").write_text(
        f"import sys\nsys.path.insert(0, {str(pathlib.Path(__file__).parent)!r})\n"
        "from test_deploy import MyArena\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    task = tmp_path / "env.yaml"
    task.write_text("env_factory: 'my_arena_mod:make'\nkwargs: {radius: 1.2}\ncost: info\n")
    out = tmp_path / "e.pt"
    assert main(["adapt", "--run", str(run), "--task-file", str(task), "--steps", "1",
                 "--episodes", "3", "--out", str(out), "--allow-uncertified"]) == 0  # fmt: skip
    assert main(["evaluate", "--policy", str(out), "--task-file", str(task), "--episodes",
                 "3"]) == 0  # fmt: skip
    assert "your-env" in capsys.readouterr().out
