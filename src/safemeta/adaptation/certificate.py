"""The high-confidence safety test of rule ``dual``: the one place that decides whether a
candidate policy may run (pure numpy; no policy, no environment).

The statement (``docs/concepts.md``, "The high-confidence certificate"): with α = 1 − confidence,
over the K steps of one adaptation from a safe π_0, with probability ≥ 1 − α every accepted
π_{k+1} satisfies J_{c_i}(π_{k+1}) ≤ max(J_{c_i}(π_k), ℓ_i) for every constraint i, hence (by
induction) J_{c_i}(π_k) ≤ ℓ_i = d_i + δ_i − m_i for all k ≤ K — under the assumptions listed
in :func:`safety_test`.

Pieces (each a pure function, tested on known distributions):

- :func:`spent_alpha`: the level α_k of step k — ``basel``: α_k = α·6/(π² k²), which sums to
  ≤ α over any number of steps; ``uniform``: α/K for a planned number K of steps (0 after K).
- :func:`student_t_upper` — the one-sided Student-t upper confidence bound of a mean,
  mean + t_{1−a, n−1} s/√n (exact for normal data, asymptotically valid otherwise);
  :func:`bernstein_upper` — the empirical Bernstein bound (Maurer & Pontil 2009) for data known
  to lie in an interval of width R (valid for any distribution; unused by the rule because
  importance-weighted terms have no known range, offered for bounded per-episode statistics).
- :func:`safety_test`: for one candidate, per constraint, pass iff
  UCB_{a_Δ}(Δ̂_i) ≤ max(0, ℓ_i − UCB_{a_J}(Ĵ_{c_i}(π_k))), with Δ̂_i the per-episode estimates
  of the candidate's cost change on *held-out* episodes.
- :func:`fixed_sequence`: candidates tested in a fixed order (increasing step size), stopping at
  the first failure; every candidate before it is certified at the full level (fixed-sequence
  testing: a false pass needs the first truly bad candidate to pass its own test).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import numpy as np

SPENDING = ("basel", "uniform")


def spent_alpha(alpha: float, step: int, spending: str = "basel", planned_steps: int = 0) -> float:
    """α_k, the share of the error budget α spent at step ``step`` = k ≥ 1.

    ``basel``: α·6/(π² k²) (Σ_{k≥1} = α, so any K is covered); ``uniform``: α / K with
    K = ``planned_steps`` for k ≤ K and 0 after (steps beyond the plan certify nothing).
    """
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    k = int(step)
    if k < 1:
        raise ValueError(f"steps are counted from 1, got {step}")
    if spending == "basel":
        return alpha * 6.0 / (math.pi**2 * k * k)
    if spending == "uniform":
        if int(planned_steps) < 1:
            raise ValueError("uniform spending needs planned_steps >= 1")
        return alpha / int(planned_steps) if k <= int(planned_steps) else 0.0
    raise ValueError(f"spending must be one of {SPENDING}, got {spending!r}")


@functools.lru_cache(maxsize=4096)
def t_quantile(p: float, df: int) -> float:
    """The p-quantile of Student's t with ``df`` degrees of freedom (``scipy.stats.t.ppf``'s
    value: the same ``scipy.special.stdtrit``, without the distribution wrapper's overhead;
    cached, since a step tests a handful of (α, n) pairs many times)."""
    from scipy.special import stdtrit

    return float(stdtrit(int(df), float(p)))


def student_t_upper(values: np.ndarray, alpha: float) -> np.ndarray:
    """One-sided (1 − α) upper bound on the mean of iid ``values`` (n, ...) along axis 0.

    mean + t_{1−α, n−1} · s / √n with s the sample standard deviation (ddof 1). Needs n ≥ 2;
    ``alpha == 0`` gives +∞ (nothing certified).
    """
    x = np.asarray(values, dtype=np.float64)
    n = x.shape[0]
    if n < 2:
        raise ValueError("a Student-t bound needs at least 2 values")
    if alpha <= 0.0:
        return np.full(x.shape[1:], np.inf)
    q = t_quantile(1.0 - alpha, n - 1)
    return x.mean(axis=0) + q * x.std(axis=0, ddof=1) / math.sqrt(n)


def bernstein_upper(values: np.ndarray, alpha: float, value_range: float) -> np.ndarray:
    """Empirical Bernstein (1 − α) upper bound on the mean of iid values in an interval of
    width ``value_range`` (Maurer & Pontil 2009, Thm. 4, one-sided):

        mean + √(2 s² ln(2/α) / n) + 7 R ln(2/α) / (3 (n − 1)),   s² with ddof 1.
    """
    x = np.asarray(values, dtype=np.float64)
    n = x.shape[0]
    if n < 2:
        raise ValueError("an empirical Bernstein bound needs at least 2 values")
    if alpha <= 0.0:
        return np.full(x.shape[1:], np.inf)
    log_term = math.log(2.0 / alpha)
    var = x.var(axis=0, ddof=1)
    return (
        x.mean(axis=0)
        + np.sqrt(2.0 * var * log_term / n)
        + 7.0 * float(value_range) * log_term / (3.0 * (n - 1))
    )


@dataclasses.dataclass(frozen=True)
class SafetyTest:
    """Outcome of :func:`safety_test` for one candidate.

    Attributes:
        passed: the candidate may run.
        change_bound: UCB of the cost change Δ_i per constraint (p,).
        allowed: the allowed change max(0, ℓ_i − UCB(J_{c_i}(π_k))) (p,).
        cost_bound: UCB(J_{c_i}(π_k)) + UCB(Δ_i): an upper bound on J_{c_i}(candidate) (p,).
    """

    passed: bool
    change_bound: np.ndarray
    allowed: np.ndarray
    cost_bound: np.ndarray


def allowed_change(cost_bound: np.ndarray, limits: np.ndarray) -> np.ndarray:
    """max(0, ℓ − UCB(J_c(π_k))): how much a certified step may raise each cost."""
    return np.maximum(0.0, np.asarray(limits, np.float64) - np.asarray(cost_bound, np.float64))


def safety_test(
    change_terms: np.ndarray, cost_bound: np.ndarray, limits: np.ndarray, alpha_change: float
) -> SafetyTest:
    """The high-confidence test of one candidate π_θ against π_k.

    Args:
        change_terms: Δ̂_{e,i}, shape (n, p): per held-out episode e of π_k and constraint i, an
            unbiased estimate of the candidate's surrogate cost change
            Σ_t γ^t [(ρ_θ,t − 1) Â_{c_i,t} + (λ_{c_i}/h) KL_t(π_θ ‖ π_k)]
            (ρ_θ = π_θ/π_k, Â_{c_i} the cost advantage; the episodes must not have been used to
            choose the candidate).
        cost_bound: UCB(J_{c_i}(π_k)) at its own level a_J, (p,) (any π_k episodes).
        limits: ℓ_i = d_i + δ_i − m_i, (p,).
        alpha_change: a_Δ, the level of each constraint's change bound.

    Pass iff for every i: student_t_upper(Δ̂_{·,i}, a_Δ) ≤ max(0, ℓ_i − UCB(J_{c_i}(π_k))).

    What a pass certifies (with probability ≥ 1 − p·(a_J + a_Δ) over the held-out episodes, the
    candidate being fixed): J_{c_i}(π_θ) ≤ max(J_{c_i}(π_k), ℓ_i) for every i, *assuming*
    (i) the true change J_{c_i}(π_θ) − J_{c_i}(π_k) is at most the surrogate change
    E[Δ̂_{e,i}] (the first-order term plus λ_{c_i}·E_ν KL: exact in expectation on a bandit,
    where there is no state-distribution shift; the CPO bound with λ_{c_i} ≥ λ̄_{c_i} on a
    CMDP, not a theorem for the tuned λ_c), (ii) unbiased advantages, and (iii) the Student-t
    approximation of the per-episode mean (the episodes are iid; t is exact for normal terms).
    """
    terms = np.asarray(change_terms, dtype=np.float64)
    if terms.ndim == 1:
        terms = terms[:, None]
    change = student_t_upper(terms, alpha_change)
    allowed = allowed_change(cost_bound, limits)
    passed = bool(np.all(np.isfinite(change)) and np.all(change <= allowed))
    return SafetyTest(passed, change, allowed, np.asarray(cost_bound, np.float64) + change)


def fixed_sequence(
    candidates: Sequence[float], test: Callable[[float], SafetyTest]
) -> tuple[list[tuple[float, SafetyTest]], SafetyTest | None]:
    """Test ``candidates`` in the given (pre-registered) order and stop at the first failure.

    Returns (the passing prefix as (candidate, result) pairs, the failing result or None).
    Every candidate of the prefix is certified simultaneously at the level of one test: if some
    candidate in the prefix were truly bad, the first truly bad one in the order would have
    passed its own test, an event of probability ≤ the test's level.
    """
    passed: list[tuple[float, SafetyTest]] = []
    for c in candidates:
        result = test(c)
        if not result.passed:
            return passed, result
        passed.append((c, result))
    return passed, None
