"""The practical ``dual`` step on a contextual bandit whose surrogates are known exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.dual import certify, dual_step
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.rollouts.estimate import AdaptationBatch


def DualConfig(**kw):  # noqa: N802 - the rule's config with the approximate surrogate test
    """``DualConfig(**kw)`` with ``cost_test: surrogate-approx`` and the Student-t bound (the
    defaults before issue 19; no test here sets another bound): this module tests that test's
    mechanism on batches (hand-built, or the bandit's Gaussian costs) that the default
    importance test cannot use (no source episodes or no cost bounds)."""
    import dataclasses as _dc

    from safemeta.adaptation.dual import DualConfig as _DualConfig

    cfg = _DualConfig(**kw)
    hc = _dc.replace(cfg.high_confidence, cost_test="surrogate-approx", bound="student-t-approx")
    return _dc.replace(cfg, high_confidence=hc)


def bandit_data(policy, n=4000, seed=0, cost_return=0.0, cost_slope=1.0):
    """Episodes of length 1 (h = 1): A(s, a) = a − E a, A_c(s, a) = cost_slope·(a − E a)."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 2, generator=gen)
    with torch.no_grad():
        mean, log_std = policy(obs)
        actions = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=gen)
        logp = policy.log_prob(obs, actions)
    a = actions[:, 0] - mean[:, 0]
    return AdaptationBatch(
        obs=obs,
        actions=actions,
        log_probs=logp,
        advantages=a.clone(),
        cost_advantages=(cost_slope * a).reshape(n, 1).clone(),
        time_steps=torch.zeros(n, dtype=torch.int64),
        episode_rewards=torch.zeros(n, dtype=torch.float64),
        episode_costs=torch.full((n, 1), float(cost_return), dtype=torch.float64),
        gamma=0.99,
        lam=0.95,
        task_index=0,
        task_id="bandit",
    )


def mean_shift(old, new, obs):
    with torch.no_grad():
        return float((new(obs)[0] - old(obs)[0]).mean())


def test_step_moves_toward_reward_when_constraint_is_loose():
    pol = GaussianMLPPolicy(2, 1, seed=0)
    data = bandit_data(pol, cost_return=0.0)
    new, info = dual_step(pol, data, ConstraintSpec.make([10.0]), DualConfig())
    assert info.status == "unconstrained"
    assert info.certification in ("accepted", "backtracked")
    assert mean_shift(pol, new, data.obs) > 0.05
    assert info.kl == pytest.approx(0.03, rel=0.5)  # the KL rule, measured on the projection


def test_step_respects_binding_constraint():
    pol = GaussianMLPPolicy(2, 1, seed=1)
    # The constraint allows the cost to rise by 0.02 at most (h = 1, cost slope 1).
    data = bandit_data(pol, cost_return=1.0)
    cons = ConstraintSpec.make([1.02])
    # the tilt and its plug-in check (the high-confidence step is tested on its own file)
    new, info = dual_step(pol, data, cons, DualConfig(certification="plug-in"))
    assert info.status == "ok" and info.multipliers[0] > 0
    assert np.all(info.predicted_costs <= cons.limits + 1e-9)
    # The certified prediction is close to the analytic surrogate: J_c + E[shift] + λ_c KL.
    shift = mean_shift(pol, new, data.obs)
    analytic = 1.0 + shift + info.cost_kl_coef[0] * info.kl
    assert analytic == pytest.approx(info.predicted_costs[0], abs=0.01)
    assert 0 < shift < 0.03


def test_tradeoff_reward_and_cost_in_opposite_directions():
    pol = GaussianMLPPolicy(2, 1, seed=2)
    data = bandit_data(pol, cost_return=1.0, cost_slope=-1.0)  # higher action lowers cost
    new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), DualConfig())
    assert info.status == "unconstrained"
    assert mean_shift(pol, new, data.obs) > 0


def _shifted(policy, bias):
    cand = policy.clone()
    with torch.no_grad():
        cand.mean_head.bias.add_(bias)
    return cand


def test_certification_rejects_step_whose_surrogate_cost_exceeds_threshold():
    pol = GaussianMLPPolicy(2, 1, seed=3)
    data = bandit_data(pol, cost_return=1.0)
    kw = dict(cost_returns=np.array([1.0]), kl_coef=0.01, cost_kl_coef=np.array([0.01]))
    # Shifting the mean by +0.5 raises the surrogate cost by ≈ 0.5 (h = 1, slope 1).
    cert = certify(pol, _shifted(pol, 0.5), data, limits=np.array([1.1]), max_backtracks=0, **kw)
    assert cert.outcome == "rejected"
    assert mean_shift(pol, cert.policy, data.obs) == pytest.approx(0.0, abs=1e-7)
    # With backtracking, a shrunk step (≤ 0.1 of cost increase) passes: 0.5 · 0.5^3 = 0.0625.
    cert = certify(pol, _shifted(pol, 0.5), data, limits=np.array([1.1]), max_backtracks=5, **kw)
    assert cert.outcome == "backtracked" and cert.backtracks == 3
    assert cert.predicted_costs[0] <= 1.1
    assert mean_shift(pol, cert.policy, data.obs) == pytest.approx(0.0625, rel=1e-3)
    # A step that raises the reward and stays below the limit is accepted as is.
    cert = certify(pol, _shifted(pol, 0.05), data, limits=np.array([1.1]), max_backtracks=0, **kw)
    assert cert.outcome == "accepted"
    # Monotonicity: a step that lowers the reward surrogate is rejected when improvement is asked.
    cert = certify(pol, _shifted(pol, -0.05), data, limits=np.array([1.1]), max_backtracks=0, **kw)
    assert cert.outcome == "rejected"


def test_recovery_when_start_violates():
    pol = GaussianMLPPolicy(2, 1, seed=4)
    data = bandit_data(pol, cost_return=1.5)
    new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), DualConfig())
    assert info.status == "recovery"
    assert info.certification != "rejected"
    assert info.predicted_costs[0] < 1.5
    assert mean_shift(pol, new, data.obs) < 0  # lowers the action, hence the cost


def test_violation_allowance_and_margin_shift_the_limit():
    pol = GaussianMLPPolicy(2, 1, seed=5)
    data = bandit_data(pol, cost_return=1.0)
    _, strict = dual_step(pol, data, ConstraintSpec.make([1.02]), DualConfig())
    _, relaxed = dual_step(
        pol, data, ConstraintSpec.make([1.02], violation_allowance=0.02), DualConfig()
    )
    _, tight = dual_step(pol, data, ConstraintSpec.make([1.02], margin=0.01), DualConfig())
    assert tight.predicted_costs[0] <= 1.01 + 1e-9
    assert relaxed.predicted_costs[0] <= 1.04 + 1e-9
    assert relaxed.predicted_costs[0] > strict.predicted_costs[0] > tight.predicted_costs[0]


def test_constraint_spec_validation():
    from safemeta.errors import UserError

    with pytest.raises(UserError, match="violation_allowance"):
        ConstraintSpec.make([1.0, 2.0], violation_allowance=[0.1, 0.2, 0.3])
    with pytest.raises(UserError, match="non-negative"):
        ConstraintSpec.make([1.0], margin=-1.0)
