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

and, under ``meta_iteration`` (:func:`bench_meta_iterations`), whole meta-iterations of
``safe-meta-dual`` on ``--tasks`` (point-circle by default, its own horizon) against the tasks
per iteration K ∈ (10, 30, 100) and the episodes per task E ∈ (10, 40), on the ``local`` and the
``process`` back-end (2 workers):

- ``backends[b].points["K=..,E=.."]``: median ``iteration_seconds`` over the timed iterations
  (after one untimed warm-up iteration) and the medians of the learner's parts
  (``sampling_seconds``, ``estimation_seconds``, ``adaptation_seconds``, ``update_seconds``);
  ``peak_rss_mb``, the largest resident memory of the training process during a timed
  iteration (Linux ``VmHWM``, reset before every iteration), ``rss_before_mb`` and
  ``peak_increase_mb`` (the peak over the resident memory just before the iteration), and for
  ``process`` ``workers_peak_rss_mb`` (the sum of the workers' peaks: an upper bound of their
  simultaneous use); every point runs in a fresh Python process, so that one point's memory
  does not carry into the next;
  ``cpu_seconds``: the CPU time of the iteration (the training process and, for ``process``,
  its workers), which other programs on the machine change much less than the wall time;
- ``backends[b].exponent_tasks[E]``: the least-squares slope b of log(seconds) against log(K)
  over K = 10, 30, 100 (time ∝ K^b), and ``exponent_tasks_endpoints[E]`` = log(t₁₀₀/t₁₀)/log 10;
  ``exponent_episodes[K]`` = log(t_{E=40}/t_{E=10})/log 4; ``exponent_tasks_x_episodes``: the
  slope against log(K·E) over all six points; the same for the CPU time
  (``cpu_exponent_tasks``, ``cpu_exponent_episodes``) and the peak memory increase
  (``memory_exponent_tasks``);
- ``target``: the issue's "time per meta-iteration grows at most linearly: exponent ≤ 1.05 from
  10 to 100 tasks", checked on every (back-end, E).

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
#: The meta-iteration grid: tasks per iteration, episodes per task, back-ends (2 workers).
META_TASK_COUNTS = (10, 30, 100)
META_EPISODES = (10, 40)
META_BACKENDS = ("local", "process")
META_WORKERS = 2
META_ALGO = "safe-meta-dual"
#: The exponent target of the issue (time against tasks per iteration, 10 to 100).
EXPONENT_TARGET = 1.05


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


# --- meta-iterations against tasks and episodes ------------------------------------------------
def _meta_settings(quick: bool) -> dict[str, Any]:
    if quick:
        return {"horizon": 100, "repeats": 1}
    return {"horizon": None, "repeats": 2}  # None: the family's own horizon


def _rss_mb(pid: int | str = "self", field: str = "VmRSS") -> float:
    """``field`` of ``/proc/<pid>/status`` in MiB (Linux; nan elsewhere)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux ``/proc/<pid>/stat``)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _reset_peak(pid: int | str = "self") -> bool:
    """Reset the peak resident memory (``VmHWM``) of a process to its current value."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def meta_iteration_point(spec: dict[str, Any]) -> dict[str, Any]:
    """One grid point: build the learner for ``spec`` (``tasks``, ``horizon``, ``K``, ``E``,
    ``backend``, ``repeats``), run a warm-up iteration and ``repeats`` timed ones; medians of
    the ``*_seconds`` metrics and the peak memory. Run by :func:`bench_meta_iterations` in a
    fresh process."""
    import torch

    from safemeta.experiments.runs.build import build, resolve_config

    torch.set_num_threads(1)
    overrides: dict[str, Any] = {
        "algo": spec.get("algo", META_ALGO),
        "tasks": spec["tasks"],
        "tasks_per_iteration": spec["K"],
        "episodes_per_task": spec["E"],
        "torch_threads": 1,
        "seed": 0,
        "sampler": {
            "backend": spec["backend"],
            "workers": None if spec["backend"] == "local" else spec.get("workers", META_WORKERS),
        },
    }
    if spec.get("horizon"):
        overrides["task_overrides"] = {"horizon": spec["horizon"]}
    config = resolve_config(None, overrides)
    rss_start = _rss_mb()
    family, learner, sampler = build(config)
    pids = [p for p in getattr(sampler, "worker_pids", list)() if p]
    rows, peaks, worker_peaks, before, increases, branches = [], [], [], [], [], []
    try:
        for r in range(-1, int(spec["repeats"])):  # r = -1: the untimed warm-up iteration
            tasks = family.sample_train(spec["K"], seed=10_000 + r)
            rss0 = _rss_mb()
            reset = _reset_peak() and all(_reset_peak(p) for p in pids)
            cpu0, wcpu0 = time.process_time(), sum(_cpu_seconds(p) for p in pids)
            m = learner.iteration(tasks, r + 1)
            cpu, wcpu = time.process_time() - cpu0, sum(_cpu_seconds(p) for p in pids) - wcpu0
            peak = _rss_mb(field="VmHWM") if reset else float("nan")
            if r < 0:
                continue
            rows.append({k: float(v) for k, v in m.items() if k.endswith("_seconds")})
            rows[-1]["cpu_seconds"] = cpu + wcpu
            rows[-1]["driver_cpu_seconds"] = cpu
            rows[-1]["workers_cpu_seconds"] = wcpu
            branches.append(m.get("branch"))
            peaks.append(peak)
            before.append(rss0)
            increases.append(peak - rss0)
            worker_peaks.append(sum(_rss_mb(p, "VmHWM") for p in pids) if pids else 0.0)
    finally:
        sampler.close()
    keys = sorted({k for row in rows for k in row})
    med = {k: statistics.median(row.get(k, 0.0) for row in rows) for k in keys}
    out = {
        "K": spec["K"],
        "E": spec["E"],
        "backend": spec["backend"],
        "horizon": int(family.horizon),
        "agent_steps_per_batch": int(spec["K"] * spec["E"] * family.horizon),
        "iteration_seconds": med.get("iteration_seconds", float("nan")),
        "cpu_seconds": med.get("cpu_seconds", float("nan")),
        "parts": med,
        "iteration_seconds_all": [row.get("iteration_seconds") for row in rows],
        "branches": branches,
        "rss_start_mb": rss_start,
        "rss_before_mb": max(before),
        "peak_rss_mb": max(peaks),
        "peak_increase_mb": max(increases),
    }
    if pids:
        out["workers_peak_rss_mb"] = max(worker_peaks)
    return out


def _run_point(spec: dict[str, Any]) -> dict[str, Any]:
    """:func:`meta_iteration_point` in a fresh Python process (stderr passes through)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "safemeta.experiments.bench.scaling", json.dumps(spec)],
        stdout=subprocess.PIPE,
        text=True,
        check=False,
    )
    lines = [x for x in proc.stdout.splitlines() if x.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {**spec, "error": f"exit code {proc.returncode}", "iteration_seconds": None}
    return json.loads(lines[-1])


def _slope(x, y) -> float:
    """Least-squares slope of log(y) against log(x) (nan with fewer than 2 usable points)."""
    import numpy as np

    pts = [(a, b) for a, b in zip(x, y) if a and b and a > 0 and b > 0]
    if len(pts) < 2:
        return float("nan")
    lx, ly = np.log([a for a, _ in pts]), np.log([b for _, b in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def _exponents(points: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The growth exponents of one back-end's grid (see the module docstring)."""
    import math

    def get(K, E, key="iteration_seconds"):
        v = points.get(f"K={K},E={E}", {}).get(key)
        return v if isinstance(v, (int, float)) and math.isfinite(v) else None

    ks, es = META_TASK_COUNTS, META_EPISODES
    out: dict[str, Any] = {
        "seconds": {str(E): {str(K): get(K, E) for K in ks} for E in es},
        "peak_rss_mb": {str(E): {str(K): get(K, E, "peak_rss_mb") for K in ks} for E in es},
        "exponent_tasks": {str(E): _slope(ks, [get(K, E) for K in ks]) for E in es},
        "exponent_tasks_endpoints": {
            str(E): _slope((ks[0], ks[-1]), (get(ks[0], E), get(ks[-1], E))) for E in es
        },
        "exponent_episodes": {
            str(K): _slope((es[0], es[-1]), (get(K, es[0]), get(K, es[-1]))) for K in ks
        },
        "exponent_tasks_x_episodes": _slope(
            [K * E for E in es for K in ks], [get(K, E) for E in es for K in ks]
        ),
        "cpu_seconds": {str(E): {str(K): get(K, E, "cpu_seconds") for K in ks} for E in es},
        "cpu_exponent_tasks": {
            str(E): _slope(ks, [get(K, E, "cpu_seconds") for K in ks]) for E in es
        },
        "cpu_exponent_episodes": {
            str(K): _slope(
                (es[0], es[-1]), (get(K, es[0], "cpu_seconds"), get(K, es[-1], "cpu_seconds"))
            )
            for K in ks
        },
        "memory_exponent_tasks": {
            str(E): _slope(ks, [get(K, E, "peak_increase_mb") for K in ks]) for E in es
        },
    }
    return out


def bench_meta_iterations(
    tasks: str = "point-circle", quick: bool = False, backends=META_BACKENDS
) -> dict[str, Any]:
    """Time and peak memory per meta-iteration against K and E (see the module docstring)."""
    s = _meta_settings(quick)
    out: dict[str, Any] = {
        "settings": {
            "tasks": tasks,
            "algo": META_ALGO,
            "horizon": s["horizon"] or "the family's",
            "repeats": s["repeats"],
            "warmup_iterations": 1,
            "task_counts": list(META_TASK_COUNTS),
            "episodes": list(META_EPISODES),
            "process_workers": META_WORKERS,
            "torch_threads": 1,
        },
        "backends": {},
    }
    for backend in backends:
        points = {}
        for E in META_EPISODES:
            for K in META_TASK_COUNTS:
                spec = {"tasks": tasks, "K": K, "E": E, "backend": backend, **s}
                points[f"K={K},E={E}"] = _run_point(spec)
        out["backends"][backend] = {"points": points, **_exponents(points)}
    worst = [
        (b, E, v)
        for b, entry in out["backends"].items()
        for E, v in entry["exponent_tasks"].items()
    ]
    finite = [v for _, _, v in worst if v == v]
    cpu = [v for entry in out["backends"].values() for v in entry["cpu_exponent_tasks"].values()]
    cpu_finite = [v for v in cpu if v == v]
    out["target"] = {
        "what": f"time per meta-iteration ∝ K^b with b <= {EXPONENT_TARGET} from K = 10 to 100 "
        "(least-squares over K = 10, 30, 100), every back-end and E",
        "exponents": {f"{b},E={E}": v for b, E, v in worst},
        "max_exponent": max(finite) if finite else float("nan"),
        "met": bool(finite) and len(finite) == len(worst) and max(finite) <= EXPONENT_TARGET,
        "max_cpu_exponent": max(cpu_finite) if cpu_finite else float("nan"),
        "met_on_cpu_time": bool(cpu_finite)
        and len(cpu_finite) == len(cpu)
        and max(cpu_finite) <= EXPONENT_TARGET,
    }
    return out


def bench_scaling(
    quick: bool = False, tasks: str = "point-circle", meta_iterations: bool = True
) -> dict[str, Any]:
    """Run the scaling benchmark (see the module docstring); a JSON-ready dict."""
    from safemeta.errors import UserError
    from safemeta.experiments.bench.core import _machine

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
    if meta_iterations:
        result["meta_iteration"] = bench_meta_iterations(tasks, quick)
        result["machine"]["load_average_after_meta_iteration"] = list(os.getloadavg())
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
    if "meta_iteration" in result:
        lines.append("")
        lines.append(format_meta_iteration_table(result["meta_iteration"]))
    return "\n".join(lines)


def format_meta_iteration_table(meta: dict[str, Any]) -> str:
    """Seconds and peak memory per meta-iteration against K and E, with the exponents."""
    st = meta["settings"]
    lines = [
        f"{st['algo']} on {st['tasks']} (horizon: {st['horizon']}), seconds per meta-iteration "
        f"(median of {st['repeats']}) / peak resident MiB",
        f"{'backend':<8} {'E':>3} "
        + " ".join(f"{'K=' + str(k):>16}" for k in st["task_counts"])
        + f" {'exponent K':>10} {'endpoints':>9} {'CPU exp K':>9}",
    ]
    for backend, entry in meta["backends"].items():
        for E in st["episodes"]:
            cells = []
            for K in st["task_counts"]:
                pt = entry["points"].get(f"K={K},E={E}", {})
                sec, mem = pt.get("iteration_seconds"), pt.get("peak_rss_mb")
                cells.append(f"{'error':>16}" if sec is None else f"{sec:>8.2f} / {mem:>5.0f}")
            b = entry["exponent_tasks"][str(E)]
            b2 = entry["exponent_tasks_endpoints"][str(E)]
            b3 = entry.get("cpu_exponent_tasks", {}).get(str(E), float("nan"))
            lines.append(
                f"{backend:<8} {E:>3} " + " ".join(cells) + f" {b:>10.3f} {b2:>9.3f} {b3:>9.3f}"
            )
    t = meta["target"]
    cpu_max = t.get("max_cpu_exponent", float("nan"))
    lines.append(
        f"target exponent <= {EXPONENT_TARGET}: {'met' if t['met'] else 'NOT met'} "
        f"(max {t['max_exponent']:.3f}; on CPU time: max {cpu_max:.3f})"
    )
    return "\n".join(lines)


if __name__ == "__main__":  # one grid point of bench_meta_iterations, in its own process
    import json
    import sys

    print(json.dumps(meta_iteration_point(json.loads(sys.argv[1]))), flush=True)
