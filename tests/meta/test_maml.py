"""MAML's second-order meta-gradient on a tiny linear-Gaussian problem with fixed batches."""

from __future__ import annotations

import numpy as np
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.pg import (
    PGConfig,
    functional_policy,
    pg_scores,
    pg_step,
    pg_surrogate,
    policy_with,
)
from safemeta.meta.maml import (
    inner_parameters,
    maml_meta_gradient,
    outer_objective,
    outer_scores,
)
from safemeta.policies.gaussian import gaussian_log_prob
from safemeta.policies.params import flat_params


def _problem(toy, penalty=0.0):
    pol = toy.linear_policy(seed=0)
    cfg = PGConfig(lr=0.5, penalty=penalty, normalize_advantages=False)
    datas = [toy.batch(pol, 400, seed=k, task_index=k) for k in range(2)]
    dist = functional_policy(pol)
    prepared = [pg_scores(d, cfg) for d in datas]
    phi0 = flat_params(pol)
    thetas = inner_parameters(
        dist, phi0.clone().requires_grad_(True), datas, prepared, cfg.lr, create_graph=False
    )
    adapted = [policy_with(pol, th) for th in thetas]
    datas2 = [toy.batch(a, 300, seed=10 + k, task_index=k) for k, a in enumerate(adapted)]
    return pol, cfg, datas, datas2, dist, prepared, adapted


def _meta_objective(dist, datas, datas2, prepared, cfg):
    scores2 = outer_scores(datas2, cfg.penalty)

    def F(phi: torch.Tensor) -> float:
        trial = phi.clone().requires_grad_(True)
        ths = inner_parameters(dist, trial, datas, prepared, cfg.lr, create_graph=False)
        with torch.no_grad():
            return float(outer_objective(dist, [t.detach() for t in ths], datas2, scores2))

    return F


def test_inner_step_is_the_pg_rule(toy):
    pol, cfg, datas, _, _, _, adapted = _problem(toy)
    for data, ad in zip(datas, adapted):
        new, _ = pg_step(pol, data, ConstraintSpec.make([1.0]), cfg)
        np.testing.assert_allclose(flat_params(new).numpy(), flat_params(ad).numpy(), rtol=1e-12)


def test_maml_meta_gradient_finite_differences_and_explicit_second_order(toy):
    for penalty in (0.0, 0.7):
        pol, cfg, datas, datas2, dist, prepared, adapted = _problem(toy, penalty)
        grad = maml_meta_gradient(pol, datas, datas2, cfg).numpy()

        F = _meta_objective(dist, datas, datas2, prepared, cfg)
        phi0 = flat_params(pol)
        eps = 1e-5
        fd = np.array(
            [
                (F(phi0 + eps * e) - F(phi0 - eps * e)) / (2 * eps)
                for e in torch.eye(phi0.numel(), dtype=phi0.dtype)
            ]
        )
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)

        # explicit: ∇F = mean_k (I + α ∇²L_k(φ)) ∇_θ F_k(θ_k), with the Hessian built densely
        scores2 = outer_scores(datas2, cfg.penalty)
        explicit, first_order = 0.0, 0.0
        for k, data in enumerate(datas):

            def L(phi, data=data, prep=prepared[k], dist=dist):
                mean, log_std = dist(phi, data.obs)
                logp = gaussian_log_prob(mean, log_std, data.actions)
                return pg_surrogate(logp, data, *prep)

            hess = torch.autograd.functional.hessian(L, phi0)
            theta = flat_params(adapted[k]).requires_grad_(True)
            Fk = outer_objective(dist, [theta], [datas2[k]], [scores2[k]])
            (v,) = torch.autograd.grad(Fk, theta)
            explicit = explicit + (v + cfg.lr * hess @ v) / len(datas)
            first_order = first_order + v / len(datas)
        np.testing.assert_allclose(grad, explicit.numpy(), rtol=1e-9, atol=1e-12)
        # the second-order term matters here, so a first-order gradient would fail the checks
        assert np.linalg.norm(grad - first_order.numpy()) > 0.05 * np.linalg.norm(grad)
