"""The constrained optimum of a tabular CMDP by the occupancy-measure linear program.

With x(s, a) = Σ_t γ^t Pr(s_t = s, a_t = a) (unnormalised discounted occupancy), every stationary
policy corresponds to one x ≥ 0 with the flow constraints

    Σ_a x(s', a) − γ Σ_{s,a} P(s' | s, a) x(s, a) = ρ(s')      for every s',

and J(π) = Σ r x, J_{c_i}(π) = Σ c_i x. The constrained optimum max_π J(π) s.t. J_{c_i}(π) ≤ d_i is
the LP max Σ r x s.t. flow, Σ c_i x ≤ d_i, x ≥ 0; the optimal policy is π(a|s) = x(s, a)/Σ_a x(s, a)
(uniform where Σ_a x(s, a) = 0). Solved with ``scipy.optimize.linprog(method="highs")``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.optimize

from safemeta.errors import InfeasibleError
from safemeta.tabular.cmdp import TabularCMDP, _evaluate_unchecked


@dataclasses.dataclass(frozen=True, eq=False)
class ConstrainedOptimum:
    """Result of :func:`solve_constrained_optimum`. Shapes: (S, A), p costs."""

    status: str
    """"optimal", "infeasible" (no policy meets every threshold) or "failed" (solver error)."""
    probs: np.ndarray | None
    """(S, A) an optimal stationary policy (None unless optimal)."""
    reward_return: float
    """J* = max J(π) s.t. J_{c_i}(π) ≤ d_i (exact evaluation of ``probs``; NaN unless optimal)."""
    cost_returns: np.ndarray
    """(p,) J_{c_i} of ``probs`` (≤ d_i up to the LP's feasibility tolerance, ~1e-9)."""
    occupancy: np.ndarray | None
    """(S, A) the optimal occupancy measure x (sums to 1/(1−γ))."""
    lp_value: float
    """Σ r x at the LP solution (equals ``reward_return`` up to solver tolerance)."""
    message: str
    """The solver's message."""


def _occupancy_lp(cmdp: TabularCMDP, objective: np.ndarray, with_costs: bool):
    n_states, n_actions = cmdp.n_states, cmdp.n_actions
    gamma = cmdp.gamma
    # Flow constraints: rows s', columns (s, a) flattened.
    a_eq = np.zeros((n_states, n_states * n_actions))
    for s_next in range(n_states):
        a_eq[s_next] = -gamma * cmdp.transitions[:, :, s_next].reshape(-1)
        a_eq[s_next, s_next * n_actions : (s_next + 1) * n_actions] += 1.0
    kwargs = {}
    if with_costs:
        kwargs = {"A_ub": cmdp.costs.reshape(cmdp.n_costs, -1), "b_ub": cmdp.thresholds}
    return scipy.optimize.linprog(
        -objective.reshape(-1),
        A_eq=a_eq,
        b_eq=cmdp.initial,
        bounds=(0.0, None),
        method="highs",
        **kwargs,
    )


def _policy_from_occupancy(x: np.ndarray) -> np.ndarray:
    x = np.maximum(x, 0.0)
    mass = x.sum(axis=1, keepdims=True)
    uniform = np.full_like(x, 1.0 / x.shape[1])
    return np.where(mass > 0, x / np.where(mass > 0, mass, 1.0), uniform)


def solve_constrained_optimum(cmdp: TabularCMDP, *, raise_if_infeasible: bool = False):
    """max_π J(π) s.t. J_{c_i}(π) ≤ d_i for all i, by the occupancy-measure LP (HiGHS).

    Returns a :class:`ConstrainedOptimum`. If no policy meets the thresholds, ``status`` is
    "infeasible" (or :class:`~safemeta.errors.InfeasibleError` is raised when
    ``raise_if_infeasible``).
    """
    res = _occupancy_lp(cmdp, cmdp.reward, with_costs=True)
    p = cmdp.n_costs
    if res.status == 2:
        message = (
            "no stationary policy satisfies every threshold "
            f"(thresholds {np.array2string(cmdp.thresholds, precision=6)}); "
            "raise the thresholds or check the costs"
        )
        if raise_if_infeasible:
            raise InfeasibleError(message)
        return ConstrainedOptimum(
            "infeasible", None, float("nan"), np.full(p, np.nan), None, float("nan"), message
        )
    if res.status != 0:
        return ConstrainedOptimum(
            "failed", None, float("nan"), np.full(p, np.nan), None, float("nan"), res.message
        )
    x = np.asarray(res.x).reshape(cmdp.n_states, cmdp.n_actions)
    probs = _policy_from_occupancy(x)
    ev = _evaluate_unchecked(cmdp, probs)
    return ConstrainedOptimum(
        status="optimal",
        probs=probs,
        reward_return=ev.reward_return,
        cost_returns=np.array(ev.cost_returns),
        occupancy=x,
        lp_value=float(-res.fun),
        message=res.message,
    )


def min_cost(cmdp: TabularCMDP, index: int = 0) -> float:
    """min_π J_{c_index}(π) over all stationary policies (the occupancy LP without constraints)."""
    res = _occupancy_lp(cmdp, -cmdp.costs[index], with_costs=False)
    if res.status != 0:  # pragma: no cover - the unconstrained LP is always feasible and bounded
        raise InfeasibleError(f"min-cost LP failed: {res.message}")
    return float(res.fun)
