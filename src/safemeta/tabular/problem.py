"""Problem (1) of one step on a tabular CMDP, as data and pure functions: the closed form π_u,
the surrogates O and U_i, and the dual g(u) with its gradient and Hessian (the maths is in
:mod:`safemeta.tabular.adapt`, whose names these are).
"""

from __future__ import annotations

import dataclasses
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

# --------------------------------------------------------------------------------------------
# The data of one step
# --------------------------------------------------------------------------------------------


def _per_constraint(name: str, value, n_costs: int, *, positive: bool) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{name} must be a number or one number per constraint ({exc})") from exc
    if array.ndim > 1 or (array.ndim == 1 and array.shape[0] not in (1, n_costs)):
        raise UserError(
            f"{name} must be a scalar or have shape (p,) = ({n_costs},), got shape {array.shape}"
        )
    array = np.broadcast_to(array.reshape(-1) if array.ndim else array, (n_costs,)).copy()
    if not np.all(np.isfinite(array)):
        raise UserError(f"{name} must be finite, got {array}")
    if positive and np.any(array <= 0):
        raise UserError(f"{name} must be > 0, got {array}")
    if not positive and np.any(array < 0):
        raise UserError(f"{name} must be >= 0, got {array}")
    array.flags.writeable = False
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class AdaptationProblem:
    """Everything problem (1) needs, for one data policy π_φ on one task. Shapes: (S, A), p costs.

    Build it with :func:`adaptation_problem`; the pure functions of this module take it.
    """

    logits: np.ndarray
    """(S, A) f_φ, logits of the data policy π_φ."""
    log_probs: np.ndarray
    """(S, A) log π_φ."""
    visitation: np.ndarray
    """(S,) ν^{π_φ}."""
    advantages: np.ndarray
    """(S, A) A^{π_φ}."""
    cost_advantages: np.ndarray
    """(p, S, A) A^{π_φ}_{c_i}."""
    cost_returns: np.ndarray
    """(p,) J_{c_i}(π_φ)."""
    limits: np.ndarray
    """(p,) d_i + δ_i, the right-hand sides of the constraints."""
    kl_coef: float
    """λ > 0."""
    cost_kl_coef: np.ndarray
    """(p,) λ_{c_i} > 0."""
    gamma: float
    """γ."""

    @property
    def n_costs(self) -> int:
        return self.cost_returns.shape[0]

    def with_coefs(self, kl_coef: float, cost_kl_coef) -> AdaptationProblem:
        """The same problem with (λ, λ_c) replaced."""
        return dataclasses.replace(
            self,
            kl_coef=_per_constraint("kl_coef", kl_coef, 1, positive=True)[0].item(),
            cost_kl_coef=_per_constraint("cost_kl_coef", cost_kl_coef, self.n_costs, positive=True),
        )

    def with_limits(self, limits) -> AdaptationProblem:
        """The same problem with the right-hand sides d + δ replaced by ``limits`` (p,)."""
        limits = np.array(np.broadcast_to(limits, (self.n_costs,)), dtype=np.float64)
        limits.flags.writeable = False
        return dataclasses.replace(self, limits=limits)


def adaptation_problem(
    cmdp: TabularCMDP,
    logits,
    kl_coef: float,
    cost_kl_coef: float | Sequence[float] | np.ndarray,
    violation_allowance: float | Sequence[float] | np.ndarray = 0.0,
    *,
    evaluation: Evaluation | None = None,
) -> AdaptationProblem:
    """Problem (1) for data policy ``logits`` (S, A) on ``cmdp`` with exact advantages.

    ``kl_coef`` is λ, ``cost_kl_coef`` λ_c and ``violation_allowance`` δ (scalars or (p,)).
    ``evaluation`` may pass a precomputed :func:`~safemeta.tabular.evaluate` of π_φ.
    """
    logits = validate_logits(cmdp, logits)
    n_costs = cmdp.n_costs
    lam = _per_constraint("kl_coef", kl_coef, 1, positive=True)[0].item()
    lam_c = _per_constraint("cost_kl_coef", cost_kl_coef, n_costs, positive=True)
    delta = _per_constraint("violation_allowance", violation_allowance, n_costs, positive=False)
    if evaluation is None:
        evaluation = _evaluate_unchecked(cmdp, softmax_policy(logits))
    limits = np.asarray(cmdp.thresholds + delta)
    limits.flags.writeable = False
    log_probs = log_softmax(logits)
    log_probs.flags.writeable = False
    return AdaptationProblem(
        logits=logits,
        log_probs=log_probs,
        visitation=evaluation.visitation,
        advantages=evaluation.advantages,
        cost_advantages=evaluation.cost_advantages,
        cost_returns=evaluation.cost_returns,
        limits=limits,
        kl_coef=lam,
        cost_kl_coef=lam_c,
        gamma=cmdp.gamma,
    )


# --------------------------------------------------------------------------------------------
# Pure functions: closed form, surrogates, dual
# --------------------------------------------------------------------------------------------


def _tilt(problem: AdaptationProblem, u: np.ndarray) -> tuple[np.ndarray, float]:
    """θ_u = B_u / η_u (S, A) and η_u."""
    if u.shape[0] == 1:  # fast path, p = 1
        u0 = float(u[0])
        eta = problem.kl_coef + (1.0 - problem.gamma) * u0 * float(problem.cost_kl_coef[0])
        if u0 == 0.0:
            return problem.advantages / eta, eta
        return (problem.advantages - u0 * problem.cost_advantages[0]) / eta, eta
    eta = problem.kl_coef + (1.0 - problem.gamma) * float(np.dot(u, problem.cost_kl_coef))
    b = problem.advantages - np.tensordot(u, problem.cost_advantages, axes=1)
    return b / eta, eta


def _log_partition(log_probs: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """log Z(s) = log Σ_a π_φ(a|s) exp θ(s,a) (S,), accurate also for a tiny tilt θ (there
    log1p(Σ π_φ expm1 θ) keeps full relative precision, which log-sum-exp loses)."""
    if float(np.max(np.abs(theta))) < 1.0:
        return np.log1p((np.exp(log_probs) * np.expm1(theta)).sum(axis=1))
    z = log_probs + theta
    m = z.max(axis=1)
    return m + np.log(np.exp(z - m[:, None]).sum(axis=1))


def closed_form_logits(
    logits: np.ndarray,
    adv: np.ndarray,
    cost_adv: np.ndarray,
    u,
    kl_coef: float,
    cost_kl_coef,
    gamma: float,
) -> np.ndarray:
    """Logits of π_u (Proposition 1): f_φ + B_u / η_u.

    ``logits`` (S, A) f_φ; ``adv`` (S, A) A^{π_φ}; ``cost_adv`` (p, S, A) A^{π_φ}_{c_i};
    ``u`` (p,) multipliers ≥ 0; ``kl_coef`` λ; ``cost_kl_coef`` λ_c (scalar or (p,)); ``gamma`` γ.
    B_u = A − Σ_i u_i A_{c_i}, η_u = λ + (1−γ) Σ_i u_i λ_{c_i}.
    """
    cost_adv = np.asarray(cost_adv, dtype=np.float64)
    if cost_adv.ndim == 2:
        cost_adv = cost_adv[None]
    u = np.broadcast_to(np.asarray(u, dtype=np.float64), (cost_adv.shape[0],))
    lam_c = np.broadcast_to(np.asarray(cost_kl_coef, dtype=np.float64), (cost_adv.shape[0],))
    eta = kl_coef + (1.0 - gamma) * float(np.dot(u, lam_c))
    b = np.asarray(adv, dtype=np.float64) - np.tensordot(u, cost_adv, axes=1)
    return np.asarray(logits, dtype=np.float64) + b / eta


@dataclasses.dataclass(frozen=True)
class _Surrogates:
    costs: np.ndarray  # (p,) U_i
    objective: float  # O
    kl: float  # E_ν KL(new ‖ old)


#: Log-probabilities are clamped here so that 0 · log 0 never produces NaN (e^-700 ≈ 1e-304).
_LOGP_FLOOR = -700.0


def _surrogates_from_logp(problem: AdaptationProblem, new_logp: np.ndarray) -> _Surrogates:
    new_logp = np.maximum(new_logp, _LOGP_FLOOR)
    probs = np.exp(new_logp)
    nu = problem.visitation
    kl_s = (probs * (new_logp - problem.log_probs)).sum(axis=1)
    kl = float(nu @ np.maximum(kl_s, 0.0))
    exp_adv = float(nu @ (probs * problem.advantages).sum(axis=1))
    exp_cost_adv = (problem.cost_advantages * probs).sum(axis=2) @ nu  # (p,)
    costs = problem.cost_returns + exp_cost_adv / (1.0 - problem.gamma) + problem.cost_kl_coef * kl
    return _Surrogates(costs=costs, objective=exp_adv - problem.kl_coef * kl, kl=kl)


def surrogate_costs(problem: AdaptationProblem, new_logits) -> np.ndarray:
    """U_i(π) (p,), the left-hand sides of the constraints of problem (1), for logits (S, A)."""
    return _surrogates_from_logp(problem, log_softmax(new_logits)).costs


def surrogate_objective(problem: AdaptationProblem, new_logits) -> float:
    """O(π) = E_ν[E_π A] − λ E_ν KL(π ‖ π_φ), the objective of problem (1), for logits (S, A)."""
    return _surrogates_from_logp(problem, log_softmax(new_logits)).objective


def _check_u(problem: AdaptationProblem, u) -> np.ndarray:
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    if u.shape != (problem.n_costs,):
        raise UserError(f"multipliers must have shape (p,) = ({problem.n_costs},), got {u.shape}")
    return u


def dual_value(problem: AdaptationProblem, u) -> float:
    """g(u) = E_ν[η_u log Z_u] + (1−γ) Σ_i u_i (d_i + δ_i − J_{c_i}(π_φ)) (eq. 4–5), u (p,)."""
    u = _check_u(problem, u)
    theta, eta = _tilt(problem, u)
    log_z = _log_partition(problem.log_probs, theta)
    slack = problem.limits - problem.cost_returns
    return float(eta * (problem.visitation @ log_z) + (1.0 - problem.gamma) * (u @ slack))


def dual_gradient(problem: AdaptationProblem, u) -> np.ndarray:
    """∇g(u) = −(1−γ)(U(π_u) − d − δ), shape (p,) (envelope theorem)."""
    u = _check_u(problem, u)
    theta, _ = _tilt(problem, u)
    sur = _surrogates_from_logp(problem, log_softmax(problem.log_probs + theta))
    return -(1.0 - problem.gamma) * (sur.costs - problem.limits)


def _weights_cov(problem: AdaptationProblem, theta: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """E_ν Cov_{π_u}(w_i, w_j) (p, p) with w_i = A_{c_i}/(1−γ) + λ_{c_i} θ_u."""
    w = (
        problem.cost_advantages / (1.0 - problem.gamma)
        + problem.cost_kl_coef[:, None, None] * theta
    )
    centred = w - np.sum(w * probs[None], axis=2, keepdims=True)
    return np.einsum("s,isa,jsa,sa->ij", problem.visitation, centred, centred, probs)


def dual_hessian(problem: AdaptationProblem, u) -> np.ndarray:
    """∇²g(u) = (1−γ)²/η_u · E_ν Cov_{π_u}(w_i, w_j), shape (p, p), positive semi-definite."""
    u = _check_u(problem, u)
    theta, eta = _tilt(problem, u)
    probs = softmax_policy(problem.log_probs + theta)
    return (1.0 - problem.gamma) ** 2 / eta * _weights_cov(problem, theta, probs)


# --------------------------------------------------------------------------------------------
# What one step reports
# --------------------------------------------------------------------------------------------

STATUSES = ("ok", "recovery", "infeasible")


@dataclasses.dataclass(frozen=True, eq=False)
class AdaptInfo:
    """What one :func:`safe_adapt` step did. Shapes: p constraints."""

    status: str
    """"ok" (problem (1) solved; the surrogate constraints hold), "recovery" (π_φ violated a
    constraint, J_{c_i}(π_φ) > d_i + δ_i; a recovery step was taken, method.md §2.2) or
    "infeasible" (the solver found no policy satisfying the surrogate constraints; π_φ kept)."""
    multipliers: np.ndarray
    """(p,) u*. In a min-cost recovery step: +inf for the violated constraints (the u → ∞ limit)."""
    predicted_costs: np.ndarray
    """(p,) U_i(π_new), the surrogate costs of the new policy (upper bounds on J_{c_i}(π_new)
    when λ_c ≥ λ̄_c)."""
    kl: float
    """E_{s~ν^{π_φ}} KL(π_new(.|s) ‖ π_φ(.|s))."""
    objective: float
    """O(π_new), the surrogate objective (a lower bound on (1−γ)(J(π_new) − J(π_φ)) when λ ≥ λ̄)."""
    dual_value: float
    """g(u*) (NaN for a min-cost recovery step, where the dual is unbounded or not used)."""
    start_costs: np.ndarray
    """(p,) J_{c_i}(π_φ)."""
    limits: np.ndarray
    """(p,) d_i + δ_i."""
    violated: np.ndarray
    """(p,) bool: J_{c_i}(π_φ) > d_i + δ_i."""
    feasible: bool
    """True iff U_i(π_new) ≤ d_i + δ_i for every i (always true for status "ok")."""
    method: str
    """How the step was found: "unconstrained" (u* = 0), "root" (p = 1 root of U = d + δ),
    "newton" (p > 1, projected Newton), "no-step" (π_φ kept), or, for recovery steps,
    "min-cost" / "constrained"."""
    mixture: float
    """β ∈ [0, 1]: the new policy is (1−β) π_anchor + β π_u; 1.0 unless a final feasibility fix
    mixed the dual solution back towards a feasible anchor (π_φ, or the recovery policy)."""
    kl_coef: float
    """λ used."""
    cost_kl_coef: np.ndarray
    """(p,) λ_c used."""
