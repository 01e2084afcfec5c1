"""The ``scaling`` benchmark: sampler back-ends against workers and against tasks per call.

``safemeta bench --suite scaling [--quick] --json FILE`` measures, per back-end (``local``,
``process``, ``ray`` when installed):

- ``env_steps_per_second[family][workers]``: agent-steps per second of wall time of whole
  ``sample`` calls (one meta-policy, ``tasks`` tasks × ``episodes_per_task`` episodes × the
  horizon), median over ``repeats`` calls after a warm-up call that builds the environments,
  for 1 and 2 workers (``local`` has none: reported under ``"1"``) on ``humanoid-dir`` (without
  early termination, see :data:`OVERRIDES`) and ``half-cheetah-vel``;
- ``speedup_2_workers[family]``: the 2-worker rate over the 1-worker rate of the same back-end,
  and ``speedup_vs_local[family]``: the 2-worker rate over the local sampler's;
- ``seconds_by_tasks[family][K]``: seconds per call for K = 2, 4, 8 tasks (2 workers), with a
  least-squares line ``seconds ≈ intercept + slope·K`` and its largest relative residual
  (``linearity``);
- ``startup_seconds``: starting the workers (per worker count), and for Ray the cluster start
  (``cluster_start_seconds``) separately; ``first_call_seconds``: the warm-up call.

The numbers depend on what else the machine runs: the report includes the load average.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

FAMILIES = ("humanoid-dir", "half-cheetah-vel")
#: Family overrides: the humanoid of a random policy falls within about 20 steps, which would
#: make every call a few hundred steps of start-up overhead; without the early termination
#: every episode runs the full horizon (the simulation cost per step is the same).
OVERRIDES = {"humanoid-dir": {"env_kwargs": {"terminate_when_unhealthy": False}}}
TASK_COUNTS = (2, 4, 8)
WORKER_COUNTS = (1, 2)


def _settings(quick: bool) -> dict[str, int]:
    if quick:
        return {"horizon": 100, "tasks": 4, "episodes_per_task": 2, "repeats": 3}
    return {"horizon": 200, "tasks": 8, "episodes_per_task": 2, "repeats": 5}


def _policy(family):
    from safemeta.policies import GaussianMLPPolicy

    return GaussianMLPPolicy(family.obs_dim, family.act_dim, hidden_sizes=(64, 64), seed=0)


def _rate(sampler, tasks, policy, repeats: int) -> tuple[float, float]:
    """(median agent-steps/s, seconds of the warm-up call) of ``sampler.sample(tasks, policy)``."""
    t0 = time.perf_counter()
    sampler.sample(tasks, policy)
    first = time.perf_counter() - t0
    rates = []
    for _ in range(repeats):
        sampler.sample(tasks, policy)
        rates.append(sampler.last_timings["agent_steps_per_second"])
    return statistics.median(rates), first


def _seconds(sampler, tasks, policy, repeats: int) -> float:
    sampler.sample(tasks, policy)  # builds the environments of these tasks
    times = []
    for _ in range(repeats):
        sampler.sample(tasks, policy)
        times.append(sampler.last_timings["sampling_seconds"])
    return statistics.median(times)


def _line(points: dict[int, float]) -> dict[str, float]:
    """Least-squares ``seconds = intercept + slope·K`` and the largest relative residual."""
    import numpy as np

    k = np.array(sorted(points), dtype=float)
    y = np.array([points[int(x)] for x in k])
    slope, intercept = np.polyfit(k, y, 1)
    fit = intercept + slope * k
    return {
        "slope_seconds_per_task": float(slope),
        "intercept_seconds": float(intercept),
        "max_relative_residual": float(np.max(np.abs(y - fit) / y)),
    }


def _bench_backend(backend: str, s: dict[str, int]) -> dict[str, Any]:
    from safemeta import tasks as task_api
    from safemeta.rollouts.backends import make_sampler

    workers_list = (1,) if backend == "local" else WORKER_COUNTS
    out: dict[str, Any] = {
        "available": True,
        "startup_seconds": {},
        "first_call_seconds": {},
        "env_steps_per_second": {},
        "seconds_by_tasks": {},
    }
    for name in FAMILIES:
        family = task_api.make(name, horizon=s["horizon"], **OVERRIDES.get(name, {}))
        policy = _policy(family)
        tasks = family.sample_train(max(s["tasks"], max(TASK_COUNTS)), seed=0)
        rates: dict[str, float] = {}
        for w in workers_list:
            t0 = time.perf_counter()
            sampler = make_sampler(
                family,
                s["episodes_per_task"],
                seed=0,
                backend=backend,
                workers=None if backend == "local" else w,
            )
            startup = time.perf_counter() - t0
            try:
                rate, first = _rate(sampler, tasks[: s["tasks"]], policy, s["repeats"])
                rates[str(w)] = rate
                out["startup_seconds"].setdefault(str(w), []).append(startup)
                out["first_call_seconds"].setdefault(name, {})[str(w)] = first
                if w == workers_list[-1]:
                    secs = {
                        k: _seconds(sampler, tasks[:k], policy, s["repeats"]) for k in TASK_COUNTS
                    }
                    out["seconds_by_tasks"][name] = {
                        **{str(k): v for k, v in secs.items()},
                        "workers": w,
                        "linearity": _line(secs),
                    }
            finally:
                sampler.close()
        out["env_steps_per_second"][name] = rates
    out["startup_seconds"] = {w: statistics.median(v) for w, v in out["startup_seconds"].items()}
    if backend != "local":
        out["speedup_2_workers"] = {
            n: r["2"] / r["1"] for n, r in out["env_steps_per_second"].items()
        }
    return out


def bench_scaling(quick: bool = False) -> dict[str, Any]:
    """Run the scaling benchmark (see the module docstring); a JSON-ready dict."""
    from safemeta.errors import UserError
    from safemeta.experiments.bench import _machine

    s = _settings(quick)
    result: dict[str, Any] = {
        "suite": "scaling",
        "settings": {
            **s,
            "families": list(FAMILIES),
            "family_overrides": OVERRIDES,
            "task_counts": list(TASK_COUNTS),
        },
        "machine": {**_machine(), "load_average_before": list(os.getloadavg())},
        "backends": {},
    }
    for backend in ("local", "process"):
        result["backends"][backend] = _bench_backend(backend, s)
    try:
        from safemeta.rollouts.backends.ray_backend import init_ray

        t0 = time.perf_counter()
        ray = init_ray(None, max(WORKER_COUNTS))
        cluster = time.perf_counter() - t0
        try:
            entry = _bench_backend("ray", s)
        finally:
            ray.shutdown()
        entry["cluster_start_seconds"] = cluster
        entry["startup_note"] = (
            "startup_seconds: starting the actors on a running cluster; the local cluster's "
            "own start is cluster_start_seconds"
        )
        result["backends"]["ray"] = entry
    except UserError as exc:  # the ray extra is not installed
        result["backends"]["ray"] = {"available": False, "skipped": str(exc)}
    local = result["backends"]["local"]["env_steps_per_second"]
    for entry in result["backends"].values():
        if entry.get("available") and "2" in next(iter(entry["env_steps_per_second"].values())):
            entry["speedup_vs_local"] = {
                n: r["2"] / local[n]["1"] for n, r in entry["env_steps_per_second"].items()
            }
    result["machine"]["load_average_after"] = list(os.getloadavg())
    hum = result["backends"]["process"]["speedup_2_workers"]["humanoid-dir"]
    result["target"] = {
        "what": "process back-end, humanoid-dir: 2 workers >= 1.6x the 1-worker rate",
        "speedup": hum,
        "met": bool(hum >= 1.6),
    }
    return result


def format_scaling_table(result: dict[str, Any]) -> str:
    """A plain-text table of :func:`bench_scaling`'s result."""
    lines = [
        f"{'backend':<8} {'family':<17} {'1 worker':>11} {'2 workers':>11} {'x2/x1':>6} "
        f"{'x2/local':>8}  {'s @K=2,4,8 tasks':<22} {'startup s':>9}"
    ]
    for backend, entry in result["backends"].items():
        if not entry.get("available"):
            lines.append(f"{backend:<8} (skipped: {entry.get('skipped', '')})")
            continue
        for name, rates in entry["env_steps_per_second"].items():
            r1, r2 = rates.get("1"), rates.get("2")
            sp = entry.get("speedup_2_workers", {}).get(name)
            spl = entry.get("speedup_vs_local", {}).get(name)
            byk = entry["seconds_by_tasks"].get(name, {})
            ks = ",".join(f"{byk[str(k)]:.2f}" for k in TASK_COUNTS if str(k) in byk)
            start = ",".join(f"{v:.1f}" for v in entry["startup_seconds"].values())
            if "cluster_start_seconds" in entry:
                start += f" +{entry['cluster_start_seconds']:.1f}"
            lines.append(
                f"{backend:<8} {name:<17} {r1 or 0:>11,.0f} "
                f"{'' if r2 is None else f'{r2:,.0f}':>11} "
                f"{'' if sp is None else f'{sp:.2f}':>6} {'' if spl is None else f'{spl:.2f}':>8}"
                f"  {ks:<22} {start:>9}"
            )
    lines.append("(env-steps/s; startup: per worker count, + the Ray cluster start)")
    return "\n".join(lines)
