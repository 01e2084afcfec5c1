"""Meta-CPO's exact meta-gradient through the CPO step (implicit differentiation of its KKT
conditions), against finite differences of the re-solved sub-problem on a tiny problem."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.cpo import CPOConfig, cpo_direction
from safemeta.adaptation.pg import functional_policy, policy_with
from safemeta.meta.meta_cpo import fisher_bilinear, meta_cpo_gradient, post_adaptation_gradient
from safemeta.policies.gaussian import gaussian_kl
from safemeta.policies.params import flat_params

CFG = CPOConfig(max_kl=0.02, cg_iters=50, fisher_samples=10**6, fisher_damping=0.05)

# (cost returns, thresholds, cost coefficients) → the sub-problem's case at φ₀
CASES = {
    "trust-region": ((0.0,), (10.0,), ((1.0, 0.5),)),
    "constrained": ((1.0,), (1.02,), ((1.0, 0.5),)),
    "recovery": ((2.0,), (1.0,), ((1.0, 0.5),)),
    "constrained-p2": ((1.0, 0.5), (1.01, 0.52), ((1.0, 0.5), (0.3, -1.0))),
}


def _setup(toy, case):
    jc, d, coef = CASES[case]
    pol = toy.linear_policy(seed=1)
    cons = ConstraintSpec.make(d)
    datas = [
        toy.batch(pol, 300, seed=k, cost_returns=jc, cost_coef=coef, task_index=k) for k in range(2)
    ]
    dirns = [cpo_direction(pol, data, cons, CFG) for data in datas]
    phi0 = flat_params(pol)
    adapted = [policy_with(pol, phi0 + dirn.step) for dirn in dirns]
    datas2 = [toy.batch(a, 300, seed=10 + k, task_index=k) for k, a in enumerate(adapted)]
    return pol, cons, datas, dirns, adapted, datas2


@pytest.mark.parametrize("case", sorted(CASES))
def test_meta_cpo_gradient_matches_finite_differences(toy, case):
    pol, cons, datas, dirns, adapted, datas2 = _setup(toy, case)
    expected_case = case.removesuffix("-p2")
    assert [d.solution.case for d in dirns] == [expected_case] * 2
    grad = meta_cpo_gradient(pol, datas, dirns, adapted, datas2, CFG.cg_iters).numpy()

    def M(phi):
        """mean_k F_k(φ + x*_k(φ)), the CPO sub-problem re-solved at φ."""
        p = policy_with(pol, phi)
        total = 0.0
        for data, data2 in zip(datas, datas2):
            step = cpo_direction(p, data, cons, CFG).step.detach()
            a = policy_with(pol, phi + step)
            with torch.no_grad():
                logp = a.log_prob(data2.obs, data2.actions)
                total += float((torch.exp(logp - data2.log_probs) * data2.advantages).mean())
        return total / len(datas)

    phi0 = flat_params(pol)
    eps = 1e-5
    fd = np.array(
        [
            (M(phi0 + eps * e) - M(phi0 - eps * e)) / (2 * eps)
            for e in torch.eye(phi0.numel(), dtype=phi0.dtype)
        ]
    )
    np.testing.assert_allclose(grad, fd, rtol=2e-4, atol=1e-7)
    # the implicit term matters: the gradient at the adapted policies alone is far off
    naive = sum(post_adaptation_gradient(a, d2) for a, d2 in zip(adapted, datas2)).numpy() / 2
    assert np.linalg.norm(naive - fd) > 0.05 * np.linalg.norm(fd)


def test_fisher_bilinear_and_its_gradient(toy):
    pol = toy.linear_policy(seed=2)
    data = toy.batch(pol, 200, seed=0)
    dist = functional_policy(pol)
    w = torch.full((200,), 1 / 200, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(4, generator=gen, dtype=torch.float64)
    x = torch.randn(4, generator=gen, dtype=torch.float64)

    def dense(phi):
        old = tuple(t.detach() for t in dist(phi, data.obs))
        H = torch.autograd.functional.hessian(
            lambda th: w @ gaussian_kl(*old, *dist(th, data.obs)), phi
        )
        return float(u @ H @ x)

    phi0 = flat_params(pol).requires_grad_(True)
    val = fisher_bilinear(dist, phi0, data.obs, w, u, x)
    assert float(val.detach()) == pytest.approx(dense(phi0.detach()), rel=1e-10)
    (grad,) = torch.autograd.grad(val, phi0)
    eps = 1e-5
    fd = [
        (dense(phi0.detach() + eps * e) - dense(phi0.detach() - eps * e)) / (2 * eps)
        for e in torch.eye(4, dtype=torch.float64)
    ]
    np.testing.assert_allclose(grad.numpy(), fd, rtol=1e-6, atol=1e-9)
