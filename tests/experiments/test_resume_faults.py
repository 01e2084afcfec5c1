"""Never lose work: SIGKILL and resume, Ctrl-C, corrupted and malicious checkpoints, and faults
(NaN environments, no safe policy, dying workers) reported as one line with their exit code.

A resumed run must reproduce the uninterrupted run's metrics on every key that does not end in
``_seconds`` (timings are the only figures allowed to differ).
"""

from __future__ import annotations

import json
import os
import pickle
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from safemeta import tasks as T
from safemeta.cli import main
from safemeta.errors import UserError
from safemeta.experiments.run import load_checkpoint
from safemeta.tasks.navigation import PointCircle

ITERATIONS = 6
TINY = f"""
tasks: point-circle
task_overrides: {{horizon: 30}}
iterations: {ITERATIONS}
tasks_per_iteration: 2
episodes_per_task: 3
checkpoint: {{every: 2, keep: 2}}
test: {{num_tasks: 2, steps: 1, explore_episodes: 2, eval_episodes: 2}}
"""


def strip(run: Path) -> list[dict]:
    """The run's metrics without the timing keys."""
    return [
        {k: v for k, v in json.loads(line).items() if not k.endswith("_seconds")}
        for line in (run / "metrics.jsonl").read_text().splitlines()
    ]


def count_lines(path: Path) -> int:
    try:
        return len(path.read_text().splitlines())
    except FileNotFoundError:
        return 0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(config path, metrics of the uninterrupted run, its run directory)."""
    root = tmp_path_factory.mktemp("reference")
    cfg = root / "tiny.yaml"
    cfg.write_text(TINY)
    run = root / "full"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    metrics = strip(run)
    assert [m["iteration"] for m in metrics] == list(range(ITERATIONS))
    return cfg, metrics, run


def start_run(cfg: Path, run: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen(
        [sys.executable, "-m", "safemeta", "train", "--config", str(cfg), "--out", str(run)]
        + ["--no-test", *extra],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )


def wait_for_lines(proc: subprocess.Popen, path: Path, k: int, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while count_lines(path) < k:
        if proc.poll() is not None:
            pytest.fail(f"the run ended (code {proc.returncode}) early: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {k} metric lines after {timeout} s")
        time.sleep(0.01)


# --- SIGKILL / SIGINT -------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["local", "process"])
def test_sigkill_at_a_random_iteration_then_resume_matches(tmp_path, tiny, backend):
    cfg, reference, _ = tiny
    seed = random.SystemRandom().randrange(2**32)
    rng = random.Random(seed)
    k, delay = rng.randint(1, ITERATIONS - 2), rng.uniform(0.0, 0.05)
    run = tmp_path / "killed"
    proc = start_run(cfg, run, "--backend", backend, "--workers", "2")
    wait_for_lines(proc, run / "metrics.jsonl", k)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    killed_at = count_lines(run / "metrics.jsonl")
    # resume on the local back-end: the sampler state means the same on every back-end
    assert main(["train", "--resume", str(run), "--no-test", "--backend", "local"]) == 0
    assert strip(run) == reference, f"seed {seed}: killed after {killed_at} metric lines"


@pytest.mark.parametrize("backend", ["local", "process"])
def test_ctrl_c_saves_and_exits_130_and_resume_matches(tmp_path, tiny, backend):
    cfg, reference, _ = tiny
    seed = random.SystemRandom().randrange(2**32)
    rng = random.Random(seed)
    k, delay = rng.randint(1, ITERATIONS - 2), rng.uniform(0.0, 0.05)
    run = tmp_path / "interrupted"
    proc = start_run(cfg, run, "--backend", backend, "--workers", "2")
    wait_for_lines(proc, run / "metrics.jsonl", k)
    time.sleep(delay)  # usually lands in the middle of an iteration
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert "interrupted: saved a checkpoint" in err
    done = count_lines(run / "metrics.jsonl")
    state = load_checkpoint(run)
    assert state is not None and state["iteration"] == done - 1, (seed, done, err)
    assert main(["train", "--resume", str(run), "--no-test"]) == 0
    assert strip(run) == reference, f"seed {seed}: interrupted after {done} metric lines"


def test_resume_truncates_metrics_written_after_the_last_checkpoint(tmp_path, tiny):
    """A killed run can have written metric lines (and half a line) past its checkpoint."""
    cfg, reference, _ = tiny
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    ckpts = sorted((run / "checkpoints").glob("ckpt-*.pt"))
    assert [p.name for p in ckpts] == ["ckpt-000003.pt", "ckpt-000005.pt"]
    ckpts[-1].unlink()  # as if killed after iteration 5's metrics, before its checkpoint
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 6, "branch": "obj')  # a half-written line
    assert main(["train", "--resume", str(run), "--no-test"]) == 0
    assert strip(run) == reference


# --- checkpoints ------------------------------------------------------------------------------
def test_corrupted_latest_checkpoint_is_skipped_with_a_warning(tmp_path, tiny, capsys):
    cfg, reference, _ = tiny
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    latest = run / "checkpoints" / "ckpt-000005.pt"
    data = bytearray(latest.read_bytes())
    data[len(data) // 2 : len(data) // 2 + 64] = os.urandom(64)  # flipped bytes mid-file
    latest.write_bytes(bytes(data[: len(data) - 100]))  # and a truncated tail
    with pytest.warns(UserWarning, match=r"ckpt-000005\.pt is unreadable.*earlier ckpt-000003"):
        state = load_checkpoint(run)
    assert state["iteration"] == 3
    assert main(["train", "--resume", str(run), "--no-test"]) == 0
    said = [x for x in capsys.readouterr().err.splitlines() if "ckpt-000005.pt" in x]
    assert len(said) == 1 and said[0].startswith("safemeta: warning: checkpoint ckpt-000005.pt")
    assert strip(run) == reference  # iterations 4 and 5 ran again, identically


class _Evil:
    """Unpickling this would create a directory (a stand-in for arbitrary code)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


def test_malicious_checkpoint_is_refused_never_executed(tmp_path, tiny):
    _, reference, full = tiny
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.yaml", "metrics.jsonl"):
        (run / name).write_bytes((full / name).read_bytes())
    (run / "checkpoints").mkdir()
    good = full / "checkpoints" / "ckpt-000005.pt"
    (run / "checkpoints" / good.name).write_bytes(good.read_bytes())
    pwned = tmp_path / "pwned"
    # a plain pickle and a torch zip archive, both carrying code, named as newer checkpoints
    (run / "checkpoints" / "ckpt-000009.pt").write_bytes(pickle.dumps(_Evil(pwned)))
    torch.save(
        {"format": "safemeta-checkpoint-1", "iteration": 8, "learner": _Evil(pwned)},
        run / "checkpoints" / "ckpt-000008.pt",
    )
    with pytest.warns(UserWarning) as record:
        state = load_checkpoint(run)
    assert not pwned.exists()
    assert state["iteration"] == 5
    messages = " ".join(str(w.message) for w in record)
    assert "ckpt-000009.pt" in messages and "ckpt-000008.pt" in messages
    ours = [w for w in record if "ckpt-" in str(w.message)]
    assert len(ours) == 1  # one warning names both skipped files and the one used
    assert main(["train", "--resume", str(run), "--no-test"]) == 0
    assert not pwned.exists()
    assert strip(run) == reference


def test_no_readable_checkpoint_refuses_to_restart_silently(tmp_path, tiny, capsys):
    _, _, full = tiny
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.yaml").write_bytes((full / "config.yaml").read_bytes())
    (run / "metrics.jsonl").write_bytes((full / "metrics.jsonl").read_bytes())
    (run / "checkpoints" / "ckpt-000005.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="its only checkpoint is unreadable.*no earlier"):
        load_checkpoint(run)
    assert main(["train", "--resume", str(run), "--no-test"]) == 2
    err = capsys.readouterr().err
    assert "its only checkpoint is unreadable" in err and len(err.strip().splitlines()) == 1
    assert (run / "metrics.jsonl").read_bytes() == (full / "metrics.jsonl").read_bytes()


# --- back-ends through the CLI ----------------------------------------------------------------
def test_train_on_the_process_backend_gives_the_local_metrics(tmp_path, tiny):
    cfg, reference, _ = tiny
    run = tmp_path / "proc"
    argv = ["train", "--config", str(cfg), "--out", str(run), "--no-test"]
    assert main([*argv, "--backend", "process", "--workers", "2"]) == 0
    assert strip(run) == reference
    assert "backend: process" in (run / "config.yaml").read_text()


def test_ray_backend_without_ray_is_a_one_line_user_error(tmp_path, tiny, monkeypatch, capsys):
    cfg, _, _ = tiny
    monkeypatch.setitem(sys.modules, "ray", None)
    rc = main(["train", "--config", str(cfg), "--out", str(tmp_path / "r"), "--backend", "ray"])
    err = capsys.readouterr().err
    assert rc == 2 and "pip install 'safemeta[ray]'" in err
    assert len(err.strip().splitlines()) == 1


# --- faults: one line, documented exit codes ----------------------------------------------------
class _SignalEnv:
    """Wraps a navigation env: NaN reward at step ``nan_at`` (copy 0), or a constant cost."""

    def __init__(self, env, mode: str, nan_at: int, main_pid: int):
        self.env, self.mode, self.nan_at, self.main_pid = env, mode, nan_at, main_pid
        self.num_envs, self.obs_dim, self.act_dim = env.num_envs, env.obs_dim, env.act_dim
        self.num_costs = env.num_costs
        self.t = 0

    def reset(self, seed=None):
        self.t = 0
        return self.env.reset(seed)

    def step(self, actions):
        self.t += 1
        obs, rew, cost, term, trunc, info = self.env.step(actions)
        if self.mode == "nan" and self.t == self.nan_at:
            rew = rew.copy()
            rew[0] = np.inf
        elif self.mode == "const-cost":
            cost = np.ones_like(cost)  # every policy violates alike: no safe policy exists
        elif self.mode == "kill" and os.getpid() != self.main_pid:
            os.kill(os.getpid(), signal.SIGKILL)
        return obs, rew, cost, term, trunc, info

    def close(self):
        self.env.close()


class SignalCircle(PointCircle):
    """point-circle with a misbehaving environment (see :class:`_SignalEnv`)."""

    def __init__(self, mode: str = "nan", nan_at: int = 7, **kw):
        super().__init__(**kw)
        self.mode, self.nan_at, self.main_pid = mode, nan_at, os.getpid()

    def make_env(self, task, num_envs, seed=None):
        return _SignalEnv(super().make_env(task, num_envs, seed), self.mode, self.nan_at, 0)

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        env = super().make_batch_env(tasks, envs_per_task, seed)
        return _SignalEnv(env, self.mode, self.nan_at, self.main_pid)


@pytest.fixture()
def fault_family():
    names = []

    def register(mode: str, **kw) -> str:
        name = f"test-{mode}-circle"
        T.register(name, lambda **o: SignalCircle(mode, **{**kw, **o}), overwrite=True)
        names.append(name)
        return name

    yield register


def run_cli(tmp_path, config: str, capsys, *extra: str) -> tuple[int, str]:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(config)
    rc = main(["train", "--config", str(cfg), "--out", str(tmp_path / "run"), "--no-test", *extra])
    return rc, capsys.readouterr().err


def test_nan_environment_exits_3_naming_task_step_and_signal(tmp_path, fault_family, capsys):
    name = fault_family("nan", nan_at=7)
    rc, err = run_cli(
        tmp_path,
        f"tasks: {name}\ntask_overrides: {{horizon: 20}}\niterations: 2\n"
        "tasks_per_iteration: 2\nepisodes_per_task: 2\n",
        capsys,
    )
    assert rc == 3, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "safemeta: environment error:" in err
    assert "task 'train-0'" in err and "reward = inf at step 7" in err


def test_no_safe_policy_exits_4_as_assumption_1(tmp_path, fault_family, capsys):
    name = fault_family("const-cost")
    rc, err = run_cli(
        tmp_path,
        f"tasks: {name}\ntask_overrides: {{horizon: 20}}\niterations: 10\n"
        "tasks_per_iteration: 2\nepisodes_per_task: 2\nmeta: {infeasible_patience: 2}\n",
        capsys,
    )
    assert rc == 4, err
    # one line for the failure; the iterations before it printed one progress line each, and
    # the stalled-steps warning may name the cause early (every step here is a recovery step)
    lines = err.strip().splitlines()
    errors = [x for x in lines if not x.startswith(("iter ", "safemeta: warning:"))]
    assert len(errors) == 1 and "Assumption 1" in errors[0] and "Traceback" not in err
    metrics = strip(tmp_path / "run")
    assert len(metrics) == 2 and all(m["branch"] == "constraint" for m in metrics)
    # the finished iterations were checkpointed (the default checkpoint.every is 10)
    assert load_checkpoint(tmp_path / "run")["iteration"] == 1


def test_worker_dying_twice_exits_5(tmp_path, capsys):
    T.register("test-kill-circle", lambda **o: SignalCircle("kill", **o), overwrite=True)
    import warnings

    with warnings.catch_warnings():  # as outside pytest (which makes it an error): shown
        warnings.simplefilter("default", RuntimeWarning)
        rc, err = run_cli(
            tmp_path,
            "tasks: test-kill-circle\ntask_overrides: {horizon: 10}\niterations: 1\n"
            "tasks_per_iteration: 2\nepisodes_per_task: 1\n",
            capsys,
            "--backend",
            "process",
            "--workers",
            "1",
        )
    assert rc == 5, err
    # the retry is a one-line warning (the CLI prints warnings so), the failure one line
    warning, error = err.strip().splitlines()
    assert warning.startswith("safemeta: warning: ") and "retrying" in warning
    assert error.startswith("safemeta: sampling worker failed:") and "twice" in error


@pytest.mark.parametrize(
    "yaml_text,message",
    [
        ("task_overrides: {gamma: 1.5}\n", "task_overrides.gamma"),
        ("task_overrides: {gamma: 0}\n", "task_overrides.gamma"),
        ("task_overrides: {thresholds: [1, 2]}\n", "task_overrides.thresholds"),
        ("task_overrides: {thresholds: [-1]}\n", "task_overrides.thresholds"),
        ("task_overrides: {thresholds: abc}\n", "task_overrides"),
        ("task_overrides: {horizon: 0}\n", "task_overrides.horizon"),
        ("task_overrides: {bogus: 1}\n", "task_overrides.bogus"),
        ("adaptation: {fixed: {kl_coef: -1}}\n", "adaptation.fixed.kl_coef"),
        ("meta: {max_kl: -0.01}\n", "meta.max_kl"),
        ("sampler: {backend: threads}\n", "sampler.backend"),
        ("sampler: {workers: 0}\n", "sampler.workers"),
        ("sampler: {workers: two}\n", "sampler.workers"),
        ("sampler: {address: auto}\n", "sampler.address"),
        ("sampler: {bogus: 1}\n", "sampler.bogus"),
    ],
)
def test_bad_values_exit_2_naming_the_key(tmp_path, capsys, yaml_text, message):
    rc, err = run_cli(tmp_path, yaml_text + "iterations: 0\n", capsys)
    assert rc == 2, err
    assert message in err and len(err.strip().splitlines()) == 1
