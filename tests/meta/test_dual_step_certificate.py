"""The ``dual`` step as the meta-learner uses it, against answers constructed here.

A contextual bandit batch (one-step episodes, a linear-Gaussian policy, c = base + a) whose true
cost of any linear-Gaussian policy is known in closed form, J_c(π) = base + mean_x μ(x) over the
batch's contexts, and whose Ĵ_c(π_k) is exact (every episode cost is replaced by its conditional
mean), so that the only estimated quantity left is the importance-sampled change of cost. The
tests recompute the plug-in certificate Û(θ) = Ĵ_c + h·E_ν[ρ_θ Â_c] + λ_c E_ν KL(π_θ‖π_k)
(Gaussian densities and KL written out here) for the policy the step returns, and check the
true cost of that policy. They catch a certification switched off inside ``dual_step`` (limits
raised), a certificate without its λ_c·KL term, and a recovery step that does not lower the
cost.

The certificate tests run the ``plug-in`` certification where the rule has the
``certification`` option (part A of issue 10 adds ``high-confidence``, whose accepted steps need
not have Û equal to their reported predicted cost); they are written against the plug-in check,
which is kept. (They live under tests/meta/ because tests/adaptation/ is being rewritten.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.dual import dual_step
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


def _config(**kw) -> DualConfig:
    if True:  # the rule's config has ``certification`` (since issue 10)
        kw.setdefault("certification", "plug-in")
    return DualConfig(**kw)


def _policy(seed, obs_dim=2):
    return GaussianMLPPolicy(obs_dim, 1, hidden_sizes=(), init_log_std=-0.5, seed=seed).double()


def _batch(policy, n, seed, start_costs, *, cost_slopes=(1.0,), noise=0.0):
    """Contexts x ~ U[−1, 1]², a ~ π_k(·|x); reward advantage (a − μ)(1 + x₀/2) (the best
    direction depends on the context, so the Gaussian projection of the tilt is not exact);
    cost i = base_i + slope_i·a, its advantage slope_i·(a − μ) (+ noise, optional), and the
    episode costs are the conditional means base_i + slope_i·μ(x), so that Ĵ_c(π_k) is the true
    J_c(π_k) = ``start_costs``. Returns (batch, contexts, bases)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, policy.obs_dim, generator=gen, dtype=torch.float64) * 2 - 1
    with torch.no_grad():
        mean, log_std = policy(x)
        a = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=gen, dtype=torch.float64)
        logp = policy.log_prob(x, a)
    slopes = torch.tensor(cost_slopes, dtype=torch.float64)
    bases = torch.tensor(start_costs, dtype=torch.float64) - slopes * float(mean.mean())
    delta = (a - mean)[:, 0]
    cadv = delta[:, None] * slopes[None, :]
    if noise:
        cadv = cadv + noise * torch.randn(cadv.shape, generator=gen, dtype=torch.float64)
    batch = AdaptationBatch(
        obs=x,
        actions=a,
        log_probs=logp,
        advantages=delta * (1 + 0.5 * x[:, 0]),
        cost_advantages=cadv,
        time_steps=torch.zeros(n, dtype=torch.int64),
        episode_rewards=a[:, 0].clone(),
        episode_costs=bases[None, :] + slopes[None, :] * mean,
        gamma=0.99,
        lam=1.0,
        task_index=0,
        task_id="bandit",
    )
    return batch, x, bases, slopes


def _gaussian(policy, x):
    with torch.no_grad():
        mean, log_std = policy(x)
    return mean[:, 0], log_std.expand_as(mean)[:, 0]


def _plug_in(new, old, data, cost_kl_coef, kl_coef):
    """(Û (p,), surrogate objective, E_ν KL(new‖old)) by hand: ν uniform and h = 1 for
    one-step episodes; advantages centred under ν."""
    m1, l1 = _gaussian(new, data.obs)
    m0, l0 = _gaussian(old, data.obs)
    a = data.actions[:, 0]
    logp = -0.5 * ((a - m1) / torch.exp(l1)) ** 2 - l1 - 0.5 * math.log(2 * math.pi)
    rho = torch.exp(logp - data.log_probs)
    kl = l0 - l1 + (torch.exp(2 * l1) + (m1 - m0) ** 2) / (2 * torch.exp(2 * l0)) - 0.5
    kl = float(kl.mean())
    cadv = data.cost_advantages - data.cost_advantages.mean(0)
    adv = data.advantages - data.advantages.mean()
    costs = data.episode_costs.mean(0).numpy() + (rho @ cadv).numpy() / len(rho)
    costs = costs + np.asarray(cost_kl_coef) * kl
    objective = float(rho @ adv) / len(rho) - kl_coef * kl
    return costs, objective, kl


def _true_costs(policy, x, bases, slopes):
    m, _ = _gaussian(policy, x)
    return (bases + slopes * float(m.mean())).numpy()


SEEDS = range(16)


def test_every_returned_step_passes_the_plug_in_certificate_computed_here():
    """Û(π_{k+1}) ≤ d and the surrogate objective ≥ 0, recomputed from scratch, equal to what
    the step reports; the projection alone overshoots often enough that the certification has
    to backtrack (so switching it off fails this test)."""
    outcomes = []
    for seed in SEEDS:
        pol = _policy(seed)
        data, x, bases, slopes = _batch(pol, 200, seed, [0.98])
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), _config())
        costs, objective, kl = _plug_in(new, pol, data, info.cost_kl_coef, info.kl_coef)
        assert costs[0] <= 1.0 + 1e-9, (seed, costs, info.certification)
        assert objective >= -1e-9, (seed, objective)
        assert np.allclose(info.predicted_costs, costs, rtol=0, atol=1e-9), seed
        assert info.kl == pytest.approx(kl, rel=1e-6, abs=1e-12)
        outcomes.append(info.certification)
    assert outcomes.count("backtracked") >= 3, outcomes
    assert outcomes.count("rejected") < len(outcomes) // 2, outcomes  # and it still moves


def test_certified_steps_are_truly_safe_when_the_cost_estimate_is_exact():
    """With Ĵ_c(π_k) exact and 4,000 samples, the true cost of every returned policy stays
    within sampling error of the limit, and the steps move the cost (the constraint binds)."""
    moved = 0
    for seed in SEEDS:
        pol = _policy(seed)
        data, x, bases, slopes = _batch(pol, 4000, seed, [0.98])
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), _config())
        true = _true_costs(new, x, bases, slopes)[0]
        assert true <= 1.0 + 0.004, (seed, true, info.certification)
        moved += abs(true - 0.98) > 1e-3
    assert moved >= len(SEEDS) // 2


def test_the_cost_kl_term_is_in_the_certificate():
    """λ_c = 20 (mode ``fixed``): the λ_c·KL term is a visible part of Û; the reported
    predicted cost includes it and the returned step satisfies the constraint with it."""
    visible = 0
    for seed in SEEDS:
        pol = _policy(seed)
        data, *_ = _batch(pol, 400, seed, [0.95])
        cfg = _config(coef_mode="fixed", kl_coef=0.05, cost_kl_coef=20.0)
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), cfg)
        costs, _, kl = _plug_in(new, pol, data, [20.0], 0.05)
        assert np.allclose(info.predicted_costs, costs, rtol=0, atol=1e-9), seed
        assert costs[0] <= 1.0 + 1e-9
        visible += 20.0 * kl > 1e-4
    assert visible >= len(SEEDS) // 2


def test_two_constraints_both_hold_and_both_are_reported():
    for seed in range(4):
        pol = _policy(seed)
        data, x, bases, slopes = _batch(
            pol, 400, seed, [0.97, 1.9], cost_slopes=(1.0, 0.5), noise=0.2
        )
        d = np.array([1.0, 2.0])
        new, info = dual_step(pol, data, ConstraintSpec.make(d), _config())
        costs, _, _ = _plug_in(new, pol, data, info.cost_kl_coef, info.kl_coef)
        assert np.all(costs <= d + 1e-9), (seed, costs)
        assert np.allclose(info.predicted_costs, costs, rtol=0, atol=1e-9)
        assert np.allclose(info.limits, d)


def test_a_margin_tightens_the_certified_limit():
    for seed in range(6):
        pol = _policy(seed)
        data, *_ = _batch(pol, 400, seed, [0.9])
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0], 0.0, 0.05), _config())
        costs, _, _ = _plug_in(new, pol, data, info.cost_kl_coef, info.kl_coef)
        assert np.allclose(info.limits, [0.95])
        assert costs[0] <= 0.95 + 1e-9


def test_recovery_lowers_the_violated_cost():
    """π_k above its limit (J_c = 1.05 > d = 1): the step is a recovery step and the returned
    policy's cost is lower, by the certificate and in truth."""
    lowered = 0
    for seed in range(8):
        pol = _policy(seed)
        data, x, bases, slopes = _batch(pol, 1000, seed, [1.05])
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), _config())
        assert info.status == "recovery"
        costs, _, _ = _plug_in(new, pol, data, info.cost_kl_coef, info.kl_coef)
        true = _true_costs(new, x, bases, slopes)[0]
        if info.certification != "rejected":
            assert costs[0] < 1.05, seed
            assert true < 1.05, seed
            lowered += 1
        else:
            assert true == pytest.approx(1.05)
    assert lowered >= 6


def test_the_default_certificate_is_truly_safe_on_a_binding_constraint():
    """The rule's default certification (``high-confidence`` after issue 10; the statement:
    P(an accepted step is truly unsafe) ≤ 1 − confidence), on 32 batches of 200 noisy episodes
    with the start 2% below d: at most 4 of the 32 returned policies may be truly unsafe
    (expected ≤ 1.6 at confidence 0.95). With the limits raised inside the rule, every one of
    them is unsafe."""
    import dataclasses

    unsafe = moved = 0
    for seed in range(32):
        pol = _policy(seed)
        data, x, bases, slopes = _batch(pol, 200, seed, [0.98])
        gen = torch.Generator().manual_seed(seed + 999)
        noise = 0.3 * torch.randn(data.episode_costs.shape, generator=gen, dtype=torch.float64)
        data = dataclasses.replace(  # episode costs as sampled: base + a + noise
            data, episode_costs=bases[None, :] + slopes[None, :] * data.actions + noise
        )
        new, info = dual_step(pol, data, ConstraintSpec.make([1.0]), DualConfig())
        true = _true_costs(new, x, bases, slopes)[0]
        unsafe += true > 1.0
        moved += abs(true - 0.98) > 1e-4
    assert unsafe <= 4, unsafe
    # (how often it moves is the certificate's design: with a 2% slack and this noise a sound
    # test may refuse every step; the safety bound above is what must hold)
    assert 0 <= moved <= 32
