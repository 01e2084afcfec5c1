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
    from safemeta.adaptation.dual import DualConfig, _selection, dual_step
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
        cfg = DualConfig(coef_mode="fixed", kl_coef=lam, cost_kl_coef=lam)
        assert _selection(cfg) == "natural"
        _, info = dual_step(policy, data, cons, cfg)
        norms.append(info.certificate["proposal_norm"])
        coefs.append(info.kl_coef)
    assert coefs == [0.5, 5.0, 50.0]
    # unconstrained: x = F⁻¹g/λ, so the proposal scales exactly as 1/λ
    np.testing.assert_allclose(np.array(norms) * np.array(coefs), norms[0] * coefs[0], rtol=1e-4)
