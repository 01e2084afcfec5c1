"""The sample dual of problem (1): gradient, convexity, and agreement with a direct solution."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from safemeta.adaptation.dual_math import DualProblem, solve_dual


def random_problem(rng, n=12, p=1, groups=None, tight=True):
    adv = rng.normal(size=n)
    cadv = rng.normal(size=(n, p))
    jc = rng.uniform(0.5, 1.0, size=p)
    h = 10.0
    grp = None if groups is None else rng.integers(0, groups, size=n)
    if grp is not None:
        grp[:groups] = np.arange(groups)  # every group non-empty
    w = rng.uniform(0.2, 1.0, size=n)
    # Limits: between the cost of π_k and that of the unconstrained tilt (active constraint).
    lim = jc + (rng.uniform(0.05, 0.5, size=p) if tight else 10.0)
    return DualProblem.build(adv, cadv, jc, lim, 1.0, rng.uniform(0.5, 2.0, size=p), h, w, grp)


@pytest.mark.parametrize("p,groups", [(1, None), (2, None), (1, 3), (3, 4)])
def test_gradient_matches_finite_differences(p, groups):
    rng = np.random.default_rng(p * 10 + (groups or 0))
    for _ in range(20):
        prob = random_problem(rng, p=p, groups=groups)
        u = rng.uniform(0.0, 2.0, size=p)
        g = prob.gradient(u)
        eps = 1e-6
        fd = np.array(
            [(prob.value(u + eps * e) - prob.value(u - eps * e)) / (2 * eps) for e in np.eye(p)]
        )
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


def test_dual_is_convex_along_random_lines():
    rng = np.random.default_rng(1)
    for _ in range(50):
        p = int(rng.integers(1, 4))
        prob = random_problem(rng, p=p, groups=int(rng.integers(1, 4)))
        a, b = rng.uniform(0, 3, size=p), rng.uniform(0, 3, size=p)
        ts = np.linspace(0, 1, 21)
        vals = np.array([prob.value((1 - t) * a + t * b) for t in ts])
        second = vals[:-2] - 2 * vals[1:-1] + vals[2:]
        assert np.all(second >= -1e-9 * np.maximum(1.0, np.abs(vals[1:-1])))


def _direct_solution(prob: DualProblem):
    """Solve the primal of the sample problem (1) with SLSQP over per-group distributions."""
    n = prob.advantages.shape[0]
    grp = np.zeros(n, dtype=int) if prob.group is None else prob.group
    g_w = prob.group_weights
    base = np.exp(prob.log_base)

    def unpack(x):
        q = np.abs(x) + 1e-300
        sums = np.bincount(grp, weights=q, minlength=g_w.shape[0])
        return q / sums[grp]

    def kl(q):
        return float(np.sum(g_w[grp] * q * (np.log(q) - np.log(base))))

    def obj(x):
        q = unpack(x)
        return -(float(np.sum(g_w[grp] * q * prob.advantages)) - prob.kl_coef * kl(q))

    cons = []
    for i in range(prob.num_constraints):

        def c(x, i=i):
            q = unpack(x)
            u_i = (
                prob.cost_returns[i]
                + prob.horizon_factor * float(np.sum(g_w[grp] * q * prob.cost_advantages[:, i]))
                + prob.cost_kl_coef[i] * kl(q)
            )
            return prob.limits[i] - u_i

        cons.append({"type": "ineq", "fun": c})
    res = minimize(
        obj, base.copy(), method="SLSQP", constraints=cons, options={"ftol": 1e-14, "maxiter": 500}
    )
    return -res.fun, unpack(res.x)


@pytest.mark.parametrize("p", [1, 2])
def test_closed_form_plus_dual_equals_direct_primal_solution(p):
    rng = np.random.default_rng(7 + p)
    checked = 0
    for _ in range(15):
        prob = random_problem(rng, n=8, p=p, groups=2)
        sol = solve_dual(prob)
        if sol.status == "recovery":
            continue
        direct_obj, _ = _direct_solution(prob)
        assert np.all(sol.surrogate_costs <= prob.limits + 1e-9)
        assert sol.objective == pytest.approx(direct_obj, abs=2e-5)
        # strong duality: the primal optimum equals the dual minimum
        assert sol.dual_value == pytest.approx(sol.objective, abs=1e-6)
        checked += 1
    assert checked >= 10


def test_p1_root_is_on_feasible_side_and_active():
    rng = np.random.default_rng(3)
    for _ in range(100):
        prob = random_problem(rng, p=1)
        sol = solve_dual(prob)
        if sol.status == "ok":
            assert sol.surrogate_costs[0] <= prob.limits[0]
            assert sol.surrogate_costs[0] == pytest.approx(prob.limits[0], abs=1e-6)
        elif sol.status == "unconstrained":
            assert sol.multipliers[0] == 0.0


def test_loose_constraint_gives_unconstrained_tilt():
    rng = np.random.default_rng(4)
    prob = random_problem(rng, p=2, tight=False)
    sol = solve_dual(prob)
    assert sol.status == "unconstrained"
    np.testing.assert_array_equal(sol.multipliers, 0.0)


def test_violating_start_takes_recovery_step_that_lowers_surrogate_cost():
    rng = np.random.default_rng(5)
    base = random_problem(rng, p=1)
    prob = DualProblem.build(
        base.advantages,
        base.cost_advantages - base.cost_advantages.mean(),
        base.limits + 0.3,  # Ĵ_c above the limit
        base.limits,
        1.0,
        1.0,
        base.horizon_factor,
    )
    sol = solve_dual(prob)
    assert sol.status == "recovery"
    assert sol.violated == (0,)
    assert sol.surrogate_costs[0] < prob.cost_returns[0]


def test_shape_errors_name_the_field():
    with pytest.raises(ValueError, match="cost_advantages"):
        DualProblem.build(np.zeros(3), np.zeros((4, 1)), [0.0], [1.0], 1.0, 1.0, 10.0)
    with pytest.raises(ValueError, match="NaN"):
        DualProblem.build(np.array([0.0, np.nan]), np.zeros((2, 1)), [0.0], [1.0], 1.0, 1.0, 10.0)


def test_p1_active_root_reports_status_ok():
    """A binding p = 1 constraint: status ``ok``, u* > 0, the tilt on the constraint."""
    rng = np.random.default_rng(8)
    seen = 0
    for _ in range(50):
        prob = random_problem(rng, p=1)
        sol = solve_dual(prob)
        assert sol.status in ("ok", "unconstrained")
        if sol.status == "ok":
            seen += 1
            assert sol.multipliers[0] > 0
    assert seen >= 10


def test_recovery_with_p2_keeps_the_other_constraint_and_names_the_violated_one():
    """p = 2, π_k violates constraint 0 only: the recovery tilt minimises c_0's surrogate subject
    to c_1's limit (u_0 = ∞, u_1 the sub-problem's finite multiplier), reports V = (0,), and its
    c_1 surrogate stays within c_1's limit."""
    from safemeta.adaptation.dual_math import recovery_tilt

    rng = np.random.default_rng(12)
    checked = 0
    for _ in range(40):
        n = 30
        adv = rng.normal(size=n)
        cadv = rng.normal(size=(n, 2))
        cadv[:, 1] -= 0.8 * cadv[:, 0]  # lowering c_0 raises c_1: the limit of c_1 binds
        jc = np.array([1.3, 0.9])
        lim = np.array([1.0, 1.0])
        prob = DualProblem.build(adv, cadv, jc, lim, 1.0, [1.0, 1.0], 10.0)
        sol = recovery_tilt(prob, (0,))
        assert sol.status == "recovery" and sol.violated == (0,)
        assert np.isinf(sol.multipliers[0])
        assert np.isfinite(sol.multipliers[1]) and sol.multipliers[1] >= 0
        assert sol.surrogate_costs[1] <= lim[1] + 1e-6
        plain = recovery_tilt(prob, (0,), keep_others=False)
        if sol.multipliers[1] > 0:  # the other constraint was active: a different tilt
            checked += 1
            assert plain.surrogate_costs[1] > lim[1] - 1e-9 or not np.allclose(
                plain.scores, sol.scores
            )
            assert sol.surrogate_costs[0] < prob.cost_returns[0]
    assert checked >= 5


def test_groups_without_weight_are_refused():
    with pytest.raises(ValueError, match="positive total weight"):
        DualProblem.build(
            np.zeros(3),
            np.zeros((3, 1)),
            [0.0],
            [1.0],
            1.0,
            1.0,
            10.0,
            np.array([1.0, 1.0, 0.0]),
            np.array([0, 0, 1]),
        )


def test_p2_binding_solution_reports_status_ok():
    """p > 1 (L-BFGS-B path): a binding solution says ``ok`` and is feasible."""
    rng = np.random.default_rng(9)
    seen = 0
    for _ in range(40):
        prob = random_problem(rng, p=2)
        sol = solve_dual(prob)
        assert sol.status in ("ok", "unconstrained", "recovery")
        if sol.status == "ok":
            seen += 1
            assert np.any(sol.multipliers > 0)
            assert np.all(sol.surrogate_costs <= prob.limits + 1e-6)
    assert seen >= 10
