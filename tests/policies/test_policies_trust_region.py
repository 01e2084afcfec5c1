"""Conjugate gradient, Fisher-vector products, line search and the TRPO step."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.func import functional_call

from safemeta.policies import (
    GaussianMLPPolicy,
    backtracking_line_search,
    conjugate_gradient,
    fisher_vector_product,
    flat_params,
    gaussian_kl,
    set_flat_params,
    trpo_step,
)


def test_conjugate_gradient_solves_spd_system():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(30, 30))
    A = torch.tensor(M @ M.T + 0.5 * np.eye(30))
    b = torch.tensor(rng.normal(size=30))
    x = conjugate_gradient(lambda v: A @ v, b, iters=60, residual_tol=1e-20)
    assert torch.allclose(x, torch.linalg.solve(A, b), atol=1e-6)
    # few iterations: a partial solution whose residual is smaller than b's
    x3 = conjugate_gradient(lambda v: A @ v, b, iters=3)
    assert (A @ x3 - b).norm() < b.norm()


def test_conjugate_gradient_stops_at_residual_tol():
    calls = []
    A = torch.eye(3, dtype=torch.float64)

    def avp(v):
        calls.append(1)
        return A @ v

    x = conjugate_gradient(avp, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), iters=10)
    assert torch.allclose(x, torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    assert len(calls) == 1  # identity: exact after one step, then the residual is 0


def explicit_kl_hessian(policy, obs):
    """∇²_θ mean KL(π_θold ‖ π_θ) at θ_old, by torch.autograd.functional.hessian."""
    names = [n for n, _ in policy.named_parameters()]
    shapes = [p.shape for p in policy.parameters()]
    theta0 = flat_params(policy).double()
    pol64 = policy.clone().double()
    with torch.no_grad():
        old_mean, old_log_std = pol64(obs.double())

    def mean_kl(theta):
        parts, offset = {}, 0
        for name, shape in zip(names, shapes):
            n = int(np.prod(shape))
            parts[name] = theta[offset : offset + n].reshape(shape)
            offset += n
        mean, log_std = functional_call(pol64, parts, (obs.double(),))
        return gaussian_kl(old_mean, old_log_std, mean, log_std).mean()

    return torch.autograd.functional.hessian(mean_kl, theta0)


@pytest.mark.parametrize("state_dependent", [False, True])
def test_fisher_vector_product_matches_explicit_hessian(state_dependent):
    pol = GaussianMLPPolicy(2, 2, hidden_sizes=(3,), state_dependent_std=state_dependent, seed=1)
    with torch.no_grad():
        pol.mean_head.weight.normal_(generator=torch.Generator().manual_seed(2))
        if state_dependent:
            pol.log_std_head.weight.normal_(0, 0.5, generator=torch.Generator().manual_seed(3))
    obs = torch.randn(9, 2, generator=torch.Generator().manual_seed(0))
    H = explicit_kl_hessian(pol, obs).float()
    assert torch.allclose(H, H.T, atol=1e-5) and H.abs().max() > 1e-3
    damping = 0.05
    fvp = fisher_vector_product(pol, obs, damping=damping)
    g = torch.Generator().manual_seed(4)
    for _ in range(3):  # repeated use of the same product
        v = torch.randn(H.shape[0], generator=g)
        assert torch.allclose(fvp(v), H @ v + damping * v, atol=1e-5)


def test_line_search_backtracks_until_accepted():
    f = lambda x: float((x**2).sum())  # noqa: E731
    x0 = torch.tensor([1.0])
    step = torch.tensor([-8.0])  # the full step overshoots to 49
    res = backtracking_line_search(
        f, x0, step, expected_improve=16.0, accept=lambda x, imp, exp: imp > 0
    )
    # fractions 1, 1/2, 1/4, 1/8 give f = 49, 9, 1 (no improvement), 0: the 4th is accepted
    assert res.accepted and res.backtracks == 3 and res.step_fraction == 0.125
    assert torch.allclose(res.x, torch.tensor([0.0])) and res.value == 0.0
    assert res.value_before == 1.0 and res.improvement == 1.0
    assert res.expected_improvement == 2.0
    # nothing acceptable: x0 comes back
    bad = backtracking_line_search(f, x0, torch.tensor([5.0]), 1.0, lambda x, i, e: i > 0, 3)
    assert not bad.accepted and torch.equal(bad.x, x0) and bad.backtracks == 3


def trpo_problem(seed=0):
    g = torch.Generator().manual_seed(seed)
    pol = GaussianMLPPolicy(3, 2, hidden_sizes=(16,), seed=seed)
    obs = torch.randn(256, 3, generator=g)
    with torch.no_grad():
        actions = pol.sample(obs, g)
        old_logp = pol.log_prob(obs, actions)
    adv = actions @ torch.tensor([1.0, -2.0]) + obs[:, 0]  # prefers some actions

    def loss_fn(p):
        return -(torch.exp(p.log_prob(obs, actions) - old_logp) * adv).mean()

    return pol, obs, loss_fn


@pytest.mark.parametrize("max_kl", [1e-3, 1e-2])
def test_trpo_step_respects_max_kl_and_improves(max_kl):
    pol, obs, loss_fn = trpo_problem()
    old = pol.clone()
    with torch.no_grad():
        loss0 = float(loss_fn(pol))
    info = trpo_step(pol, obs, loss_fn, max_kl=max_kl)
    assert info.accepted and info.reason == "accepted"
    with torch.no_grad():
        kl = float(gaussian_kl(*old(obs), *pol(obs)).mean())
        loss1 = float(loss_fn(pol))
    assert 0 < kl <= max_kl
    assert kl > 0.2 * max_kl  # the step uses the trust region, not a tiny fraction of it
    assert loss1 < loss0
    assert info.kl == pytest.approx(kl, rel=1e-4)
    assert info.improvement == pytest.approx(loss0 - loss1, rel=1e-4)
    assert info.loss_before == pytest.approx(loss0) and info.step_norm > 0
    assert info.expected_improvement > 0 and info.grad_norm > 0


def test_trpo_step_larger_radius_moves_further():
    sizes = []
    for max_kl in (1e-4, 1e-2):
        pol, obs, loss_fn = trpo_problem(1)
        sizes.append(trpo_step(pol, obs, loss_fn, max_kl=max_kl).step_norm)
    assert sizes[1] > 3 * sizes[0]


def test_trpo_step_rejects_and_restores():
    pol, obs, loss_fn = trpo_problem(2)
    theta0 = flat_params(pol)
    info = trpo_step(pol, obs, loss_fn, max_kl=1e-2, accept_fn=lambda p: False, max_backtracks=4)
    assert not info.accepted and info.reason == "line search failed" and info.backtracks == 4
    assert torch.equal(flat_params(pol), theta0)
    # an ascent direction given as the gradient cannot decrease the loss
    g = torch.autograd.grad(loss_fn(pol), list(pol.parameters()))
    wrong = -torch.cat([x.reshape(-1) for x in g])
    info = trpo_step(pol, obs, loss_fn, max_kl=1e-2, gradient=wrong)
    assert not info.accepted and torch.equal(flat_params(pol), theta0)


def test_trpo_step_given_gradient_is_used():
    pol, obs, loss_fn = trpo_problem(3)
    g = torch.autograd.grad(loss_fn(pol), list(pol.parameters()))
    flat = torch.cat([x.reshape(-1) for x in g])
    twin = pol.clone()
    a = trpo_step(pol, obs, loss_fn, max_kl=1e-3)
    b = trpo_step(twin, obs, loss_fn, max_kl=1e-3, gradient=flat)
    assert a.accepted and b.accepted
    assert torch.allclose(flat_params(pol), flat_params(twin), atol=1e-6)


def test_trpo_step_zero_gradient_is_a_no_op():
    pol, obs, _ = trpo_problem(4)
    theta0 = flat_params(pol)
    info = trpo_step(pol, obs, lambda p: 0.0 * p.log_std.sum(), max_kl=1e-2)
    assert not info.accepted and info.reason == "zero gradient"
    assert torch.equal(flat_params(pol), theta0)
    with pytest.raises(ValueError):
        trpo_step(pol, obs, lambda p: p.log_std.sum(), max_kl=0.0)
    set_flat_params(pol, theta0)


def test_trpo_line_search_enforces_the_kl_bound():
    """A Fisher matrix from unrepresentative states underestimates the curvature: the full
    step overshoots the trust region and the line search must shrink it."""
    pol, obs, loss_fn = trpo_problem(5)
    old = pol.clone()
    max_kl = 1e-3
    info = trpo_step(pol, obs, loss_fn, max_kl=max_kl, fvp_obs=0.01 * obs[:8], damping=1e-4)
    assert info.accepted and info.backtracks > 0
    with torch.no_grad():
        kl = float(gaussian_kl(*old(obs), *pol(obs)).mean())
    assert kl <= max_kl
