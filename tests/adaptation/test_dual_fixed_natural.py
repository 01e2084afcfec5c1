"""``coef_mode: fixed`` with the natural candidate (the default under the high-confidence
certificate): λ and λ_c are used as given. The multipliers from the model's dual
(``fixed_coef_natural_multipliers``) against a direct solution of the primal on explicit random
instances, and the rule's step on a real batch responding to λ (it ignored it before)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from safemeta.adaptation.dual_math import fixed_coef_natural_multipliers


def _instance(rng, n, p):
    A = rng.normal(size=(n, n))
    F = A @ A.T / n + 0.1 * np.eye(n)
    g = rng.normal(size=n)
    B = rng.normal(size=(n, p))
    return F, g, B


def _moments(F, g, B):
    Fi = np.linalg.inv(F)
    return g @ Fi @ g, B.T @ Fi @ g, B.T @ Fi @ B, Fi


def _primal(F, g, B, c, lam, lam_c):
    """max gᵀx − λ/2 xᵀFx s.t. c_i + B_iᵀx + λ_ci/2 xᵀFx ≤ 0, by SLSQP from several starts."""
    n = g.size
    cons = [
        {
            "type": "ineq",
            "fun": lambda x, i=i: -(c[i] + B[:, i] @ x + 0.5 * lam_c[i] * x @ F @ x),
            "jac": lambda x, i=i: -(B[:, i] + lam_c[i] * F @ x),
        }
        for i in range(c.size)
    ]
    best = None
    for x0 in (np.zeros(n), np.linalg.solve(F, g) / lam, -np.linalg.solve(F, B.sum(1))):
        res = minimize(
            lambda x: -(g @ x - 0.5 * lam * x @ F @ x),
            x0,
            jac=lambda x: -(g - lam * F @ x),
            method="SLSQP",
            constraints=cons,
            options={"ftol": 1e-14, "maxiter": 1000},
        )
        viol = max(-con["fun"](res.x) for con in cons)
        if viol < 1e-8 and (best is None or res.fun < best.fun):
            best = res
    return best


@pytest.mark.parametrize("p", [1, 2, 3])
def test_multipliers_give_the_primal_optimum(p):
    rng = np.random.default_rng(100 + p)
    checked = 0
    for _ in range(40):
        n = 6
        F, g, B = _instance(rng, n, p)
        q, r, S, Fi = _moments(F, g, B)
        lam = float(rng.uniform(0.3, 3.0))
        lam_c = rng.uniform(0.3, 3.0, size=p)
        c = rng.uniform(-1.0, 0.3, size=p)
        u, feasible = fixed_coef_natural_multipliers(q, r, S, c, lam, lam_c)
        ref = _primal(F, g, B, c, lam, lam_c)
        if ref is None:  # SLSQP found no feasible point: the model must say infeasible
            assert not feasible or np.all(c <= 0)
            continue
        assert feasible
        assert np.all(u >= 0)
        x = Fi @ (g - B @ u) / (lam + lam_c @ u)
        np.testing.assert_allclose(x, ref.x, atol=2e-5, rtol=1e-4)
        # complementary slackness: a positive multiplier only on an active constraint
        slack = c + B.T @ x + 0.5 * lam_c * (x @ F @ x)
        assert np.all(slack <= 1e-6)
        assert np.all((u < 1e-6) | (np.abs(slack) < 1e-5))
        checked += 1
    assert checked >= 30


def test_unconstrained_when_the_free_step_is_feasible_and_infeasible_when_nothing_is():
    rng = np.random.default_rng(7)
    F, g, B = _instance(rng, 5, 1)
    q, r, S, Fi = _moments(F, g, B)
    u, ok = fixed_coef_natural_multipliers(q, r, S, np.array([-1e6]), 1.0, np.array([1.0]))
    assert ok and u[0] == 0.0
    # the constraint's own minimum over x is c − S/(2 λ_c) > 0: no x meets it
    c = np.array([float(S[0, 0]) / 2.0 + 1.0])
    _, ok = fixed_coef_natural_multipliers(q, r, S, c, 1.0, np.array([1.0]))
    assert not ok
    with pytest.raises(ValueError, match="kl_coef"):
        fixed_coef_natural_multipliers(q, r, S, c, 0.0, np.array([1.0]))


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_fixed_mode_step_shrinks_as_lambda_grows_on_a_real_batch():
    from safemeta import tasks as task_api
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.adaptation.dual import DualConfig, FixedCoefConfig, _selection, dual_step
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    torch.manual_seed(0)
    family = task_api.make("point-circle", horizon=60)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=0)
    task = family.sample_test(1, seed=0)
    cons = ConstraintSpec.make(np.full(family.num_costs, 1e6))  # loose: the free step
    data = estimate(Sampler(family, 12, seed=3).sample(task, policy)[0])
    norms, coefs = [], []
    for lam in (0.5, 5.0, 50.0):
        cfg = DualConfig(coef_mode="fixed", fixed=FixedCoefConfig(kl_coef=lam, cost_kl_coef=lam))
        assert _selection(cfg) == "natural"
        _, info = dual_step(policy, data, cons, cfg)
        norms.append(info.certificate["proposal_norm"])
        coefs.append(info.kl_coef)
    assert coefs == [0.5, 5.0, 50.0]
    # unconstrained: x = F⁻¹g/λ, so the proposal scales exactly as 1/λ
    np.testing.assert_allclose(np.array(norms) * np.array(coefs), norms[0] * coefs[0], rtol=1e-4)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("family_name", ["context-bandit", "car-circle-hazard"])
def test_fixed_mode_binding_step_meets_the_model_constraint(family_name):
    """With limits below Ĵ_c (but reachable), the fixed-λ candidate lies on the boundary of
    its second-order model: c_i + B_iᵀx + (λ_c/2) xᵀFx = 0 for the binding constraints, ≤ 0
    for the others."""
    from safemeta import tasks as task_api
    from safemeta.adaptation.base import horizon_factor, visitation_weights
    from safemeta.adaptation.batched import run_serial
    from safemeta.adaptation.dual import (
        DualConfig,
        FixedCoefConfig,
        natural_candidate,
        natural_moments_gen,
    )
    from safemeta.policies.gaussian import GaussianMLPPolicy
    from safemeta.policies.params import flat_params
    from safemeta.rollouts.estimate import estimate
    from safemeta.rollouts.sampler import Sampler

    family = task_api.make(family_name)
    policy = GaussianMLPPolicy(family.obs_dim, family.act_dim, seed=1)
    task = family.sample_test(1, seed=0)
    data = estimate(Sampler(family, 30, seed=5).sample(task, policy)[0])
    cfg = DualConfig(coef_mode="fixed", fixed=FixedCoefConfig(kl_coef=2.0, cost_kl_coef=2.0))
    nu, h = visitation_weights(data, cfg.visitation), horizon_factor(data)
    m = run_serial(natural_moments_gen(policy, data, cfg, nu, h))
    jc = data.episode_costs.double().mean(0).numpy()
    # limits a little below Ĵ_c (each reachable alone: S_ii/(2 λ_c) is the most the model lowers)
    reach = np.diag(m.S) / (2.0 * cfg.cost_kl_coef)
    assert np.all(reach > 0), "the batch must see costs"
    limits = jc - 0.2 * reach
    prop = natural_candidate(policy, data, jc, limits, cfg, nu, h, moments=m)
    x = (flat_params(prop.policy) - flat_params(policy)).detach()
    u = prop.solution.multipliers
    assert prop.solution.status == "ok" and np.any(u > 0)
    # the model as the solver has it (as for CPO's subproblem): q, r, S = BᵀW from the same
    # conjugate-gradient solves as x, S symmetrised (BᵀW is symmetric only up to the solves'
    # tolerance, and so is the operator's own xᵀFx)
    big_l = cfg.kl_coef + cfg.cost_kl_coef * u.sum()
    S = 0.5 * (m.S + m.S.T)
    quad = (m.q - 2.0 * u @ m.r + u @ S @ u) / big_l**2
    assert quad == pytest.approx(float(x @ m.fvp(x)), rel=0.05)
    model = jc - limits + (m.r - S @ u) / big_l + 0.5 * cfg.cost_kl_coef * quad
    assert np.all(model <= 1e-4 * reach.max())
    binding = u > 1e-8
    np.testing.assert_allclose(model[binding], 0.0, atol=1e-4 * reach.max())
    # and the step is the stationary point x = F⁻¹(g − Bu)/Λ
    expect = (m.v - m.W @ torch.as_tensor(u, dtype=m.v.dtype)) / big_l
    np.testing.assert_allclose(x.numpy(), expect.numpy(), rtol=1e-5, atol=1e-7)
