"""The exact constrained optimum of benchmarks/exact_optimum.py against brute force."""

from __future__ import annotations

import importlib.util
import itertools
import pathlib

import numpy as np
import pytest
import scipy.optimize

from safemeta.tasks.exact import ContextBanditTasks, TabularCMDPTasks, finite_horizon_returns

_PATH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "exact_optimum.py"
_spec = importlib.util.spec_from_file_location("exact_optimum", _PATH)
opt = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(opt)


def _tiny(seed, S=2, A=2):
    rng = np.random.default_rng(seed)
    P = rng.dirichlet(np.ones(S), size=(S, A))
    r = rng.uniform(size=(S, A))
    c = rng.uniform(size=(1, S, A))
    rho = rng.dirichlet(np.ones(S))
    return P, r, c, rho


def _brute(P, r, c, rho, d, gamma, H):
    """max over mixtures of deterministic Markov policies (one constraint: the optimum is a
    mixture of at most two of them), by enumeration."""
    S, A, _ = P.shape
    vals = []
    for acts in itertools.product(range(A), repeat=S * H):
        pi = np.zeros((H, S, A))
        for t in range(H):
            for s in range(S):
                pi[t, s, acts[t * S + s]] = 1.0
        j, jc = opt.markov_returns(P, r, c, rho, pi, gamma)
        vals.append((j, float(jc[0])))
    best = -np.inf
    for j, jc in vals:
        if jc <= d:
            best = max(best, j)
    for (j1, c1), (j2, c2) in itertools.product(vals, vals):
        if c1 <= d < c2:
            w = (d - c1) / (c2 - c1)
            best = max(best, (1 - w) * j1 + w * j2)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_tabular_lp_equals_brute_force_on_tiny_cmdps(seed):
    P, r, c, rho = _tiny(seed)
    gamma, H = 0.9, 3
    # a threshold between the cheapest and the unconstrained cost, so the constraint binds
    lo = _brute(P, -c[0], c, rho, np.inf, gamma, H)  # −(min cost)
    d = 0.5 * (-lo) + 0.5 * float(c.max()) * (1 - gamma**H) / (1 - gamma)
    j_lp, x = opt.tabular_optimum(P, r, c, rho, [d], gamma, H)
    assert j_lp == pytest.approx(_brute(P, r, c, rho, d, gamma, H), abs=1e-9)
    # the LP's Markov policy attains its value and meets the threshold
    j, jc = opt.markov_returns(P, r, c, rho, opt.markov_policy(x), gamma)
    assert j == pytest.approx(j_lp, abs=1e-9)
    assert jc[0] <= d + 1e-9


def test_tabular_lp_infeasible_and_stationary_evaluation():
    P, r, c, rho = _tiny(7)
    assert opt.tabular_optimum(P, r, c, rho, [-1.0], 0.9, 3)[0] == -np.inf
    # a stationary policy repeated over time: the family's exact returns
    pi = np.random.default_rng(0).dirichlet(np.ones(2), size=2)
    j, jc = opt.markov_returns(P, r, c, rho, np.stack([pi] * 5), 0.9)
    j2, jc2 = finite_horizon_returns(P, r, c, rho, pi, 0.9, 5)
    assert j == pytest.approx(j2, abs=1e-12) and jc == pytest.approx(jc2, abs=1e-12)


def test_tabular_optimum_of_family_tasks_beats_the_start_policy():
    fam = TabularCMDPTasks(slack=(0.1, 0.3))
    for task in fam.sample_test(3, seed=0):
        probs = np.exp(task.start_logits)
        probs /= probs.sum(-1, keepdims=True)
        j0, jc0 = fam.exact_returns(task, probs)
        assert jc0[0] < fam.thresholds[0]
        assert opt.task_optimum(fam, task) >= j0 - 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_bandit_closed_form_equals_numeric_qp(seed):
    fam = ContextBanditTasks(contexts=8, slack=(0.1, 0.3))
    task = fam.sample_test(1, seed=seed)[0]
    x = fam.context_grid()
    d = fam.thresholds[0]
    j_star = opt.task_optimum(fam, task)

    def neg(mu):
        return -fam.exact_returns(task, mu, np.zeros_like(mu))[0] / fam.h

    cons = {"type": "ineq", "fun": lambda mu: 1 - fam.exact_returns(task, mu, 0 * mu)[1][0] / d}
    res = scipy.optimize.minimize(
        neg, np.zeros(x.size), constraints=[cons], method="SLSQP", options={"ftol": 1e-12}
    )
    assert res.success
    assert j_star == pytest.approx(-res.fun * fam.h, rel=1e-6, abs=1e-6)
    # no Gaussian policy meeting d does better (random feasible ones, exact evaluation)
    rng = np.random.default_rng(seed)
    for _ in range(200):
        mu, sd = rng.normal(0, 1, x.size), np.exp(rng.normal(-1, 1, x.size))
        j, jc = fam.exact_returns(task, mu, sd)
        if jc[0] <= d:
            assert j <= j_star + 1e-9


def test_task_statement_of_a_meta_policy_against_exact_costs_on_context_bandit():
    """The statement made from 40 tasks × 10 sampled episodes (the real sampler, discounted
    costs) against the exact J_c of the same policy on 2000 fresh tasks: the exact share of
    tasks above the bound q is at most α_task-ish (its mean over calibration draws is ≤ 1/41 at
    rank 40 of 40; a share above 15% has probability < 0.2%), and q is not below the exact
    median (the bound is an upper bound)."""
    import copy

    import torch

    from safemeta.config import from_dict
    from safemeta.experiments.config import TrainConfig
    from safemeta.experiments.run import build

    cfg = from_dict(
        TrainConfig,
        {
            "algo": "safe-meta-dual",
            "tasks": "context-bandit",
            "task_overrides": {"slack": [0.1, 0.3]},
            "episodes_per_task": 10,
            "seed": 0,
        },
    )
    family, learner, sampler = build(cfg)
    st = learner.task_statement(family.sample_train(40, seed=5))
    sampler.close()
    p64 = copy.deepcopy(learner.policy).double()
    with torch.no_grad():
        mean, log_std = p64(torch.as_tensor(family.context_grid()[:, None]))
    mu, sd = mean[:, 0].numpy(), np.exp(log_std[:, 0].numpy())
    jc = np.array([family.exact_returns(t, mu, sd)[1][0] for t in family.sample_test(2000, 9)])
    q = st["bound"][0]
    assert np.mean(jc > q) <= 0.15
    assert q >= np.median(jc)
    assert st["holds"] == bool(q <= family.thresholds[0])
