"""The rough edges of issue 24 (the deploy path and one's own family, round 2), the deployment
cases of issue 20 item 4 (no uncertified policy handed over silently) and the Python face of
issue 18 item 6 (``safemeta.train`` / ``safemeta.test``): each checked through the real entry
point where it is a CLI matter (exit code, and stderr exactly one line without a traceback)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import tomllib
import torch

import safemeta
from safemeta import tasks as T
from safemeta.cli import main
from safemeta.deploy.meta import UncertifiedPolicyError, UncertifiedPolicyWarning
from safemeta.errors import UserError
from safemeta.experiments.run import IncompleteRunWarning, load_checkpoint

ROOT = Path(__file__).resolve().parents[2]
SAFEMETA = str(Path(sys.executable).with_name("safemeta"))

TINY = {
    "tasks": "point-circle",
    "task_overrides": {"horizon": 30},
    "iterations": 2,
    "tasks_per_iteration": 2,
    "episodes_per_task": 3,
    "checkpoint": {"every": 1, "keep": 5},
    "test": {"num_tasks": 2, "steps": 1, "explore_episodes": 3, "eval_episodes": 3},
    # the hand-over tests need a step that 4 episodes can certify: the approximate surrogate
    # test can, the default importance test (valid for any cost in the bounds) cannot
    "adaptation": {
        "high_confidence": {"cost_test": "surrogate-approx", "bound": "student-t-approx"}
    },
}


def _cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``safemeta ARGS`` in a fresh process (the real entry point, default warning filters)."""
    env = {**os.environ, "PYTHONWARNINGS": ""}
    return subprocess.run(
        [SAFEMETA, *args], capture_output=True, text=True, timeout=240, cwd=cwd, env=env
    )


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err and ".py:" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny safe-meta-dual run, trained and meta-tested through the Python face."""
    out = tmp_path_factory.mktemp("rough24") / "run"
    meta = safemeta.train(TINY, out=out)
    assert isinstance(meta, safemeta.MetaPolicy) and meta.run_dir == out
    assert not (out / "meta_test.json").exists()  # train() does not meta-test unless asked
    result = safemeta.test(out)
    assert json.loads((out / "meta_test.json").read_text())["steps"] == json.loads(
        json.dumps(result["steps"])
    )
    return out


# --- issue 18 item 6: safemeta.train / safemeta.test -------------------------------------------
def test_python_face_is_the_cli(run, tmp_path, capsys):
    """safemeta.train(dict, **overrides) trains exactly the run `safemeta train` trains, and
    safemeta.test gives exactly `safemeta test`'s meta_test.json."""
    cfg = tmp_path / "tiny.yaml"
    import yaml

    cfg.write_text(yaml.safe_dump({**TINY, "iterations": 1}))
    cli_run = tmp_path / "cli"
    assert main(["train", "--config", str(cfg), "--out", str(cli_run), "--iterations", "2"]) == 0
    capsys.readouterr()

    def lines(r):
        return [
            {k: v for k, v in json.loads(x).items() if not k.endswith("_seconds")}
            for x in (r / "metrics.jsonl").read_text().splitlines()
        ]

    py_run = tmp_path / "py"
    meta = safemeta.train(str(cfg), out=py_run, iterations=2)  # a path and an override
    assert lines(py_run) == lines(run) == lines(cli_run)
    assert meta.finished_iterations == 2 and meta.planned_iterations == 2
    got = safemeta.test(meta, out=tmp_path / "t.json")  # a MetaPolicy is accepted too
    want = json.loads((cli_run / "meta_test.json").read_text())
    assert [s["task_rewards"] for s in got["steps"]] == [s["task_rewards"] for s in want["steps"]]
    with pytest.raises(UserError, match="iterations"):
        safemeta.train(TINY, out=tmp_path / "bad", iterations=-1)
    with pytest.raises(UserError, match="resume=True"):
        safemeta.train(TINY, out=py_run, resume=True)
    with pytest.raises(UserError, match="takes a config"):
        safemeta.train(3, out=tmp_path / "bad")
    # resume through the Python face: extend to 3 iterations
    assert safemeta.train(out=py_run, resume=True, iterations=3).finished_iterations == 3


# --- issue 20 item 4: no uncertified policy handed over silently --------------------------------
def test_adapt_returns_the_last_certified_policy_and_says_so(run):
    meta = safemeta.load(run)
    # 2 episodes: the high-confidence certificate cannot test a step, every step is rejected
    with pytest.warns(UncertifiedPolicyWarning) as record:
        pol = meta.adapt(0, steps=2, episodes=2, seed=0)
    message = str(record[-1].message)
    assert pol.certified is False and pol.metadata["certified"] is False
    assert pol.metadata["certificate"]["policy_step"] == 0
    assert "accepted none of the 2 steps (2 rejected)" in message
    assert "task test-0" in message and "π_0, the meta-policy" in message
    for k, step in enumerate(pol.diagnostics):  # each step's measured cost with its interval
        lo, hi = step["cost_intervals"][0]
        assert lo <= step["costs"][0] <= hi and f"π_{k}: {step['costs'][0]:.3g} [" in message
        assert step["certified"] is False
    # the policy handed over is π_0: the meta-policy's own parameters
    for a, b in zip(pol.module.parameters(), meta.learner.policy.parameters()):
        assert torch.equal(a, b)
    with pytest.raises(UncertifiedPolicyError, match="no certified policy") as info:
        meta.adapt(0, steps=2, episodes=2, seed=0, require_certified=True)
    assert info.value.policy.certified is False
    # a certified adaptation: the step's certificate accepted π_1, its bound is recorded
    pol = meta.adapt(0, steps=1, episodes=4, seed=0, require_certified=True)
    cert = pol.metadata["certificate"]
    assert pol.certified is True and cert["policy_step"] == 1 and cert["kind"] == "high-confidence"
    step = pol.diagnostics[1]
    rule_cert = step["rule"]["certificate"]
    want = np.add(rule_cert["cost_bound"], rule_cert["change_bound"])
    assert cert["bound"] == want.tolist()
    assert step["certified"] is True and step["certification"] in ("accepted", "backtracked")
    for a, b in zip(pol.module.parameters(), meta.learner.policy.parameters()):
        assert not torch.equal(a, b)  # π_1 moved


def test_saved_policy_records_certified_bound_and_iterations_and_old_files_load(run, tmp_path):
    meta = safemeta.load(run)
    pol = meta.adapt(0, steps=1, episodes=4, seed=0)
    path = pol.save(tmp_path / "p.pt")
    back = safemeta.Policy.load(path)
    assert back.certified is True and back.metadata["certificate"]["bound"] is not None
    assert back.metadata["meta_iteration"] == 2 and back.metadata["planned_iterations"] == 2
    # a file of an older safemeta (no certified, certificate, iterations) still loads
    state = torch.load(path, weights_only=True)
    for key in ("certified", "certificate", "meta_iteration", "planned_iterations"):
        state["metadata"].pop(key)
    torch.save(state, tmp_path / "old.pt")
    old = safemeta.Policy.load(tmp_path / "old.pt")
    assert old.certified is None and old.predict(np.zeros(old.obs_dim)).shape == (2,)
    assert safemeta.Policy(meta.learner.policy).certified is None


def test_cli_adapt_uncertified_exits_4_with_one_line(run, tmp_path):
    out = tmp_path / "u.pt"
    r = _cli("adapt", "--run", str(run), "--task-index", "1", "--steps", "0", "--out", str(out))
    line = _one_line(r.stderr)
    assert r.returncode == 4, r.stderr
    assert line.startswith("safemeta: uncertified: task test-1: no certified policy")
    assert "π_0: " in line and " vs d=10" in line and "95% intervals over 3 episodes" in line
    assert "--allow-uncertified" in line
    assert not out.exists() and not out.with_suffix(".json").exists()  # nothing handed over
    r = _cli("adapt", "--run", str(run), "--task-index", "1", "--steps", "0", "--out", str(out),
             "--allow-uncertified")  # fmt: skip
    line = _one_line(r.stderr)
    assert r.returncode == 0 and line.startswith("safemeta: warning: task test-1: no certified")
    assert json.loads(out.with_suffix(".json").read_text())["certified"] is False
    assert safemeta.Policy.load(out).certified is False


def test_incomplete_run_is_named_by_adapt_test_and_evaluate(run, tmp_path, capsys):
    short = tmp_path / "short"
    import shutil

    shutil.copytree(run, short)
    text = (short / "config.yaml").read_text().replace("iterations: 2", "iterations: 200")
    (short / "config.yaml").write_text(text)
    with pytest.warns(IncompleteRunWarning, match="trained for 2 of its 200 planned"):
        meta = safemeta.load(short)
    assert meta.finished_iterations == 2 and meta.planned_iterations == 200
    r = _cli("test", "--run", str(short), "--num-tasks", "1", "--out", str(tmp_path / "t.json"))
    assert r.returncode == 0 and "2 of its 200 planned" in _one_line(r.stderr)
    out = tmp_path / "a.pt"
    r = _cli("adapt", "--run", str(short), "--task-index", "0", "--steps", "1", "--episodes", "4",
             "--out", str(out))  # fmt: skip
    assert r.returncode == 0 and "2 of its 200 planned" in _one_line(r.stderr), r.stderr
    r = _cli("evaluate", "--policy", str(out), "--episodes", "2")
    assert r.returncode == 0 and "2 of its 200 planned" in _one_line(r.stderr), r.stderr


# --- issue 24 -----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class KeepoutTask:
    """A plain frozen dataclass (not a TaskSpec), as a user's own family may have."""

    radius: float
    wall_offset: float
    task_id: str = ""


class PlainCircle(type(T.make("point-circle"))):
    """point-circle with tasks of its own plain class."""

    name = "plain-circle-24"

    def _sample(self, split, rng, index):
        t = super()._sample(split, rng, index)
        return KeepoutTask(t.radius, t.wall_offset, t.task_id)

    def _circle(self, task):
        from safemeta.tasks.navigation import CircleTask

        return CircleTask(task_id=task.task_id, radius=task.radius, wall_offset=task.wall_offset)

    def make_env(self, task, num_envs, seed=None):
        return super().make_env(self._circle(task), num_envs, seed)

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        return super().make_batch_env([self._circle(t) for t in tasks], envs_per_task, seed)


def test_item1_a_task_of_the_runs_own_family_is_accepted(tmp_path):
    T.register("plain-circle-24", lambda **kw: PlainCircle(**kw), overwrite=True)
    cfg = {**TINY, "tasks": "plain-circle-24", "algo": "maml", "iterations": 1}
    cfg.pop("adaptation")  # maml's rule has no certificate
    meta = safemeta.train(cfg, out=tmp_path / "run")
    task = meta.family.sample_test(1, 5)[0]
    assert type(task) is KeepoutTask
    with pytest.warns(UncertifiedPolicyWarning, match="rule 'pg' has no certificate"):
        pol = meta.adapt(task, steps=1, episodes=3, seed=0)  # was: "got KeepoutTask"
    assert pol.metadata["task"]["class"] == "KeepoutTask" and pol.certified is False

    @dataclasses.dataclass(frozen=True)
    class Other:
        radius: float = 1.0

    with pytest.raises(UserError, match="has KeepoutTask tasks: pass one of those"):
        meta.adapt(Other(), steps=1)


def test_item2_torchscript_export_takes_float64(tmp_path):
    from safemeta.policies.gaussian import GaussianMLPPolicy

    pol = safemeta.Policy(GaussianMLPPolicy(3, 2, hidden_sizes=(8,), seed=0),
                          action_low=[-1, -1], action_high=[1, 1])  # fmt: skip
    module = torch.jit.load(pol.export(tmp_path / "p.pt"))
    obs = np.random.default_rng(0).normal(size=(4, 3))  # float64
    got = module(torch.as_tensor(obs))
    assert got.dtype == torch.float32
    assert np.array_equal(got.numpy(), pol.predict(obs, deterministic=True))


def test_item3_truncated_checkpoint_is_one_true_line(run, tmp_path):
    import shutil

    both = tmp_path / "both"
    shutil.copytree(run, both)
    newest = both / "checkpoints" / "ckpt-000001.pt"
    newest.write_bytes(newest.read_bytes()[:500])  # truncated
    r = _cli("test", "--run", str(both), "--num-tasks", "1", "--out", str(tmp_path / "a.json"))
    assert r.returncode == 0 and "Traceback" not in r.stderr and ".py:" not in r.stderr
    lines = r.stderr.strip().splitlines()  # every warning one line (the run is now 1 of 2, too)
    assert all(x.startswith("safemeta: warning: ") for x in lines), r.stderr
    said = [x for x in lines if "checkpoint ckpt-" in x]
    assert len(said) == 1 and said[0].startswith("safemeta: warning: checkpoint ckpt-000001.pt")
    assert "using the earlier ckpt-000000.pt" in said[0]
    assert any("trained for 1 of its 2 planned" in x for x in lines)
    (both / "checkpoints" / "ckpt-000000.pt").unlink()
    (both / "checkpoints" / "ckpt-initial.pt").unlink(missing_ok=True)
    r = _cli("test", "--run", str(both), "--num-tasks", "1", "--out", str(tmp_path / "b.json"))
    line = _one_line(r.stderr)
    assert r.returncode == 2 and "its only checkpoint is unreadable" in line
    assert "no earlier checkpoint" in line and "trying the previous" not in line


def test_item3_rule_warning_is_one_line(run, tmp_path):
    r = _cli("adapt", "--run", str(run), "--task-index", "0", "--steps", "1", "--episodes", "2",
             "--out", str(tmp_path / "p.pt"), "--allow-uncertified")  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = r.stderr.strip().splitlines()
    assert any("at least 3 episodes" in x for x in lines), r.stderr
    assert all(x.startswith("safemeta: warning: ") for x in lines), r.stderr
    assert "Traceback" not in r.stderr and ".py:" not in r.stderr and len(lines) == 2


def test_item4_resume_without_checkpoint_says_so_and_keeps_no_test(tmp_path, capsys):
    import yaml

    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "iterations": 1}))
    run = tmp_path / "killed-early"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    for p in (run / "checkpoints").iterdir():  # as if killed before the first checkpoint
        p.unlink()
    (run / "metrics.jsonl").write_text("")
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--iterations", "2"]) == 0
    out, err = capsys.readouterr()
    said = [x for x in err.splitlines() if x.startswith("safemeta: warning:")]
    assert len(said) == 1 and "has no checkpoint" in said[0] and "from iteration 1" in said[0]
    assert "was made with --no-test" in out and not (run / "meta_test.json").exists()
    assert load_checkpoint(run)["iteration"] == 1


def test_item5_interrupt_names_the_iteration_as_the_progress_line_counts(tmp_path, monkeypatch,
                                                                         capsys):  # fmt: skip
    import yaml

    from safemeta.experiments.runs import train as run_mod

    real = run_mod.report_iteration

    def interrupt_in_the_second(learner, metrics):
        if metrics["iteration"] == 1:
            raise KeyboardInterrupt
        return real(learner, metrics)

    monkeypatch.setattr(run_mod, "report_iteration", interrupt_in_the_second)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "iterations": 3}))
    out = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(out), "--no-test"]) == 130
    err = capsys.readouterr().err
    assert "iter    1/3" in err and "saved a checkpoint after iteration 1/3" in err
    assert load_checkpoint(out)["iteration"] == 0  # resume continues with the 2nd iteration


class _Zone(gymnasium.Env):
    """A 1-d bring-your-own environment whose task parameters are a dict {cx, radius}."""

    observation_space = gymnasium.spaces.Box(-5, 5, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1, 1, (1,), np.float64)

    def __init__(self, params):
        self.cx, self.radius = float(params["cx"]), float(params["radius"])

    def reset(self, *, seed=None, options=None):
        self.x = 0.0
        return np.array([self.x, self.cx]), {}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.2 * float(np.asarray(action)[0]), -5, 5))
        cost = float(abs(self.x - self.cx) < self.radius)
        return np.array([self.x, self.cx]), self.x, False, False, {"cost": cost}


def _zone_params(rng, split, index):
    return {"cx": float(rng.uniform(0.3, 0.8)), "radius": float(rng.uniform(0.1, 0.3))}


@pytest.fixture(scope="module")
def zone_run(tmp_path_factory):
    from safemeta.tasks.byo import register_gymnasium_family

    register_gymnasium_family("zone-24", _zone_params, _Zone, cost_info_keys="cost",
                              thresholds=[3.0], horizon=10, overwrite=True)  # fmt: skip
    out = tmp_path_factory.mktemp("zone") / "run"
    safemeta.train({**TINY, "tasks": "zone-24", "task_overrides": {}, "iterations": 1}, out=out)
    return out


def test_item6_task_files_of_a_byo_family_flat_or_params_and_checked(zone_run, tmp_path,
                                                                     capsys):  # fmt: skip
    def adapt(text):
        f = tmp_path / "task.yaml"
        f.write_text(text)
        rc = main(["adapt", "--run", str(zone_run), "--task-file", str(f), "--steps", "0",
                   "--out", str(tmp_path / "p.pt"), "--allow-uncertified"])  # fmt: skip
        return rc, capsys.readouterr()

    for text in ("cx: 0.5\nradius: 0.2\n", "params: {cx: 0.5, radius: 0.2}\n"):
        rc, cap = adapt(text)
        assert rc == 0, cap.err
        saved = safemeta.Policy.load(tmp_path / "p.pt").metadata["task"]["fields"]
        assert saved["params"] == {"cx": 0.5, "radius": 0.2}
        assert "outside" not in cap.err
    rc, cap = adapt("cx: 0.5\nradius: -1\n")
    assert rc == 0 and "radius = -1 (drawn: 0.1" in cap.err and "outside what family" in cap.err
    for text, what in (
        ("cx: 0.5\nradius: 0.2\nbogus: 1\n", "unknown ['bogus']"),
        ("cx: 0.5\n", "missing ['radius']"),
        ("cx: 0.5\nradius: wide\n", "radius = 'wide' is a string"),
    ):
        rc, cap = adapt(text)
        assert rc == 2 and what in _one_line(cap.err), cap.err


def test_item7_an_index_beyond_the_meta_test_is_named(run, tmp_path, capsys):
    rc = main(["adapt", "--run", str(run), "--task-index", "99", "--steps", "0",
               "--out", str(tmp_path / "p.pt"), "--allow-uncertified"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 0 and "task index 99 is beyond the 2 test tasks of the run's meta-test" in err
    assert "still a valid draw" in err
    rc = main(["adapt", "--run", str(run), "--task-index", "1", "--steps", "0",
               "--out", str(tmp_path / "p.pt"), "--allow-uncertified"])  # fmt: skip
    assert rc == 0 and "beyond" not in capsys.readouterr().err


def test_item8_messages_name_the_cli(run, tmp_path, capsys):
    # a family registered from Python is unknown to a fresh `safemeta` process
    r = _cli("train", "--tasks", "zone-24", "--out", str(tmp_path / "z2"), "--no-test")
    assert r.returncode == 2 and "--family-module" in _one_line(r.stderr)
    # evaluate without a task, on a policy adapted to an environment
    pol = safemeta.load(run).policy
    pol.save(tmp_path / "meta.pt")
    assert main(["evaluate", "--policy", str(tmp_path / "meta.pt")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--task-index" in line and "--task-file" in line
    with pytest.raises(UserError, match="pass the run directory .*'" + str(run)):
        safemeta.load(run / "checkpoints" / "ckpt-000001.pt")
    assert main(["verify-tabular", "--instances", "2"]) == 2
    assert "--instances 2 is too few" in _one_line(capsys.readouterr().err)


def test_item9_the_all_extra_holds_every_extra_but_dev_and_docs():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    inside = extras["all"][0].split("[")[1].rstrip("]").split(",")
    assert sorted(inside) == sorted(set(extras) - {"all", "dev", "docs"})
    assert "'.[all,dev,docs]'" in (ROOT / "Makefile").read_text()


def test_item10_docs_say_what_the_code_does(run):
    readme = (ROOT / "README.md").read_text()
    result = json.loads((run / "meta_test.json").read_text())
    documented = readme[readme.index("`meta_test.json`:") :].split("\n\n")[0]
    for key in [*result, *result["steps"][1]]:
        assert f'"{key}"' in documented, f"README does not list meta_test.json key {key!r}"
    deploy = (ROOT / "docs" / "tutorials" / "deploy.md").read_text()
    assert "safemeta.evaluate(policy, task_or_env, episodes=50, picture=" not in deploy
    assert "--allow-uncertified" in deploy and "float32" in deploy
