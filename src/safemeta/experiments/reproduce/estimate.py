"""Estimated seconds of every cell, from rates measured on a 2-core machine.

:data:`RATES` holds, per task family, what ``safemeta bench --suite algorithms --quick --tasks
FAMILY`` measured (10 tasks × 10 episodes × the family's horizon, one torch thread):
``iteration[algo]`` seconds per meta-iteration, ``per_step`` seconds of sampling + estimation
per agent-step, ``adapt_per_task[rule]`` seconds of one adaptation step on one task's batch.
A cell's estimate scales these linearly with its agent-steps (tasks × episodes × horizon):

- training: ``iterations × iteration[algo] × batch / reference batch`` plus the meta-test
  (``(K + 1)`` measured batches and ``K`` adaptation steps on every test task);
- a rule from one meta-policy: its meta-test; the reference: ``J + 1`` batches and ``J`` steps;
- tabular cells: seconds per instance × step measured here.

Families without a measured rate (the faithful navigation families of issue 11, until measured)
use their kinematic stand-in's rates with sampling :data:`UNMEASURED_SLOWDOWN` times slower — a
guess, flagged as such in the printed estimate. The runner rescales the remaining estimate by the
ratio of measured to estimated seconds of the cells it has run.
"""

from __future__ import annotations

from typing import Any

from safemeta.experiments.reproduce.plan import STAND_IN_OF, Budget

#: Sampling slowdown assumed for a family without measured rates, relative to its stand-in.
UNMEASURED_SLOWDOWN = 10.0
#: Seconds of fixed cost per cell (building the family, the learner, loading checkpoints).
CELL_OVERHEAD = 2.0

#: Measured with ``safemeta bench --suite algorithms --quick --tasks FAMILY`` (2-core machine,
#: 2026-12-15, other jobs running beside it). Horizon: the family's own.
RATES: dict[str, dict[str, Any]] = {}

#: Seconds per (instance × step) of verify-tabular and per instance of the meta-gradient bias.
TABULAR_SECONDS_PER_INSTANCE_STEP = 0.01
BIAS_SECONDS_PER_INSTANCE = 0.5
VERIFY_SAMPLED_SECONDS_PER_INSTANCE_STEP_EPISODE = 0.002

_REFERENCE_BATCH = 10 * 10  # tasks × episodes of the bench


def _rates(family: str) -> tuple[dict[str, Any], bool]:
    if family in RATES:
        return RATES[family], True
    stand_in = {v: k for k, v in STAND_IN_OF.items()}.get(family)
    if stand_in in RATES:
        r = dict(RATES[stand_in])
        slow = UNMEASURED_SLOWDOWN
        sampling = r["per_step"] * r["horizon"] * _REFERENCE_BATCH * 2
        r["iteration"] = {a: t + (slow - 1) * sampling for a, t in r["iteration"].items()}
        r["per_step"] = r["per_step"] * slow
        return r, False
    if RATES:  # the slowest measured family, as a pessimistic guess
        worst = max(RATES.values(), key=lambda r: max(r["iteration"].values()))
        return worst, False
    return {
        "horizon": 500,
        "per_step": 1e-5,
        "iteration": {},
        "adapt_per_task": {},
    }, False


def _horizon(rates, budget: Budget) -> int:
    return budget.horizon if budget.horizon is not None else int(rates["horizon"])


def _meta_test_seconds(rates, budget: Budget, rule: str, tasks: int, episodes: int, steps: int):
    h = _horizon(rates, budget)
    sample = (steps + 1) * tasks * episodes * h * rates["per_step"]
    adapt = rates["adapt_per_task"].get(rule, 0.1) * (h / rates["horizon"])
    return sample + steps * tasks * adapt * (episodes / 10.0)


def cell_seconds(cell, budget: Budget) -> tuple[float, bool]:
    """(estimated seconds, whether measured rates were used) of one cell."""
    kind, spec = cell.kind, cell.spec
    if kind == "tabular":
        return TABULAR_SECONDS_PER_INSTANCE_STEP * spec["instances"] * spec["steps"] * 3, True
    if kind == "bias":
        return BIAS_SECONDS_PER_INSTANCE * spec["instances"], True
    if kind == "verify-sampled":
        n = spec["instances"] * spec["steps"] * sum(spec["episodes"])
        return VERIFY_SAMPLED_SECONDS_PER_INSTANCE_STEP_EPISODE * n * 6, False
    rates, exact = _rates(cell.scenario)
    h = _horizon(rates, budget)
    scale = h / rates["horizon"]
    if kind in ("grid", "frontier", "delta"):
        cfg = spec["config"]
        from safemeta.meta.base import get_learner

        algo = spec["algo"]
        per_it = rates["iteration"].get(algo, max(rates["iteration"].values(), default=5.0))
        batch = cfg["tasks_per_iteration"] * cfg["episodes_per_task"] / _REFERENCE_BATCH
        train = cfg["iterations"] * per_it * batch * scale
        t = cfg["test"]
        rule = get_learner(algo).rule_name
        test = _meta_test_seconds(
            rates,
            budget,
            rule,
            t["num_tasks"],
            max(t["eval_episodes"], t["explore_episodes"]),
            t["steps"],
        )
        return CELL_OVERHEAD + train + test, exact
    eps = max(budget.eval_episodes, budget.episodes(cell.scenario))
    if kind in ("rules", "lambda"):
        test = _meta_test_seconds(rates, budget, spec["rule"], budget.test_tasks, eps, budget.steps)
        return CELL_OVERHEAD + test, exact
    if kind == "trajectories":
        test = _meta_test_seconds(rates, budget, "dual", 1, eps, budget.steps)
        return CELL_OVERHEAD + test + (budget.steps + 1) * h * 2e-4, exact
    if kind == "reference":
        e = spec["episodes"]
        test = _meta_test_seconds(
            rates, budget, spec["rule"], budget.test_tasks, e, spec["iterations"]
        )
        check = budget.test_tasks * budget.eval_episodes * h * rates["per_step"]
        return CELL_OVERHEAD + test + check, exact
    return CELL_OVERHEAD, False


def measure_rates(families, algorithms=None, log=print) -> dict[str, dict[str, Any]]:
    """Measure :data:`RATES` entries: one warm-up and one timed meta-iteration per algorithm at
    10 tasks × 10 episodes (one torch thread), and one adaptation step per rule on the same
    batches (``safemeta.experiments.bench_algorithms``). An algorithm that fails is recorded
    under ``errors`` instead of stopping the measurement."""
    import time

    import torch

    from safemeta.experiments.bench_algorithms import bench_adaptation_steps
    from safemeta.experiments.reproduce.plan import ALGORITHMS
    from safemeta.experiments.run import build, resolve_config

    algorithms = tuple(algorithms or ALGORITHMS)
    out: dict[str, dict[str, Any]] = {}
    for fam in families:
        entry: dict[str, Any] = {"iteration": {}, "errors": {}}
        for algo in algorithms:
            cfg = resolve_config(
                None,
                {
                    "algo": algo,
                    "tasks": fam,
                    "tasks_per_iteration": 10,
                    "episodes_per_task": 10,
                    "torch_threads": 1,
                },
            )
            try:
                family, learner, sampler = build(cfg)
                torch.set_num_threads(1)
                try:
                    for r in range(2):
                        t = time.perf_counter()
                        learner.iteration(family.sample_train(10, seed=10_000 + r), r)
                        seconds = time.perf_counter() - t
                finally:
                    sampler.close()
                entry["iteration"][algo] = seconds
                entry["horizon"] = int(family.horizon)
                log(f"{fam:<20} {algo:<16} {seconds:8.2f} s / meta-iteration")
            except Exception as exc:  # noqa: BLE001 - reported, the others still measured
                entry["errors"][algo] = f"{type(exc).__name__}: {exc}"
                log(f"{fam:<20} {algo:<16} FAILED: {type(exc).__name__}: {exc}")
        steps = bench_adaptation_steps(fam, 1)
        entry["per_step"] = (
            steps["shared_sampling_seconds"] + steps["shared_estimation_seconds"]
        ) / steps["agent_steps_per_batch"]
        entry["adapt_per_task"] = steps["adaptation_step_seconds_per_task"]
        entry.setdefault("horizon", int(steps["agent_steps_per_batch"] // 100))
        out[fam] = entry
    return out
