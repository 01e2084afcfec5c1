"""The exact constrained optimum of one task of the exact families (issue 20's gap closed).

J* = max_π J_τ(π) s.t. J_{c_i,τ}(π) ≤ d_i over *all* policies (history-dependent, randomised):
the reference of "the share of the gap to each task's exact constrained optimum closed" in
``benchmarks/safe_pce_exact.py``. The learners' policy class (a Gaussian MLP, rounded to an action
index on ``tabular-cmdp``) is a subset, so the share measured against J* is a lower bound of the
share against the class's own optimum.

- ``tabular-cmdp`` (finite horizon H, returns Σ_{t<H} γ^t): the linear program over
  time-indexed occupancy measures x_t(s, a) = Pr(s_t = s, a_t = a) ≥ 0,

      Σ_a x_0(s, a) = ρ(s),   Σ_a x_{t+1}(s', a) = Σ_{s,a} P(s'|s, a) x_t(s, a)   (t < H − 1),
      max Σ_t γ^t Σ_{s,a} r(s, a) x_t(s, a)   s.t.  Σ_t γ^t Σ_{s,a} c_i(s, a) x_t(s, a) ≤ d_i,

  solved with ``scipy.optimize.linprog`` (HiGHS). Every Markov policy π_t(a|s) = x_t(s, a)/Σ_a x_t
  attains its x, and Markov policies attain every history-dependent policy's occupancy, so the LP
  value is J*.
- ``context-bandit``: contexts are i.i.d. and independent of the past, so the optimum chooses an
  action law per context; a law's variance only lowers the reward (q ≥ 0), so J* is the concave
  quadratic programme over the means μ_x (uniform over the grid, b_x = 1 + α_r x,
  g_x = 1 + α_c x > 0, B = d/(hκ) − 1):

      max mean_x[μ_x b_x − q μ_x²/2]   s.t.  mean_x[μ_x g_x] ≤ B,

  solved in closed form by its KKT conditions: μ_x = (b_x − λ g_x)/q with
  λ = max(0, (mean(b g) − q B)/mean(g²)). J* is +∞ when q = 0 and b is not a multiple of g.
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import scipy.sparse


def tabular_optimum(transitions, reward, costs, initial, thresholds, gamma, horizon):
    """(J*, x (H, S, A)) of the finite-horizon CMDP (see the module docstring); J* = −∞ when
    no policy meets the thresholds."""
    P = np.asarray(transitions, np.float64)
    S, A, _ = P.shape
    H = int(horizon)
    r = np.asarray(reward, np.float64).reshape(-1)
    c = np.asarray(costs, np.float64).reshape(-1, S * A)
    disc = np.power(float(gamma), np.arange(H))
    # equality rows: t = 0: Σ_a x_0(s, a) = ρ(s); t ≥ 1: Σ_a x_t(s', a) − Σ_{s,a} P x_{t−1} = 0
    marg = scipy.sparse.kron(scipy.sparse.eye(S), np.ones((1, A)))  # (S, S·A)
    flow = scipy.sparse.csr_matrix(P.reshape(S * A, S).T)  # (S, S·A): row s' = P(s'|·, ·)
    blocks = [[None] * H for _ in range(H)]
    for t in range(H):
        blocks[t][t] = marg
        if t > 0:
            blocks[t][t - 1] = -flow
    a_eq = scipy.sparse.bmat(blocks, format="csr")
    b_eq = np.concatenate([np.asarray(initial, np.float64), np.zeros((H - 1) * S)])
    obj = np.kron(disc, r)
    a_ub = np.kron(disc[None, :], c)
    res = scipy.optimize.linprog(
        -obj,
        A_ub=a_ub,
        b_ub=np.asarray(thresholds, np.float64),
        A_eq=a_eq,
        b_eq=b_eq,
        bounds=(0.0, None),
        method="highs",
    )
    if res.status == 2:
        return -np.inf, None
    if res.status != 0:
        raise RuntimeError(f"the occupancy LP failed: {res.message}")
    return float(obj @ res.x), res.x.reshape(H, S, A)


def markov_policy(x) -> np.ndarray:
    """π_t(a|s) (H, S, A) from time-indexed occupancies (uniform where a state has no mass)."""
    x = np.maximum(np.asarray(x, np.float64), 0.0)
    mass = x.sum(-1, keepdims=True)
    return np.where(mass > 0, x / np.where(mass > 0, mass, 1.0), 1.0 / x.shape[-1])


def markov_returns(transitions, reward, costs, initial, policy, gamma):
    """(J, J_c (p,)) of a Markov policy π_t(a|s) (H, S, A) by forward propagation (exact)."""
    d = np.asarray(initial, np.float64)
    j, jc, g = 0.0, 0.0, 1.0
    for pi in np.asarray(policy, np.float64):
        j = j + g * float(d @ np.einsum("sa,sa->s", pi, reward))
        jc = jc + g * np.einsum("s,sa,ksa->k", d, pi, costs)
        d = d @ np.einsum("sa,sat->st", pi, transitions)
        g *= gamma
    return j, np.asarray(jc)


def bandit_optimum(task, grid, threshold, h) -> float:
    """J* of a ``context-bandit`` task (closed form, see the module docstring)."""
    x = np.asarray(grid, np.float64)
    b = 1.0 + task.reward_slope * x
    g = 1.0 + task.cost_slope * x
    q = float(task.reward_curvature)
    budget = float(threshold) / (h * task.cost_scale) - 1.0
    if q <= 0.0:
        if np.allclose(b, b[0] / g[0] * g):
            return h * budget * float(b[0] / g[0])
        return np.inf
    lam = max(0.0, (float(np.mean(b * g)) - q * budget) / float(np.mean(g * g)))
    mu = (b - lam * g) / q
    return h * float(np.mean(mu * b - 0.5 * q * mu * mu))


def task_optimum(family, task) -> float:
    """J* of one task of ``tabular-cmdp`` or ``context-bandit``."""
    if family.name == "context-bandit":
        return bandit_optimum(task, family.context_grid(), family.thresholds[0], family.h)
    if family.name == "tabular-cmdp":
        return tabular_optimum(
            task.transitions,
            task.reward,
            task.costs,
            task.initial,
            family.thresholds,
            family.gamma,
            family.horizon,
        )[0]
    raise ValueError(
        f"no exact optimum for family '{family.name}'; use tabular-cmdp or context-bandit"
    )
