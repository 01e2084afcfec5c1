"""Estimated seconds of every cell, from rates measured on a 2-core machine.

:data:`RATES` holds, per task family, what :func:`measure_rates` measured (the same as
``safemeta bench --suite algorithms --quick``: 10 tasks × 10 episodes × the family's horizon, one
torch thread): ``iteration[algo]`` seconds per meta-iteration, ``per_step`` seconds of sampling +
estimation per slot of tasks × episodes × horizon (hopper and humanoid, whose random policies end
their episodes early, raised to full-length episodes), ``adapt_per_task[rule]`` seconds of one
adaptation step on one task's batch. A cell's estimate scales these with its size:

- training: ``iterations × iteration[algo] × (f + (1 − f) · batch / reference batch)``
  (:data:`FIXED_FRACTION` f) plus the meta-test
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
UNMEASURED_SLOWDOWN = 5.0
#: Fraction of a meta-iteration's time that does not grow with the batch (CG, Fisher products,
#: line searches). Measured on a loaded 2-core machine, 5×5 vs 10×10 batches (a + b·batch):
#: point-circle 0.47 / 0.06 / 0.6 / 0.43 (safe-meta-dual / maml / meta-cpo / meta-crpo),
#: half-cheetah-vel 0.06 / 0.03 / 0 / 0.08.
FIXED_FRACTION = 0.25
#: Seconds of fixed cost per cell (building the family, the learner, loading checkpoints).
CELL_OVERHEAD = 2.0

#: Measured with ``safemeta bench --suite algorithms --quick --tasks FAMILY`` (2-core machine,
#: 2026-12-15, other jobs running beside it). Horizon: the family's own.
RATES: dict[str, dict[str, Any]] = {
    "point-circle": {
        "horizon": 500,
        "per_step": 3.028e-06,
        "iteration": {"safe-meta-dual": 1.39, "maml": 5.60, "meta-cpo": 2.14, "meta-crpo": 1.16},
        "adapt_per_task": {
            "dual": 0.0231,
            "cpo": 0.0488,
            "crpo": 0.0376,
            "ppo-lagrangian": 0.1377,
            "focops": 0.0914,
            "pg": 0.0085,
        },
    },
    "car-circle-hazard": {
        "horizon": 500,
        "per_step": 2.583e-05,
        "iteration": {"safe-meta-dual": 3.78, "maml": 6.64, "meta-cpo": 6.77, "meta-crpo": 6.46},
        "adapt_per_task": {
            "dual": 0.3507,
            "cpo": 0.2763,
            "crpo": 0.2396,
            "ppo-lagrangian": 0.4043,
            "focops": 0.4773,
            "pg": 0.0330,
        },
    },
    "point-button": {
        "horizon": 500,
        "per_step": 1.407e-05,
        "iteration": {"safe-meta-dual": 3.65, "maml": 14.64, "meta-cpo": 6.21, "meta-crpo": 4.54},
        "adapt_per_task": {
            "dual": 0.1181,
            "cpo": 0.2073,
            "crpo": 0.1387,
            "ppo-lagrangian": 0.3685,
            "focops": 0.2580,
            "pg": 0.0178,
        },
    },
    "half-cheetah-vel": {
        "horizon": 200,
        "per_step": 5.045e-05,
        "iteration": {"safe-meta-dual": 3.28, "maml": 20.90, "meta-cpo": 5.60, "meta-crpo": 4.15},
        "adapt_per_task": {
            "dual": 0.0179,
            "cpo": 0.0608,
            "crpo": 0.0393,
            "ppo-lagrangian": 0.0827,
            "focops": 0.0646,
            "pg": 0.0040,
        },
    },
    "hopper-vel": {
        # measured at random init (episodes end after ~20 steps); raised to full
        # 200-step episodes at the single-env MuJoCo rate (benchmarks.md)
        "horizon": 200,
        "per_step": 3.000e-04,
        "iteration": {
            "safe-meta-dual": 10.73,
            "maml": 11.83,
            "meta-cpo": 12.18,
            "meta-crpo": 11.55,
        },
        "adapt_per_task": {
            "dual": 0.0410,
            "cpo": 0.2832,
            "crpo": 0.3299,
            "ppo-lagrangian": 0.1378,
            "focops": 0.1012,
            "pg": 0.0058,
        },
    },
    "swimmer-vel": {
        "horizon": 200,
        "per_step": 2.003e-04,
        "iteration": {"safe-meta-dual": 8.36, "maml": 8.91, "meta-cpo": 9.63, "meta-crpo": 9.20},
        "adapt_per_task": {
            "dual": 0.0622,
            "cpo": 0.3284,
            "crpo": 0.0772,
            "ppo-lagrangian": 0.1358,
            "focops": 0.1552,
            "pg": 0.0096,
        },
    },
    "humanoid-dir": {
        # measured at random init (episodes end after ~20 steps); raised to full
        # 200-step episodes at the single-env MuJoCo rate (benchmarks.md)
        "horizon": 200,
        "per_step": 5.500e-04,
        "iteration": {
            "safe-meta-dual": 25.22,
            "maml": 28.43,
            "meta-cpo": 30.53,
            "meta-crpo": 23.69,
        },
        "adapt_per_task": {
            "dual": 0.0820,
            "cpo": 0.1361,
            "crpo": 0.0829,
            "ppo-lagrangian": 0.2842,
            "focops": 0.3412,
            "pg": 0.0500,
        },
    },
}

#: Seconds per (instance × step) of verify-tabular and per instance of the meta-gradient bias.
TABULAR_SECONDS_PER_INSTANCE_STEP = 0.01
BIAS_SECONDS_PER_INSTANCE = 0.5
VERIFY_SAMPLED_SECONDS_PER_INSTANCE_STEP_EPISODE = 0.002

_REFERENCE_BATCH = 10 * 10  # tasks × episodes of the bench


#: Rates measured on this machine by ``safemeta reproduce --measure-rates`` (``OUT/rates.json``),
#: used before :data:`RATES` once loaded by :func:`load_measured`.
MEASURED: dict[str, dict[str, Any]] = {}


def load_measured(path) -> None:
    """Use the rates of ``path`` (``OUT/rates.json``) before the built-in :data:`RATES`."""
    import json
    from pathlib import Path

    MEASURED.clear()
    path = Path(path)
    if path.is_file():
        data = json.loads(path.read_text(encoding="utf-8"))
        MEASURED.update({k: v for k, v in data.items() if v.get("iteration")})


def _rates(family: str) -> tuple[dict[str, Any], bool]:
    if family in MEASURED:
        return MEASURED[family], True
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
        grow = FIXED_FRACTION + (1.0 - FIXED_FRACTION) * batch * scale
        train = cfg["iterations"] * per_it * grow
        t = cfg["test"]
        rule = get_learner(algo).rule_name
        test = _meta_test_seconds(
            rates,
            budget,
            rule,
            t["num_tasks"],
            # with decide, the cap: an upper bound (rounds stop once a task-step is decided)
            max(t.get("max_eval_episodes") or t["eval_episodes"], t["explore_episodes"]),
            t["steps"],
        )
        return CELL_OVERHEAD + train + test, exact
    ev = (budget.max_eval_episodes or budget.eval_episodes) if budget.decide else 0
    eps = max(budget.eval_episodes, ev, budget.episodes(cell.scenario))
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
    batches (``safemeta.experiments.bench.algorithms``). An algorithm that fails is recorded
    under ``errors`` instead of stopping the measurement."""
    import time

    import torch

    from safemeta.experiments.bench.algorithms import bench_adaptation_steps
    from safemeta.experiments.reproduce.plan import ALGORITHMS
    from safemeta.experiments.runs.build import build, resolve_config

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
