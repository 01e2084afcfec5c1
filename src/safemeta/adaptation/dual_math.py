"""The sample form of the dual of problem (1) — pure numpy, no policy, no environment.

Notation (method.md §2.1–2.3). For a batch of N state-action samples drawn by the policy π_k that
is being adapted, with advantages Â_n (reward) and Â_{c_i,n} (costs), base weights β_n (the sample
measure: discounted visitation ν times π_k, normalised within each *group*), and multipliers
u ∈ R^p_{≥0}:

    B_u(n)  = Â_n − Σ_i u_i Â_{c_i,n}
    η_u     = λ + Σ_i u_i λ_{c_i} / h
    w_u(n)  = β_n exp(B_u(n)/η_u) / Z_{u,g(n)}           (self-normalised within each group g)
    ĝ(u)    = Σ_g ν_g η_u log Z_{u,g} + (1/h) Σ_i u_i (d_i + δ_i − Ĵ_{c_i})

``h`` is the horizon factor that multiplies the expected advantage in the performance-difference
identity: h = 1/(1−γ) for an infinite horizon, Σ_{t<H} γ^t for episodes truncated at H
(``horizon_factor``). With one group (the usual case: one action per visited state) ĝ is the
REPS/MPO-style sample dual; with one group per state and all actions enumerated it equals the
exact tabular dual g(u) of eq. (4)–(5), which the tests check.

Identities used (and tested against finite differences):

    U_i(u)  = Ĵ_{c_i} + h Σ_n ν_{g(n)} w_u(n) Â_{c_i,n} + λ_{c_i} KL_w(u)   (surrogate cost of π_u)
    ∂ĝ/∂u_i = −(1/h) (U_i(u) − d_i − δ_i)   (minus the scaled slack)
    KL_w(u) = Σ_g ν_g Σ_{n∈g} w_u(n) log(w_u(n)/β_n)                       (the tilt's KL)

All computations are in log-space (log-sum-exp).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.optimize import brentq, minimize

_BIG = 1e12


@dataclasses.dataclass(frozen=True)
class DualProblem:
    """Problem (1) on a batch, in the sample form of §2.3 (see the module docstring).

    Attributes:
        advantages: Â, shape (N,).
        cost_advantages: Â_c, shape (N, p).
        log_base: log β, shape (N,), normalised within each group (log-sum-exp over a group is 0).
        group: group index of each sample, shape (N,) ints in [0, G), or None for one group.
        group_weights: ν_g, shape (G,), summing to 1 ((1,) when ``group`` is None).
        cost_returns: Ĵ_c(π_k), shape (p,).
        limits: d + δ (thresholds plus allowance; minus a calibration margin), shape (p,).
        kl_coef: λ > 0.
        cost_kl_coef: λ_c > 0, shape (p,).
        horizon_factor: h (1/(1−γ) for an infinite horizon).
    """

    advantages: np.ndarray
    cost_advantages: np.ndarray
    log_base: np.ndarray
    group: np.ndarray | None
    group_weights: np.ndarray
    cost_returns: np.ndarray
    limits: np.ndarray
    kl_coef: float
    cost_kl_coef: np.ndarray
    horizon_factor: float

    @property
    def num_constraints(self) -> int:
        return int(self.cost_advantages.shape[1])

    @staticmethod
    def build(
        advantages,
        cost_advantages,
        cost_returns,
        limits,
        kl_coef,
        cost_kl_coef,
        horizon_factor,
        sample_weights=None,
        group=None,
    ) -> DualProblem:
        """Validate shapes and normalise the base measure.

        ``sample_weights`` (N,) are non-negative weights of the samples (e.g. γ^t for the
        discounted visitation); uniform when None. With ``group`` given, weights are normalised
        within each group and the group weights are the groups' total weight.
        """
        adv = np.asarray(advantages, dtype=np.float64).reshape(-1)
        cadv = np.asarray(cost_advantages, dtype=np.float64)
        n = adv.shape[0]
        if cadv.ndim == 1:
            cadv = cadv.reshape(n, 1)
        if cadv.ndim != 2 or cadv.shape[0] != n:
            raise ValueError(f"cost_advantages must have shape (N, p) with N={n}, got {cadv.shape}")
        p = cadv.shape[1]
        if n == 0:
            raise ValueError("the batch is empty: no samples to adapt from")
        jc = np.asarray(cost_returns, dtype=np.float64).reshape(-1)
        lim = np.broadcast_to(np.asarray(limits, dtype=np.float64), (p,)).copy()
        lc = np.broadcast_to(np.asarray(cost_kl_coef, dtype=np.float64), (p,)).copy()
        if jc.shape != (p,):
            raise ValueError(f"cost_returns must have shape ({p},), got {jc.shape}")
        if not (kl_coef > 0 and np.all(lc > 0)):
            raise ValueError("kl_coef (λ) and cost_kl_coef (λ_c) must be positive")
        if not horizon_factor > 0:
            raise ValueError("horizon_factor must be positive")
        for name, arr in (("advantages", adv), ("cost_advantages", cadv), ("cost_returns", jc)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains NaN or inf")
        w = np.ones(n) if sample_weights is None else np.asarray(sample_weights, np.float64)
        if w.shape != (n,) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
            raise ValueError("sample_weights must be (N,), finite, non-negative, not all zero")
        with np.errstate(divide="ignore"):
            logw = np.log(w)
        if group is None:
            total = w.sum()
            log_base = logw - math.log(total)
            gw = np.ones(1)
            grp = None
        else:
            grp = np.asarray(group, dtype=np.int64).reshape(-1)
            if grp.shape != (n,) or grp.min() < 0:
                raise ValueError("group must be (N,) non-negative integers")
            g = int(grp.max()) + 1
            totals = np.bincount(grp, weights=w, minlength=g)
            if np.any(totals <= 0):
                raise ValueError("every group needs positive total weight")
            log_base = logw - np.log(totals)[grp]
            gw = totals / totals.sum()
        return DualProblem(
            adv, cadv, log_base, grp, gw, jc, lim, float(kl_coef), lc, float(horizon_factor)
        )

    # --- the tilt π_u ----------------------------------------------------------------------
    def eta(self, u: np.ndarray) -> float:
        """η_u = λ + Σ_i u_i λ_{c_i} / h."""
        return float(self.kl_coef + np.dot(u, self.cost_kl_coef) / self.horizon_factor)

    def tilt_scores(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        """(B_u, η_u): the exponent of the tilt, B_u/η_u is added to log π_k."""
        u = np.asarray(u, dtype=np.float64)
        return self.advantages - self.cost_advantages @ u, self.eta(u)

    def _log_partition(self, z: np.ndarray) -> np.ndarray:
        """log Σ_{n∈g} exp(z_n) for every group, shape (G,)."""
        if self.group is None:
            m = np.max(z)
            return np.array([m + math.log(np.sum(np.exp(z - m)))])
        g = self.group_weights.shape[0]
        m = np.full(g, -np.inf)
        np.maximum.at(m, self.group, z)
        s = np.bincount(self.group, weights=np.exp(z - m[self.group]), minlength=g)
        return m + np.log(s)

    def _per_sample(self, values_g: np.ndarray) -> np.ndarray:
        return values_g[0] if self.group is None else values_g[self.group]

    def log_weights(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """(log w_u within groups (N,), log Z per group (G,), η_u); the last result is cached."""
        u = np.asarray(u, dtype=np.float64)
        cache = self.__dict__.get("_cache")
        if cache is not None and np.array_equal(cache[0], u):
            return cache[1]
        b, eta = self.tilt_scores(u)
        z = self.log_base + b / eta
        lz = self._log_partition(z)
        out = (z - self._per_sample(lz), lz, eta)
        object.__setattr__(self, "_cache", (u.copy(), out))
        return out

    def sample_weights(self, u: np.ndarray) -> np.ndarray:
        """w_u(n) · ν_{g(n)}: the tilt as one distribution over all samples, sums to 1, (N,)."""
        logw, _, _ = self.log_weights(u)
        return np.exp(logw) * self._per_sample(self.group_weights)

    def weight_kl(self, u: np.ndarray) -> float:
        """KL_w(u) = Σ_g ν_g KL(w_u|g ‖ β|g): the KL of the tilt from π_k on the batch."""
        logw, _, _ = self.log_weights(u)
        wg = np.exp(logw) * self._per_sample(self.group_weights)
        return float(np.sum(wg * (logw - self.log_base)))

    def surrogate_costs(self, u: np.ndarray) -> np.ndarray:
        """U_i(π_u) = Ĵ_{c_i} + h Σ ν w Â_{c_i} + λ_{c_i} KL_w, shape (p,)."""
        logw, _, _ = self.log_weights(u)
        wg = np.exp(logw) * self._per_sample(self.group_weights)
        kl = float(np.sum(wg * (logw - self.log_base)))
        return (
            self.cost_returns
            + self.horizon_factor * (wg @ self.cost_advantages)
            + self.cost_kl_coef * kl
        )

    def surrogate_objective(self, u: np.ndarray) -> float:
        """Σ ν w Â − λ KL_w: the objective of problem (1) at π_u."""
        logw, _, _ = self.log_weights(u)
        wg = np.exp(logw) * self._per_sample(self.group_weights)
        kl = float(np.sum(wg * (logw - self.log_base)))
        return float(wg @ self.advantages - self.kl_coef * kl)

    # --- the dual -----------------------------------------------------------------------------
    def value(self, u: np.ndarray) -> float:
        """ĝ(u) (eq. 4 in sample form)."""
        u = np.asarray(u, dtype=np.float64)
        _, lz, eta = self.log_weights(u)
        return float(
            eta * np.dot(self.group_weights, lz)
            + np.dot(u, self.limits - self.cost_returns) / self.horizon_factor
        )

    def gradient(self, u: np.ndarray) -> np.ndarray:
        """∇ĝ(u) = −(1/h)(U(π_u) − d − δ), shape (p,)."""
        return -(self.surrogate_costs(u) - self.limits) / self.horizon_factor


@dataclasses.dataclass(frozen=True)
class DualSolution:
    """Result of :func:`solve_dual`.

    Attributes:
        multipliers: u*, shape (p,) (for ``status == "recovery"``: the constraints' weights).
        status: ``"ok"`` (u* found, the tilt is feasible), ``"unconstrained"`` (u* = 0),
            ``"recovery"`` (π_k violates a constraint, or no u makes the tilt feasible: the
            recovery tilt π ∝ π_k exp(−Σ_{i∈V} Â_{c_i}/η) of method.md §2.2 is returned).
        scores: B (N,) of the returned tilt; ``eta``: its η, so that the tilt is β·exp(B/η).
        surrogate_costs: U(π) of the tilt (p,); ``kl``: KL_w of the tilt;
        objective: the surrogate objective of the tilt; ``dual_value``: ĝ(u*) (nan in recovery).
        violated: indices of the constraints that π_k violates (recovery only).
    """

    multipliers: np.ndarray
    status: str
    scores: np.ndarray
    eta: float
    surrogate_costs: np.ndarray
    kl: float
    objective: float
    dual_value: float
    violated: tuple[int, ...] = ()
    iterations: int = 0


def _solution(problem: DualProblem, u: np.ndarray, status: str, it: int) -> DualSolution:
    b, eta = problem.tilt_scores(u)
    return DualSolution(
        multipliers=np.asarray(u, dtype=np.float64),
        status=status,
        scores=b,
        eta=eta,
        surrogate_costs=problem.surrogate_costs(u),
        kl=problem.weight_kl(u),
        objective=problem.surrogate_objective(u),
        dual_value=problem.value(u),
        iterations=it,
    )


def _tilt_solution(problem: DualProblem, scores, eta, u, violated) -> DualSolution:
    """The recovery solution for the tilt β·exp(scores/η), with its surrogates on ``problem``."""
    fake = dataclasses.replace(
        problem,
        advantages=np.asarray(scores, dtype=np.float64),
        cost_advantages=np.zeros_like(problem.cost_advantages),
        kl_coef=float(eta),
    )
    logw, _, _ = fake.log_weights(np.zeros(problem.num_constraints))
    wg = np.exp(logw) * fake._per_sample(fake.group_weights)
    kl = float(np.sum(wg * (logw - problem.log_base)))
    costs = (
        problem.cost_returns
        + problem.horizon_factor * (wg @ problem.cost_advantages)
        + problem.cost_kl_coef * kl
    )
    obj = float(wg @ problem.advantages - problem.kl_coef * kl)
    return DualSolution(
        u, "recovery", fake.advantages, float(eta), costs, kl, obj, float("nan"), violated, 0
    )


def recovery_tilt(problem: DualProblem, violated, *, keep_others: bool = True) -> DualSolution:
    """The recovery step when the constraints V = ``violated`` cannot be met (method.md §2.2).

    With every constraint violated (or ``keep_others`` false): the u → ∞ limit of π_u along V,
    π ∝ π_k exp(−Σ_{i∈V} Â_{c_i} / η), η = Σ_{i∈V} λ_{c_i} / h, the minimiser of
    Σ_{i∈V} (h E[Â_{c_i}] + λ_{c_i} KL). With other constraints O (p > 1), it does not trade one
    for another: the violated surrogate costs are minimised *subject to* the others' limits,
    i.e. problem (1) with objective −Σ_{i∈V} Â_{c_i}, KL coefficient η and the constraints O
    (solved by the same dual; π_k itself is feasible for it). If even that fails, the plain
    tilt is returned (and the certificate decides).
    """
    violated = tuple(int(i) for i in violated)
    idx = list(violated)
    p = problem.num_constraints
    others = [j for j in range(p) if j not in violated]
    scores = -problem.cost_advantages[:, idx].sum(axis=1)
    eta = float(problem.cost_kl_coef[idx].sum() / problem.horizon_factor)
    u = np.zeros(p)
    u[idx] = np.inf
    if keep_others and others:
        sub = DualProblem(
            scores,
            problem.cost_advantages[:, others],
            problem.log_base,
            problem.group,
            problem.group_weights,
            problem.cost_returns[others],
            problem.limits[others],
            eta,
            problem.cost_kl_coef[others],
            problem.horizon_factor,
        )
        sol = solve_dual(sub, allow_infeasible_start=True)
        if sol.status != "recovery":
            u[others] = sol.multipliers
            return _tilt_solution(problem, sol.scores, sol.eta, u, violated)
    return _tilt_solution(problem, scores, eta, u, violated)


def solve_dual(
    problem: DualProblem,
    *,
    tol: float = 1e-10,
    max_iter: int = 200,
    u_max: float = 1e8,
    allow_infeasible_start: bool = False,
) -> DualSolution:
    """u* = argmin_{u ≥ 0} ĝ(u), returning the tilt on the feasible side.

    p = 1: u* = 0 if the unconstrained tilt is feasible, else the root of U(π_u) = d + δ,
    bracketed by doubling and found by bisection; the upper (feasible) end of the bracket is
    returned, so the returned tilt satisfies the constraint to float precision.
    p > 1: L-BFGS-B on the smooth convex ĝ with u ≥ 0, then a feasibility repair: if some
    U_i still exceeds its limit, the multipliers are scaled up along u* + t·e_viol by bisection.
    If π_k itself violates a constraint (Ĵ_c > d + δ) or no u ≥ 0 reaches feasibility, the
    recovery tilt is returned (status ``"recovery"``). With ``allow_infeasible_start`` a
    violating π_k is not a reason for recovery by itself: the tilt that maximises the objective
    subject to U(π_u) ≤ limits is sought as usual (the limits may lie below Ĵ_c, e.g. the
    tightened limits of the high-confidence candidate selection), and recovery is returned
    only if no u reaches them.
    """
    p = problem.num_constraints
    violated = np.flatnonzero(problem.cost_returns > problem.limits)
    if violated.size and not allow_infeasible_start:
        return recovery_tilt(problem, violated)
    zero = np.zeros(p)
    slack = problem.limits - problem.surrogate_costs(zero)
    if np.all(slack >= 0):
        return _solution(problem, zero, "unconstrained", 0)
    if p == 1:

        def excess(x: float) -> float:
            return float(problem.surrogate_costs(np.array([x]))[0] - problem.limits[0])

        lo, hi = 0.0, 1.0
        it = 0
        while excess(hi) > 0:
            lo, hi = hi, hi * 4.0
            it += 1
            if hi > u_max:
                return recovery_tilt(problem, [0])
        # Brent's method on the monotone excess U(π_u) − (d + δ), then the feasible side.
        x = brentq(
            excess, lo, hi, xtol=tol * max(1.0, hi), rtol=4 * np.finfo(float).eps, maxiter=max_iter
        )
        step = tol * max(1.0, x)
        for _ in range(60):  # nudge onto the feasible side by doubling steps
            if excess(x) <= 0:
                break
            x = min(hi, x + step)
            step *= 2.0
        else:
            x = hi
        return _solution(problem, np.array([x]), "ok", it + 1)

    scale = problem.horizon_factor

    def fun(x):
        u = x * 1.0
        return problem.value(u) * scale, problem.gradient(u) * scale

    res = minimize_on_box(fun, np.ones(p), u_max, max_iter)
    u = np.clip(res.x, 0.0, u_max)
    over = problem.surrogate_costs(u) > problem.limits
    if np.any(over):
        # Repair: push the violated multipliers up until all constraints hold.
        direction = np.where(over, np.maximum(u, 1.0), 0.0)
        lo, hi = 0.0, 1.0
        while np.any(problem.surrogate_costs(u + hi * direction) > problem.limits):
            lo, hi = hi, hi * 4.0
            if hi > u_max:
                return recovery_tilt(problem, np.flatnonzero(over))
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            if np.any(problem.surrogate_costs(u + mid * direction) > problem.limits):
                lo = mid
            else:
                hi = mid
            if hi - lo <= tol * max(1.0, hi):
                break
        u = u + hi * direction
    return _solution(problem, u, "ok", int(res.nit))


def fixed_coef_natural_multipliers(
    q: float,
    r: np.ndarray,
    S: np.ndarray,
    excess: np.ndarray,
    kl_coef: float,
    cost_kl_coef: np.ndarray,
    bound: float = 1e8,
) -> tuple[np.ndarray, bool]:
    """Multipliers u of problem (1) in the natural-gradient model with λ, λ_c *given*
    (``coef_mode: fixed``):

        max_x  gᵀx − (λ/2) xᵀF x   s.t.  c_i + B_iᵀx + (λ_{c_i}/2) xᵀF x ≤ 0,   c = Ĵ_c − ℓ,

    from the moments q = gᵀF⁻¹g, r = BᵀF⁻¹g (p,), S = BᵀF⁻¹B (p, p). With Λ(u) = λ + Σ u_i λ_{c_i}
    the Lagrangian's maximiser is x(u) = F⁻¹(g − B u)/Λ(u) and the dual

        D(u) = (q − 2 uᵀr + uᵀS u) / (2 Λ(u)) − uᵀc

    is convex on u ≥ 0 (a maximum of functions affine in u); its minimiser gives the step.
    Returns ``(u, feasible)``; ``feasible`` is False when D is unbounded below (no x meets every
    constraint: the minimiser runs to ``bound``).
    """
    S = 0.5 * (np.atleast_2d(S) + np.atleast_2d(S).T)
    r = np.atleast_1d(np.asarray(r, dtype=np.float64))
    c = np.atleast_1d(np.asarray(excess, dtype=np.float64))
    lam_c = np.broadcast_to(np.asarray(cost_kl_coef, dtype=np.float64), c.shape)
    lam = float(kl_coef)
    if not (lam > 0.0 and np.all(lam_c > 0.0)):
        raise ValueError("fixed natural multipliers need kl_coef > 0 and cost_kl_coef > 0")

    def dual(u):
        big_l = lam + lam_c @ u
        su = S @ u
        num = q - 2.0 * (u @ r) + u @ su
        val = num / (2.0 * big_l) - u @ c
        grad = (su - r) / big_l - num * lam_c / (2.0 * big_l * big_l) - c
        return val, grad

    res = minimize_on_box(dual, np.zeros_like(c), bound, 2000)
    u = np.clip(np.asarray(res.x, dtype=np.float64), 0.0, bound)
    feasible = bool(np.all(u < 0.5 * bound))
    return u, feasible


def minimize_on_box(fun, x0, upper: float | None, max_iter: int):
    """Minimise ``fun`` (returning value and gradient) over the box [0, upper]^p (``upper=None``:
    the non-negative orthant) by L-BFGS-B with the tight tolerances the duals here need (ftol
    1e-15, gtol 1e-12) and at most ``max_iter`` iterations; scipy's result (the caller clips
    ``.x``)."""
    return minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, upper)] * len(x0),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": max_iter},
    )
