"""The exact task families: their J and J_c checked against Monte Carlo through the shared
sampler, and (tabular) against ``safemeta.tabular.evaluate``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safemeta.experiments.verify_sampled import bandit_problem, start_policy, tabular_problem
from safemeta.policies import TabularSoftmaxPolicy
from safemeta.rollouts import Sampler
from safemeta.tabular import evaluate
from safemeta.tasks import make
from safemeta.tasks.exact import ContextBanditTasks, TabularCMDPTasks, finite_horizon_returns


def _z(samples: np.ndarray, exact: float) -> float:
    return float((samples.mean() - exact) / (samples.std(ddof=1) / np.sqrt(len(samples))))


def test_families_are_registered():
    assert isinstance(make("tabular-cmdp"), TabularCMDPTasks)
    assert isinstance(make("context-bandit", horizon=5), ContextBanditTasks)


@pytest.mark.parametrize("n_costs", [1, 2])
def test_tabular_exact_returns_match_monte_carlo(n_costs):
    fam = TabularCMDPTasks(n_costs=n_costs, horizon=15)
    tasks = fam.sample_test(5, seed=3)
    rng = np.random.default_rng(0)
    pols = [TabularSoftmaxPolicy(5, 3, rng.normal(size=(5, 3))) for _ in tasks]
    batches = Sampler(fam, 8000, seed=1).sample(tasks, pols)
    zs = []
    for task, pol, batch in zip(tasks, pols, batches):
        j, jc = fam.exact_returns(task, pol.probs())
        zs.append(_z(batch.episode_rewards().numpy(), j))
        for i in range(n_costs):
            zs.append(_z(batch.episode_costs().numpy()[:, i], jc[i]))
    # 5–15 z-scores of a correct mean: all within 4.5 standard errors
    assert np.max(np.abs(zs)) < 4.5, zs


def test_tabular_exact_returns_match_tabular_evaluate():
    """J_∞ = J_H + γ^H ρ P_π^H · V_∞ exactly, with J_∞ and V_∞ from tabular.evaluate."""
    fam = TabularCMDPTasks(n_costs=2, horizon=12)
    for task in fam.sample_test(6, seed=11):
        cmdp = fam.cmdp(task)
        probs = np.exp(task.start_logits) / np.exp(task.start_logits).sum(1, keepdims=True)
        j_h, jc_h = fam.exact_returns(task, probs)
        ev = evaluate(cmdp, probs)
        p_pi = np.einsum("sa,sat->st", probs, cmdp.transitions)
        d_h = cmdp.initial @ np.linalg.matrix_power(p_pi, fam.horizon)
        g_h = fam.gamma**fam.horizon
        assert ev.reward_return == pytest.approx(j_h + g_h * d_h @ ev.values, rel=1e-10)
        np.testing.assert_allclose(ev.cost_returns, jc_h + g_h * ev.cost_values @ d_h, rtol=1e-10)
        # and the long-horizon limit
        j_long, jc_long = finite_horizon_returns(
            cmdp.transitions, cmdp.reward, cmdp.costs, cmdp.initial, probs, cmdp.gamma, 400
        )
        assert j_long == pytest.approx(ev.reward_return, rel=1e-12)
        np.testing.assert_allclose(jc_long, ev.cost_returns, rtol=1e-12)


@pytest.mark.parametrize("kind,slack", [("binding", (0.0, 0.02)), ("loose", (0.1, 0.3))])
def test_start_policies_are_safe_with_the_drawn_slack(kind, slack):
    for prob in (tabular_problem(slack), bandit_problem(slack)):
        d = prob.family.thresholds
        for task in prob.family.sample_test(10, seed=5):
            _, jc = prob.exact(task, prob.start_policy(task))
            np.testing.assert_allclose(jc * (1 + task.slack), d, rtol=1e-9)
            assert np.all(jc <= d)


def test_bandit_exact_returns_match_monte_carlo():
    fam = ContextBanditTasks(horizon=10)
    tasks = fam.sample_test(4, seed=2)
    pols = [start_policy(t) for t in tasks]
    # move each mean off the constant start so that μ(x) depends on the context
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in pols:
            p.mean_head.weight.normal_(0.0, 0.5, generator=gen)
            p.log_std.add_(0.3)
    prob = bandit_problem((0.0, 0.02), horizon=10)
    batches = Sampler(fam, 6000, seed=4).sample(tasks, pols)
    zs = []
    for task, pol, batch in zip(tasks, pols, batches):
        j, jc = prob.exact(task, pol)
        zs.append(_z(batch.episode_rewards().numpy(), j))
        zs.append(_z(batch.episode_costs().numpy()[:, 0], jc[0]))
    assert np.max(np.abs(zs)) < 4.5, zs


def test_exact_kl_matches_the_policies_own_kl():
    prob = tabular_problem((0.0, 0.02))
    task = prob.family.sample_test(1, seed=0)[0]
    old = prob.start_policy(task)
    new = old.clone()
    with torch.no_grad():
        new.logits.add_(torch.randn(new.logits.shape, generator=torch.Generator().manual_seed(1)))
    kl = prob.exact_kl(task, new, old)
    obs = torch.eye(5)
    per_state = new.dist_kl(new(obs), old(obs)).detach().double().numpy()
    assert min(per_state) - 1e-6 <= kl <= max(per_state) + 1e-6
    assert prob.exact_kl(task, old, old) == 0.0


def test_environments_are_deterministic_given_the_seed():
    for fam in (TabularCMDPTasks(), ContextBanditTasks()):
        tasks = fam.sample_test(3, seed=0)
        if isinstance(fam, TabularCMDPTasks):
            pols = [TabularSoftmaxPolicy(5, 3, t.start_logits) for t in tasks]
        else:
            pols = [start_policy(t) for t in tasks]
        a = Sampler(fam, 4, seed=9).sample(tasks, pols, seed=5)
        b = Sampler(fam, 4, seed=9).sample(tasks, pols, seed=5)
        for x, y in zip(a, b):
            assert torch.equal(x.rewards, y.rewards) and torch.equal(x.costs, y.costs)
            assert torch.equal(x.actions, y.actions)
