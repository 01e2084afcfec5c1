"""Sampler back-ends: the same seed gives the same batches, bit for bit, on local, process and
Ray; worker deaths are survived; errors from workers name the task, step and signal.

The Ray tests share one local cluster (the module-scoped ``ray_cluster`` fixture) and skip, with
the reason printed, when Ray is not installed. The multi-node cluster tests are in
``test_ray_cluster.py``.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from safemeta import tasks as T
from safemeta.errors import EnvironmentSignalError, MissingExtraError, UserError
from safemeta.policies import GaussianMLPPolicy
from safemeta.rollouts import Sampler, SamplerBackend
from safemeta.rollouts.backends import WorkerError, make_sampler, split_tasks
from safemeta.tasks.navigation import PointCircle

FIELDS = ("obs", "actions", "log_probs", "rewards", "costs", "mask")

try:
    import mujoco  # noqa: F401

    HAS_MUJOCO = True
except ImportError:
    HAS_MUJOCO = False

try:
    import ray

    HAS_RAY = True
except ImportError:
    HAS_RAY = False

needs_ray = pytest.mark.skipif(
    not HAS_RAY, reason="ray is not installed (pip install 'safemeta[ray]'): Ray tests skipped"
)


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert (x.task_index, x.task_id, x.gamma) == (y.task_index, y.task_id, y.gamma)
        assert x.task == y.task
        for f in FIELDS:
            u, v = getattr(x, f), getattr(y, f)
            assert u.dtype == v.dtype and u.shape == v.shape, f
            assert torch.equal(u, v), f"{f} of task {x.task_index} differs"


def policies(family, n, seed=0):
    return [
        GaussianMLPPolicy(family.obs_dim, family.act_dim, hidden_sizes=(16,), seed=seed + i)
        for i in range(n)
    ]


def call_modes(family, tasks):
    """(policies, kwargs) pairs covering the sampler's three forward paths and its options."""
    pols = policies(family, len(tasks), seed=3)
    mixed = [pols[0], pols[1]] * len(tasks)
    return [
        (pols[0], {}),  # one policy: one forward on all copies
        (pols, {}),  # one policy per task: the stacked actor
        (mixed[: len(tasks)], {}),  # repeated objects: per-policy groups
        (pols[0], {"deterministic": True}),
        (pols, {"seed": 12345}),
    ]


# --- families used by the fault tests (module level: workers import them by name) -------------
class _FaultEnv:
    """Wraps a navigation env; at step ``at`` it kills its own process (not the test's) or
    returns NaN in the reward of copy 1."""

    def __init__(self, env, mode: str, at: int, marker: str, main_pid: int):
        self.env, self.mode, self.at, self.marker, self.main_pid = env, mode, at, marker, main_pid
        self.num_envs, self.obs_dim, self.act_dim = env.num_envs, env.obs_dim, env.act_dim
        self.num_costs = env.num_costs
        self.t = 0

    def reset(self, seed=None):
        self.t = 0
        return self.env.reset(seed)

    def step(self, actions):
        self.t += 1
        out = list(self.env.step(actions))
        if self.t == self.at:
            if self.mode == "nan":
                out[1] = out[1].copy()
                out[1][1] = np.nan
            elif os.getpid() != self.main_pid and (
                self.mode == "kill-always" or not os.path.exists(self.marker)
            ):
                Path(self.marker).touch()
                os.kill(os.getpid(), signal.SIGKILL)
        return tuple(out)

    def close(self):
        self.env.close()


class FaultyCircle(PointCircle):
    """point-circle whose task of radius ``bad_radius`` misbehaves (see :class:`_FaultEnv`)."""

    def __init__(self, mode: str, bad_radius: float = -1.0, marker: str = "", at: int = 3):
        super().__init__(horizon=12)
        self.mode, self.bad_radius, self.marker, self.at = mode, bad_radius, marker, at
        self.main_pid = os.getpid()

    def make_env(self, task, num_envs, seed=None):
        env = super().make_env(task, num_envs, seed)
        if task.radius == self.bad_radius:
            return _FaultEnv(env, self.mode, self.at, self.marker, self.main_pid)
        return env

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        return T.TaskFamily.make_batch_env(self, tasks, envs_per_task, seed)


# --- pure helpers --------------------------------------------------------------------------------
def test_split_tasks_is_contiguous_and_balanced():
    assert split_tasks(5, 2) == [(0, 3), (3, 5)]
    assert split_tasks(1, 4) == [(0, 1)]
    assert split_tasks(8, 3) == [(0, 3), (3, 6), (6, 8)]
    for k in range(1, 12):
        for w in range(1, 5):
            parts = split_tasks(k, w)
            assert parts[0][0] == 0 and parts[-1][1] == k
            assert all(a < b for a, b in parts)
            assert all(p[1] == q[0] for p, q in zip(parts, parts[1:]))
            sizes = [b - a for a, b in parts]
            assert max(sizes) - min(sizes) <= 1


def test_make_sampler_checks_its_arguments():
    fam = T.make("point-circle", horizon=10)
    assert isinstance(make_sampler(fam, 2, seed=1), Sampler)
    with pytest.raises(UserError, match="unknown sampler back-end"):
        make_sampler(fam, 2, backend="threads")
    with pytest.raises(UserError, match="only used by the ray back-end"):
        make_sampler(fam, 2, backend="process", address="auto")
    with pytest.raises(UserError, match="workers must be a positive integer"):
        make_sampler(fam, 2, backend="process", workers=0)


def test_ray_backend_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` fail
    fam = T.make("point-circle", horizon=10)
    with pytest.raises(MissingExtraError, match=r"pip install 'safemeta\[ray\]'"):
        make_sampler(fam, 2, backend="ray", workers=1)


# --- the process back-end ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "name,overrides,workers",
    [
        ("point-circle", {"horizon": 30}, 2),  # native batch env vs per-task envs
        ("car-circle-hazard", {"horizon": 30}, 3),  # two costs; uneven parts
        # known bug (found at stop 28): the exact families' native batch envs (TabularVecEnv,
        # BanditVecEnv) draw from one generator across all tasks instead of the per-task
        # seeding the workers use, so the process back-end's batches differ from the local
        # ones; fixing it changes these families' local batches (and every published number
        # measured on them), so it waits for its own decision. Strict: it fails once fixed.
        pytest.param(
            "tabular-cmdp",
            {},
            2,
            marks=pytest.mark.xfail(strict=True, reason="native batch env not per-task seeded"),
        ),
        pytest.param(
            "context-bandit",
            {},
            2,
            marks=pytest.mark.xfail(strict=True, reason="native batch env not per-task seeded"),
        ),
        pytest.param(
            "humanoid-dir",
            {"horizon": 40},
            2,  # MuJoCo; the humanoid falls: episodes end early, at different steps
            marks=pytest.mark.skipif(not HAS_MUJOCO, reason="needs the mujoco extra"),
        ),
    ],
)
def test_process_backend_equals_local_bit_for_bit(name, overrides, workers):
    fam = T.make(name, **overrides)
    tasks = fam.sample_train(5, seed=2)
    local = Sampler(fam, 3, seed=11)
    proc = make_sampler(fam, 3, seed=11, backend="process", workers=workers)
    try:
        assert isinstance(proc, SamplerBackend)
        uneven = False
        for pols, kw in call_modes(fam, tasks):
            expected = local.sample(tasks, pols, **kw)
            assert_same(expected, proc.sample(tasks, pols, **kw))
            lengths = [b.episode_lengths for b in expected]
            uneven |= len({int(x.max()) for x in lengths}) > 1  # parts end at different steps
        assert uneven or name != "humanoid-dir"  # the finished-copies path was exercised
        assert proc.state_dict() == local.state_dict() == {"seed": 11, "calls": 4}
        one = call_modes(fam, tasks)[0][0]
        assert_same(local.sample(tasks[:1], one), proc.sample(tasks[:1], one))  # K < workers
        timings = proc.last_timings
        assert timings["workers_used"] == 1 and timings["agent_steps"] > 0
        assert set(timings) >= {"sampling_seconds", "env_seconds", "policy_seconds"}
    finally:
        proc.close()
        local.close()


def test_process_sampler_state_resumes_on_another_backend():
    fam = T.make("point-circle", horizon=20)
    tasks = fam.sample_train(3, seed=0)
    pol = policies(fam, 1)[0]
    local = Sampler(fam, 2, seed=5)
    for _ in range(3):
        expected = local.sample(tasks, pol)
    proc = make_sampler(fam, 2, seed=0, backend="process", workers=2)
    try:
        replay = Sampler(fam, 2, seed=5)
        replay.sample(tasks, pol)
        replay.sample(tasks, pol)
        proc.load_state_dict(replay.state_dict())
        assert_same(expected, proc.sample(tasks, pol))
    finally:
        proc.close()


def test_shared_sampler_runs_on_the_same_workers_with_its_own_seed_and_episodes():
    fam = T.make("car-circle-hazard", horizon=20)
    tasks = fam.sample_train(3, seed=6)
    pols = policies(fam, 3, seed=1)
    proc = make_sampler(fam, 2, seed=4, backend="process", workers=2)
    try:
        shared = proc.share(3, seed=8)
        assert shared.backend == "process" and shared.episodes_per_task == 3
        own_local, shared_local = Sampler(fam, 2, seed=4), Sampler(fam, 3, seed=8)
        pids = proc.worker_pids()
        for _ in range(2):  # interleaved: each finds its own environments again
            assert_same(own_local.sample(tasks, pols), proc.sample(tasks, pols))
            assert_same(shared_local.sample(tasks, pols[0]), shared.sample(tasks, pols[0]))
        assert shared.state_dict() == {"seed": 8, "calls": 2} == shared_local.state_dict()
        assert proc.worker_pids() == pids  # no new worker processes
        shared.close()  # leaves the workers running
        assert_same(own_local.sample(tasks, pols), proc.sample(tasks, pols))
        again = proc.share(3, seed=8)
    finally:
        proc.close()
    with pytest.raises(UserError, match="closed"):
        again.sample(tasks, pols[0])
    local = Sampler(fam, 2, seed=4)
    assert isinstance(local.share(3, seed=8), Sampler)
    assert_same(
        local.share(3, seed=8).sample(tasks, pols), Sampler(fam, 3, seed=8).sample(tasks, pols)
    )


def test_process_worker_killed_between_calls_is_replaced():
    fam = T.make("point-circle", horizon=15)
    tasks = fam.sample_train(4, seed=1)
    pol = policies(fam, 1)[0]
    local = Sampler(fam, 2, seed=3)
    proc = make_sampler(fam, 2, seed=3, backend="process", workers=2)
    try:
        assert_same(local.sample(tasks, pol), proc.sample(tasks, pol))
        os.kill(proc.worker_pids()[1], signal.SIGKILL)
        with pytest.warns(RuntimeWarning, match=r"sampling worker 1 .*killed by SIGKILL"):
            got = proc.sample(tasks, pol)
        assert_same(local.sample(tasks, pol), got)
        assert proc.restarts == 1
    finally:
        proc.close()


def test_process_worker_dying_mid_call_is_retried_without_losing_results(tmp_path):
    marker = tmp_path / "died-once"
    fam = FaultyCircle("kill-once", bad_radius=-1.0, marker=str(marker))
    tasks = fam.sample_train(4, seed=0)
    fam.bad_radius = tasks[3].radius  # the task of the second worker
    pols = policies(fam, 4)
    local = Sampler(fam, 2, seed=9)
    proc = make_sampler(fam, 2, seed=9, backend="process", workers=2)
    try:
        with pytest.warns(RuntimeWarning, match=r"sampling worker 1 .*tasks 2\.\.3"):
            got = proc.sample(tasks, pols)
        assert marker.exists() and proc.restarts == 1
        assert_same(local.sample(tasks, pols), got)
    finally:
        proc.close()


def test_process_worker_dying_twice_raises_worker_error(tmp_path):
    fam = FaultyCircle("kill-always", bad_radius=-1.0, marker=str(tmp_path / "m"))
    tasks = fam.sample_train(2, seed=0)
    fam.bad_radius = tasks[0].radius
    proc = make_sampler(fam, 2, seed=0, backend="process", workers=2)
    try:
        with pytest.warns(RuntimeWarning, match="retrying"):
            with pytest.raises(WorkerError, match=r"died|killed.*twice.*train-0"):
                proc.sample(tasks, policies(fam, 1)[0])
    finally:
        proc.close()


def test_process_backend_reports_nan_with_the_local_message():
    fam = FaultyCircle("nan", bad_radius=-1.0, at=4)
    tasks = fam.sample_train(4, seed=0)
    fam.bad_radius = tasks[2].radius  # position 2: the second worker's first task
    pol = policies(fam, 1)[0]
    with pytest.raises(EnvironmentSignalError) as local_err:
        Sampler(fam, 2, seed=0).sample(tasks, pol)
    proc = make_sampler(fam, 2, seed=0, backend="process", workers=2)
    try:
        with pytest.raises(EnvironmentSignalError) as proc_err:
            proc.sample(tasks, pol)
    finally:
        proc.close()
    a, b = local_err.value, proc_err.value
    assert str(a) == str(b)
    assert (b.task_index, b.step, b.signal, b.episode) == (2, 4, "reward", 1)
    assert "task 2 of the call" in str(b) and "at step 4" in str(b)


def test_unpicklable_family_is_a_user_error():
    fam = T.make("point-circle", horizon=10)
    fam.hook = lambda: None  # a lambda does not pickle
    with pytest.raises(UserError, match="cannot be sent to worker processes"):
        make_sampler(fam, 2, backend="process", workers=1)


# --- the Ray back-end ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    """One private local Ray cluster (2 CPUs, loopback only) for this module's tests (module
    scope: ``test_ray_cluster.py`` connects this process to a multi-node cluster of its own)."""
    if not HAS_RAY:
        pytest.skip("ray is not installed (pip install 'safemeta[ray]'): Ray tests skipped")
    from safemeta.rollouts.backends.ray_backend import init_ray

    if ray.is_initialized():
        ray.shutdown()
    init_ray(None, 2)
    # the fault-test families live in this test module, which Ray workers cannot import
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


@needs_ray
def test_ray_cluster_is_local_and_loopback(ray_cluster):
    address = ray_cluster.get_runtime_context().gcs_address
    assert address.startswith("127.0.0.1:"), address
    assert ray_cluster.cluster_resources()["CPU"] == 2


@needs_ray
def test_ray_backend_equals_local_bit_for_bit(ray_cluster):
    fam = T.make("car-circle-hazard", horizon=25)
    tasks = fam.sample_train(3, seed=4)
    local = Sampler(fam, 2, seed=21)
    rs = make_sampler(fam, 2, seed=21, backend="ray", workers=2)
    try:
        assert rs.startup_seconds > 0 and rs.address.startswith("127.0.0.1:")
        for pols, kw in call_modes(fam, tasks):
            assert_same(local.sample(tasks, pols, **kw), rs.sample(tasks, pols, **kw))
        assert rs.state_dict() == local.state_dict()
    finally:
        rs.close()
    assert ray_cluster.is_initialized()  # a cluster it did not start is left running


@needs_ray
def test_ray_actor_dying_mid_call_is_replaced(ray_cluster, tmp_path):
    marker = tmp_path / "died-once"
    fam = FaultyCircle("kill-once", bad_radius=-1.0, marker=str(marker))
    tasks = fam.sample_train(2, seed=0)
    fam.bad_radius = tasks[0].radius
    pols = policies(fam, 2)
    rs = make_sampler(fam, 2, seed=9, backend="ray", workers=2)
    try:
        with pytest.warns(RuntimeWarning, match=r"sampling worker 0 \(Ray actor\) died"):
            got = rs.sample(tasks, pols)
        assert marker.exists() and rs.restarts == 1
        assert_same(Sampler(fam, 2, seed=9).sample(tasks, pols), got)
    finally:
        rs.close()


@needs_ray
def test_ray_backend_reports_nan(ray_cluster):
    fam = FaultyCircle("nan", bad_radius=-1.0, at=2)
    tasks = fam.sample_train(2, seed=0)
    fam.bad_radius = tasks[1].radius
    rs = make_sampler(fam, 2, seed=0, backend="ray", workers=2)
    try:
        with pytest.raises(EnvironmentSignalError, match=r"at step 2 \(task 1 of the call") as e:
            rs.sample(tasks, policies(fam, 1)[0])
    finally:
        rs.close()
    assert (e.value.task_index, e.value.step, e.value.signal) == (1, 2, "reward")


@needs_ray
def test_meta_test_on_ray_equals_local(ray_cluster):
    """The meta-test evaluator's episodes on Ray actors: the same result as locally."""
    from safemeta.config import from_dict
    from safemeta.experiments.config import TrainConfig
    from safemeta.experiments.run import build
    from safemeta.meta.evaluator import meta_test

    config = from_dict(
        TrainConfig,
        {"task_overrides": {"horizon": 30}, "policy": {"hidden_sizes": [16]}, "seed": 3},
    )
    family, learner, sampler = build(config)
    try:
        learner.iteration(family.sample_train(2, seed=0), 0)  # calibrates the margin
    finally:
        sampler.close()

    def strip_timings(result):
        return {k: v for k, v in result.items() if not k.endswith("_seconds")} | {
            "sampler_backend": None
        }

    tasks = family.sample_test(3, seed=1)
    kw = dict(steps=2, explore_episodes=4, eval_episodes=4, seed=5)
    local = meta_test(learner, family, tasks, **kw)
    on_ray = meta_test(learner, family, tasks, backend="ray", workers=2, **kw)
    assert on_ray["sampler_backend"] == "ray"
    assert strip_timings(on_ray) == strip_timings(local)
    assert ray_cluster.is_initialized()  # the module's cluster is left running


def test_docs_ray_page_python_snippets_run(tmp_path, monkeypatch):
    """docs/ray.md's runnable Python blocks (the docs snippet runner leaves this page to us)."""
    import re

    page = Path(__file__).resolve().parents[2] / "docs" / "ray.md"
    text = page.read_text(encoding="utf-8")
    blocks = re.findall(r"(<!-- snippet: skip[^\n]*-->\n)?```python\n(.*?)```", text, re.S)
    runnable = [code for skip, code in blocks if not skip]
    assert runnable, "docs/ray.md should show a runnable example"
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    for code in runnable:
        exec(compile(code, str(page), "exec"), namespace)  # noqa: S102 - our own docs
