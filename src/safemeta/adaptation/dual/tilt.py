"""The tilt candidate (``candidate_selection: tilt``, the default with the plug-in certificate):
the sample dual ĝ(u) of :mod:`safemeta.adaptation.dual_math` over the batch, λ tuned to the KL
target, and the projection of the non-parametric π_u* ∝ π_k exp(B_u*/η) onto the policy class
(options under ``tilt``)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.optimize import brentq

from safemeta.adaptation.batched import FisherSolve
from safemeta.adaptation.dual.config import DualConfig
from safemeta.adaptation.dual.state import Proposal
from safemeta.adaptation.dual_math import DualProblem, DualSolution, solve_dual
from safemeta.policies.params import flat_grad, flat_params, set_flat_params


def _problem(data, cost_returns, limits, kl_coef, cost_kl_coef, nu, h) -> DualProblem:
    adv = data.advantages.detach().double().cpu().numpy()
    cadv = data.cost_advantages.detach().double().cpu().numpy()
    adv = adv - nu @ adv
    cadv = cadv - nu @ cadv
    return DualProblem.build(adv, cadv, cost_returns, limits, kl_coef, cost_kl_coef, h, nu)


def tune_kl_coef(
    data_problem,
    target_kl: float,
    ratio: float,
    lo: float = 1e-6,
    hi: float = 1e6,
    *,
    allow_infeasible_start: bool = False,
) -> tuple[float, DualSolution]:
    """λ (with λ_c = ratio·λ) such that the solved tilt's KL equals ``target_kl``.

    The tilt's KL decreases as λ grows; Brent's method on log λ. Returns (λ, solution).
    ``allow_infeasible_start`` is passed to :func:`solve_dual`.
    """

    def solve(log_lam: float) -> DualSolution:
        lam = float(np.exp(log_lam))
        prob = dataclasses.replace(
            data_problem,
            kl_coef=lam,
            cost_kl_coef=np.full(data_problem.num_constraints, ratio * lam),
        )
        return solve_dual(prob, tol=1e-8, allow_infeasible_start=allow_infeasible_start)

    def f(log_lam: float) -> float:
        return np.log(max(solve(log_lam).kl, 1e-300)) - np.log(target_kl)

    a, b = np.log(lo), np.log(hi)
    fa, fb = f(a), f(b)
    if fa <= 0:  # even the smallest λ moves less than the target: take it
        return lo, solve(a)
    if fb >= 0:
        return hi, solve(b)
    log_lam = brentq(f, a, b, xtol=0.01, rtol=1e-6, maxiter=60)
    return float(np.exp(log_lam)), solve(log_lam)


def tilt_candidate_gen(
    policy, data, jc, limits, cfg: DualConfig, nu, h, *, allow_infeasible_start=False
):
    """The tilt candidate on ``data``: the sample dual (λ tuned in the tuned modes), then the
    projection of π_u* onto the policy class, as a step generator (the natural projection's
    Fisher solves yielded; see ``safemeta.adaptation.batched``)."""
    p = data.num_costs
    if cfg.coef_mode == "fixed":
        prob = _problem(data, jc, limits, cfg.fixed.kl_coef, cfg.fixed.cost_kl_coef, nu, h)
        sol = solve_dual(prob, allow_infeasible_start=allow_infeasible_start)
        lam, lam_c = cfg.fixed.kl_coef, np.full(p, cfg.fixed.cost_kl_coef)
    else:
        prob = _problem(data, jc, limits, 1.0, cfg.cost_kl_ratio, nu, h)
        lam, sol = tune_kl_coef(
            prob, cfg.target_kl, cfg.cost_kl_ratio, allow_infeasible_start=allow_infeasible_start
        )
        lam_c = np.full(p, cfg.cost_kl_ratio * lam)
        prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
    dtype = data.obs.dtype
    nu_t = torch.as_tensor(nu, dtype=dtype)
    with torch.no_grad():
        old_dist = policy(data.obs)
    new = yield from _project_gen(policy, data, prob, sol, cfg, nu_t, old_dist)
    if cfg.coef_mode != "fixed" and cfg.tilt.kl_rule == "policy":
        # The KL rule on the step itself: the policy class captures only part of the tilt, so
        # the tilt's target is raised by the measured ratio and λ re-tuned once (secant step in
        # the tilt target), then projected again.
        kl1 = _mean_kl(new, data.obs, nu_t, old_dist)
        if kl1 > 0 and abs(kl1 / cfg.target_kl - 1.0) > 0.25:
            tilt_target = float(
                np.clip(cfg.target_kl**2 / kl1, cfg.target_kl, cfg.tilt.max_tilt_kl)
            )
            base = dataclasses.replace(
                prob, kl_coef=1.0, cost_kl_coef=np.full(p, cfg.cost_kl_ratio)
            )
            lam, sol = tune_kl_coef(
                base, tilt_target, cfg.cost_kl_ratio, allow_infeasible_start=allow_infeasible_start
            )
            lam_c = np.full(p, cfg.cost_kl_ratio * lam)
            prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
            new = yield from _project_gen(policy, data, prob, sol, cfg, nu_t, old_dist)
    return Proposal(new, prob, sol, float(lam), np.asarray(lam_c, dtype=np.float64))


def _natural_projection_gen(new, data, nu_t, target, cfg: DualConfig):
    """θ = φ + F⁻¹ g: the Newton step of min_θ E_ν KL(π_θ ‖ π_u*) at θ = φ.

    At φ the gradient of the objective is −g with g = ∇_θ E_ν[log π_θ(a|s) B/η], and its Hessian
    is the Fisher matrix F of E KL(π_φ ‖ π_θ), so the step is the natural gradient of the tilt's
    log-density ratio (solved by conjugate gradient with Fisher-vector products).
    """
    params = list(new.parameters())
    logp = new.log_prob(data.obs, data.actions)
    g = flat_grad((nu_t * target) @ logp, params)
    stride = max(1, data.obs.shape[0] // cfg.fisher_samples)
    if cfg.tilt.fisher_weighting == "visitation":
        w = nu_t[::stride].to(data.obs.dtype)
        weights = w / w.sum()
    else:
        weights = None  # the mean KL
    sol = yield FisherSolve(
        new, data.obs[::stride], weights, cfg.fisher_damping, g[None], cfg.projection_steps
    )
    x = sol.x[0]
    set_flat_params(new, flat_params(new) + x)


def _mean_kl(new, obs, nu_t, old_dist) -> float:
    with torch.no_grad():
        return float(nu_t @ new.dist_kl(new(obs), old_dist))


def _project_gen(policy, data, prob, sol, cfg: DualConfig, nu_t, old_dist):
    """π_θ ≈ π_{u*} in the policy class, θ starting at φ (step 3 of the module docstring), as a
    step generator (the natural projection's Fisher solve yielded)."""
    dtype = data.obs.dtype
    target = torch.as_tensor(sol.scores / sol.eta, dtype=dtype)
    new = policy.clone()
    if cfg.tilt.projection == "natural":
        yield from _natural_projection_gen(new, data, nu_t, target, cfg)
        return new
    opt = torch.optim.Adam(new.parameters(), lr=cfg.tilt.projection_lr)
    if cfg.tilt.projection == "likelihood":
        w = prob.sample_weights(sol.multipliers) if sol.status != "recovery" else None
        weights = torch.as_tensor(w if w is not None else _recovery_weights(prob, sol), dtype=dtype)
    for _ in range(cfg.projection_steps):
        opt.zero_grad(set_to_none=True)
        params = new(data.obs)
        if cfg.tilt.projection == "kl":
            logp = new.dist_log_prob(params, data.actions)
            ratio = torch.exp(logp - data.log_probs)
            kl = new.dist_kl(params, old_dist)
            loss = nu_t @ kl - (nu_t * ratio) @ target
        else:
            loss = -(weights @ new.dist_log_prob(params, data.actions))
        loss.backward()
        opt.step()
    return new


def _recovery_weights(prob: DualProblem, sol: DualSolution) -> np.ndarray:
    z = prob.log_base + sol.scores / sol.eta
    z = z - z.max()
    w = np.exp(z)
    return w / w.sum()
