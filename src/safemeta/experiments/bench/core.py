"""Benchmarks (``safemeta bench``): throughput, the adaptation step's time split, demo wall time.

Speed targets are checked here, never by timed unit tests. Every figure is a median over
repeats, measured in the same process, and returned as a JSON-ready dict.

Suites:
- ``envs``: navigation env throughput with 1,024 copies (target ≥ 1 M agent-steps/s for
  ``point-circle``), and the MuJoCo wrapper overhead when the ``mujoco`` extra is installed;
- ``adaptation``: one meta-test adaptation step on 10 tasks, split into sampling, estimation and
  the ``dual`` rule (dual / projection / certification), with the share outside sampling
  (targets: ≤ 0.10, and issue 13's per family: ≤ 0.30 on point-circle, ≤ 0.10 on
  half-cheetah-vel);
- ``demo``: wall time of ``safemeta demo --quick`` (and of the full demo unless ``quick``);
- ``core``: ``envs`` + ``adaptation``.
"""

from __future__ import annotations

import platform
import statistics
import tempfile
import time
from typing import Any


def _machine() -> dict[str, Any]:
    import os

    import numpy as np

    info = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "load_average_before": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    return info


def bench_envs(quick: bool = False) -> dict[str, Any]:
    from safemeta.experiments.bench.envs import measure_env_throughput

    out: dict[str, Any] = {}
    for name in ("point-circle", "car-circle-hazard", "point-button"):
        out[name] = measure_env_throughput(name, num_envs=1024, repeats=2 if quick else 3)
    try:
        from safemeta.experiments.bench.envs_mujoco import measure_wrapper_overhead

        out["half-cheetah-vel_wrapper"] = measure_wrapper_overhead(
            steps=2000 if quick else 5000, repeats=3 if quick else 5
        )
    except ImportError as exc:  # the mujoco extra is not installed
        out["half-cheetah-vel_wrapper"] = {"skipped": str(exc)}
    pc = out["point-circle"]
    rate = pc.get("agent_steps_per_s")
    out["targets"] = {"point-circle_agent_steps_per_second>=1e6": bool(rate and rate >= 1e6)}
    overhead = out["half-cheetah-vel_wrapper"].get("overhead")
    if overhead is not None:  # the wrapper's cost over the raw Gymnasium env (issue 5: ≤ 10%)
        out["targets"]["half-cheetah-vel_wrapper_overhead<=0.10"] = bool(overhead <= 0.10)
    from safemeta.experiments.bench.envs import bench_faithful  # issue 11: the MuJoCo families

    out["faithful"] = bench_faithful(quick)
    out["targets"].update(out["faithful"].get("targets", {}))
    return out


#: Issue 13's targets for the share of an adaptation step outside sampling, per family (others:
#: 0.10).
OUTSIDE_SAMPLING_TARGETS = {"point-circle": 0.30, "half-cheetah-vel": 0.10}


def bench_adaptation(tasks: str = "point-circle", quick: bool = False) -> dict[str, Any]:
    """Time one meta-test adaptation step (10 tasks, 10 episodes each) and split it.

    ``rule_seconds`` is the ``dual`` rule as every learner runs it (``adapt_tasks``: the tasks'
    steps batched); ``rule_seconds_per_task_path`` the per-task reference (``dual_step`` task
    after task) on the same batches, timed in the same repeat. The shares use the former."""
    import numpy as np
    import torch

    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, adapt_tasks
    from safemeta.adaptation.dual import DualConfig, dual_step
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    task_list = family.sample_test(10, seed=0)
    sampler = Sampler(family, 10, seed=0)
    cons = ConstraintSpec.make(family.thresholds)
    rows = []
    for rep in range(-1, 3 if quick else 7):  # repeat -1 warms up (imports, caches)
        t0 = time.perf_counter()
        batches = sampler.sample(task_list, policy)
        t1 = time.perf_counter()
        datas = [estimate(b) for b in batches]
        t2 = time.perf_counter()
        # the rule as the library runs it (meta-test, Algorithm 2, deploy: ``adapt_tasks``,
        # every task's step batched) ...
        parts = {"dual_seconds": 0.0, "projection_seconds": 0.0, "certification_seconds": 0.0}
        _, infos, _ = adapt_tasks("dual", [policy] * len(datas), datas, cons, DualConfig())
        for info in infos:
            for k in parts:
                parts[k] += info.seconds[k]
        t3 = time.perf_counter()
        # ... and the per-task reference path (``dual_step`` task after task), for comparison
        for d in datas:
            dual_step(policy, d, cons, DualConfig())
        t4 = time.perf_counter()
        if rep < 0:
            continue
        rows.append(
            {
                "sampling_seconds": t1 - t0,
                "estimation_seconds": t2 - t1,
                "rule_seconds": t3 - t2,
                "rule_seconds_per_task_path": t4 - t3,
                **parts,
                "total_seconds": t3 - t0,
            }
        )
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    outside = (med["estimation_seconds"] + med["rule_seconds"]) / med["total_seconds"]
    rule_only = med["rule_seconds"] / med["total_seconds"]
    sampler.close()
    limit = OUTSIDE_SAMPLING_TARGETS.get(tasks, 0.10)
    return {
        "tasks": tasks,
        "num_tasks": 10,
        "episodes_per_task": 10,
        "horizon": family.horizon,
        "median": med,
        "fraction_outside_sampling": outside,
        "fraction_in_adaptation_rule": rule_only,
        "targets": {
            "fraction_outside_sampling<=0.10": bool(outside <= 0.10),
            f"fraction_outside_sampling<={limit:.2f} ({tasks})": bool(outside <= limit),
        },
        "repeats": len(rows),
        "agent_steps": int(np.sum([b.num_steps for b in batches])),
    }


def bench_demo(quick: bool = False, tasks: str = "point-circle") -> dict[str, Any]:
    """Wall time of ``safemeta demo --quick`` (and of the full demo unless ``quick``): the
    demo's function (:func:`safemeta.experiments.runs.demo.run_demo`), as the command runs it."""
    from safemeta.experiments.runs.demo import run_demo

    out = {}
    for variant in ["--quick"] if quick else ["--quick", ""]:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            rc = run_demo(tasks, bool(variant), out=f"{tmp}/demo")
            seconds = time.perf_counter() - t0
        key = "demo_quick" if variant else "demo"
        limit = 180 if variant else 600
        out[key] = {"seconds": seconds, "exit_code": rc, f"under_{limit}_seconds": seconds < limit}
    return out


def run_bench(suite: str = "core", tasks: str = "point-circle", quick: bool = False):
    result: dict[str, Any] = {"suite": suite, "machine": _machine(), "date": time.strftime("%F")}
    if suite in ("core", "envs"):
        result["envs"] = bench_envs(quick)
    if suite in ("core", "adaptation"):
        result["adaptation"] = bench_adaptation(tasks, quick)
    if suite == "demo":
        result["demo"] = bench_demo(quick, tasks)
    return result
