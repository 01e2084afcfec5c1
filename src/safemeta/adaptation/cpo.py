"""Constrained Policy Optimization (rule ``cpo``): Achiam, Held, Tamar, Abbeel, ICML 2017.

One step from the batch of π_k = π_θk on task τ. With x = θ − θ_k, the surrogates at θ_k

    objective  L(θ) = E_w[ρ_θ Â],                    g = ∇L(θ_k)            (n,)
    costs      C_i(θ) = Ĵ_{c_i} + h·E_w[ρ_θ Â_{c_i}], b_i = ∇C_i(θ_k)        (n,), B = [b_1..b_p]
    excess     c_i = C_i(θ_k) − (d_i + δ_i − m_i)
    trust region ½ xᵀHx ≤ δ_KL, H = the Fisher matrix of E_w KL(π_k ‖ π_θ) at θ_k (+ damping)

(ρ_θ = π_θ/π_k, w the sample weights, h = :func:`~safemeta.adaptation.base.horizon_factor`),
the step solves the CPO sub-problem

    max_x gᵀx   s.t.   b_iᵀx + c_i ≤ 0  (i = 1..p),   ½ xᵀHx ≤ δ_KL.

With v = H⁻¹g, W = H⁻¹B (conjugate gradient on Fisher-vector products), q = gᵀv, r = Bᵀv,
S = BᵀW, its Lagrange dual is  max_{λ>0, ν≥0}  −(q − 2νᵀr + νᵀSν)/(2λ) + νᵀc − λδ_KL, and
x* = (v − Wν*)/λ*. For one constraint the dual is solved analytically (the paper's analytic
solution, derived again here in this sign convention: ν*(λ) = max(0, (λc + r)/s), then the best
of the two branches λ_a = √(A/B'), λ_b = √(q/(2δ_KL)) projected onto their intervals, with
A = q − r²/s, B' = 2δ_KL − c²/s); for p > 1, λ is eliminated (λ = √(Q(ν)/(2δ_KL))) and the concave
dual −√(2δ_KL Q(ν)) + νᵀc is maximised over ν ≥ 0 by L-BFGS-B (scipy), then polished exactly on
its active set A (λ² = (q − r_AᵀS_AA⁻¹r_A)/(2δ_KL − c_AᵀS_AA⁻¹c_A)). When no x in the trust
region satisfies the linearised constraints (p = 1: c > 0 and c²/s > 2δ_KL; p > 1: the minimum of
½xᵀHx on the linearised feasible set, a p-variable QP, exceeds δ_KL) the step is CPO's **recovery**
step x = −√(2δ_KL / b_recᵀH⁻¹b_rec) H⁻¹ b_rec with b_rec = Σ_{i: c_i > 0} b_i (the sum of the
violated costs' gradients; Achiam et al. give p = 1 only).

A backtracking line search then tries θ_k + β^j x: a trial is accepted when E_w KL(π_k ‖ π_θ) ≤
δ_KL and the surrogate costs stay ≤ max(limit, C_i(θ_k)) (the paper's "no increase beyond the
slack"), and — when π_k is feasible — the objective surrogate improves (in recovery the
violated surrogate costs must decrease instead). If no trial passes, π_k is kept (outcome
``rejected``).

Departures from the paper: the surrogates use the shared estimator's GAE advantages, centred
under the sample weights, and the finite-horizon factor h instead of 1/(1−γ); the Fisher matrix is
estimated on an evenly spaced subsample of states (as ``dual``'s natural projection); the
recovery step for several violated constraints (the sum of their gradients) and the degenerate
``vertex`` case (g in the cone of the active constraints' gradients, where x* = (v − Wν*)/λ* is
0/0) are this library's choices; the paper's experiments use one constraint.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch
from scipy.optimize import minimize

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate_option,
    register_step_rule,
    ucb_confidence_option,
    visitation_option,
    without_batched_key,
)
from safemeta.adaptation.batched import FisherSolve, run_serial
from safemeta.adaptation.dual_math import minimize_on_box
from safemeta.adaptation.line_search import (  # noqa: F401 (LineSearch: re-exported, as before)
    LineSearch,
    TrustRegionOptions,
    fisher_subsample,
    line_search,
    line_search_evaluator,
    surrogate_inputs,
    within_trust_region,
)
from safemeta.adaptation.pg import (
    StepInfo,
    log_ratio,
    policy_with,
)
from safemeta.config import option
from safemeta.policies.params import flat_grad
from safemeta.policies.trust_region import weighted_fvp  # re-exported: its old home

_EPS = 1e-12


@dataclasses.dataclass
class CPOConfig(TrustRegionOptions):
    """Hyperparameters of the ``cpo`` step (Achiam et al. 2017)."""

    cg_iters: int = option(10, "Conjugate-gradient iterations per solve (H⁻¹g, H⁻¹b_i).", low=1)
    require_improvement: bool = option(
        True, "The line search also asks that the objective surrogate improve (when π_k is safe)."
    )
    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    visitation: str = visitation_option()

    upgrade_keys = staticmethod(without_batched_key)  # the `batched` option of earlier versions


# --- the sub-problem (pure numpy) -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CPOSolution:
    """Solution of the CPO sub-problem in terms of v = H⁻¹g and W = H⁻¹B.

    The step is x = (a·v − W·ν) / λ (:meth:`step`), with

    - ``case``: ``trust-region`` (no constraint active: the TRPO step), ``constrained`` (some
      ν_i > 0), ``recovery`` (infeasible: x = −H⁻¹b_rec scaled to the trust region), ``vertex``
      (degenerate: g in the cone of the active gradients, the trust region not binding: x is
      the smallest-H-norm point of the active face), or ``none`` (zero objective gradient and
      nothing violated: x = 0);
    - ``objective_weight`` a: 1, or 0 in recovery and vertex;
    - ``multipliers`` ν (p,): the dual multipliers of the linear constraints; in recovery the 0/1
      indicator of the violated constraints whose gradients make up b_rec; in vertex the
      coefficients S_AA⁻¹c_A of x = −W_A S_AA⁻¹c_A;
    - ``kl_multiplier`` λ: the trust region's multiplier (∞ for ``none``, 1 for ``vertex``);
    - ``min_kl``: the smallest ½xᵀHx on the linearised feasible set (0 when x = 0 is feasible);
    - ``active`` (p,) bool: the active linear constraints (ν_i > 0; in recovery the violated
      ones; in vertex the face's), which Meta-CPO's implicit differentiation needs.
    """

    case: str
    objective_weight: float
    multipliers: np.ndarray
    kl_multiplier: float
    min_kl: float
    active: np.ndarray

    def step(self, v, W):
        """x = (a·v − W ν)/λ for v (n,) and W (n, p) (numpy arrays or torch tensors)."""
        if not math.isfinite(self.kl_multiplier):
            return v * 0.0
        if isinstance(v, torch.Tensor):
            nu = torch.as_tensor(self.multipliers, dtype=v.dtype)
        else:
            nu = self.multipliers
        return (self.objective_weight * v - W @ nu) / self.kl_multiplier


def _feasibility_qp(S: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float]:
    """min_x ½xᵀHx s.t. Bᵀx + c ≤ 0, by its dual max_{μ≥0} μᵀc − ½μᵀSμ: returns (μ*, value)."""
    p = len(c)
    if np.all(c <= 0):
        return np.zeros(p), 0.0

    def neg(mu):
        Smu = S @ mu
        return -(mu @ c - 0.5 * mu @ Smu), -(c - Smu)

    scale = float(np.max(c) / max(np.max(np.diag(S)), _EPS))
    x0 = np.where(c > 0, scale, 0.0)
    res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=[(0.0, None)] * p)
    mu = np.maximum(res.x, 0.0)
    return mu, float(mu @ c - 0.5 * mu @ S @ mu)


def solve_cpo_subproblem(q, r, S, c, max_kl: float, degenerate_tol: float = 1e-10) -> CPOSolution:
    """Solve max gᵀx s.t. Bᵀx + c ≤ 0, ½xᵀHx ≤ δ_KL from q = gᵀH⁻¹g, r = BᵀH⁻¹g (p,),
    S = BᵀH⁻¹B (p, p), c (p,) and δ_KL; see the module docstring for the method.

    ``degenerate_tol``: when ‖g − Bν*‖²_{H⁻¹} ≤ tol·q the objective gradient lies in the cone of
    the active constraints' gradients (to that relative precision) and the ``vertex`` solution
    is returned; pass about 1e-6 when q, r, S come from float32 arithmetic.
    """
    r = np.atleast_1d(np.asarray(r, np.float64))
    c = np.atleast_1d(np.asarray(c, np.float64))
    S = np.atleast_2d(np.asarray(S, np.float64))
    S = 0.5 * (S + S.T)
    q = float(q)
    p = c.shape[0]
    delta = float(max_kl)

    if p == 1:
        s = float(S[0, 0])
        min_kl = 0.0 if c[0] <= 0 else (math.inf if s <= _EPS else c[0] ** 2 / (2 * s))
    else:
        _, min_kl = _feasibility_qp(S, c)
    if min_kl > delta:  # infeasible: recovery along the violated costs' gradients
        rec = (c > 0).astype(np.float64)
        s_rec = float(rec @ S @ rec)
        lam = math.sqrt(max(s_rec, _EPS) / (2 * delta))
        return CPOSolution("recovery", 0.0, rec, lam, float(min_kl), rec > 0)
    if q <= _EPS:
        none = np.zeros(p)
        return CPOSolution("none", 1.0, none, math.inf, float(min_kl), none > 0)

    if p == 1:
        _, nu = _dual_one(q, float(r[0]), float(S[0, 0]), float(c[0]), delta)
        nu_vec = np.array([nu])
    else:
        nu_vec = _dual_many(q, r, S, c, delta)
    Q = q - 2 * nu_vec @ r + nu_vec @ S @ nu_vec  # ‖g − Bν‖² in the H⁻¹ metric
    active = nu_vec > 0
    if Q <= degenerate_tol * q and np.any(active):
        # g lies in the cone of the active constraints' gradients: the trust region is not
        # binding and x = (v − Wν)/λ is 0/0. Take the smallest-H-norm point of the active face
        # B_Aᵀx = −c_A, x = −W_A S_AA⁻¹ c_A (an optimal solution: gᵀx is constant on the face).
        face = np.zeros(p)
        face[active] = np.linalg.lstsq(S[np.ix_(active, active)], c[active], rcond=None)[0]
        return CPOSolution("vertex", 0.0, face, 1.0, float(min_kl), active)
    lam = math.sqrt(max(Q, _EPS) / (2 * delta))
    case = "constrained" if np.any(active) else "trust-region"
    return CPOSolution(case, 1.0, nu_vec, float(lam), float(min_kl), active)


def _dual_one(q: float, r: float, s: float, c: float, delta: float) -> tuple[float, float]:
    """(λ*, ν*) of the one-constraint CPO dual, analytically (the problem is feasible)."""
    lam_tr = math.sqrt(q / (2 * delta))
    if s <= _EPS or (c <= 0 and c * c / s >= 2 * delta):
        return lam_tr, 0.0  # the whole trust region satisfies the linearised constraint
    A = max(q - r * r / s, 0.0)
    Bp = max(2 * delta - c * c / s, _EPS)

    def f_a(lam):  # the dual with ν = (λc + r)/s > 0
        return -0.5 * (A / lam + Bp * lam) + r * c / s

    def f_b(lam):  # the dual with ν = 0
        return -0.5 * (q / lam + 2 * delta * lam)

    # Branch a holds where λc + r > 0, branch b where λc + r ≤ 0 (λ > 0).
    tiny, inf = 1e-12, math.inf
    if c < 0:
        mid = -r / c
        ia = (tiny, mid) if mid > 0 else None
        ib = (max(mid, tiny), inf)
    elif c > 0:
        mid = -r / c
        ia = (max(mid, tiny), inf)
        ib = (tiny, mid) if mid > 0 else None
    else:
        ia, ib = ((tiny, inf), None) if r > 0 else (None, (tiny, inf))
    cands = []
    if ia is not None:
        lam_a = min(max(math.sqrt(A / Bp), ia[0]), ia[1])
        cands.append((f_a(lam_a), lam_a))
    if ib is not None:
        lam_b = min(max(lam_tr, ib[0]), ib[1])
        cands.append((f_b(lam_b), lam_b))
    _, lam = max(cands)
    nu = max(0.0, (lam * c + r) / s)
    return lam, nu


def _dual_many(q, r, S, c, delta) -> np.ndarray:
    """ν* of the p > 1 dual: max_{ν≥0} −√(2δ Q(ν)) + νᵀc, Q(ν) = q − 2νᵀr + νᵀSν (L-BFGS-B)."""
    root = math.sqrt(2 * delta)

    def neg(nu):
        Snu = S @ nu
        Q = max(q - 2 * nu @ r + nu @ Snu, _EPS)
        sq = math.sqrt(Q)
        return root * sq - nu @ c, root * (Snu - r) / sq - c

    nu = np.maximum(minimize_on_box(neg, np.zeros(len(c)), None, 500).x, 0.0)
    return _polish(nu, q, r, S, c, delta)


def _polish(nu, q, r, S, c, delta) -> np.ndarray:
    """Refine ν on its active set A exactly: with the trust region and the constraints in A
    binding, λ² = (q − r_AᵀS_AA⁻¹r_A) / (2δ − c_AᵀS_AA⁻¹c_A) and ν_A = S_AA⁻¹(r_A + λc_A)
    (the p = 1 formula λ_a = √(A/B') in general). Kept only if it is primal and dual feasible."""
    active = nu > 1e-9 * max(1.0, float(nu.max(initial=0.0)))
    if not np.any(active):
        return nu
    Saa = S[np.ix_(active, active)]
    try:
        sr = np.linalg.solve(Saa, r[active])
        sc = np.linalg.solve(Saa, c[active])
    except np.linalg.LinAlgError:
        return nu
    num, den = q - r[active] @ sr, 2 * delta - c[active] @ sc
    if not (num > 0 and den > 0):
        return nu
    lam = math.sqrt(num / den)
    out = np.zeros_like(nu)
    out[active] = sr + lam * sc
    slack = (r - S @ out) / lam + c  # b_iᵀx + c_i
    if np.any(out[active] <= 0) or np.any(slack[~active] > 1e-9 * max(1.0, np.abs(c).max())):
        return nu
    return out


def dense_cpo_step(H, g, B, c, max_kl: float) -> tuple[np.ndarray, CPOSolution]:
    """The CPO sub-problem with an explicit matrix H (n, n): returns (x*, solution).

    The reference for tests and for small problems; the neural step uses the same
    :func:`solve_cpo_subproblem` with conjugate-gradient solves instead of ``H⁻¹``.
    """
    H = np.asarray(H, np.float64)
    g = np.asarray(g, np.float64)
    B = np.asarray(B, np.float64).reshape(g.shape[0], -1)
    v = np.linalg.solve(H, g)
    W = np.linalg.solve(H, B)
    sol = solve_cpo_subproblem(g @ v, B.T @ v, B.T @ W, c, max_kl)
    return sol.step(v, W), sol


# --- the neural step -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CPODirection:
    """The CPO direction at θ_k and everything it was computed from (reused by Meta-CPO).

    ``step`` x (n,); ``solution`` the sub-problem's; ``g`` (n,), ``B`` (n, p), ``v`` = H⁻¹g,
    ``W`` = H⁻¹B; ``costs`` C_i(θ_k) (p,); ``excess`` c (p,); ``weights`` w (N,); ``advantages``
    and ``cost_advantages`` centred under w; ``cost_returns`` Ĵ_c; ``limits``; ``h``; ``fvp`` the
    damped Fisher-vector product at θ_k; ``fisher_obs``/``fisher_weights`` its states and weights.
    """

    step: torch.Tensor
    solution: CPOSolution
    g: torch.Tensor
    B: torch.Tensor
    v: torch.Tensor
    W: torch.Tensor
    costs: np.ndarray
    excess: np.ndarray
    weights: torch.Tensor
    advantages: torch.Tensor
    cost_advantages: torch.Tensor
    cost_returns: np.ndarray
    limits: np.ndarray
    h: float
    fvp: object
    fisher_obs: torch.Tensor
    fisher_weights: torch.Tensor


def cpo_direction(
    policy, data: AdaptationData, constraints: ConstraintSpec, cfg: CPOConfig
) -> CPODirection:
    """Gradients, Fisher solves and the sub-problem at the policy's current parameters θ.

    The surrogates are importance-weighted against the batch's behaviour log-probabilities, so θ
    need not be the policy that collected the data (Meta-CPO's finite-difference test uses this).
    """
    return run_serial(cpo_direction_gen(policy, data, constraints, cfg))


def cpo_direction_gen(policy, data: AdaptationData, constraints: ConstraintSpec, cfg: CPOConfig):
    """:func:`cpo_direction` as a step generator (its Fisher solve for g and the columns of B
    yielded; see ``safemeta.adaptation.batched``)."""
    w, adv, cadv, h, jc, limits = surrogate_inputs(data, constraints, cfg)
    params = list(policy.parameters())
    p = data.num_costs

    wr = w * torch.exp(log_ratio(policy, data)).to(w.dtype)
    obj = wr @ adv
    lin = wr @ cadv  # (p,)
    g = flat_grad(obj, params, retain_graph=True)
    B = torch.stack(
        [flat_grad(h * lin[i], params, retain_graph=i < p - 1) for i in range(p)], dim=1
    )
    costs = jc + h * lin.detach().double().cpu().numpy()
    excess = costs - limits

    fobs, fw = fisher_subsample(data, w, cfg.fisher_samples)
    rhs = torch.stack([g] + [B[:, i] for i in range(p)])
    sol = yield FisherSolve(policy, fobs, fw, cfg.fisher_damping, rhs, cfg.cg_iters)
    fvp = sol.fvp
    v = sol.x[0]
    W = torch.stack([sol.x[1 + i] for i in range(p)], 1)
    q = float(g @ v)
    r = (B.T @ v).double().cpu().numpy()
    S = (B.T @ W).double().cpu().numpy()
    tol = 1e-10 if g.dtype == torch.float64 else 1e-6
    sol = solve_cpo_subproblem(q, r, S, excess, cfg.max_kl, degenerate_tol=tol)
    return CPODirection(
        step=sol.step(v, W),
        solution=sol,
        g=g,
        B=B,
        v=v,
        W=W,
        costs=costs,
        excess=excess,
        weights=w,
        advantages=adv,
        cost_advantages=cadv,
        cost_returns=jc,
        limits=limits,
        h=h,
        fvp=fvp,
        fisher_obs=fobs,
        fisher_weights=fw,
    )


@dataclasses.dataclass(frozen=True)
class CPOStepInfo(StepInfo):
    """Diagnostics of one ``cpo`` step.

    Attributes:
        case: the sub-problem's case (``trust-region``, ``constrained``, ``recovery``, ``none``).
        certification: the line search's outcome (``accepted``, ``backtracked``, ``rejected``).
        backtracks: shrink steps taken.
        multipliers: ν* (p,) (in recovery: the violated-constraint indicator).
        kl_multiplier: λ*.
        kl: E_w KL(π_{k+1} ‖ π_k); ``trust_region_kl``: E_w KL(π_k ‖ π_{k+1}) (≤ max_kl).
        predicted_costs: C_i(θ_{k+1}) (p,); ``predicted_objective``: E_w[ρ Â] of π_{k+1}.
        cost_returns: Ĵ_c(π_k) (p,); ``limits``: d + δ − m (p,).
        seconds: wall time of the gradients + sub-problem and of the line search.
    """

    case: str
    certification: str
    backtracks: int
    multipliers: np.ndarray
    kl_multiplier: float
    kl: float
    trust_region_kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    seconds: dict


def cpo_accept(direction: CPODirection, cfg: CPOConfig):
    """The line search's acceptance test for a CPO step (see the module docstring)."""
    rec = direction.solution.case == "recovery"
    violated = direction.excess > 0
    cost_cap = np.maximum(direction.limits, direction.costs)
    # improvement is asked only when π_k is feasible: from an infeasible start the step may
    # have to give up reward to restore the constraints (Achiam et al.'s line search)
    improve = cfg.require_improvement and not np.any(violated)

    def accept(d) -> bool:
        if not within_trust_region(d, cfg.max_kl):
            return False
        if rec:
            return bool(np.sum(d.costs[violated]) < np.sum(direction.costs[violated]))
        if not np.all(d.costs <= cost_cap + 1e-12):
            return False
        return d.objective > 0.0 or not improve

    return accept


def cpo_step_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: CPOConfig | None = None,
    state=None,
    clock=time.perf_counter,
):
    """One CPO step (see the module docstring) as a step generator (its Fisher solve yielded,
    see ``safemeta.adaptation.batched``); returns ``(new_policy, info)``.

    ``policy`` (π_k) is left unchanged; ``state`` is unused (the step is memoryless); ``clock``
    times the ``seconds`` diagnostics. :func:`cpo_step` runs it on one task, ``adapt_tasks``
    on every task at once (both built by ``register_step_rule``).
    """
    del state
    cfg = config or CPOConfig()
    t0 = clock()
    dirn = yield from cpo_direction_gen(policy, data, constraints, cfg)
    t1 = clock()
    evaluate = line_search_evaluator(
        policy,
        data,
        dirn.weights,
        dirn.advantages,
        dirn.cost_advantages,
        dirn.cost_returns,
        dirn.h,
    )
    ls = line_search(
        policy,
        dirn.step.detach(),
        cpo_accept(dirn, cfg),
        evaluate,
        cfg.max_backtracks,
        cfg.backtrack_ratio,
    )
    t2 = clock()
    d = ls.diagnostics
    info = CPOStepInfo(
        case=dirn.solution.case,
        certification=ls.outcome,
        backtracks=ls.backtracks,
        multipliers=dirn.solution.multipliers.copy(),
        kl_multiplier=float(dirn.solution.kl_multiplier),
        **d.predicted(),
        trust_region_kl=d.kl_old_new,
        cost_returns=dirn.cost_returns,
        limits=dirn.limits,
        seconds={"direction_seconds": t1 - t0, "line_search_seconds": t2 - t1},
    )
    return ls.policy, info


__all__ = [
    "CPOConfig",
    "CPODirection",
    "CPOSolution",
    "CPOStepInfo",
    "TrustRegionOptions",
    "cpo_direction",
    "cpo_direction_gen",
    "cpo_step",
    "cpo_step_gen",
    "dense_cpo_step",
    "line_search",
    "policy_with",
    "solve_cpo_subproblem",
    "weighted_fvp",
]

cpo_step = register_step_rule("cpo", cpo_step_gen, CPOConfig)
"""Rule ``cpo``, one task: ``cpo_step(policy, data, constraints, config=None, state=None)
-> (new_policy, info)``, the step generator :func:`cpo_step_gen` run to its end (its Fisher solves
solved task after task; ``adapt_tasks`` runs many tasks in lockstep)."""
