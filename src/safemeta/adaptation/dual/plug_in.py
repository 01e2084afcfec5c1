"""The plug-in certificate (``certification: plug-in``): the candidate scored on the batch that
chose it (method.md §2.3.4), with backtracking; no confidence statement (options under
``plug_in``)."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from safemeta.adaptation.base import (
    AdaptationData,
    cost_estimate,
    horizon_factor,
    visitation_weights,
)
from safemeta.adaptation.dual.candidate import propose_gen
from safemeta.adaptation.dual.interface import Certificate
from safemeta.adaptation.dual.state import DualState, DualStepInfo
from safemeta.policies.params import flat_params, set_flat_params


def _surrogates(policy, data, nu_t, adv_t, cadv_t, old_dist, h):
    """(objective part E_ν[ρÂ], cost parts E_ν[ρÂ_c] (p,), E_ν KL) of ``policy``, no grad."""
    with torch.no_grad():
        params = policy(data.obs)
        logp = policy.dist_log_prob(params, data.actions)
        ratio = torch.exp(logp - data.log_probs)
        kl = policy.dist_kl(params, old_dist)
        w = nu_t * ratio
        return (
            float(w @ adv_t),
            (w @ cadv_t).double().cpu().numpy(),
            float(nu_t @ kl),
        )


@dataclasses.dataclass(frozen=True)
class Certification:
    """Outcome of :func:`certify`: the accepted policy and its certified surrogates."""

    policy: object
    outcome: str
    backtracks: int
    predicted_costs: np.ndarray
    predicted_objective: float
    kl: float


def certify(
    policy,
    candidate,
    data: AdaptationData,
    *,
    cost_returns: np.ndarray,
    limits: np.ndarray,
    kl_coef: float,
    cost_kl_coef: np.ndarray,
    h_factor: float | None = None,
    nu_t: torch.Tensor | None = None,
    advantages: torch.Tensor | None = None,
    cost_advantages: torch.Tensor | None = None,
    recovery: list[int] | None = None,
    require_improvement: bool = True,
    max_backtracks: int = 10,
    backtrack_ratio: float = 0.5,
    old_dist: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Certification:
    """Certify ``candidate`` against π_k = ``policy`` by importance sampling (method.md §2.3.4).

    Û_i(θ) = Ĵ_{c_i} + h·E_ν[ρ_θ Â_{c_i}] + λ_{c_i} E_ν KL(π_θ‖π_k) must be ≤ ``limits`` and the
    objective E_ν[ρ_θ Â] − λ E_ν KL ≥ 0 (if ``require_improvement``); in recovery mode (the
    indices V of the violated constraints given) the violated surrogate costs must decrease in
    sum and none of them may increase (Û_i ≤ Ĵ_{c_i}, i ∈ V), and every other constraint must
    stay within its limit (Û_j ≤ ℓ_j, j ∉ V): recovery never trades one constraint for another. The
    step is shrunk θ ← φ + β^j (θ − φ), j = 0..max_backtracks; if none passes, π_k is kept
    (outcome ``rejected``). ``candidate`` is modified in place and returned in the result.
    Advantages default to the data's, centred under ν.
    """
    if nu_t is None:
        nu_t = torch.as_tensor(visitation_weights(data), dtype=data.obs.dtype)
    if advantages is None:
        advantages = data.advantages - nu_t @ data.advantages
    if cost_advantages is None:
        cost_advantages = data.cost_advantages - nu_t @ data.cost_advantages
    h = horizon_factor(data) if h_factor is None else h_factor
    if old_dist is None:
        with torch.no_grad():
            old_dist = policy(data.obs)
    jc = np.asarray(cost_returns, dtype=np.float64)
    lam_c = np.asarray(cost_kl_coef, dtype=np.float64)
    phi = flat_params(policy).detach()
    theta = flat_params(candidate).detach()
    for j in range(max_backtracks + 1):
        set_flat_params(candidate, phi + backtrack_ratio**j * (theta - phi))
        obj_lin, cost_lin, kl = _surrogates(
            candidate, data, nu_t, advantages, cost_advantages, old_dist, h
        )
        costs = jc + h * cost_lin + lam_c * kl
        objective = obj_lin - kl_coef * kl
        if recovery:
            viol = np.zeros(len(jc), dtype=bool)
            viol[list(recovery)] = True
            ok = bool(
                np.sum(costs[viol]) < np.sum(jc[viol])
                and np.all(costs[viol] <= jc[viol])
                and np.all(costs[~viol] <= np.asarray(limits)[~viol])
            )
        else:
            ok = bool(np.all(costs <= limits)) and (objective >= 0.0 or not require_improvement)
        if ok:
            return Certification(
                candidate,
                "accepted" if j == 0 else "backtracked",
                j,
                costs,
                float(objective),
                float(kl),
            )
    set_flat_params(candidate, phi)
    return Certification(candidate, "rejected", max_backtracks + 1, jc.copy(), 0.0, 0.0)


class PlugInCertificate(Certificate):
    """Propose on the whole batch (:func:`~safemeta.adaptation.dual.candidate.propose_gen`,
    Ĵ_c by ``plug_in.cost_estimate``), then :func:`certify` on the same batch."""

    name = "plug-in"

    def certify(self, policy, data, constraints, cfg, state=None, clock=time.perf_counter):
        steps = state.steps if isinstance(state, DualState) else 0
        t0 = clock()
        nu = visitation_weights(data, cfg.visitation)
        h = horizon_factor(data)
        pi = cfg.plug_in
        ucb = pi.ucb_confidence if pi.cost_estimate == "ucb" else 0.9  # 0.9: unused by `mean`
        jc = cost_estimate(data, pi.cost_estimate, ucb)
        limits = constraints.limits
        prop = yield from propose_gen(policy, data, jc, limits, cfg, nu, h)
        t1 = clock()

        # --- certification ----------------------------------------------------------------------
        dtype = data.obs.dtype
        nu_t = torch.as_tensor(nu, dtype=dtype)
        with torch.no_grad():
            old_dist = policy(data.obs)
        sol = prop.solution
        cert = certify(
            policy,
            prop.policy,
            data,
            nu_t=nu_t,
            advantages=None
            if prop.problem is None
            else torch.as_tensor(prop.problem.advantages, dtype=dtype),
            cost_advantages=None
            if prop.problem is None
            else torch.as_tensor(prop.problem.cost_advantages, dtype=dtype),
            cost_returns=jc,
            limits=limits,
            kl_coef=prop.kl_coef,
            cost_kl_coef=prop.cost_kl_coef,
            h_factor=h,
            recovery=list(sol.violated) if sol.status == "recovery" else None,
            require_improvement=cfg.require_improvement,
            max_backtracks=cfg.plug_in.max_backtracks,
            backtrack_ratio=cfg.plug_in.backtrack_ratio,
            old_dist=old_dist,
        )
        t2 = clock()
        info = DualStepInfo(
            status=sol.status,
            certification=cert.outcome,
            backtracks=cert.backtracks,
            multipliers=np.where(np.isfinite(sol.multipliers), sol.multipliers, -1.0),
            kl_coef=prop.kl_coef,
            cost_kl_coef=prop.cost_kl_coef,
            kl=cert.kl,
            weight_kl=float(sol.kl),
            predicted_costs=cert.predicted_costs,
            predicted_objective=cert.predicted_objective,
            cost_returns=jc,
            limits=limits,
            seconds=DualStepInfo.step_seconds(t1 - t0, t2 - t1),
            state=DualState(steps + 1),
        )
        return cert.policy, info
