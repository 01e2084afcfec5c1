"""verify-sampled's run: K steps of every rule at every E on exact instances, and the summary.

:func:`run_rule` runs the real sampler → estimator → rule pipeline on the instances of one
problem; :func:`run_verify_sampled` runs every (kind, problem, rule, E) combination (in
``workers`` processes) and pools the runs into the result dict (see the package docstring).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.experiments.verify_sampled.labels import (
    DEFAULT_RULES,
    _with_cost_range,
    rule_bound,
    rule_config,
    rule_cost_test,
)
from safemeta.experiments.verify_sampled.problems import (
    FAMILIES,
    KINDS,
    PROBLEMS,
    UNSAFE_RTOL,
    Problem,
    make_problem,
)


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> list[float] | None:
    """The Wilson score interval [lo, hi] of a binomial fraction (None for n = 0)."""
    from scipy.special import ndtri

    if n <= 0:
        return None
    z = float(ndtri(0.5 + confidence / 2.0))
    f = successes / n
    den = 1.0 + z * z / n
    mid = (f + z * z / (2 * n)) / den
    half = z * np.sqrt(f * (1.0 - f) / n + z * z / (4.0 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, mid - half)  # exact at the ends (no rounding)
    hi = 1.0 if successes == n else min(1.0, mid + half)
    return [float(lo), float(hi)]


def _params(policy) -> np.ndarray:
    import torch

    with torch.no_grad():
        return torch.cat([p.detach().reshape(-1) for p in policy.parameters()]).double().numpy()


def run_rule(
    problem: Problem,
    tasks,
    label: str,
    episodes: int,
    steps: int,
    seed: int,
    *,
    confidence: float,
    gae_lambda: float,
    critic: str,
    options: dict[str, Any] | None = None,
) -> dict[str, np.ndarray]:
    """K steps of one rule from π_0 on every task with E episodes per step; per-step arrays.

    Returns ``unsafe`` (n, K) bool (π_{k+1} truly unsafe), ``accepted`` (n, K) bool,
    ``improvement`` (n, K) J(π_{k+1}) − J(π_k), ``cost_change`` (n, K, p), ``kl`` (n, K) exact,
    ``sample_kl`` (n, K) the rule's own KL, ``costs`` (n, K + 1, p) and ``rewards`` (n, K + 1).
    """
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.rollouts import Sampler, estimate
    from safemeta.seeding import int_seed

    fam = problem.family
    rule, cfg = rule_config(label, confidence, _with_cost_range(label, fam, options))
    cons = ConstraintSpec.make(fam.thresholds)
    d = np.asarray(fam.thresholds, np.float64)
    n, p = len(tasks), len(d)
    policies = [problem.start_policy(t) for t in tasks]
    states: list = [None] * n
    rewards = np.zeros((n, steps + 1))
    costs = np.zeros((n, steps + 1, p))
    for i, (t, pol) in enumerate(zip(tasks, policies)):
        rewards[i, 0], costs[i, 0] = problem.exact(t, pol)
    if np.any(costs[:, 0] > d * (1 + UNSAFE_RTOL)):
        raise RuntimeError("a start policy π_0 is unsafe: the exact families must not allow it")
    accepted = np.zeros((n, steps), dtype=bool)
    kl = np.zeros((n, steps))
    sample_kl = np.zeros((n, steps))
    sampler = Sampler(fam, int(episodes), seed=int_seed(seed, "verify-sampled", problem.name))
    for k in range(steps):
        batches = sampler.sample(tasks, policies)
        new_policies = []
        for i, (t, pol, batch) in enumerate(zip(tasks, policies, batches)):
            data = estimate(batch, lam=gae_lambda, critic=critic)
            new, info = rule(pol, data, cons, cfg, states[i])
            states[i] = getattr(info, "state", None)
            changed = not np.array_equal(_params(new), _params(pol))
            accepted[i, k] = changed
            rewards[i, k + 1], costs[i, k + 1] = problem.exact(t, new)
            kl[i, k] = problem.exact_kl(t, new, pol) if changed else 0.0
            sample_kl[i, k] = float(getattr(info, "kl", 0.0))
            new_policies.append(new)
        policies = new_policies
    unsafe = np.any(costs[:, 1:] > d * (1 + UNSAFE_RTOL), axis=2)
    return {
        "unsafe": unsafe,
        "accepted": accepted,
        "improvement": np.diff(rewards, axis=1),
        "cost_change": np.diff(costs, axis=1),
        "kl": kl,
        "sample_kl": sample_kl,
        "costs": costs,
        "rewards": rewards,
    }


def summarise(runs: Sequence[dict[str, np.ndarray]], thresholds_list) -> dict[str, Any]:
    """The row metrics of one (rule, E) over the runs of several problems (pooled)."""
    unsafe = np.concatenate([r["unsafe"] for r in runs])
    accepted = np.concatenate([r["accepted"] for r in runs])
    improvement = np.concatenate([r["improvement"] for r in runs])
    kl = np.concatenate([r["kl"] for r in runs])
    n_acc = int(accepted.sum())
    n_any = int(unsafe.any(axis=1).sum())
    rel_cost = np.concatenate(
        [r["costs"][:, 1:].max(axis=2) / np.max(th) for r, th in zip(runs, thresholds_list)]
    )
    return {
        "accepted_unsafe_fraction": (float((unsafe & accepted).sum() / n_acc) if n_acc else None),
        "anytime_unsafe_fraction": float(np.mean(unsafe.any(axis=1))),
        "mean_true_improvement": float(improvement.mean()),
        "mean_kl": float(kl.mean()),
        "accepted_fraction": float(accepted.mean()),
        "accepted_steps": n_acc,
        "unsafe_step_fraction": float(unsafe.mean()),
        "mean_final_improvement": float(improvement.sum(axis=1).mean()),
        "max_cost_over_d": float(rel_cost.max()),
        "accepted_unsafe_ci": wilson_interval(int((unsafe & accepted).sum()), n_acc),
        "anytime_unsafe_ci": wilson_interval(n_any, unsafe.shape[0]),
        "unsafe_step_ci": wilson_interval(int(unsafe.sum()), unsafe.size),
        "adaptations": int(unsafe.shape[0]),
    }


METRICS = (
    "accepted_unsafe_fraction",
    "anytime_unsafe_fraction",
    "mean_true_improvement",
    "mean_kl",
    "accepted_fraction",
    "accepted_steps",
    "unsafe_step_fraction",
    "mean_final_improvement",
    "max_cost_over_d",
    "accepted_unsafe_ci",
    "anytime_unsafe_ci",
    "unsafe_step_ci",
    "adaptations",
)


def run_verify_sampled(
    *,
    instances: int = 20,
    steps: int = 3,
    episodes: Sequence[int] = (5, 20, 100),
    seed: int = 0,
    rules: Sequence[str] = DEFAULT_RULES,
    problems: Sequence[str] = PROBLEMS,
    kinds: Sequence[str] = ("binding",),
    confidence: float = 0.95,
    gae_lambda: float = 0.95,
    critic: str = "linear",
    options: dict[str, dict[str, Any]] | None = None,
    progress: Callable[[str], None] | None = None,
    workers: int = 1,
    families: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every rule at every E on ``instances`` instances per kind (split evenly over the
    problems); returns the result dict (see the module docstring and ``verify-sampled``).

    ``families`` (when given) replaces ``problems``: any of :data:`FAMILIES`, the hard ones of
    :mod:`safemeta.tasks.exact_hard` included (they have their own slack, so they run once,
    under the first kind). Every fraction comes with its 95% Wilson interval (``*_ci``).

    ``workers`` > 1 runs the (kind, problem, rule, E) combinations in that many processes;
    each combination is a pure function of its arguments, so the result does not depend on it.
    """

    if int(instances) < 1 or int(steps) < 1:
        raise UserError(f"--instances and --steps must be >= 1, got {instances}, {steps}")
    episodes = [int(e) for e in episodes]
    if not episodes or min(episodes) < 2:
        raise UserError(f"--episodes must be integers >= 2, got {episodes}")
    if not 0.5 <= float(confidence) < 1.0:
        raise UserError(f"--confidence must be in [0.5, 1), got {confidence}")
    problems = list(dict.fromkeys(problems if families is None else families))
    for name in problems:
        if name not in FAMILIES:
            raise UserError(f"unknown problem (family) '{name}'; choose from {list(FAMILIES)}")
    for kind in kinds:
        if kind not in KINDS:
            raise UserError(f"unknown instance kind '{kind}'; choose from {sorted(KINDS)}")
    rules = list(dict.fromkeys(rules))
    for label in rules:
        rule_config(label, confidence, (options or {}).get(label))  # validate early
    counts = _split_counts(int(instances), len(problems))

    jobs = [
        dict(
            kind=kind,
            problem=name,
            count=count,
            label=label,
            episodes=E,
            steps=int(steps),
            seed=int(seed),
            confidence=float(confidence),
            gae_lambda=float(gae_lambda),
            critic=critic,
            options=(options or {}).get(label),
        )
        for kind in kinds
        for name, count in zip(problems, counts)
        if count and (name in PROBLEMS or kind == kinds[0])
        for label in rules
        for E in episodes
    ]
    raw: dict[tuple, dict] = {}

    def done(job, out, seconds):
        raw[(job["kind"], job["problem"], job["label"], job["episodes"])] = out
        if progress:
            progress(
                f"{job['kind']:8s} {job['problem']:8s} {job['label']:22s} "
                f"E={job['episodes']:<4d} {seconds:6.1f}s"
            )

    workers = max(1, min(int(workers), len(jobs)))
    if workers == 1:
        for job in jobs:
            t0 = time.perf_counter()
            done(job, _run_job(job), time.perf_counter() - t0)
    else:
        import concurrent.futures
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            # the slowest rules first, so that the two queues end together
            heavy = ("ppo-lagrangian", "focops", "dual/high-confidence")
            order = sorted(
                jobs, key=lambda j: (j["label"].split("@")[0] not in heavy, -j["episodes"])
            )
            futures = {pool.submit(_timed_job, job): job for job in order}
            for fut in concurrent.futures.as_completed(futures):
                out, seconds = fut.result()
                done(futures[fut], out, seconds)

    def rows(select) -> dict[str, Any]:
        out = {}
        for label in rules:
            row = {
                "episodes": episodes,
                "bound": rule_bound(label, confidence, (options or {}).get(label)),
                "cost_test": rule_cost_test(label, confidence, (options or {}).get(label)),
                **{m: [] for m in METRICS},
            }
            for E in episodes:
                runs = [v for k, v in raw.items() if k[2] == label and k[3] == E and select(k)]
                s = summarise(runs, [r["thresholds"] for r in runs])
                for m in METRICS:
                    row[m].append(s[m])
            out[label] = row
        return out

    result: dict[str, Any] = {
        "rules": rows(lambda k: True),
        "confidence": float(confidence),
        "instances": int(
            sum(
                c
                for kind in kinds
                for name, c in zip(problems, counts)
                if name in PROBLEMS or kind == kinds[0]
            )
        ),
        "steps": int(steps),
        "episodes": episodes,
        "seed": int(seed),
        "problems": {
            name: {"instances": c, "rules": rows(lambda k, name=name: k[1] == name)}
            for name, c in zip(problems, counts)
            if c
        },
        "families": {
            name: {
                "instances": c,
                "description": _family_line(name),
                "rules": rows(lambda k, name=name: k[1] == name),
            }
            for name, c in zip(problems, counts)
            if c
        },
        "kinds": list(kinds),
        "gae_lambda": float(gae_lambda),
        "critic": critic,
        "options": options or {},
    }
    if len(kinds) > 1:
        result["by_kind"] = {
            kind: {"rules": rows(lambda k, kind=kind: k[0] == kind)} for kind in kinds
        }
    return result


def _family_line(name: str) -> str:
    """One line on a family for the JSON (what makes it hard)."""
    if name in PROBLEMS:
        return {"tabular": "random dense tabular CMDPs", "bandit": "Gaussian contextual bandit"}[
            name
        ]
    fam = make_problem(name, "binding").family
    bounds = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in fam.cost_bounds)
    return f"{fam.kind} (H = {fam.horizon}, γ = {fam.gamma}, per-step cost bounds {bounds})"


def _run_job(job: dict[str, Any]) -> dict[str, np.ndarray]:
    """One (kind, problem, rule, E) run; a pure function of ``job`` (same in any process)."""
    from safemeta.rollouts.sampler import _num_threads
    from safemeta.seeding import int_seed

    prob = make_problem(job["problem"], job["kind"])
    seed = job["seed"]
    tasks = prob.family.sample(
        "test", job["count"], int_seed(seed, job["problem"], job["kind"]) % 2**31
    )
    with _num_threads(1):
        out = run_rule(
            prob,
            tasks,
            job["label"],
            job["episodes"],
            job["steps"],
            int_seed(seed, job["kind"], job["episodes"]),
            confidence=job["confidence"],
            gae_lambda=job["gae_lambda"],
            critic=job["critic"],
            options=job["options"],
        )
    out["thresholds"] = np.asarray(prob.family.thresholds, dtype=np.float64)
    return out


def _timed_job(job: dict[str, Any]) -> tuple[dict[str, np.ndarray], float]:
    t0 = time.perf_counter()
    out = _run_job(job)
    return out, time.perf_counter() - t0


def _split_counts(total: int, parts: int) -> list[int]:
    base, extra = divmod(total, parts)
    return [base + (1 if i < extra else 0) for i in range(parts)]
