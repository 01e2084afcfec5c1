"""One safe adaptation step, problem (1), solved exactly by its closed form and convex dual.

method.md §2–2.2. With π_φ the data policy, ν = ν^{π_φ}, A = A^{π_φ}, A_{c_i} = A^{π_φ}_{c_i}:

    max_π   O(π) = E_ν[E_π A] − λ E_ν KL(π ‖ π_φ)
    s.t.    U_i(π) = J_{c_i}(π_φ) + E_ν[E_π A_{c_i}] / (1−γ) + λ_{c_i} E_ν KL(π ‖ π_φ) ≤ d_i + δ_i.

Closed form (Proposition 1): for multipliers u ≥ 0, B_u = A − Σ_i u_i A_{c_i},
η_u = λ + (1−γ) Σ_i u_i λ_{c_i}, and π_u ∝ π_φ exp(B_u / η_u), i.e. logits f_φ + B_u / η_u.
Dual (eqs. 4–5): g(u) = E_ν[η_u log Z_u] + (1−γ) Σ_i u_i (d_i + δ_i − J_{c_i}(π_φ)), convex,
∂g/∂u_i = −(1−γ)(U_i(π_u) − d_i − δ_i), and (derived here) the Hessian
∂²g/∂u_i∂u_j = (1−γ)²/η_u · E_ν Cov_{π_u}(w_i, w_j) with w_i = A_{c_i}/(1−γ) + λ_{c_i} B_u/η_u.

Every function here is pure: arrays in, arrays out; nothing is evaluated on an environment.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

from safemeta.errors import UserError
from safemeta.tabular.cmdp import (
    Evaluation,
    TabularCMDP,
    _evaluate_unchecked,
    log_softmax,
    softmax_policy,
    validate_logits,
)
from safemeta.tabular.problem import (  # noqa: F401 - the names of this module before the split
    _LOGP_FLOOR,
    STATUSES,
    AdaptationProblem,
    AdaptInfo,
    _check_u,
    _log_partition,
    _per_constraint,
    _Surrogates,
    _surrogates_from_logp,
    _tilt,
    _weights_cov,
    adaptation_problem,
    closed_form_logits,
    dual_gradient,
    dual_hessian,
    dual_value,
    surrogate_costs,
    surrogate_objective,
)

#: Smallest coefficient :func:`certified_coefs` returns (when an advantage is identically 0).
COEF_FLOOR = 1e-12
_EPS = np.finfo(np.float64).eps

#: Relative tolerance of the start-violation check J_{c_i}(π_φ) > (d_i + δ_i)(1 + tol): rounding
#: level (64 ulp), so that a policy that ended a step exactly on the boundary is not "unsafe".
START_TOLERANCE = 64 * np.finfo(np.float64).eps
RECOVERY_MODES = ("min-cost", "constrained")


# --------------------------------------------------------------------------------------------
# Solving the dual
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Candidate:
    logits: np.ndarray
    logp: np.ndarray
    sur: _Surrogates
    u: np.ndarray
    method: str
    mixture: float = 1.0


def _candidate(problem: AdaptationProblem, u: np.ndarray, method: str) -> _Candidate:
    theta, _ = _tilt(problem, u)
    logits = problem.logits + theta
    logp = log_softmax(problem.log_probs + theta)
    return _Candidate(logits, logp, _surrogates_from_logp(problem, logp), u, method)


def _no_step(problem: AdaptationProblem, u: np.ndarray) -> _Candidate:
    """π_new = π_φ, whose surrogates are known exactly: U_i = J_{c_i}(π_φ), O = 0, KL = 0
    (computing them would add rounding noise E_{π_φ} A_c ≈ 1e-16 instead of 0)."""
    sur = _Surrogates(costs=np.array(problem.cost_returns), objective=0.0, kl=0.0)
    return _Candidate(problem.logits, problem.log_probs, sur, u, "no-step")


def _feasible(problem: AdaptationProblem, sur: _Surrogates) -> bool:
    return bool(np.all(sur.costs <= problem.limits))


def _mix(anchor: np.ndarray, cand: np.ndarray, beta: float) -> np.ndarray:
    if beta <= 0.0:
        return anchor
    if beta >= 1.0:
        return cand
    return np.logaddexp(math.log1p(-beta) + anchor, math.log(beta) + cand)


def _mixture_fix(problem: AdaptationProblem, anchor: _Candidate, cand: _Candidate) -> _Candidate:
    """Largest β ∈ [0, 1] with U_i((1−β) π_anchor + β π_cand) ≤ d_i + δ_i for all i.

    U_i is convex in π along mixtures (linear term + convex KL), so with a feasible anchor the
    feasible β form an interval [0, β*]; bisection returns its feasible end. O is concave along
    the same path, so O(mix) ≥ (1−β) O(anchor) + β O(cand).
    """
    lo, hi = 0.0, 1.0
    best = anchor
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        logp = _mix(anchor.logp, cand.logp, mid)
        sur = _surrogates_from_logp(problem, logp)
        if _feasible(problem, sur):
            lo = mid
            best = _Candidate(logp, logp, sur, cand.u, cand.method, mid)
        else:
            hi = mid
    return best


def _root_single(problem: AdaptationProblem, h0: float) -> tuple[np.ndarray, bool]:
    """p = 1: the feasible-side root of h(u) = U(π_u) − (d + δ), given h(0) = h0 > 0.

    U(π_u) is non-increasing in u with dU/du = −(1−γ)/η_u · E_ν Var_{π_u}(w). Safeguarded Newton
    inside a bracket [lo, hi] with h(lo) > 0 ≥ h(hi); returns (hi, found). Returning hi (the
    feasible side) makes U(π_new) ≤ d + δ hold in floating point, not only approximately.
    ``found`` is False when h > 0 up to u = 1e12 · max(1, λ / ((1−γ) λ_c)).
    """
    gamma = problem.gamma
    limit = float(problem.limits[0])
    tol = 8.0 * _EPS * max(1.0, abs(limit))
    lam_c = float(problem.cost_kl_coef[0])
    u_cap = 1e12 * max(1.0, problem.kl_coef / ((1.0 - gamma) * lam_c))
    cadv = problem.cost_advantages[0]
    cadv_scaled = cadv / (1.0 - gamma)
    nu = problem.visitation

    def h_and_slope(u: float) -> tuple[float, float]:
        theta, eta = _tilt(problem, np.array([u]))
        logp = log_softmax(problem.log_probs + theta)
        sur = _surrogates_from_logp(problem, logp)
        probs = np.exp(np.maximum(logp, _LOGP_FLOOR))
        w = cadv_scaled + lam_c * theta
        centred = w - (probs * w).sum(axis=1, keepdims=True)
        var = float(nu @ (probs * centred * centred).sum(axis=1))
        return float(sur.costs[0]) - limit, -(1.0 - gamma) / eta * var

    lo, h_lo = 0.0, h0
    _, slope = h_and_slope(0.0)
    guess = -h_lo / slope if slope < 0 else 1.0
    if not np.isfinite(guess) or guess <= 0:
        guess = 1.0
    u = min(guess, u_cap)
    while True:  # bracket: Newton guesses from lo, at least doubling
        h_u, s_u = h_and_slope(u)
        if h_u <= 0:
            hi, h_hi, s_hi = u, h_u, s_u
            break
        lo, h_lo = u, h_u
        if u >= u_cap:
            return np.array([lo]), False
        newton = u - h_u / s_u if s_u < 0 else np.inf
        u = min(max(2.0 * u, newton) if newton < 1e6 * u else 4.0 * u, u_cap)
    if h_hi >= -tol:
        return np.array([hi]), True
    if lo == 0.0:
        # Probe downwards geometrically for a positive lower end (a Newton guess from u = 0
        # can overshoot by many orders of magnitude when h is nearly a step, i.e. λ is tiny).
        while hi > 1e-300:
            u = hi / 16.0
            h_u, s_u = h_and_slope(u)
            if h_u > 0:
                lo = u
                break
            hi, h_hi, s_hi = u, h_u, s_u
            if h_hi >= -tol:
                return np.array([hi]), True
    u, h_u, s_u = hi, h_hi, s_hi  # safeguarded Newton (rtsafe) from the feasible end
    for _ in range(200):
        if hi - lo <= 1e-13 * hi:
            break
        newton = u - h_u / s_u if s_u < 0 else np.nan
        if np.isfinite(newton) and lo < newton < hi:
            u = newton
        elif lo > 0 and hi > 16.0 * lo:
            u = math.sqrt(lo * hi)
        else:
            u = 0.5 * (lo + hi)
        if not (lo < u < hi):
            break
        h_u, s_u = h_and_slope(u)
        if h_u > 0:
            lo = u
        else:
            hi, h_hi = u, h_u
            if h_hi >= -tol:
                break
    return np.array([hi]), True


def _dual_pieces(problem: AdaptationProblem, u: np.ndarray):
    """g(u), ∇g(u) and ∇²g(u) in one pass (see the module docstring)."""
    gamma = problem.gamma
    theta, eta = _tilt(problem, u)
    log_z = _log_partition(problem.log_probs, theta)
    logp = problem.log_probs + theta - log_z[:, None]
    sur = _surrogates_from_logp(problem, logp)
    value = eta * float(problem.visitation @ log_z) + (1.0 - gamma) * float(
        u @ (problem.limits - problem.cost_returns)
    )
    grad = -(1.0 - gamma) * (sur.costs - problem.limits)
    probs = np.exp(np.maximum(logp, _LOGP_FLOOR))
    hess = (1.0 - gamma) ** 2 / eta * _weights_cov(problem, theta, probs)
    return value, grad, hess


def _projected_norm(u: np.ndarray, grad: np.ndarray) -> float:
    """‖P(∇g)‖_∞ for u ≥ 0: components at the bound with a positive gradient are optimal."""
    return float(np.max(np.abs(np.where((u <= 0.0) & (grad > 0.0), 0.0, grad))))


def _solve_projected_newton(problem: AdaptationProblem, max_iter: int = 100) -> np.ndarray:
    """p > 1: u* = argmin_{u ≥ 0} g(u) by projected Newton with an active set and Armijo
    backtracking (Bertsekas 1982), using the exact Hessian. Converges quadratically; stops
    when the projected gradient is at rounding level (|U_i − d_i − δ_i| ≲ 1e-13 on the free set).
    """
    p = problem.n_costs
    gamma = problem.gamma
    tol = 64.0 * _EPS * (1.0 - gamma) * max(1.0, float(np.max(np.abs(problem.limits))))
    u = np.zeros(p)
    value, grad, hess = _dual_pieces(problem, u)
    for _ in range(max_iter):
        at_bound = (u <= 0.0) & (grad > 0.0)
        free = ~at_bound
        if not np.any(free) or float(np.max(np.abs(grad[free]))) <= tol:
            break
        # Pseudo-inverse Newton step on the free set: g can be flat along some directions
        # (collinear cost advantages), where a damped solve would take huge steps.
        h_ff = hess[np.ix_(free, free)]
        step_f = -np.linalg.lstsq(h_ff, grad[free], rcond=1e-12)[0]
        direction = np.zeros(p)
        direction[free] = step_f
        if not float(grad @ direction) < 0.0:  # not a descent direction: use the gradient
            direction = np.where(free, -grad, 0.0)
        t = 1.0
        accepted = False
        for _ in range(40):
            trial = np.maximum(u + t * direction, 0.0)
            v_t, g_t, h_t = _dual_pieces(problem, trial)
            # Armijo on g along the projection arc, or (near the optimum, where g is flat to
            # rounding) a halving of the projected gradient, the KKT residual that Newton
            # drives to 0 quadratically.
            flat = abs(v_t - value) <= 1e-10 * max(abs(value), 1e-300)
            if np.isfinite(v_t) and (
                v_t <= value + 1e-4 * float(grad @ (trial - u))
                or (flat and _projected_norm(trial, g_t) < 0.5 * _projected_norm(u, grad))
            ):
                accepted = True
                break
            t *= 0.5
        if not accepted or np.array_equal(trial, u):
            break
        u, value, grad, hess = trial, v_t, g_t, h_t
    return u


def _solve_dual(problem: AdaptationProblem, anchor: _Candidate) -> tuple[_Candidate, bool]:
    """Solve problem (1) by the dual, given a policy ``anchor`` that satisfies every surrogate
    constraint. Returns (candidate, found), the candidate satisfying the constraints in floats."""
    p = problem.n_costs
    zero = _candidate(problem, np.zeros(p), "unconstrained")
    if _feasible(problem, zero.sur):
        return zero, True
    if p == 1:
        u, found = _root_single(problem, float(zero.sur.costs[0] - problem.limits[0]))
        cand = _candidate(problem, u, "root")
    else:
        u = _solve_projected_newton(problem)
        cand = _candidate(problem, u, "newton")
        found = True
    if not found:
        return anchor, False
    if not _feasible(problem, cand.sur):
        cand = _mixture_fix(problem, anchor, cand)
    return cand, True


def _recovery_candidate(problem: AdaptationProblem, violated: np.ndarray) -> _Candidate:
    """Min-cost recovery (method.md §2.2): π ∝ π_φ exp(−Σ_{i∈V} A_{c_i} / ((1−γ) Σ_{i∈V} λ_{c_i})),
    the u → ∞ limit of π_u along u ∝ 1_V; it minimises Σ_{i∈V} U_i(π)."""
    adv = problem.cost_advantages[violated].sum(axis=0)
    theta = -adv / ((1.0 - problem.gamma) * problem.cost_kl_coef[violated].sum())
    logp = log_softmax(problem.log_probs + theta)
    u = np.where(violated, np.inf, 0.0)
    return _Candidate(
        problem.logits + theta, logp, _surrogates_from_logp(problem, logp), u, "min-cost"
    )


def solve_adaptation(
    problem: AdaptationProblem, *, recovery: str = "min-cost"
) -> tuple[np.ndarray, AdaptInfo]:
    """Solve problem (1) for ``problem``; see :func:`safe_adapt` (same return value)."""
    if recovery not in RECOVERY_MODES:
        raise UserError(f"recovery must be one of {RECOVERY_MODES}, got {recovery!r}")
    p = problem.n_costs
    # A start within rounding of the limit (e.g. J_c(π_k) = d + 1e-16 after a step that ended
    # on the boundary) counts as feasible: see START_TOLERANCE.
    start_tol = START_TOLERANCE * np.maximum(1.0, np.abs(problem.limits))
    violated = problem.cost_returns > problem.limits + start_tol
    dual = math.nan
    if not np.any(violated):
        status = "ok"
        anchor = _no_step(problem, np.zeros(p))
        cand, found = _solve_dual(problem, anchor)
        if not found:
            # U(π_u) > d + δ for every finite u: only π_φ meets the constraint (tight start
            # with A_c = 0 on the support of ν); keep it.
            cand = anchor
        if cand.sur.objective < 0.0:
            # π_φ is feasible with O = 0, so the optimum has O ≥ 0: a negative value is
            # rounding or a mixture artefact. Keep π_φ (certified monotone, exactly).
            cand = dataclasses.replace(anchor, u=cand.u)
        if np.all(np.isfinite(cand.u)) and cand.method != "no-step":
            dual = dual_value(problem, cand.u)
    else:
        status = "recovery"
        cand = _recovery_candidate(problem, violated)
        if recovery == "constrained" and np.all(cand.sur.costs < problem.limits):
            solved, found = _solve_dual(problem, cand)
            if found:
                cand = dataclasses.replace(solved, method="constrained")
                dual = dual_value(problem, cand.u)
    feasible = _feasible(problem, cand.sur) or (
        cand.method == "no-step" and bool(np.all(cand.sur.costs <= problem.limits + start_tol))
    )
    if status == "ok" and not feasible:  # pragma: no cover - defensive: π_φ is always feasible
        status = "infeasible"
    info = AdaptInfo(
        status=status,
        multipliers=np.asarray(cand.u, dtype=np.float64),
        predicted_costs=np.asarray(cand.sur.costs),
        kl=cand.sur.kl,
        objective=cand.sur.objective,
        dual_value=dual,
        start_costs=problem.cost_returns,
        limits=problem.limits,
        violated=violated,
        feasible=feasible,
        method=cand.method,
        mixture=cand.mixture,
        kl_coef=problem.kl_coef,
        cost_kl_coef=problem.cost_kl_coef,
    )
    return np.array(cand.logits, dtype=np.float64), info


def safe_adapt(
    cmdp: TabularCMDP,
    logits,
    kl_coef: float,
    cost_kl_coef: float | Sequence[float] | np.ndarray,
    violation_allowance: float | Sequence[float] | np.ndarray = 0.0,
    *,
    evaluation: Evaluation | None = None,
    recovery: str = "min-cost",
) -> tuple[np.ndarray, AdaptInfo]:
    """One safe adaptation step π_{k+1} = A^s(π_k, Λ, Δ, τ): problem (1) with exact advantages.

    Parameters
    ----------
    cmdp : the task τ.
    logits : (S, A) f_φ, softmax logits of the data policy π_φ.
    kl_coef : λ > 0.  cost_kl_coef : λ_c > 0, scalar or (p,).
    violation_allowance : δ ≥ 0, scalar or (p,).
    evaluation : optional precomputed ``evaluate(cmdp, softmax_policy(logits))``.
    recovery : what to do when π_φ violates a constraint (J_{c_i}(π_φ) > d_i + δ_i):
        ``"min-cost"`` (method.md §2.2, the default) minimises the violated surrogate costs;
        ``"constrained"`` solves problem (1) anyway when the min-cost policy is strictly feasible
        for all constraints (Slater holds from there), else falls back to min-cost.

    Returns
    -------
    new_logits : (S, A) the logits of π_new: f_φ + B_{u*}/η_{u*} (Proposition 1), unless a
        safeguard applied (see :class:`AdaptInfo`, fields ``method`` and ``mixture``).
    info : :class:`AdaptInfo`.

    The dual is solved for u* ≥ 0: u* = 0 if the unconstrained tilt is feasible; p = 1 by a
    safeguarded Newton root of U(π_u) = d + δ returning the feasible side; p > 1 by projected
    Newton on g with its exact Hessian. A final check guarantees U_i(π_new) ≤ d_i + δ_i in
    floating point whenever the status is "ok" (mixing back towards π_φ if rounding left a
    violation; keeping π_φ if nothing better is feasible).
    """
    problem = adaptation_problem(
        cmdp, logits, kl_coef, cost_kl_coef, violation_allowance, evaluation=evaluation
    )
    return solve_adaptation(problem, recovery=recovery)


# --------------------------------------------------------------------------------------------
# Coefficients: certified (method.md §2) and tuned (the KL ≈ 0.03 rule)
# --------------------------------------------------------------------------------------------


def visitation_floor(cmdp: TabularCMDP) -> float:
    """ν_min = (1−γ) min_s ρ(s), a policy-free lower bound on ν^π(s) (Assumption 2).

    Raises :class:`UserError` when ρ lacks full support (then ν_min = 0 and no finite
    coefficient is certified).
    """
    rho_min = float(cmdp.initial.min())
    if rho_min <= 0.0:
        missing = np.flatnonzero(cmdp.initial <= 0.0).tolist()
        raise UserError(
            "certified coefficients need a full-support initial distribution "
            f"(ν_min = (1−γ)·min ρ > 0), but initial is 0 on states {missing}; "
            "give every state some initial probability or choose the coefficients yourself"
        )
    return (1.0 - cmdp.gamma) * rho_min


def certified_coefs(
    cmdp: TabularCMDP, logits, *, evaluation: Evaluation | None = None
) -> tuple[float, np.ndarray]:
    """The smallest (λ, λ_c) for which method.md §2's bounds certify the step from π_φ.

    λ̄ = 2γ‖A^{π_φ}‖_∞ / ((1−γ) ν_min),  λ̄_{c_i} = 2γ‖A^{π_φ}_{c_i}‖_∞ / ((1−γ)² ν_min),
    with ν_min = (1−γ) min_s ρ(s). With λ ≥ λ̄ the step is monotone (J(π_new) ≥ J(π_φ)); with
    λ_c ≥ λ̄_c and δ = 0 it is safe from a safe start. An identically zero advantage gives
    ``COEF_FLOOR`` instead of 0 (any λ > 0 is then certified). Returns (λ, λ_c (p,)).
    """
    logits = validate_logits(cmdp, logits)
    nu_min = visitation_floor(cmdp)
    if evaluation is None:
        evaluation = _evaluate_unchecked(cmdp, softmax_policy(logits))
    gamma = cmdp.gamma
    adv_inf = float(np.max(np.abs(evaluation.advantages)))
    cost_adv_inf = np.max(np.abs(evaluation.cost_advantages), axis=(1, 2))
    kl_coef = max(2.0 * gamma * adv_inf / ((1.0 - gamma) * nu_min), COEF_FLOOR)
    cost_kl_coef = np.maximum(
        2.0 * gamma * cost_adv_inf / ((1.0 - gamma) ** 2 * nu_min), COEF_FLOOR
    )
    return kl_coef, cost_kl_coef


@dataclasses.dataclass(frozen=True, eq=False)
class TunedStep:
    """Result of the KL-target search (:func:`tune_step`)."""

    kl_coef: float
    """λ = λ_c found."""
    new_logits: np.ndarray
    """(S, A) the step taken with that coefficient."""
    info: AdaptInfo
    """Its :class:`AdaptInfo` (``info.kl`` ≈ the target when reachable)."""
    reached: bool
    """False when no coefficient in the searched range gives the target KL (e.g. A = 0)."""
    iterations: int


def tune_step(
    problem: AdaptationProblem,
    target_kl: float = 0.03,
    *,
    rtol: float = 0.02,
    max_iter: int = 60,
    recovery: str = "min-cost",
) -> TunedStep:
    """Choose λ = λ_c so that the step's E_ν KL(π_new ‖ π_φ) ≈ ``target_kl`` (the paper's rule).

    Log-space safeguarded secant/bisection on log KL(λ) − log target (KL decreases with λ). The
    first guess uses the second-order expansion KL ≈ E_ν Var_{π_φ}(A) / (2λ²) of the
    unconstrained tilt. ``rtol``: accepted relative error on the KL. The coefficients already in
    ``problem`` are ignored.
    """
    if not (target_kl > 0 and np.isfinite(target_kl)):
        raise UserError(f"target_kl must be a positive number, got {target_kl!r}")
    probs = np.exp(problem.log_probs)
    nu = problem.visitation
    centred = problem.advantages - np.sum(probs * problem.advantages, axis=1, keepdims=True)
    var = float(nu @ np.sum(probs * centred**2, axis=1))
    if var <= 0:
        cadv = problem.cost_advantages.sum(axis=0) / (1.0 - problem.gamma)
        centred = cadv - np.sum(probs * cadv, axis=1, keepdims=True)
        var = float(nu @ np.sum(probs * centred**2, axis=1))
    scale = math.sqrt(var / (2.0 * target_kl)) if var > 0 else 1.0
    log_target = math.log(target_kl)

    def run(log_lam: float):
        lam = math.exp(log_lam)
        lam_c = np.full(problem.n_costs, lam)
        lam_c.flags.writeable = False
        trial = dataclasses.replace(problem, kl_coef=lam, cost_kl_coef=lam_c)
        logits, info = solve_adaptation(trial, recovery=recovery)
        f = (math.log(info.kl) if info.kl > 0 else -745.0) - log_target
        return f, logits, info

    tol = math.log1p(rtol)
    x0 = math.log(max(scale, 1e-300))
    lo_x = hi_x = None  # f(lo_x) > 0 (KL too big, λ too small), f(hi_x) < 0
    best = None
    x, step = x0, math.log(4.0)
    iterations = 0
    bound = 25.0  # search λ within e^{±25} ≈ 1e±11 of the first guess
    while iterations < max_iter:
        f, logits, info = run(x)
        iterations += 1
        # Prefer the KL closest to the target from below (within rtol above); never take a
        # step much larger than the target when the target cannot be met (KL(λ) can jump when
        # π_φ is nearly deterministic).
        key = (0, -f) if f <= tol else (1, f)
        if best is None or key < best[0]:
            best = (key, f, x, logits, info)
        if abs(f) <= tol:
            break
        if f > 0:
            lo_x, f_lo = x, f
        else:
            hi_x, f_hi = x, f
        if lo_x is None:
            x = x - step  # KL too small: decrease λ
            step *= 2.0
            if x < x0 - bound:
                break
            continue
        if hi_x is None:
            x = x + step
            step *= 2.0
            if x > x0 + bound:
                break
            continue
        # bracketed: secant in log-log space, safeguarded by bisection
        secant = lo_x - f_lo * (hi_x - lo_x) / (f_hi - f_lo)
        width = hi_x - lo_x
        x = secant if lo_x + 0.05 * width < secant < hi_x - 0.05 * width else 0.5 * (lo_x + hi_x)
        if abs(width) < 1e-12:
            break
    _, f, x, logits, info = best
    return TunedStep(
        kl_coef=math.exp(x),
        new_logits=logits,
        info=info,
        reached=abs(f) <= tol,
        iterations=iterations,
    )


def tuned_coefs(
    cmdp: TabularCMDP,
    logits,
    target_kl: float = 0.03,
    violation_allowance: float | Sequence[float] | np.ndarray = 0.0,
    *,
    evaluation: Evaluation | None = None,
    rtol: float = 0.02,
    recovery: str = "min-cost",
) -> tuple[float, np.ndarray]:
    """(λ, λ_c (p,)) with λ = λ_c chosen so the step's E_ν KL ≈ ``target_kl`` (method.md §2).

    The paper's practical rule (Appendix D.4): "set λ = λ_{c_i} and tune them such that the KL
    divergence of the initial and adapted policy is close to 0.03". See :func:`tune_step`.
    """
    problem = adaptation_problem(cmdp, logits, 1.0, 1.0, violation_allowance, evaluation=evaluation)
    tuned = tune_step(problem, target_kl, rtol=rtol, recovery=recovery)
    return tuned.kl_coef, np.full(cmdp.n_costs, tuned.kl_coef)
