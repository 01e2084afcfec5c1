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
- :func:`student_t_upper`: mean + t_{1−a, n−1} s/√n (exact for normal data only: approximate);
  :func:`bernstein_upper` (Maurer & Pontil 2009) and :func:`betting_upper` (the default) for
  values in a known range, valid for any distribution.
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


def _two_or_more(values, alpha: float, bound: str) -> tuple[np.ndarray, int, np.ndarray | None]:
    """``values`` as float64 ``x``, their number n ≥ 2 (else ``ValueError`` naming ``bound``),
    and the bound's value when nothing is certified (``alpha <= 0``: +∞ per column), else
    ``None``."""
    x = np.asarray(values, dtype=np.float64)
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"{bound} needs at least 2 values")
    return x, n, np.full(x.shape[1:], np.inf) if alpha <= 0.0 else None


def student_t_upper(values: np.ndarray, alpha: float) -> np.ndarray:
    """One-sided (1 − α) upper bound on the mean of iid ``values`` (n, ...) along axis 0.

    mean + t_{1−α, n−1} · s / √n with s the sample standard deviation (ddof 1). Needs n ≥ 2;
    ``alpha == 0`` gives +∞ (nothing certified).
    """
    x, n, nothing = _two_or_more(values, alpha, "a Student-t bound")
    if nothing is not None:
        return nothing
    q = t_quantile(1.0 - alpha, n - 1)
    return x.mean(axis=0) + q * x.std(axis=0, ddof=1) / math.sqrt(n)


def bernstein_upper(values: np.ndarray, alpha: float, value_range: float) -> np.ndarray:
    """Empirical Bernstein (1 − α) upper bound on the mean of iid values in an interval of
    width ``value_range`` (Maurer & Pontil 2009, Thm. 4, one-sided):

        mean + √(2 s² ln(2/α) / n) + 7 R ln(2/α) / (3 (n − 1)),   s² with ddof 1.

    ``value_range`` R is one width or one per column of ``values``.
    """
    x, n, nothing = _two_or_more(values, alpha, "an empirical Bernstein bound")
    if nothing is not None:
        return nothing
    log_term = math.log(2.0 / alpha)
    var = x.var(axis=0, ddof=1)
    return (
        x.mean(axis=0)
        + np.sqrt(2.0 * var * log_term / n)
        + 7.0 * np.asarray(value_range, np.float64) * log_term / (3.0 * (n - 1))
    )


#: The bounds on a mean that :func:`mean_upper` offers: ``student-t-approx`` (approximate: exact
#: only for normal data; the pre-issue-19 bound), ``bernstein`` (empirical Bernstein, valid for
#: values in a known range), ``betting`` (a betting confidence sequence, valid for values in a
#: known range at every sample size at once).
BOUNDS = ("student-t-approx", "bernstein", "betting")


def episode_cost_range(step_bounds, gamma: float, horizon: int, early_stop: bool = True):
    """The range [low_i, high_i] of one episode's discounted cost Σ_{t<T} γ^t c_{i,t}, (p, 2),
    from per-step bounds [lo_i, hi_i] (p, 2): T = H, or any 1 ≤ T ≤ H with ``early_stop``.

    With h_T = Σ_{t<T} γ^t (1 ≤ h_T ≤ h_H): low = lo·h_H, except lo > 0 with early stops
    (lo·1); high = hi·h_H, except hi < 0 with early stops (hi·1).
    """
    b = np.asarray(step_bounds, np.float64).reshape(-1, 2)
    if np.any(b[:, 0] > b[:, 1]) or not np.all(np.isfinite(b)):
        raise ValueError(f"step bounds must be finite pairs (low <= high), got {step_bounds!r}")
    if int(horizon) < 1 or not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"need horizon >= 1 and gamma in (0, 1], got {horizon}, {gamma}")
    h = float(np.sum(float(gamma) ** np.arange(int(horizon))))
    short = 1.0 if early_stop else h
    lo = np.where(b[:, 0] > 0, b[:, 0] * short, b[:, 0] * h)
    hi = np.where(b[:, 1] < 0, b[:, 1] * short, b[:, 1] * h)
    return np.stack([lo, hi], axis=1)


def clip_to_range(values, value_range) -> np.ndarray:
    """``values`` (..., p) clipped to the per-constraint [low, high] of ``value_range`` (p, 2):
    a prediction of a quantity that cannot leave its range (e.g. a negative prediction of a
    non-negative cost) moved to the nearest possible value."""
    r = np.asarray(value_range, np.float64).reshape(-1, 2)
    return np.clip(np.asarray(values, np.float64), r[:, 0], r[:, 1])


def _check_in_range(x: np.ndarray, r: np.ndarray) -> None:
    span = r[:, 1] - r[:, 0]
    tol = 1e-9 * np.maximum(1.0, np.abs(r).max(axis=1))
    if np.any(x < r[:, 0] - tol) or np.any(x > r[:, 1] + tol):
        raise ValueError(
            "values lie outside their declared range "
            f"(min {x.min(axis=0)}, max {x.max(axis=0)}, range {r.tolist()}): the declared "
            "cost bounds are wrong"
        )
    if np.any(span < 0):
        raise ValueError(f"a range must have low <= high, got {r.tolist()}")


def betting_upper(
    values: np.ndarray,
    alpha: float,
    value_range,
    *,
    max_bet: float = 0.5,
    hedge: float | None = 0.75,
) -> np.ndarray:
    """(1 − α) upper confidence bound on the mean of iid values in [low, high], from a betting
    confidence sequence (Waudby-Smith & Ramdas 2023, one-sided, predictable plug-in bets):

    with x_j ∈ [0, 1] the values rescaled to the range, the capital of a bettor who bets that
    the mean is below m, K_n(m) = Π_{j≤n} (1 + λ_j (m − x_j)), is a non-negative
    supermartingale when m ≤ μ; by Ville's inequality P(∃n: K_n(μ) ≥ 1/α) ≤ α, so
    U_n = sup{m : K_n(m) < 1/α} ≥ μ at every n at once with probability ≥ 1 − α. The bets
    λ_j = √(2 ln(1/α) / (σ̂²_{j−1} j ln(1 + j))) use only x_1..x_{j−1} (σ̂²: a running variance
    with prior 1/4, mean prior 1/2), capped at ``hedge``/(1 − m) for the candidate mean m
    (WSR's truncation: every factor stays positive; a low-variance sample can then bet
    boldly), or — ``hedge=None``, the earlier form — at ``max_bet`` for every m. Either way
    K_n rises with m and U_n is found by bisection. Order matters (the values in their given
    order); ``values`` (n, p) per column with ``value_range`` (p, 2) or one (low, high).
    """
    x = np.asarray(values, dtype=np.float64)
    squeeze = x.ndim == 1
    if squeeze:
        x = x[:, None]
    n, p = x.shape
    r = np.asarray(value_range, np.float64).reshape(-1, 2)
    if r.shape[0] == 1 and p > 1:
        r = np.repeat(r, p, axis=0)
    if r.shape != (p, 2):
        raise ValueError(f"value_range must be (low, high) or ({p}, 2) pairs, got {r.tolist()}")
    if n < 1:
        raise ValueError("a betting bound needs at least 1 value")
    if not 0.0 < max_bet < 1.0:
        raise ValueError(f"max_bet must be in (0, 1), got {max_bet}")
    if alpha <= 0.0:
        out = np.full(p, np.inf)
        return out[0] if squeeze else out
    _check_in_range(x, r)
    span = r[:, 1] - r[:, 0]
    safe_span = np.where(span > 0, span, 1.0)
    z = np.clip((x - r[:, 0]) / safe_span, 0.0, 1.0)
    j = np.arange(1, n + 1, dtype=np.float64)[:, None]
    csum = np.cumsum(z, axis=0)
    mu_hat = (0.5 + csum) / (j + 1.0)
    var_hat = (0.25 + np.cumsum((z - mu_hat) ** 2, axis=0)) / (j + 1.0)
    prev_var = np.vstack([np.full((1, p), 0.25), var_hat[:-1]])
    lam = np.sqrt(2.0 * math.log(1.0 / alpha) / (prev_var * j * np.log1p(j)))
    log_target = math.log(1.0 / alpha)
    if hedge is None:
        lam = np.minimum(lam, max_bet)

        def log_capital(m):  # m (p,)
            return np.sum(np.log1p(lam * (m[None, :] - z)), axis=0)

    else:
        # bets capped per candidate mean m at hedge/(1 − m) < 1/(1 − m): every factor
        # 1 + λ(m)(m − x) stays positive, and λ(m)(m − x) rises with m for every x in [0, 1]
        # (d/dm of hedge(m − x)/(1 − m) is hedge(1 − x)/(1 − m)² ≥ 0), so the capital still
        # rises with m and the bisection finds the bound
        def log_capital(m):  # m (p,)
            cap = hedge / np.maximum(1.0 - m, 1e-12)
            return np.sum(np.log1p(np.minimum(lam, cap[None, :]) * (m[None, :] - z)), axis=0)

    lo, hi = np.zeros(p), np.ones(p)
    # every m in [0, 1] keeps the capital positive (λ ≤ max_bet < 1); if even m = 1 is not
    # rejected, the bound is the top of the range
    top_ok = log_capital(hi) < log_target
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.all((mid == lo) | (mid == hi)):
            break  # float64 resolution reached: every further halving leaves lo, hi as they are
        rejected = log_capital(mid) >= log_target
        hi = np.where(rejected, mid, hi)
        lo = np.where(rejected, lo, mid)
    u = np.where(top_ok, 1.0, hi)
    out = np.where(span > 0, r[:, 0] + u * span, r[:, 0])
    return out[0] if squeeze else out


def cost_range_for(flat, p: int, bound: str) -> np.ndarray | None:
    """The (p, 2) episode cost range of rule ``dual``'s ``cost_range`` option (flattened
    [low_1, high_1, ...]); None when it is empty and ``bound`` does not need it. Bad input is a
    :class:`~safemeta.errors.UserError` naming the fix."""
    from safemeta.errors import UserError

    if flat is None or len(flat) == 0:
        if bound != "student-t-approx":
            raise UserError(
                f"bound: {bound} needs adaptation.high_confidence.cost_range (the range "
                "[low, high] of one episode's discounted cost per constraint): declare the task "
                "family's cost_bounds and pass episode_cost_range(...), or use "
                "bound: student-t-approx"
            )
        return None
    return flat_pairs(flat, p, "cost_range", "constraint(s)")


def flat_pairs(flat, p: int, key: str, what: str = "cost(s)") -> np.ndarray:
    """A flattened option [low_1, high_1, low_2, high_2, ...] as (p, 2) pairs, checked: a
    :class:`~safemeta.errors.UserError` naming ``key`` when it is not 2p finite numbers with
    low <= high."""
    from safemeta.errors import UserError

    r = np.asarray(flat, np.float64).reshape(-1)
    if r.size != 2 * p or not np.all(np.isfinite(r)) or np.any(r[0::2] > r[1::2]):
        raise UserError(
            f"{key} must be {2 * p} finite numbers low_1, high_1, ... (low <= high) for "
            f"{p} {what}, got {list(flat)!r}"
        )
    return r.reshape(p, 2)


def mean_upper(values: np.ndarray, alpha: float, bound: str, value_range=None) -> np.ndarray:
    """(1 − α) upper bound on the mean of iid ``values`` (n, p) by ``bound`` (:data:`BOUNDS`);
    ``bernstein`` and ``betting`` need the values' ``value_range`` (p, 2) (or one pair), and the
    result is clipped to it (a mean cannot leave the range)."""
    if bound == "student-t-approx":
        return student_t_upper(values, alpha)
    if bound not in BOUNDS:
        raise ValueError(f"bound must be one of {BOUNDS}, got {bound!r}")
    if value_range is None:
        from safemeta.errors import UserError

        raise UserError(
            f"the {bound} bound needs the range of the values (declare the family's "
            "cost_bounds, or use the approximate bound student-t-approx)"
        )
    x = np.asarray(values, dtype=np.float64)
    p = x.shape[1] if x.ndim > 1 else 1
    r = np.asarray(value_range, np.float64).reshape(-1, 2)
    if r.shape[0] == 1 and p > 1:
        r = np.repeat(r, p, axis=0)
    if bound == "betting":
        return betting_upper(x, alpha, r)
    x2 = x if x.ndim > 1 else x[:, None]
    _check_in_range(x2, r)
    up = np.minimum(bernstein_upper(x2, alpha, r[:, 1] - r[:, 0]), r[:, 1])
    return up if x.ndim > 1 else up[0]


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
    change_terms: np.ndarray,
    cost_bound: np.ndarray,
    limits: np.ndarray,
    alpha_change: float,
    value_range=None,
    bound: str = "student-t-approx",
    terms_range=None,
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

    ``bound`` (:data:`BOUNDS`) bounds the mean of the terms, with ``terms_range`` (p, 2) when
    it needs one (the ``importance`` terms of :func:`importance_change_terms`: valid then for
    the true change, under the cost bounds, with no assumption (i)–(iii) but iid episodes).

    With ``value_range`` (p, 2), the known range [low_i, high_i] of one episode's cost (hence of
    J_{c_i} of every policy): the candidate's bound is clipped to it (raising an upper bound to
    ``low`` and lowering it to ``high`` are both valid: J_{c_i} cannot leave the range), and a
    constraint with high_i ≤ ℓ_i holds for every policy, so it passes whatever the change bound.
    """
    terms = np.asarray(change_terms, dtype=np.float64)
    if terms.ndim == 1:
        terms = terms[:, None]
    if bound == "student-t-approx":
        change = student_t_upper(terms, alpha_change)
    else:
        change = mean_upper(terms, alpha_change, bound, terms_range)
    allowed = allowed_change(cost_bound, limits)
    ok = np.isfinite(change) & (change <= allowed)
    bound = np.asarray(cost_bound, np.float64) + change
    if value_range is not None:
        r = np.asarray(value_range, np.float64).reshape(-1, 2)
        ok = ok | (r[:, 1] <= np.asarray(limits, np.float64))
        bound = clip_to_range(bound, r)
    return SafetyTest(bool(np.all(ok)), change, allowed, bound)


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


#: the statistics the high-confidence certificate can test a candidate with
COST_TESTS = ("importance", "surrogate-approx")


def importance_cost_terms(
    log_ratios, costs, mask, gamma: float, step_bounds, rho_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode variables X_{e,i} whose mean is an upper bound on J_{c_i}(π_θ), from
    episodes of the behaviour policy π_k, whatever any critic; with their known range.

    Truncated per-decision importance sampling with the truncated mass charged at the cost's
    upper bound: with ρ_{0:t} = Π_{u≤t} π_θ(a_u|s_u)/π_k(a_u|s_u) and w_t = min(ρ_{0:t}, ρ_max),

        X_{e,i} = Σ_{t<T} γ^t [ w_t c_{i,t} + c̄_i (1 − w_t) ],   c̄_i = max(hi_i, 0).

    Why E_{π_k}[X_i] ≥ J_{c_i}(π_θ) (exactly, for any π_θ ≪ π_k): J_{c_i}(π_θ) =
    Σ_t γ^t E_{π_k}[ρ_{0:t} c_{i,t}] (per-decision IS); ρ c = w c + (ρ − w) c ≤ w c + (ρ − w) c̄
    because ρ − w ≥ 0 and c ≤ c̄; and E_{π_k}[ρ_{0:t}] = 1 for every t < T. After an episode
    ends it sits in a cost-free absorbing state whose actions have ratio 1: its steps add
    γ^t c̄ (1 − w) with w frozen (the π_θ-trajectories that live longer are charged at c̄).
    With ρ_max = ∞ the mean is J_{c_i}(π_θ) itself. Each X_{e,i} lies in
    [h·(c̄_i − ρ_max (c̄_i − c_i)), h·c̄_i], c_i = min(lo_i, 0), h = Σ_{t<T} γ^t: a bounded
    variable, so a bound valid for bounded iid values (``bernstein``, ``betting``) on its
    mean is an upper confidence bound on J_{c_i}(π_θ) under the declared cost bounds only.

    Args:
        log_ratios: log π_θ(a_t|s_t) − log π_k(a_t|s_t), ``(T, n)`` (entries after the end
            are ignored).
        costs: c_{i,t}, ``(T, n, p)`` (ignored after the end).
        mask: ``(T, n)``, 1 while alive (a prefix of ones).
        gamma: γ.
        step_bounds: per-step [lo_i, hi_i] of each cost, ``(p, 2)`` (or one pair).
        rho_max: the truncation ρ_max ≥ 1 (``inf``: none; the range is then unbounded).

    Returns:
        ``(X, value_range)``: X ``(n, p)`` float64 and its range ``(p, 2)``.
    """
    parts = _importance_parts(log_ratios, costs, mask, gamma, step_bounds, rho_max)
    return _cost_terms(parts, _importance_x(*parts[:4]), rho_max)


def _cost_terms(parts, x, rho_max: float) -> tuple[np.ndarray, np.ndarray]:
    """X of :func:`importance_cost_terms` (already computed from ``parts``) and its range."""
    _, _, disc, hi, lo = parts
    h = float(disc.sum())
    return x, np.stack([h * (hi - rho_max * (hi - lo)), h * hi], axis=1)


def _importance_parts(log_ratios, costs, mask, gamma: float, step_bounds, rho_max: float):
    """What both importance variables are made of, checked: the truncated weights w (T, n),
    the costs cc (T, n, p) with zeros after the end, the discounts γ^t (T,) and
    c̄ = max(hi, 0), c = min(lo, 0) per cost (p,)."""
    lr = np.asarray(log_ratios, np.float64)
    c = np.asarray(costs, np.float64)
    m = np.asarray(mask, np.float64)
    if c.ndim == 2:
        c = c[:, :, None]
    T, n, p = c.shape
    if lr.shape != (T, n) or m.shape != (T, n):
        raise ValueError(
            f"log_ratios and mask must be (T, n) = {(T, n)}, got {lr.shape} and {m.shape}"
        )
    if not (rho_max >= 1.0):
        raise ValueError(f"rho_max must be >= 1, got {rho_max}")
    b = np.asarray(step_bounds, np.float64).reshape(-1, 2)
    if b.shape[0] == 1 and p > 1:
        b = np.repeat(b, p, axis=0)
    if b.shape != (p, 2) or not np.all(np.isfinite(b)) or np.any(b[:, 0] > b[:, 1]):
        raise ValueError(f"step_bounds must be {p} finite pairs (low <= high), got {step_bounds!r}")
    alive = m > 0
    # the log-ratio of a dead step is 0 (absorbing state, ratio 1): ρ_{0:t} is frozen
    cum = np.cumsum(np.where(alive, lr, 0.0), axis=0)
    w = np.exp(np.minimum(cum, math.log(rho_max))) if np.isfinite(rho_max) else np.exp(cum)
    cc = np.where(alive[:, :, None], c, 0.0)
    disc = np.power(float(gamma), np.arange(T, dtype=np.float64))
    return w, cc, disc, np.maximum(b[:, 1], 0.0), np.minimum(b[:, 0], 0.0)


def _importance_x(w, cc, disc, hi) -> np.ndarray:
    """X = Σ_t γ^t [w_t c_t + c̄ (1 − w_t)] per episode and cost, (n, p)."""
    per_step = w[:, :, None] * cc + hi[None, None, :] * (1.0 - w[:, :, None])
    return np.einsum("t,tnp->np", disc, per_step)


def importance_change_terms(
    log_ratios,
    costs,
    mask,
    gamma: float,
    step_bounds,
    rho_max: float,
    log_ratio_bounds: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode variables D_{e,i} whose mean is an upper bound on the cost change
    J_{c_i}(π_θ) − J_{c_i}(π_k), from episodes of π_k, whatever any critic; with their range.

    D = X − Y, X of :func:`importance_cost_terms` and Y = Σ_t γ^t c_{i,t} the episode's own
    discounted cost (E[Y] = J_{c_i}(π_k)):

        D_{e,i} = Σ_{t<T} γ^t (w_t − 1)(c_{i,t} − c̄_i),

    paired on the same episode, so that a small step has a small D (w ≈ 1) and its bound is
    narrow. Per step (w − 1) ∈ [−1, ρ_max − 1] and c − c̄ ∈ [c_i − c̄_i, 0], so D_{e,i} lies in
    [−h (ρ_max − 1)(c̄_i − c_i), h (c̄_i − c_i)] (c_i = min(lo_i, 0), c̄_i = max(hi_i, 0)).
    Same arguments as :func:`importance_cost_terms`.

    ``log_ratio_bounds`` (ℓ_lo ≤ 0 ≤ ℓ_hi), when the candidate's per-step log-ratio
    log π_θ(a|s) − log π_k(a|s) is known to lie in [ℓ_lo, ℓ_hi] at *every* state and action
    (e.g. two tables: :meth:`~safemeta.policies.TabularSoftmaxPolicy.log_ratio_bounds`; fixed
    before the held-out episodes are seen), narrows the range: ρ_{0:t} ∈ [e^{(t+1)ℓ_lo},
    e^{(t+1)ℓ_hi}] on every trajectory (after an episode's end ρ is frozen inside the same
    interval, as ℓ_lo ≤ 0 ≤ ℓ_hi), so

        D_{e,i} ∈ [−(c̄_i − c_i) Σ_t γ^t (min(e^{(t+1)ℓ_hi}, ρ_max) − 1),
                   (c̄_i − c_i) Σ_t γ^t (1 − e^{(t+1)ℓ_lo})],

    a range that shrinks with the step (a small step's variable is known to be small, so its
    bound is narrow where the fixed range charges every step the full h (c̄_i − c_i)).
    """
    parts = _importance_parts(log_ratios, costs, mask, gamma, step_bounds, rho_max)
    return _change_terms(parts, _importance_x(*parts[:4]), rho_max, log_ratio_bounds)


def _change_terms(parts, x, rho_max: float, log_ratio_bounds=None):
    """D = X − Y of :func:`importance_change_terms` from ``parts`` and X, and its range."""
    _, cc, disc, hi, lo = parts
    y, span, h = np.einsum("t,tnp->np", disc, cc), hi - lo, float(disc.sum())
    if log_ratio_bounds is None:
        value_range = np.stack([-h * (rho_max - 1.0) * span, h * span], axis=1)
        return x - y, value_range
    l_lo, l_hi = (float(v) for v in log_ratio_bounds)
    if not (l_lo <= 0.0 <= l_hi) or not (np.isfinite(l_lo) and np.isfinite(l_hi)):
        raise ValueError(
            f"log_ratio_bounds must be finite with low <= 0 <= high, got {log_ratio_bounds}"
        )
    steps = np.arange(1, disc.shape[0] + 1, dtype=np.float64)
    up = float(disc @ -np.expm1(steps * l_lo))  # Σ γ^t (1 − e^{(t+1)ℓ_lo})
    top = np.minimum(np.exp(np.minimum(steps * l_hi, 700.0)), rho_max)
    down = float(disc @ (top - 1.0))  # Σ γ^t (min(e^{(t+1)ℓ_hi}, ρ_max) − 1)
    value_range = np.stack([-down * span, up * span], axis=1)
    return x - y, value_range


def mean_lower(values: np.ndarray, alpha: float, bound: str, value_range=None) -> np.ndarray:
    """(1 − α) lower bound on the mean of iid ``values`` (n, p): :func:`mean_upper` of the
    negated values (and range)."""
    r = None
    if value_range is not None:
        r = -np.asarray(value_range, np.float64).reshape(-1, 2)[:, ::-1]
    return -mean_upper(-np.asarray(values, np.float64), alpha, bound, r)


#: How the ``importance`` test decides a candidate: ``change`` (the change D bounded against the
#: allowed change max(0, ℓ − UCB J_c(π_k))) or ``either`` (pass if the candidate's own cost X is
#: certified below ℓ, or its change D certified ≤ 0; the two tests at half the level each).
IMPORTANCE_FORMS = ("change", "either")


def importance_test(
    log_ratios,
    costs,
    mask,
    gamma: float,
    step_bounds,
    rho_max: float,
    *,
    cost_bound: np.ndarray,
    limits: np.ndarray,
    alpha: float,
    bound: str,
    value_range=None,
    log_ratio_bounds: tuple[float, float] | None = None,
    form: str = "change",
) -> SafetyTest:
    """The critic-free high-confidence test of one candidate from held-out episodes of π_k.

    ``change``: :func:`safety_test` of the change variables D (:func:`importance_change_terms`)
    at level ``alpha`` against max(0, ℓ_i − ``cost_bound``_i).

    ``either``: per constraint, pass iff UCB_{α/2}(X_i) ≤ ℓ_i or UCB_{α/2}(D_i) ≤ 0 (X of
    :func:`importance_cost_terms`). A candidate with J_{c_i}(π_θ) > max(ℓ_i, J_{c_i}(π_k))
    passes only if one bound undershoots its mean (≤ α/2 each): the same statement at the same
    level, without paying the bound on J_{c_i}(π_k) on top of D's range (X's tops at h·c̄).

    ``cost_bound`` of the result: an upper bound on J_{c_i}(π_θ) (``change``: UCB J_c(π_k) +
    UCB D; ``either``: the smaller of UCB X and that sum), clipped to ``value_range``.
    """
    if form not in IMPORTANCE_FORMS:
        raise ValueError(f"form must be one of {IMPORTANCE_FORMS}, got {form!r}")
    # one pass over the episodes for both variables (D = X − Y shares X's weights and sums)
    parts = _importance_parts(log_ratios, costs, mask, gamma, step_bounds, rho_max)
    x_raw = _importance_x(*parts[:4])
    d, d_range = _change_terms(parts, x_raw, rho_max, log_ratio_bounds)
    if form == "change":
        return safety_test(d, cost_bound, limits, alpha, value_range, bound, d_range)
    half = 0.5 * alpha
    x, x_range = _cost_terms(parts, x_raw, rho_max)
    lim = np.asarray(limits, np.float64)
    change = mean_upper(d, half, bound, d_range)
    own = mean_upper(x, half, bound, x_range)
    ok = np.isfinite(own) & (own <= lim) | np.isfinite(change) & (change <= 0.0)
    cand = np.minimum(own, np.asarray(cost_bound, np.float64) + change)
    if value_range is not None:
        r = np.asarray(value_range, np.float64).reshape(-1, 2)
        ok = ok | (r[:, 1] <= lim)
        cand = clip_to_range(cand, r)
    allowed = allowed_change(cost_bound, lim)
    return SafetyTest(bool(np.all(ok)), change, allowed, cand)
