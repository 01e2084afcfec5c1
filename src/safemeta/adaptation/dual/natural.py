"""The natural candidate: problem (1) over the policy class in its natural-gradient model
(``candidate_selection: natural``, the default with the high-confidence certificate)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from safemeta.adaptation.batched import FisherSolve, run_serial
from safemeta.adaptation.dual.config import DualConfig
from safemeta.adaptation.dual.state import Proposal
from safemeta.adaptation.dual_math import fixed_coef_natural_multipliers
from safemeta.policies.params import flat_grad, flat_params, set_flat_params


@dataclasses.dataclass(frozen=True)
class _NaturalSolution:
    """The multipliers of problem (1) solved in the natural-gradient model of the class."""

    status: str
    multipliers: np.ndarray
    kl: float
    violated: tuple[int, ...] = ()


@dataclasses.dataclass(frozen=True, eq=False)
class NaturalMoments:
    """What :func:`natural_candidate` needs from φ and the batch, whatever the limits.

    ``g`` (P,) and ``B`` (P, p): the gradients of E_ν[ρ_θ Â] and h·E_ν[ρ_θ Â_{c_i}] at φ;
    ``v`` = F⁻¹g, ``W`` = F⁻¹B (conjugate gradient); ``q`` = gᵀv, ``r`` = Bᵀv (p,),
    ``S`` = BᵀW (p, p); ``fvp`` the damped Fisher-vector product at φ; ``dist`` φ's
    distribution parameters at the batch's states (``policy(data.obs)``, detached), or None.
    """

    g: torch.Tensor
    B: torch.Tensor
    v: torch.Tensor
    W: torch.Tensor
    q: float
    r: np.ndarray
    S: np.ndarray
    fvp: object
    dist: tuple | None = None


def natural_moments_gen(policy, data, cfg: DualConfig, nu, h):
    """Step generator (``safemeta.adaptation.batched``) of :class:`NaturalMoments`: the
    gradients at φ, then one Fisher solve for g and the p columns of B (computed as
    ``fisher_solve`` says: by default the closed-form operator and one lockstep conjugate
    gradient over the 1 + p right-hand sides, also task after task)."""
    dtype = data.obs.dtype
    w = torch.as_tensor(nu, dtype=dtype)
    adv = data.advantages.to(dtype)
    cadv = data.cost_advantages.to(dtype)
    adv, cadv = adv - w @ adv, cadv - w @ cadv
    params = list(policy.parameters())  # π_k is never modified by the step
    # log π_φ through the distribution parameters (what ``log_prob`` computes), which the
    # certificate then needs no second forward pass for
    dist = policy(data.obs)
    logp = policy.dist_log_prob(dist, data.actions)
    p = cadv.shape[1]
    g = flat_grad(w @ (logp * adv), params, retain_graph=True)
    B = torch.stack(
        [flat_grad(h * (w @ (logp * cadv[:, i])), params, retain_graph=True) for i in range(p)],
        dim=1,
    )
    stride = max(1, data.obs.shape[0] // cfg.fisher_samples)
    ws = w[::stride]
    rhs = torch.stack([g] + [B[:, i] for i in range(p)])
    sol = yield FisherSolve(
        policy,
        data.obs[::stride],
        ws / ws.sum(),
        cfg.fisher_damping,
        rhs,
        cfg.projection_steps,
        operator=cfg.fisher_solve,
    )
    v = sol.x[0]
    W = torch.stack([sol.x[1 + i] for i in range(p)], 1)
    q = float(g @ v)
    r = (B.T @ v).double().cpu().numpy()
    S = (B.T @ W).double().cpu().numpy()
    old = tuple(t.detach() for t in dist)
    return NaturalMoments(g, B, v, W, q, r, S, _remembered(sol.fvp), old)


def _remembered(fvp):
    """``fvp`` that computes each product once: the candidate's KL ½xᵀFx is asked again for
    the same x when the margin iterations leave the step unchanged (a recovery or an
    unconstrained step does not depend on the limits). The same numbers as calling ``fvp``."""
    seen: dict[bytes, torch.Tensor] = {}

    def product(v: torch.Tensor) -> torch.Tensor:
        key = v.detach().cpu().numpy().tobytes()
        if key not in seen:
            seen.clear()  # only the last product is asked for again
            seen[key] = fvp(v)
        return seen[key]

    product.__wrapped__ = fvp
    return product


def natural_candidate(
    policy,
    data,
    jc,
    limits,
    cfg: DualConfig,
    nu,
    h,
    moments: NaturalMoments | None = None,
    out=None,
):
    """Problem (1) over the policy class itself, to second order in θ = φ + x:

        max_x  gᵀx − (λ/2) xᵀF x   s.t.  Ĵ_{c_i} + h b_iᵀx + (λ_{c_i}/2) xᵀF x ≤ ℓ_i,

    with g = ∇_θ E_ν[ρ_θ Â], b_i = ∇_θ E_ν[ρ_θ Â_{c_i}] at φ and F the ν-weighted Fisher matrix
    (the Hessian of E_ν KL). Its solution is x = F⁻¹(g − Σ_i u_i h b_i)/(λ + Σ_i u_i λ_{c_i}) —
    the same family as the natural projection of the tilt π_u (method.md §2.1), but u is set by
    the constraint *of the projected policy*, whose first-order terms are linear in the
    advantages (unbiased under noise), instead of by the non-parametric tilt on the samples
    (whose weights exp(B_n/η) are nonlinear in the noisy Â_n and chase noise). The KL rule
    fixes ½xᵀFx = ``target_kl`` (the trust region), solved in closed form by
    :func:`safemeta.adaptation.cpo.solve_cpo_subproblem`; λ = λ*/(1 + ratio Σu) from its KL
    multiplier λ*, λ_c = ``cost_kl_ratio``·λ. With ``coef_mode: fixed`` λ and λ_c are the
    given ``kl_coef`` and ``cost_kl_coef`` and u minimises the model's dual
    (:func:`~safemeta.adaptation.dual_math.fixed_coef_natural_multipliers`), with no KL
    target. Infeasible: the recovery direction of the violated costs (scaled to the trust
    region ``target_kl``, in every mode). ``moments``: :func:`natural_moments_gen`'s
    result for (``policy``, ``data``) if already known (they do not depend on the limits).
    ``out``: a clone of ``policy`` no longer needed (an earlier candidate), which becomes the
    candidate instead of a new clone (its parameters are overwritten).
    """
    from safemeta.adaptation.cpo import solve_cpo_subproblem

    m = run_serial(natural_moments_gen(policy, data, cfg, nu, h)) if moments is None else moments
    g, B, v, W, q, r, S, fvp = m.g, m.B, m.v, m.W, m.q, m.r, m.S, m.fvp
    p = B.shape[1]
    new = policy.clone() if out is None else out
    phi = flat_params(policy)
    excess = np.asarray(jc, np.float64) - np.asarray(limits, np.float64)
    tol = 1e-10 if g.dtype == torch.float64 else 1e-6
    need = excess > 0
    fixed = None
    if cfg.coef_mode == "fixed":  # λ, λ_c as given: the multipliers from the model's dual
        lam_c_fixed = np.full(p, float(cfg.fixed.cost_kl_coef))
        fixed = fixed_coef_natural_multipliers(q, r, S, excess, cfg.fixed.kl_coef, lam_c_fixed)
    infeasible = (
        not fixed[1]
        if fixed is not None
        else bool(np.any(need) and _min_linear_kl(S, excess) > cfg.target_kl)
    )
    if infeasible and np.any(need):
        # The limits cannot all be met within the KL target. Recovery without trading one
        # constraint for another: lower the costs that must fall (Σ of their gradients) subject
        # to the other constraints' linearised limits, in the same trust region.
        v_rec = -W[:, need].sum(dim=1)
        g_rec = -B[:, need].sum(dim=1)
        q_rec = float(g_rec @ v_rec)
        others = ~need
        if np.any(others) and q_rec > 0:
            sub = solve_cpo_subproblem(
                q_rec,
                (B[:, others].T @ v_rec).double().cpu().numpy(),
                S[np.ix_(others, others)],
                excess[others],
                cfg.target_kl,
                degenerate_tol=tol,
            )
            x = sub.step(v_rec, W[:, others]).detach()
        else:
            x = (v_rec * math.sqrt(2.0 * cfg.target_kl / max(q_rec, 1e-300))).detach()
        kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
        set_flat_params(new, phi + x)
        u = np.where(need, np.inf, 0.0)
        lam = float(math.sqrt(max(q_rec, 1e-300) / (2.0 * cfg.target_kl)))
        lam_c = np.full(p, cfg.cost_kl_ratio * lam)
        violated = tuple(int(i) for i in np.flatnonzero(need))
        if fixed is not None:
            lam, lam_c = float(cfg.fixed.kl_coef), np.full(p, float(cfg.fixed.cost_kl_coef))
        return Proposal(new, None, _NaturalSolution("recovery", u, kl, violated), lam, lam_c)
    if fixed is not None:
        u = fixed[0]
        lam = float(cfg.fixed.kl_coef)
        lam_c = np.full(p, float(cfg.fixed.cost_kl_coef))
        big_l = lam + float(lam_c @ u)
        x = ((v - W @ torch.as_tensor(u, dtype=v.dtype)) / big_l).detach()
        kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
        set_flat_params(new, phi + x)
        status = "ok" if np.any(u > 0) else "unconstrained"
        return Proposal(new, None, _NaturalSolution(status, u, kl, ()), lam, lam_c)
    sol = solve_cpo_subproblem(q, r, S, excess, cfg.target_kl, degenerate_tol=tol)
    x = sol.step(v, W).detach()
    kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
    set_flat_params(new, phi + x)
    lam_star = sol.kl_multiplier if math.isfinite(sol.kl_multiplier) else 1e6
    # reported as multipliers u ≥ 0 (a degenerate "vertex" solution has face coefficients)
    u = np.maximum(np.asarray(sol.multipliers, dtype=np.float64), 0.0)
    if sol.case == "recovery":
        status, violated = "recovery", tuple(int(i) for i in np.flatnonzero(excess > 0))
        lam = lam_star
    else:
        status = "ok" if sol.case in ("constrained", "vertex") else "unconstrained"
        violated = ()
        lam = lam_star / (1.0 + cfg.cost_kl_ratio * float(u.sum()))
    lam_c = np.full(p, cfg.cost_kl_ratio * lam)
    return Proposal(new, None, _NaturalSolution(status, u, kl, violated), float(lam), lam_c)


def _min_linear_kl(S: np.ndarray, c: np.ndarray, bound: float = 1e8) -> float:
    """A lower bound on min ½xᵀHx s.t. Bᵀx + c ≤ 0 (S = BᵀH⁻¹B): its dual
    max_{0 ≤ μ ≤ bound} μᵀc − ½μᵀSμ, +∞-like when the linear limits contradict each other
    (collinear gradients pulling apart; the unbounded dual is capped instead of overflowing)."""
    from scipy.optimize import minimize

    S = 0.5 * (np.atleast_2d(S) + np.atleast_2d(S).T)
    c = np.atleast_1d(c)

    def neg(mu):
        smu = S @ mu
        return -(mu @ c - 0.5 * mu @ smu), -(c - smu)

    x0 = np.where(c > 0, 1.0, 0.0)
    res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=[(0.0, bound)] * len(c))
    return float(max(-res.fun, 0.0))
