"""``meta-cpo``: Meta-CPO (Cho & Sun, AAAI 2024, arXiv 2312.10230): MAML with a CPO inner step.

Each meta-iteration, on K training tasks:

1. D_k: episodes of π_φ on τ_k → Â, Â_c, Ĵ_c(π_φ; τ_k);
2. inner step: θ_k(φ) = φ + x*_k(φ), x*_k the solution of the CPO sub-problem at φ on D_k
   (:mod:`safemeta.adaptation.cpo`: max gᵀx s.t. b_iᵀx + c_i ≤ 0, ½xᵀHx ≤ δ_KL, with g, b_i, c_i
   and H all functions of φ through the importance-weighted surrogates and the Fisher matrix);
3. D'_k: episodes of π_{θ_k} → Â';
4. meta-gradient of F(φ) = mean_k F_k(θ_k(φ)), F_k(θ) = mean_{n∈D'_k} ρ_θ Â'_n:
   ∇_φ F_k = v_k + (∂x*_k/∂φ)ᵀ v_k with v_k = ∇_θ F_k(θ_k), the second term **exact** by implicit
   differentiation of the sub-problem's KKT conditions (:func:`cpo_step_vjp`);
5. outer step: the averaged meta-gradient ĝ is turned into a trust-region step on the
   meta-policy and projected onto the linearised safe half-space of the meta-policy,
   {Δ : b̄ᵀΔ + c̄ ≤ 0} with b̄ = mean_k ∇_φ C_k(φ), c̄ = mean_k Ĵ_c(π_φ; τ_k) − (1 − margin)·d
   (``meta.meta_cost_margin``, the same margin ``safe-meta-dual`` keeps; with
   ``meta.violation_rule: task-conformal`` the limit is lowered further by the data-driven margin
   of ``safe-meta-dual``'s switch, :meth:`MetaCPO.task_margin`): that is, the CPO
   sub-problem again, with ĝ, b̄, c̄ and the meta-policy's Fisher matrix (recovery when the
   half-space misses the trust region), then a line search on the KL and the surrogate cost.

**Implicit differentiation.** With the active set A (ν_i > 0) and the trust region active, the
KKT conditions R(z, φ) = 0 in z = (x, ν_A, λ) are

    R₁ = a·g(φ) − B(φ)m − B_A(φ)ν_A − λH(φ)x,   R₂ = B_A(φ)ᵀx + c_A(φ),   R₃ = ½xᵀH(φ)x − δ_KL

(a = 1, m = 0; in recovery a = 0, m = the violated-constraint indicator and A = ∅). Then
vᵀ∂x/∂φ = −yᵀ ∂R/∂φ with Mᵀy = (v, 0, 0), M = ∂R/∂z. With C = [B_A, Hx] (so H⁻¹C = [W_A, x]),
the block solve is (CᵀH⁻¹C) y₂ = CᵀH⁻¹v = (W_Aᵀv, xᵀv) (an |A|+1 system) and
y₁ = (W_A y₂ₐ + x y₂ᵦ − H⁻¹v)/λ (one more conjugate-gradient solve). The contraction −yᵀ∂R/∂φ is
the gradient of the scalar Ψ(φ) = y₁·∇P(φ) + x·∇Q(φ) + Q(φ) + uᵀH(φ)x with P = aL − (m + ν)ᵀC,
Q = y₂ₐᵀC_A, u = −λy₁ + ½y₂ᵦx: Hessian-vector products of the surrogates and, for the Fisher
term, a third derivative of the KL, all by autograd (:func:`fisher_bilinear`). The degenerate
``vertex`` case uses the KKT conditions of min ½xᵀHx s.t. B_Aᵀx + c_A = 0 instead.

Departures from the paper: Meta-CPO differentiates the CPO step with a differentiable convex
layer (cvxpylayers); its public code (Mgineer117/Meta-CPO) poses the sub-problem over all policy
parameters with a Euclidean trust region ½‖x‖² ≤ δ, which a conic solver then handles at a cost
that grows quickly with the parameter count. Here the sub-problem keeps CPO's Fisher metric and
its derivative comes from implicit differentiation (exact for the sub-problem that is solved; with
truncated conjugate gradient the sub-problem itself is solved approximately, and the derivative
is that of the approximate solution's KKT system): a much faster Meta-CPO than the paper timed.
The inner step during meta-training is the sub-problem's solution without the line search (a
line search is not differentiable); meta-test adaptation is the full ``cpo`` rule with its line
search. The meta-policy's half-space uses the mean over the training tasks and the shared margin
and, as the rest, the Fisher metric (the public code projects in the Euclidean metric). Like
MAML, the dependence of the sampled data on φ is ignored.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from safemeta.adaptation.cpo import (
    CPOConfig,
    CPODirection,
    cpo_direction,
    line_search,
    solve_cpo_subproblem,
    weighted_fvp,
)
from safemeta.adaptation.pg import functional_policy, policy_with
from safemeta.meta.base import register_learner
from safemeta.meta.calibration import MarginCalibrator, task_levels, task_upper_bounds
from safemeta.meta.maml import BaselineLearner, step_record
from safemeta.policies.params import flat_grad, flat_params
from safemeta.policies.trust_region import conjugate_gradient


def fisher_bilinear(dist, phi, obs, weights, u, x) -> torch.Tensor:
    """uᵀH(φ)x with H(φ) = ∇²_θ Σ_n w_n KL(π_φ(.|s_n) ‖ π_θ(.|s_n)) at θ = φ, differentiable in φ.

    Computed as ∂²/∂s∂t Σ_n w_n KL(π_φ ‖ π_{φ + s·u + t·x}) at s = t = 0 (two scalar reverse
    passes with the graph kept), so that a further backward gives ∇_φ(uᵀH(φ)x).
    """
    s = torch.zeros((), dtype=phi.dtype, requires_grad=True)
    t = torch.zeros((), dtype=phi.dtype, requires_grad=True)
    params0 = dist(phi, obs)
    params = dist(phi + s * u.detach() + t * x.detach(), obs)
    kl = weights @ dist.kl(params0, params).to(weights.dtype)
    (ds,) = torch.autograd.grad(kl, s, create_graph=True)
    (dst,) = torch.autograd.grad(ds, t, create_graph=True)
    return dst


def surrogates_at(dist, phi, data, dirn: CPODirection):
    """(L(φ), C(φ)) of the CPO sub-problem as differentiable functions of the flat ``phi``.

    L = E_w[ρ_φ Â] and C_i = Ĵ_{c_i} + h E_w[ρ_φ Â_{c_i}] on the fixed batch, with the weights and
    centred advantages the direction ``dirn`` was computed with (so ∇L = g, ∇C = B there).
    """
    logp = dist.log_prob(dist(phi, data.obs), data.actions)
    wr = dirn.weights * torch.exp(logp - data.log_probs.to(logp.dtype))
    jc = torch.as_tensor(dirn.cost_returns, dtype=logp.dtype)
    return wr @ dirn.advantages, jc + dirn.h * (wr @ dirn.cost_advantages)


def cpo_step_vjp(policy, data, dirn: CPODirection, v: torch.Tensor, cg_iters: int) -> torch.Tensor:
    """(∂x*/∂φ)ᵀ v for the CPO step x*(φ) of ``dirn`` at the policy's parameters φ (n,).

    See the module docstring (implicit differentiation of the KKT conditions).
    """
    sol = dirn.solution
    if sol.case == "none":
        return torch.zeros_like(v)
    dtype = v.dtype
    dist = functional_policy(policy)
    phi = flat_params(policy).requires_grad_(True)
    x = dirn.step.detach()
    active = np.flatnonzero(sol.active)
    hinv_v = conjugate_gradient(dirn.fvp, v, iters=cg_iters)

    def tensor(a):
        return torch.as_tensor(np.asarray(a, np.float64), dtype=dtype)

    if sol.case == "vertex":
        WA, BA = dirn.W[:, active], dirn.B[:, active]
        mu = tensor(sol.multipliers[active])
        gram = (BA.T @ WA).double().numpy()
        y2 = tensor(_solve(gram, (WA.T @ v).double().numpy()))
        y1 = hinv_v - WA @ y2
        L, C = surrogates_at(dist, phi, data, dirn)
        P = mu @ C[active]
        Q = y2 @ C[active]
        u = y1
        lin = active
    else:
        lam = float(sol.kl_multiplier)
        lin = np.array([], dtype=int) if sol.case == "recovery" else active
        WA, BA = dirn.W[:, lin], dirn.B[:, lin]
        Hx = dirn.fvp(x)
        m = len(lin)
        gram = np.zeros((m + 1, m + 1))
        gram[:m, :m] = (BA.T @ WA).double().numpy()
        gram[:m, m] = gram[m, :m] = (BA.T @ x).double().numpy()
        gram[m, m] = float(x @ Hx)
        rhs = np.concatenate([(WA.T @ v).double().numpy(), [float(x @ v)]])
        y2 = tensor(_solve(gram, rhs))
        y1 = (WA @ y2[:m] + x * y2[m] - hinv_v) / lam
        weights = np.zeros(len(sol.multipliers))
        if sol.case == "recovery":
            weights += sol.multipliers  # the indicator m
        else:
            weights[lin] += sol.multipliers[lin]
        L, C = surrogates_at(dist, phi, data, dirn)
        P = sol.objective_weight * L - tensor(weights) @ C
        Q = y2[:m] @ C[lin] if m else None
        u = -lam * y1 + 0.5 * y2[m] * x
    (gP,) = torch.autograd.grad(P, phi, create_graph=True, retain_graph=True)
    psi = gP @ y1.detach()
    if Q is not None and len(lin):
        (gQ,) = torch.autograd.grad(Q, phi, create_graph=True, retain_graph=True)
        psi = psi + gQ @ x + Q
    psi = psi + fisher_bilinear(dist, phi, dirn.fisher_obs, dirn.fisher_weights, u, x)
    (grad,) = torch.autograd.grad(psi, phi)
    return -grad.detach()


def _solve(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """The small symmetric KKT block solve (least squares if it is singular)."""
    return np.linalg.lstsq(0.5 * (gram + gram.T), rhs, rcond=None)[0]


def post_adaptation_gradient(adapted, data2) -> torch.Tensor:
    """v = ∇_θ mean_n exp(log π_θ(a'_n|s'_n) − log p'_n) Â'_n at the adapted policy (n,)."""
    logp = adapted.log_prob(data2.obs, data2.actions)
    adv = data2.advantages.to(logp.dtype)
    obj = (torch.exp(logp - data2.log_probs.to(logp.dtype)) * adv).mean()
    return flat_grad(obj, list(adapted.parameters()))


def meta_cpo_gradient(policy, datas, dirns, adapted, datas2, cg_iters: int) -> torch.Tensor:
    """mean_k [v_k + (∂x*_k/∂φ)ᵀ v_k]: the exact meta-gradient through the CPO steps (n,)."""
    total = 0.0
    for data, dirn, pol_k, data2 in zip(datas, dirns, adapted, datas2):
        v = post_adaptation_gradient(pol_k, data2).to(dirn.step.dtype)
        total = total + v + cpo_step_vjp(policy, data, dirn, v, cg_iters)
    return total / len(datas)


class MetaCPO(BaselineLearner):
    """Meta-CPO (see the module docstring); rule ``cpo`` (``adaptation``: :class:`CPOConfig`)."""

    name = "meta-cpo"
    rule_name = "cpo"

    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        t_start = time.perf_counter()
        timings = self._timings()
        cfg: CPOConfig = self.adaptation
        cons = self.constraints()
        datas = self._collect(tasks, self.policy, timings)
        t = time.perf_counter()
        phi = flat_params(self.policy)
        dirns = [cpo_direction(self.policy, d, cons, cfg) for d in datas]
        adapted = [policy_with(self.policy, phi + dirn.step) for dirn in dirns]
        timings["adaptation_seconds"] += time.perf_counter() - t
        datas2 = self._collect(tasks, adapted, timings)
        t = time.perf_counter()
        grad = meta_cpo_gradient(self.policy, datas, dirns, adapted, datas2, cfg.cg_iters)
        timings["meta_gradient_seconds"] = time.perf_counter() - t
        t = time.perf_counter()
        step, case = self._outer_step(datas, dirns, grad)
        timings["update_seconds"] += time.perf_counter() - t
        infos = [_InnerInfo(_kl(self.policy, a, d)) for a, d in zip(adapted, datas)]
        cases = [dirn.solution.case for dirn in dirns]
        return self._metrics(
            iteration,
            "constraint" if case == "recovery" else "objective",
            datas,
            datas2,
            infos,
            step,
            timings,
            t_start,
            inner_cases={c: cases.count(c) for c in sorted(set(cases))},
        )

    def _outer_step(self, datas, dirns, grad) -> tuple[dict[str, Any], str]:
        """The meta-level CPO step: trust region on π_φ, linearised mean-cost half-space."""
        K = len(dirns)
        obs = torch.cat([d.fisher_obs for d in dirns])
        weights = torch.cat([d.fisher_weights for d in dirns]) / K
        fvp = weighted_fvp(self.policy, obs, weights, self.meta.cg_damping)
        b = sum(d.B for d in dirns) / K  # (n, p)
        costs = np.mean([d.costs for d in dirns], axis=0)  # mean_k Ĵ_c(π_φ; τ_k)
        limit = (1.0 - self.meta.meta_cost_margin) * self.thresholds
        limit = limit - self.task_margin(datas)
        excess = costs - limit
        iters = self.meta.cg_iters
        v = conjugate_gradient(fvp, grad, iters=iters)
        W = torch.stack(
            [conjugate_gradient(fvp, b[:, i], iters=iters) for i in range(b.shape[1])], 1
        )
        tol = 1e-10 if grad.dtype == torch.float64 else 1e-6
        sol = solve_cpo_subproblem(
            float(grad @ v),
            (b.T @ v).double().numpy(),
            (b.T @ W).double().numpy(),
            excess,
            self.meta.max_kl,
            degenerate_tol=tol,
        )
        step = sol.step(v, W).detach()
        with torch.no_grad():
            old = self.policy(obs)

        def evaluate(candidate):
            with torch.no_grad():
                kl = float(weights @ candidate.dist_kl(old, candidate(obs)).to(weights.dtype))
                pred = []
                for data, d in zip(datas, dirns):
                    logp = candidate.log_prob(data.obs, data.actions)
                    wr = d.weights * torch.exp(logp - data.log_probs).to(d.weights.dtype)
                    pred.append(d.cost_returns + d.h * (wr @ d.cost_advantages).double().numpy())
                return kl, np.mean(pred, axis=0)

        violated = excess > 0

        def accept(result) -> bool:
            kl, pred = result
            if not kl <= self.meta.max_kl:
                return False
            if sol.case == "recovery":
                return bool(np.sum(pred[violated]) < np.sum(costs[violated]))
            return bool(np.all(pred <= np.maximum(limit, costs) + 1e-12))

        ls = line_search(self.policy, step, accept, evaluate, self.meta.line_search_steps, 0.5)
        with torch.no_grad():
            self.policy.load_state_dict(ls.policy.state_dict())
        kl, pred = ls.diagnostics
        record = step_record(
            case=sol.case,
            outcome=ls.outcome,
            backtracks=ls.backtracks,
            kl=kl,
            grad_norm=float(grad.norm()),
            predicted_meta_cost=pred,
            meta_cost=costs,
        )
        return record, sol.case

    def task_margin(self, datas) -> np.ndarray:
        """m (p,) subtracted from the mean-cost limit: 0 unless ``meta.violation_rule`` is
        ``task-conformal``; then, as ``safe-meta-dual``'s switch, the split-conformal quantile
        (α_conf) of the scores U_k − mean_{k'≠k} Ĵ_c(π_φ; τ_k') (U_k: task k's Student-t upper
        bound at β, ``task_levels(task_miss_rate, p)``) over the last ``meta_cost_window``
        tasks, and max_k Ĵ_c − mean_k Ĵ_c (the `any` rule) while too few scores are known."""
        p = len(self.thresholds)
        if self.meta.violation_rule != "task-conformal":
            return np.zeros(p)
        alpha_conf, beta = task_levels(self.meta.task_miss_rate, p)
        if getattr(self, "task_calibrator", None) is None:
            self.task_calibrator = MarginCalibrator(p, alpha_conf * p, self.meta.meta_cost_window)
        costs = np.stack([d.cost_returns.double().numpy() for d in datas])  # (K, p)
        K = costs.shape[0]
        u = task_upper_bounds([d.episode_costs.double().numpy() for d in datas], beta)
        if K >= 2:
            loo = (costs.sum(axis=0, keepdims=True) - costs) / (K - 1)
            self.task_calibrator.update(loo, u.reshape(K, p))
        m = self.task_calibrator.margin()
        if not np.all(np.isfinite(m)):
            return costs.max(axis=0) - costs.mean(axis=0)
        return m

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        if getattr(self, "task_calibrator", None) is not None:
            state["task_calibrator"] = self.task_calibrator.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        if "task_calibrator" in state:  # checkpoints before issue 20 have none
            p = len(self.thresholds)
            self.task_calibrator = MarginCalibrator(p, 0.5, 1)
            self.task_calibrator.load_state_dict(state["task_calibrator"])


class _InnerInfo:
    """What the metrics need from an inner step that is not a rule call."""

    certification = "accepted"

    def __init__(self, kl: float):
        self.kl = kl


def _kl(policy, adapted, data) -> float:
    with torch.no_grad():
        return float(policy.dist_kl(adapted(data.obs), policy(data.obs)).mean())


register_learner("meta-cpo", MetaCPO)

__all__ = ["MetaCPO", "cpo_step_vjp", "fisher_bilinear", "meta_cpo_gradient"]
