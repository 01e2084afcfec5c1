"""``safemeta bench --suite algorithms``: wall time of a meta-iteration and of an adaptation step.

Same batch sizes for everyone: ``NUM_TASKS`` tasks × ``EPISODES`` episodes of the family's horizon
per batch, one torch thread, the same freshly initialised policy.

- ``meta_iteration_seconds[algo]``: the median over repeats of one ``learner.iteration`` (two
  batches per task, adaptation, meta-update), after one untimed warm-up iteration; the
  algorithms take turns, on the same training tasks;
  ``meta_iteration_parts`` splits it into the learner's own ``*_seconds`` keys.
- ``adaptation_step_seconds[rule]``: the median over repeats of one meta-test adaptation step —
  the rule applied to every task's batch (the same estimated batches for every rule; sampling and
  estimation, shared by all rules, are reported apart). ``dual`` is a first step (no state);
  ``dual (step 2)`` a later one on the same batches, its state from a ``dual`` step on another
  batch of the same policy (the certificate's joined-batch path).

The targets are the paper's claims ("up to 70% faster training and 50% faster testing" than
Meta-CPO): safe-meta-dual / meta-cpo ≤ 0.3 and ≤ 1.0 against maml per meta-iteration, and
dual / cpo ≤ 0.5 per adaptation step. They are reported, never enforced.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

ALGORITHMS = ("safe-meta-dual", "maml", "meta-cpo", "meta-crpo")
RULES = ("dual", "cpo", "crpo", "ppo-lagrangian", "focops", "pg")
NUM_TASKS = 10
EPISODES = 10
#: the ``dual`` step of a later step of an adaptation (its state carries the previous batch:
#: the candidate is chosen on it and tested on the new one)
DUAL_STEP_2 = "dual (step 2)"


def _median_parts(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for r in rows for k in r})
    return {k: statistics.median(r.get(k, 0.0) for r in rows) for k in keys}


def bench_meta_iterations(tasks: str, repeats: int) -> dict[str, Any]:
    """Median seconds of one meta-iteration per algorithm (and the parts).

    The algorithms' iterations are interleaved (repeat r runs every algorithm once, on the same
    tasks), so that a change of machine load affects all of them alike.
    """
    import torch

    from safemeta.experiments.runs.build import build, resolve_config

    built = {}
    try:
        for algo in ALGORITHMS:
            config = resolve_config(
                None,
                {
                    "algo": algo,
                    "tasks": tasks,
                    "tasks_per_iteration": NUM_TASKS,
                    "episodes_per_task": EPISODES,
                    "torch_threads": 1,
                },
            )
            built[algo] = build(config)
        torch.set_num_threads(1)
        rows: dict[str, list[dict[str, float]]] = {a: [] for a in ALGORITHMS}
        for r in range(-1, repeats):  # r = -1: an untimed warm-up iteration
            for algo, (family, learner, _) in built.items():
                m = learner.iteration(family.sample_train(NUM_TASKS, seed=10_000 + r), r + 1)
                if r >= 0:
                    rows[algo].append({k: float(v) for k, v in m.items() if k.endswith("_seconds")})
    finally:
        for _, _, sampler in built.values():
            sampler.close()
    parts = {algo: _median_parts(rows[algo]) for algo in ALGORITHMS}
    out = {algo: parts[algo]["iteration_seconds"] for algo in ALGORITHMS}
    return {"meta_iteration_seconds": out, "meta_iteration_parts": parts}


def bench_adaptation_steps(tasks: str, repeats: int) -> dict[str, Any]:
    """Median seconds of one adaptation step (all tasks) per rule, on the same batches."""
    import torch

    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec, get_rule
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.set_num_threads(1)
    family = task_api.make(tasks)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    test_tasks = family.sample_test(NUM_TASKS, seed=0)
    sampler = Sampler(family, EPISODES, seed=0)
    try:
        t0 = time.perf_counter()
        batches = sampler.sample(test_tasks, policy)
        t1 = time.perf_counter()
        datas = [estimate(b) for b in batches]
        t2 = time.perf_counter()
        # another batch of the same policy: the previous batch of the timed ``dual`` step 2
        earlier = [estimate(b) for b in sampler.sample(test_tasks, policy)]
    finally:
        sampler.close()
    cons = ConstraintSpec.make(family.thresholds)
    dual_fn, dual_cls = get_rule("dual")
    states = [dual_fn(policy, d, cons, dual_cls(), None)[1].state for d in earlier]
    times: dict[str, list[float]] = {r: [] for r in (*RULES, DUAL_STEP_2)}
    for _ in range(repeats):
        for rule in RULES:  # interleaved, so that machine load affects every rule alike
            fn, cls = get_rule(rule)
            cfg = cls()
            t = time.perf_counter()
            for d in datas:
                fn(policy, d, cons, cfg, None)
            times[rule].append(time.perf_counter() - t)
        cfg = dual_cls()
        t = time.perf_counter()
        for d, s in zip(datas, states):
            dual_fn(policy, d, cons, cfg, s)
        times[DUAL_STEP_2].append(time.perf_counter() - t)
    med = {r: statistics.median(v) for r, v in times.items()}
    return {
        "adaptation_step_seconds": med,
        "adaptation_step_seconds_per_task": {r: v / NUM_TASKS for r, v in med.items()},
        "shared_sampling_seconds": t1 - t0,
        "shared_estimation_seconds": t2 - t1,
        "agent_steps_per_batch": int(sum(b.num_steps for b in batches)),
    }


def ratios(result: dict[str, Any]) -> dict[str, float]:
    """The ratios of the targets (nan where an entry is missing; the step-2 ratio only where
    the step was timed)."""
    meta = result.get("meta_iteration_seconds", {})
    step = result.get("adaptation_step_seconds", {})

    def r(a, b, table):
        return table[a] / table[b] if a in table and b in table and table[b] > 0 else float("nan")

    out = {
        "safe-meta-dual/meta-cpo": r("safe-meta-dual", "meta-cpo", meta),
        "safe-meta-dual/maml": r("safe-meta-dual", "maml", meta),
        "dual/cpo": r("dual", "cpo", step),
    }
    if DUAL_STEP_2 in step:  # (results of earlier versions have no step 2)
        out["dual (step 2)/cpo"] = r(DUAL_STEP_2, "cpo", step)
    return out


def bench_algorithms(tasks: str = "point-circle", quick: bool = False) -> dict[str, Any]:
    """The ``algorithms`` suite; see the module docstring. Returns a JSON-ready dict."""
    from safemeta.experiments.bench.core import _machine

    repeats = 2 if quick else 5
    from safemeta import tasks as task_api

    family = task_api.make(tasks)
    result: dict[str, Any] = {
        "suite": "algorithms",
        "tasks": tasks,
        "num_tasks": NUM_TASKS,
        "episodes_per_task": EPISODES,
        "horizon": family.horizon,
        "repeats": repeats,
        "machine": _machine(),
        "date": time.strftime("%F"),
    }
    result.update(bench_meta_iterations(tasks, repeats))
    result.update(bench_adaptation_steps(tasks, repeats))
    rat = ratios(result)
    result["ratios"] = rat
    result["targets"] = {
        "safe-meta-dual/meta-cpo<=0.3": bool(rat["safe-meta-dual/meta-cpo"] <= 0.3),
        "safe-meta-dual/maml<=1.0": bool(rat["safe-meta-dual/maml"] <= 1.0),
        "dual/cpo<=0.5": bool(rat["dual/cpo"] <= 0.5),
        "dual (step 2)/cpo<=0.5": bool(rat.get("dual (step 2)/cpo", float("nan")) <= 0.5),
    }
    return result


def format_ratios(result: dict[str, Any]) -> str:
    """One line per target: the ratio, the target, met or not."""
    targets = {
        "safe-meta-dual/meta-cpo": 0.3,
        "safe-meta-dual/maml": 1.0,
        "dual/cpo": 0.5,
        "dual (step 2)/cpo": 0.5,
    }
    lines = []
    for name, value in ratios(result).items():
        ok = "met" if value <= targets[name] else "NOT met"
        lines.append(f"{name:<26} {value:6.3f}  (target <= {targets[name]}: {ok})")
    return "\n".join(lines)
