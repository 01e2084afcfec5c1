"""A simulated multi-node Ray cluster on one machine (``ray.cluster_utils.Cluster``): training
goes on when a node is removed in the middle of a meta-iteration, and its results equal an
uninterrupted run's on every non-timing key; the sampler shrinks to the surviving actors and
grows back when a node joins.

The cluster is a head node with 1 CPU and one worker node with 1 CPU, so the two sampling actors
(one CPU each) run one per node. An environment running on the doomed node touches a marker
file at a given step and then waits; a watcher thread in the test sees the marker and removes
the node (its raylet and its worker processes are killed), so the node disappears while the
actor is in the middle of its part of a call. Skipped, with the reason, without Ray.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time

import pytest
import torch

from safemeta import tasks as T
from safemeta.config import from_dict
from safemeta.experiments.config import TrainConfig
from safemeta.experiments.run import load_checkpoint, train
from safemeta.policies import GaussianMLPPolicy
from safemeta.rollouts import Sampler
from safemeta.rollouts.backends import make_sampler
from safemeta.seeding import int_seed
from safemeta.tasks.navigation import PointCircle

ray = pytest.importorskip(
    "ray", reason="ray is not installed (pip install 'safemeta[ray]'): Ray cluster tests skipped"
)

FIELDS = ("obs", "actions", "log_probs", "rewards", "costs", "mask")
FAMILY = "node-fault-circle"


class _NodeFaultEnv:
    """Wraps a navigation env; on its ``resets``-th reset, at step ``at``, if it runs on the
    node ``doomed_node`` and ``marker`` does not exist yet, touches ``marker`` and waits (the
    test removes the node meanwhile, which kills this process)."""

    def __init__(self, env, doomed_node: str, marker: str, at: int, resets: int):
        self.env, self.doomed_node, self.marker = env, doomed_node, marker
        self.at, self.resets = at, resets
        self.num_envs, self.obs_dim, self.act_dim = env.num_envs, env.obs_dim, env.act_dim
        self.num_costs = env.num_costs
        self.t = self.reset_count = 0

    def reset(self, seed=None):
        self.t = 0
        self.reset_count += 1
        return self.env.reset(seed)

    def step(self, actions):
        self.t += 1
        if self.reset_count == self.resets and self.t == self.at and self._on_doomed_node():
            if not os.path.exists(self.marker):
                with open(self.marker, "w") as f:
                    f.write(str(os.getpid()))
                time.sleep(120)  # the node is removed meanwhile; never returns normally
        return self.env.step(actions)

    def _on_doomed_node(self) -> bool:
        import ray as _ray

        return _ray.is_initialized() and (
            _ray.get_runtime_context().get_node_id() == self.doomed_node
        )

    def close(self):
        self.env.close()


class NodeFaultCircle(PointCircle):
    """point-circle (horizon 20) whose tasks with a radius in ``trigger_radii`` misbehave on the
    node ``doomed_node`` (see :class:`_NodeFaultEnv`); elsewhere it is plain point-circle."""

    name = FAMILY

    def __init__(
        self,
        doomed_node: str = "",
        marker: str = "",
        trigger_radii: tuple = (),
        at: int = 5,
        resets: int = 2,
        horizon: int = 20,
    ):
        super().__init__(horizon=horizon)
        self.doomed_node, self.marker = doomed_node, marker
        self.trigger_radii = tuple(float(r) for r in trigger_radii)
        self.at, self.resets = at, resets

    def make_env(self, task, num_envs, seed=None):
        env = super().make_env(task, num_envs, seed)
        if self.doomed_node and float(task.radius) in self.trigger_radii:
            return _NodeFaultEnv(env, self.doomed_node, self.marker, self.at, self.resets)
        return env

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        return T.TaskFamily.make_batch_env(self, tasks, envs_per_task, seed)


class NodeRemover(threading.Thread):
    """Removes ``node`` from ``cluster`` as soon as ``marker`` exists."""

    def __init__(self, cluster, node, marker: str, timeout: float = 120.0):
        super().__init__(daemon=True)
        self.cluster, self.node, self.marker, self.timeout = cluster, node, marker, timeout
        self.removed_at: float | None = None
        self.error: BaseException | None = None
        self._stop_event = threading.Event()

    def run(self):
        deadline = time.monotonic() + self.timeout
        try:
            while not self._stop_event.is_set() and time.monotonic() < deadline:
                if os.path.exists(self.marker):
                    self.cluster.remove_node(self.node)
                    self.removed_at = time.monotonic()
                    return
                time.sleep(0.02)
        except BaseException as exc:  # noqa: BLE001 - re-raised by the test
            self.error = exc

    def finish(self):
        self._stop_event.set()
        self.join(10)
        if self.error is not None:
            raise self.error


@pytest.fixture(scope="module")
def cluster():
    """A head node (1 CPU) of a simulated multi-node cluster, this process connected to it."""
    from ray.cluster_utils import Cluster

    if ray.is_initialized():  # another module's cluster: not this one
        ray.shutdown()
    c = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 1, "include_dashboard": False},
    )
    ray.init(address=c.address, configure_logging=False)
    # the family lives in this test module, which Ray workers cannot import
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield c
    finally:
        ray.shutdown()
        c.shutdown()


def _add_node(cluster):
    node = cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    return node


def assert_same(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.task_index == y.task_index and x.task == y.task
        for f in FIELDS:
            assert torch.equal(getattr(x, f), getattr(y, f)), f"{f} of task {x.task_index}"


def _non_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if not k.endswith("_seconds")}


def _metrics(run_dir) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines]


def test_training_goes_on_when_a_node_is_removed_mid_iteration(cluster, tmp_path):
    doomed = _add_node(cluster)
    assert ray.cluster_resources()["CPU"] == 2
    marker = tmp_path / "node-going"
    data = {
        "tasks": FAMILY,
        "seed": 4,
        "iterations": 3,
        "tasks_per_iteration": 4,
        "episodes_per_task": 4,
        "policy": {"hidden_sizes": [16]},
        "checkpoint": {"every": 1, "keep": 3},
    }
    # iteration 1's tasks misbehave on the doomed node, in the second sample call (D', after
    # the adaptation): the node goes away in the middle of that meta-iteration
    radii = [t.radius for t in NodeFaultCircle().sample_train(4, seed=int_seed(4, "iteration", 1))]

    def factory(**overrides):  # the family's settings are this test's, not config keys
        return NodeFaultCircle(
            doomed_node=doomed.node_id, marker=str(marker), trigger_radii=radii, **overrides
        )

    T.register(FAMILY, factory, overwrite=True)
    reference = tmp_path / "uninterrupted"
    train(from_dict(TrainConfig, data), reference)
    assert not marker.exists()  # locally, nothing runs on the doomed node

    config = from_dict(TrainConfig, {**data, "sampler": {"backend": "ray", "workers": 2}})
    remover = NodeRemover(cluster, doomed, str(marker))
    remover.start()
    t0 = time.monotonic()
    try:
        with pytest.warns(RuntimeWarning, match=r"no free CPU.*going on with 1 of 2 actors"):
            train(config, tmp_path / "node-removed")
    finally:
        remover.finish()
    assert marker.exists() and remover.removed_at is not None, "the node was never removed"
    assert remover.removed_at > t0
    assert ray.cluster_resources()["CPU"] == 1  # the node is gone

    got, want = _metrics(tmp_path / "node-removed"), _metrics(reference)
    assert [m["iteration"] for m in got] == [0, 1, 2]
    assert [_non_timing(m) for m in got] == [_non_timing(m) for m in want]
    a = load_checkpoint(tmp_path / "node-removed")["learner"]["policy"]
    b = load_checkpoint(reference)["learner"]["policy"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_sampler_shrinks_to_the_survivors_and_grows_when_a_node_joins(cluster, tmp_path):
    doomed = _add_node(cluster)
    marker = tmp_path / "node-going"
    base = NodeFaultCircle()
    tasks = base.sample_train(4, seed=0)
    fam = NodeFaultCircle(
        doomed_node=doomed.node_id,
        marker=str(marker),
        trigger_radii=[t.radius for t in tasks],
        resets=1,
    )
    pols = [
        GaussianMLPPolicy(fam.obs_dim, fam.act_dim, hidden_sizes=(16,), seed=i) for i in range(4)
    ]
    local = Sampler(fam, 2, seed=9)
    rs = make_sampler(fam, 2, seed=9, backend="ray", workers=2)
    remover = NodeRemover(cluster, doomed, str(marker))
    remover.start()
    try:
        with pytest.warns(RuntimeWarning, match="no free CPU"):
            got = rs.sample(tasks, pols)
        remover.finish()
        assert marker.exists() and rs.lost_workers == 1 and rs.live_workers == 1
        assert_same(local.sample(tasks, pols), got)
        assert_same(local.sample(tasks, pols[0]), rs.sample(tasks, pols[0]))
        assert rs.last_timings["workers_used"] == 1

        _add_node(cluster)  # a node joins: the pending replacement actor gets placed
        deadline = time.monotonic() + 60
        while rs._pending and time.monotonic() < deadline:
            rs._promote_pending()
            time.sleep(0.1)
        assert rs.live_workers == 2 and rs.restarts == 1
        assert_same(local.sample(tasks, pols), rs.sample(tasks, pols))
        assert rs.last_timings["workers_used"] == 2
        assert rs.state_dict() == local.state_dict()
    finally:
        remover.finish()
        rs.close()
        local.close()
