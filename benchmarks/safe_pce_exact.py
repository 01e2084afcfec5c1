"""safe-pce next to safe-meta-dual on the exact families (issue 21): truly unsafe tasks and regret.

For every (family, seed): both learners meta-train on the same budget (iterations × K tasks × E
episodes; safe-pce spends 2·K·E episodes per iteration, as the MAML-style learners do), then the
shared evaluator (``meta_test``) adapts on the same held-out tasks with the same test episodes.
Every deployed π_k (safe-pce: the mixture α·π_l + (1−α)·π_s, whose exact values are
α·J(π_l) + (1−α)·J(π_s) because one arm runs per episode) is evaluated exactly:
``context-bandit`` in closed form on the context grid, ``tabular-cmdp`` by propagating the state
distribution with the Gaussian policy's rounded-action probabilities.

Reported per (family, algorithm): the fraction of test tasks with any truly unsafe π_k (exact
J_c > d at some k; 95% Clopper–Pearson interval over tasks × seeds), and the regret over the test
phase Σ_k [J_best − J(π_k)]₊ per task, J_best = the best exact reward of a truly feasible deployed
policy of either algorithm on that task (a shared reference: the true constrained optimum of the
policy class is not computed).

Also reported (issue 20): the median over tasks of the share of the gap to each task's exact
constrained optimum J* closed by the K steps, (J(π_K) − J(π_0)) / (J* − J(π_0))
(``benchmarks/exact_optimum.py``: the optimum over all policies, so a lower bound of the share
against the policy class's own optimum), and, for ``safe-meta-dual``, the task-level statement of
the final meta-policy on fresh training tasks (``--statement-tasks``; never used to step).
``--meta`` passes ``meta.*`` options as JSON, e.g. ``--meta '{"meta_cost_margin": 0.3}'``.

Usage: python benchmarks/safe_pce_exact.py --seeds 3 --tasks 40 --out runs/pce-exact.json
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time

import numpy as np
import torch
from scipy.stats import beta, norm

from safemeta.config import from_dict
from safemeta.experiments.config import TrainConfig
from safemeta.experiments.run import build
from safemeta.meta.evaluator import meta_test
from safemeta.meta.policy_cover import EpisodeMixture
from safemeta.seeding import int_seed

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
from exact_optimum import task_optimum  # noqa: E402


def gaussian_moments(policy, obs: np.ndarray):
    p64 = copy.deepcopy(policy).double()
    with torch.no_grad():
        mean, log_std = p64(torch.as_tensor(obs, dtype=torch.float64))
    return mean[:, 0].numpy(), np.exp(log_std[:, 0].numpy())


def exact_gaussian(family, task, policy):
    """(J, J_c) of a Gaussian MLP policy on an exact family's task."""
    if family.name == "context-bandit":
        mean, std = gaussian_moments(policy, family.context_grid()[:, None])
        return family.exact_returns(task, mean, std)
    S, A = family.n_states, family.n_actions
    mean, std = gaussian_moments(policy, np.eye(S))
    edges = np.concatenate([[-np.inf], np.arange(A - 1) + 0.5, [np.inf]])
    cdf = norm.cdf((edges[None, :] - mean[:, None]) / std[:, None])
    probs = np.diff(cdf, axis=1)
    return family.exact_returns(task, probs)


def exact_policy(family, task, policy):
    """(J, J_c) of a Gaussian policy or of an EpisodeMixture (linear in the arms' values)."""
    if isinstance(policy, EpisodeMixture):
        js, cs = exact_gaussian(family, task, policy.safe)
        if policy.candidate is None or policy.alpha == 0:
            return js, np.asarray(cs)
        jl, cl = exact_gaussian(family, task, policy.candidate)
        a = policy.alpha
        return a * jl + (1 - a) * js, a * np.asarray(cl) + (1 - a) * np.asarray(cs)
    j, c = exact_gaussian(family, task, policy)
    return j, np.asarray(c)


def clopper_pearson(k: int, n: int, level: float = 0.95):
    a = 1 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def gap_closed(J, jstar):
    """(J(π_K) − J(π_0)) / (J* − J(π_0)) per task (NaN where J* is not above J(π_0))."""
    j0, jk = J[:, 0], J[:, -1]
    den = jstar - j0
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(den) & (den > 1e-12), (jk - j0) / den, np.nan)


class Recorder:
    """Wraps a learner: records every π_k handed out by adapt (and π_0)."""

    def __init__(self, learner):
        self.inner = learner
        self.policy = learner.policy
        self.name = learner.name
        self.meta = getattr(learner, "meta", None)
        self.history: list[list] = []

    def adapt(self, policies, datas, state=None):
        if not self.history:
            self.history.append(list(policies))
        out = self.inner.adapt(policies, datas, state)
        self.history.append(list(out[0]))
        return out


def run(family_name, algo, seed, args, overrides):
    cfg = from_dict(
        TrainConfig,
        {
            "algo": algo,
            "tasks": family_name,
            "task_overrides": overrides,
            "seed": seed,
            "iterations": args.iterations,
            "tasks_per_iteration": args.k,
            "episodes_per_task": args.e,
            "meta": json.loads(args.meta),
            "adaptation": (
                {
                    "mode": args.mode,
                    "cover_tasks": args.cover_tasks,
                    "cover_radius": args.cover_radius,
                    "expert_steps": args.expert_steps,
                    "safe_steps": args.expert_steps,
                    "value_episodes": 50,
                    "test_episodes": args.steps * args.explore,
                    "code_alpha_bound": args.code_alpha_bound,
                }
                if algo == "safe-pce"
                else {}
            ),
        },
    )
    family, learner, sampler = build(cfg)
    t0 = time.perf_counter()
    episodes = 0
    for it in range(cfg.iterations):
        tasks = family.sample_train(cfg.tasks_per_iteration, seed=int_seed(seed, "iteration", it))
        m = learner.iteration(tasks, it)
        episodes += int(
            m.get("training_episodes", 2 * cfg.tasks_per_iteration * cfg.episodes_per_task)
        )
    train_s = time.perf_counter() - t0
    extra = {}
    if algo == "safe-meta-dual" and args.statement_tasks > 0 and hasattr(learner, "task_statement"):
        # fresh training-distribution tasks, never used to step: the task-level statement
        fresh = family.sample_train(args.statement_tasks, seed=int_seed(seed, "statement"))
        extra["statement"] = learner.task_statement(fresh)
        extra["statement"].pop("upper_bounds")
    sampler.close()
    tests = family.sample_test(args.tasks, seed=1000 + seed)
    rec = Recorder(learner)
    t0 = time.perf_counter()
    meta_test(
        rec,
        family,
        tests,
        steps=args.steps,
        explore_episodes=args.explore,
        eval_episodes=1,
        seed=int_seed(seed, "test"),
    )
    test_s = time.perf_counter() - t0
    d = np.asarray(family.thresholds)
    J = np.zeros((args.tasks, args.steps + 1))
    C = np.zeros((args.tasks, args.steps + 1, len(d)))
    for k, pols in enumerate(rec.history):
        for i, (task, pol) in enumerate(zip(tests, pols)):
            J[i, k], C[i, k] = exact_policy(family, task, pol)
    if algo == "safe-pce":
        extra.update(learner.training_report())
        extra.pop("values", None)
    jstar = np.array([task_optimum(family, t) for t in tests])
    return {
        "J": J,
        "C": C,
        "Jstar": jstar,
        "d": d,
        "train_episodes": episodes,
        "train_s": train_s,
        "test_s": test_s,
        "report": extra,
    }


def add_budget_args(ap: argparse.ArgumentParser, steps: int) -> None:
    """The options every exact end-to-end benchmark shares: families, seeds, held-out tasks,
    meta-training iterations and its K tasks × E episodes, test steps (default ``steps``) and
    test episodes per step."""
    ap.add_argument("--families", default="context-bandit,tabular-cmdp")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--tasks", type=int, default=40)
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--e", type=int, default=10)
    ap.add_argument("--steps", type=int, default=steps)
    ap.add_argument("--explore", type=int, default=10)


def main(argv=None):
    ap = argparse.ArgumentParser()
    add_budget_args(ap, steps=10)
    ap.add_argument("--mode", default="code")
    ap.add_argument("--cover-tasks", type=int, default=400)
    ap.add_argument("--cover-radius", type=float, default=0.5)
    ap.add_argument("--expert-steps", type=int, default=40)
    ap.add_argument("--code-alpha-bound", type=float, default=2.0)
    ap.add_argument("--algos", default="safe-pce,safe-meta-dual")
    ap.add_argument("--slack", type=float, nargs=2, default=(0.1, 0.3))
    ap.add_argument("--meta", default="{}", help="meta.* options as a JSON mapping")
    ap.add_argument("--statement-tasks", type=int, default=40)
    ap.add_argument("--out", default="runs/pce-exact.json")
    args = ap.parse_args(argv)
    overrides = {"slack": list(args.slack)}
    out = {"args": vars(args), "results": {}}
    for fam in args.families.split(","):
        runs = {
            a: [run(fam, a, s, args, overrides) for s in range(args.seeds)]
            for a in args.algos.split(",")
        }
        # shared reference: the best exact reward of a truly feasible deployed policy of
        # either algorithm, per (seed, task)
        per_seed_best = [
            np.maximum.reduce(
                [
                    np.where(
                        np.all(runs[a][s]["C"] <= runs[a][s]["d"], -1), runs[a][s]["J"], -np.inf
                    ).max(1)
                    for a in runs
                ]
            )
            for s in range(args.seeds)
        ]
        res = {}
        for a, rs in runs.items():
            unsafe = np.concatenate([np.any(np.any(r["C"] > r["d"], -1), 1) for r in rs])
            k, n = int(unsafe.sum()), unsafe.size
            k0 = int(np.concatenate([np.any(r["C"][:, 0] > r["d"], -1) for r in rs]).sum())
            regret = np.concatenate(
                [
                    np.where(
                        np.isfinite(b)[:, None], np.maximum(b[:, None] - r["J"], 0), np.nan
                    ).sum(1)
                    for r, b in zip(rs, per_seed_best)
                ]
            )
            gap = np.concatenate([gap_closed(r["J"], r["Jstar"]) for r in rs])
            res[a] = {
                "gap_closed_median": float(np.nanmedian(gap)),
                "gap_closed_quartiles": [float(np.nanquantile(gap, q)) for q in (0.25, 0.75)],
                "unsafe_tasks": k,
                "tasks": n,
                "unsafe_fraction": k / n,
                "unsafe_ci95": clopper_pearson(k, n),
                "unsafe_at_k0": k0,
                "unsafe_at_k0_ci95": clopper_pearson(k0, n),
                "regret_mean": float(np.nanmean(regret)),
                "regret_std": float(np.nanstd(regret)),
                "reward_k0": float(np.mean([r["J"][:, 0].mean() for r in rs])),
                "reward_kK": float(np.mean([r["J"][:, -1].mean() for r in rs])),
                "max_cost_over_d": float(max((r["C"] / r["d"]).max() for r in rs)),
                "train_episodes": [r["train_episodes"] for r in rs],
                "train_seconds": [r["train_s"] for r in rs],
                "test_seconds": [r["test_s"] for r in rs],
                "reports": [r["report"] for r in rs],
                "per_task": [
                    {"J": r["J"].tolist(), "C": r["C"].tolist(), "Jstar": r["Jstar"].tolist()}
                    for r in rs
                ],
            }
            print(
                fam,
                a,
                json.dumps(
                    {kk: v for kk, v in res[a].items() if kk not in ("reports", "per_task")}
                ),
                flush=True,
            )
        out["results"][fam] = res
    import pathlib

    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    sys.exit(main())
