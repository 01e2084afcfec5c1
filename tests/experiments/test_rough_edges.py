"""The rough edges a new user hit (issue 12), each fixed and checked here; and training logs."""

from __future__ import annotations

import csv
import json
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import tomllib

from safemeta import tasks as T
from safemeta.cli import main
from safemeta.errors import UserError
from safemeta.experiments.run import load_checkpoint, resolve_config

ROOT = Path(__file__).resolve().parents[2]
TINY = """
tasks: point-circle
task_overrides: {horizon: 30}
iterations: 2
tasks_per_iteration: 2
episodes_per_task: 3
checkpoint: {every: 1, keep: 5}
test: {num_tasks: 2, steps: 1, explore_episodes: 3, eval_episodes: 3}
"""


@pytest.fixture()
def tiny(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def _metrics(run: Path) -> list[dict]:
    return [
        {k: v for k, v in json.loads(x).items() if not k.endswith("_seconds")}
        for x in (run / "metrics.jsonl").read_text().splitlines()
    ]


# --- config: a task_family: section without tasks: ------------------------------------------------
def test_task_family_section_without_tasks_trains_that_family(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "examples"))
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "task_family:\n  factory: 'byo_point_1d:make_family'\n"
        "  kwargs: {kind: cost_fn, name: point-1d-edge, horizon: 20}\n"
    )
    assert resolve_config(str(cfg)).tasks == "point-1d-edge"
    cfg.write_text(cfg.read_text() + "  name: point-1d-edge\n")
    assert resolve_config(str(cfg)).tasks == "point-1d-edge"
    assert resolve_config(str(cfg), {"tasks": "point-circle"}).tasks == "point-circle"


# --- resume ---------------------------------------------------------------------------------------
def test_resume_refuses_run_defining_flags_and_extends_with_iterations(tmp_path, tiny, capsys):
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny), "--out", str(run), "--no-test"]) == 0
    capsys.readouterr()
    for extra in (["--tasks", "point-button"], ["--config", str(tiny)], ["--seed", "3"]):
        assert main(["train", "--resume", str(run), *extra]) == 2
        err = capsys.readouterr().err
        assert extra[0] in err and "refused" in err and len(err.strip().splitlines()) == 1
    assert main(["train", "--resume", str(run), "--iterations", "1", "--no-test"]) == 2
    assert "fewer than the 2 iterations" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--iterations", "3", "--no-test"]) == 0
    assert "iterations: 3" in (run / "config.yaml").read_text()
    # extending gives exactly the run trained for 3 iterations from the start
    full = tmp_path / "full"
    cfg3 = tmp_path / "three.yaml"
    cfg3.write_text(TINY.replace("iterations: 2", "iterations: 3"))
    assert main(["train", "--config", str(cfg3), "--out", str(full), "--no-test"]) == 0
    assert _metrics(run) == _metrics(full)


# --- a NaN from a bring-your-own family exits 3 ---------------------------------------------------
def test_nan_reward_of_a_byo_family_exits_3(tmp_path, capsys):
    from safemeta.tasks.byo import register_gymnasium_family

    class NanEnv:
        import gymnasium

        observation_space = gymnasium.spaces.Box(-1, 1, (2,), np.float64)
        action_space = gymnasium.spaces.Box(-1, 1, (1,), np.float64)

        def __init__(self, params):
            self.t = 0

        def reset(self, seed=None):
            self.t = 0
            return np.zeros(2), {}

        def step(self, action):
            self.t += 1
            r = float("nan") if self.t == 3 else 0.0
            return np.zeros(2), r, False, False, {"cost": 0.0}

    register_gymnasium_family(
        "nan-byo-edge", lambda rng, s, i: None, NanEnv, cost_info_keys="cost",
        thresholds=[1.0], horizon=5, overwrite=True,
    )  # fmt: skip
    cfg = tmp_path / "c.yaml"
    cfg.write_text("tasks: nan-byo-edge\niterations: 1\ntasks_per_iteration: 1\n")
    rc = main(["train", "--config", str(cfg), "--out", str(tmp_path / "r"), "--no-test"])
    err = capsys.readouterr().err
    assert rc == 3 and "environment error" in err and "reward nan" in err
    assert not (tmp_path / "r").exists()  # nothing finished: no husk of a run left


# --- help, list -----------------------------------------------------------------------------------
def test_list_algos_rules_families_and_help_lists_them(capsys):
    from safemeta.adaptation.base import rules
    from safemeta.meta.base import learners

    assert main(["list", "algos"]) == 0
    assert capsys.readouterr().out.split() == learners()
    assert main(["list", "rules"]) == 0
    assert capsys.readouterr().out.split() == rules()
    assert main(["list", "families"]) == 0
    families = capsys.readouterr().out
    assert main(["list"]) == 0 and capsys.readouterr().out == families
    for argv, names in ((["train", "--help"], learners()), (["compare", "--help"], rules())):
        with pytest.raises(SystemExit):
            main(argv)
        out = capsys.readouterr().out
        assert all(n in out.split("algorithms")[-1] + out for n in names)
        assert ", ".join(names) in out
    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    assert "(default: 50)" in capsys.readouterr().out  # defaults are shown


# --- test: --num-tasks, --out; Python-registered families -----------------------------------------
def test_test_num_tasks_and_out_keep_the_training_result(tmp_path, tiny, capsys):
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny), "--out", str(run)]) == 0
    trained = (run / "meta_test.json").read_text()
    other = tmp_path / "other.json"
    assert main(["test", "--run", str(run), "--num-tasks", "1", "--out", str(other)]) == 0
    assert (run / "meta_test.json").read_text() == trained
    assert len(json.loads(other.read_text())["tasks"]) == 1
    assert main(["test", "--run", str(run), "--tasks", "3", "--out", str(other)]) == 0  # old flag
    assert len(json.loads(other.read_text())["tasks"]) == 3
    assert f"wrote {other}" in capsys.readouterr().out


MODULE = """
import safemeta.tasks
from safemeta.tasks.navigation import PointCircle

def make_edge_family(**kw):
    return PointCircle(**{"horizon": 20, **kw})

safemeta.tasks.register("edge-py-family", make_edge_family, overwrite=True)
"""


def _python(tmp_path, code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip


def test_a_family_registered_from_python_reopens_with_safemeta_test(tmp_path):
    (tmp_path / "edge_mod.py").write_text(MODULE)
    train = """
    import edge_mod
    from safemeta.experiments.run import resolve_config, train
    cfg = resolve_config(None, {"tasks": "edge-py-family", "iterations": 1,
        "tasks_per_iteration": 1, "episodes_per_task": 3,
        "test": {"num_tasks": 1, "steps": 1, "explore_episodes": 3, "eval_episodes": 3}})
    train(cfg, "run", verbose=False)
    """
    assert _python(tmp_path, train).returncode == 0
    assert "module: edge_mod" in (tmp_path / "run" / "config.yaml").read_text()
    test = _python(
        tmp_path, "from safemeta.cli import main; raise SystemExit(main(['test', '--run', 'run']))"
    )
    assert test.returncode == 0, test.stderr
    # registered in __main__ (a script): not importable, so a clear message and --family-module
    script = MODULE.replace("edge-py-family", "edge-main-family") + textwrap.dedent(train).replace(
        "import edge_mod", ""
    ).replace("edge-py-family", "edge-main-family").replace('"run"', '"run2"')
    assert _python(tmp_path, script).returncode == 0
    cli = "from safemeta.cli import main; raise SystemExit(main(['test', '--run', 'run2'%s]))"
    bad = _python(tmp_path, cli % "")
    assert bad.returncode == 2 and "--family-module" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    (tmp_path / "edge_main_mod.py").write_text(MODULE.replace("edge-py-family", "edge-main-family"))
    good = _python(tmp_path, cli % ", '--family-module', 'edge_main_mod'")
    assert good.returncode == 0, good.stderr


# --- files: umask, failed runs, checkpoint names --------------------------------------------------
def test_result_files_follow_the_umask(tmp_path):
    from safemeta._io import atomic_write_json

    old = os.umask(0o022)
    try:
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o644
        os.umask(0o077)
        atomic_write_json(tmp_path / "b.json", {"x": 1})
        assert stat.S_IMODE((tmp_path / "b.json").stat().st_mode) == 0o600
        os.chmod(tmp_path / "a.json", 0o640)
        atomic_write_json(tmp_path / "a.json", {"x": 2})  # an existing file keeps its mode
        assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640
    finally:
        os.umask(old)


def test_failed_and_empty_runs_leave_no_husk_and_no_negative_checkpoint(tmp_path, tiny, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY + "adaptation: {certification: plug-in, nonsense_key: 1}\n")
    run = tmp_path / "run"
    assert main(["train", "--config", str(bad), "--out", str(run), "--no-test"]) == 2
    assert not run.exists()
    zero = tmp_path / "zero.yaml"
    zero.write_text(TINY.replace("iterations: 2", "iterations: 0"))
    assert main(["train", "--config", str(zero), "--out", str(run), "--no-test"]) == 0
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["ckpt-initial.pt"]
    assert load_checkpoint(run)["iteration"] == -1
    # resuming an empty run to 2 iterations writes ckpt-000000/1 after the initial state
    assert main(["train", "--resume", str(run), "--iterations", "2", "--no-test"]) == 0
    assert load_checkpoint(run)["iteration"] == 1
    assert all("--" not in p.name for p in (run / "checkpoints").iterdir())


# --- demo --config --------------------------------------------------------------------------------
def test_demo_takes_a_config(tmp_path, capsys):
    cfg = tmp_path / "demo.yaml"
    cfg.write_text(
        "tasks: point-circle\ntask_overrides: {horizon: 20}\niterations: 1\n"
        "tasks_per_iteration: 1\nepisodes_per_task: 3\n"
        "test: {num_tasks: 1, steps: 1, explore_episodes: 3, eval_episodes: 3}\n"
    )
    out = tmp_path / "demo"
    assert main(["demo", "--config", str(cfg), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "for 1 iterations" in text and "on 1 held-out tasks" in text
    report = (out / "report.md").read_text()
    assert "## Training" in report and "training_cost.png" in report


# --- register() checks a family -------------------------------------------------------------------
class _Space:
    def __init__(self, n):
        self.shape, self.low, self.high = (n,), -np.ones(n), np.ones(n)


class GymStyleFamily:
    """Not a TaskFamily: Gymnasium-style single spaces, no make_batch_env, an env without close."""

    name = "gym-style-edge"
    single_observation_space = _Space(3)
    single_action_space = _Space(2)
    thresholds = [1.0]
    horizon = 4
    gamma = 0.9

    def _sample(self, split, rng, index):
        return T.TaskSpec(task_id=f"{split}-{index}")

    def make_env(self, task, num_envs, seed=None):
        return _NoCloseEnv(num_envs)


class _NoCloseEnv:
    obs_dim, act_dim, num_costs = 3, 2, 1

    def __init__(self, n):
        self.num_envs, self.t = n, 0

    def reset(self, seed=None):
        self.t = 0
        return np.zeros((self.num_envs, 3))

    def step(self, actions):
        self.t += 1
        n = self.num_envs
        z = np.zeros(n, bool)
        return np.zeros((n, 3)), np.ones(n), np.zeros((n, 1)), z, z | (self.t >= 4), {}


def test_register_checks_families_and_accepts_single_spaces():
    class NoActDim:
        obs_dim, thresholds, horizon, gamma = 3, [1.0], 10, 0.99

        def make_env(self, *a):
            return None

    with pytest.raises(UserError, match=r"missing: act_dim \(or single_action_space\), sample"):
        T.register("edge-bad", NoActDim, overwrite=True)
    T.register("edge-bad-factory", lambda **kw: NoActDim(), overwrite=True)
    with pytest.raises(UserError, match="missing: act_dim"):
        T.make("edge-bad-factory")
    with pytest.raises(UserError, match="not a family object"):
        T.register("edge-obj", T.make("point-circle"), overwrite=True)
    T.register("gym-style-edge", GymStyleFamily, overwrite=True)
    fam = T.make("gym-style-edge")
    assert (fam.obs_dim, fam.act_dim, fam.num_costs) == (3, 2, 1)
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.sampler import Sampler

    with Sampler(fam, 2, seed=0) as sampler:
        (batch,) = sampler.sample(fam.sample_train(1, 0), GaussianMLPPolicy(3, 2))
    assert batch.episode_rewards(1.0).tolist() == [4.0, 4.0]


# --- plots ----------------------------------------------------------------------------------------
def test_plot_labels_and_integer_step_ticks(tmp_path):
    from safemeta.experiments import report

    assert report.cost_label("cost") == "cost" and report.cost_label("wall") == "wall cost"
    plt = report._plt()
    fig, ax = plt.subplots()
    ax.plot([0, 1, 2], [1, 2, 3])
    report._integer_steps(ax)
    fig.canvas.draw()
    ticks = [t for t in ax.get_xticks() if 0 <= t <= 2]
    assert ticks and all(float(t).is_integer() for t in ticks)
    plt.close(fig)


# --- packaging and README -------------------------------------------------------------------------
def test_license_is_an_spdx_string_and_readme_says_how_to_get_the_cpu_torch():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert data["project"]["license"] == "MIT"
    assert {"onnx", "tensorboard", "video"} <= set(data["project"]["optional-dependencies"])
    readme = (ROOT / "README.md").read_text()
    assert "--index-url https://download.pytorch.org/whl/cpu" in readme


# --- watching training: CSV, TensorBoard, progress lines, report ----------------------------------
def test_training_writes_csv_tensorboard_progress_lines_and_a_report(tmp_path, tiny, capsys):
    run = tmp_path / "run"
    assert main(["train", "--config", str(tiny), "--out", str(run), "--no-test",
                 "--tensorboard"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    progress = [x for x in err.splitlines() if x.startswith("iter ")]
    assert [x.split()[1] for x in progress] == ["1/2", "2/2"]  # stderr is not a terminal
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == [m["iteration"] for m in lines]
    for r, m in zip(rows, lines):
        assert float(r["meta_reward_mean"]) == pytest.approx(m["meta_reward_mean"])
        assert float(r["meta_cost_max/wall"]) == pytest.approx(m["meta_cost_max"][0])
        assert float(r["certification/accepted"]) == m["certification"]["accepted"]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run / "tensorboard"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert "reward/meta_reward_mean" in tags and "cost/meta_cost_max/wall" in tags
    assert "safety/certification/accepted" in tags
    values = [e.value for e in acc.Scalars("reward/meta_reward_mean")]
    assert values == pytest.approx([m["meta_reward_mean"] for m in lines], rel=1e-6)
    report = (run / "report.md").read_text()
    for png in ("training_reward.png", "training_cost.png", "training_safety.png"):
        assert png in report and (run / png).stat().st_size > 5000
    assert "2 meta-iterations" in report
