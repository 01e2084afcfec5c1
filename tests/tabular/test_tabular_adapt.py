"""Problem (1): closed form + dual against a generic solver, the dual's calculus, recovery."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.errors import UserError
from safemeta.tabular import (
    RandomCMDPFamily,
    TabularCMDP,
    adaptation_problem,
    certified_coefs,
    closed_form_logits,
    dual_gradient,
    dual_hessian,
    dual_value,
    evaluate_logits,
    safe_adapt,
    softmax_policy,
    solve_adaptation,
    surrogate_costs,
    surrogate_objective,
    tuned_coefs,
)


def _instances(n, seed, n_costs=1, slack=0.02, n_states=(2, 4), n_actions=(2, 3)):
    family = RandomCMDPFamily(
        n_states=n_states, n_actions=n_actions, n_costs=n_costs, threshold_slack=slack
    )
    return family.sample_instances(n, seed, "test")


def _kkt_certificate(problem, new_logits, v):
    """Optimality of ``new_logits`` for problem (1), checked from the KKT conditions alone.

    Problem (1) over the policy simplex is convex (linear terms plus λ·KL in the objective,
    linear terms plus λ_c·KL in the constraints), so a policy π that satisfies the KKT conditions
    with some multipliers v is a global optimum, however π and v were found. Written here from
    the problem's raw arrays (no closed form, no dual, no solver of the library): with
    L = log(π/π_φ), stationarity in π(·|s) says that A − λL − Σ_i v_i (A_{c_i}/(1−γ) + λ_{c_i} L)
    is constant over the actions of every visited state s. Together with v ≥ 0, primal
    feasibility and complementary slackness this is the certificate. Exact up to rounding:
    nothing depends on the BLAS thread count (the SLSQP reference it replaces stopped with
    "Positive directional derivative for linesearch" under OMP_NUM_THREADS=1).

    Returns (objective, costs (p,), max over visited states of the stationarity spread).
    """
    nu, gamma = problem.visitation, problem.gamma
    logp = new_logits - np.log(np.sum(np.exp(new_logits), axis=1, keepdims=True))
    pi = np.exp(logp)
    ratio_log = logp - problem.log_probs
    kl = float(nu @ np.sum(pi * ratio_log, axis=1))
    objective = float(nu @ np.sum(pi * problem.advantages, axis=1)) - problem.kl_coef * kl
    lin = np.einsum("s,isa,sa->i", nu, problem.cost_advantages, pi) / (1 - gamma)
    costs = problem.cost_returns + lin + problem.cost_kl_coef * kl
    grad = problem.advantages - problem.kl_coef * ratio_log
    for i, vi in enumerate(np.asarray(v, dtype=np.float64)):
        grad = grad - vi * (
            problem.cost_advantages[i] / (1 - gamma) + problem.cost_kl_coef[i] * ratio_log
        )
    spread = np.ptp(grad, axis=1)[nu > 1e-12]
    return objective, costs, float(np.max(spread))


@pytest.mark.parametrize("n_costs", [1, 2])
def test_closed_form_and_dual_equal_a_generic_solver(n_costs):
    active = 0
    for inst in _instances(12, seed=10 + n_costs, n_costs=n_costs):
        problem = adaptation_problem(inst.cmdp, inst.start_logits, 0.3, 0.3)
        new_logits, info = solve_adaptation(problem)
        assert info.status == "ok"
        # the reported multipliers u, in the KKT convention v = (1 − γ) u of the closed form
        # (see test_closed_form_logits_is_proposition_1)
        v = (1 - problem.gamma) * np.asarray(info.multipliers)
        ref_objective, ref_costs, spread = _kkt_certificate(problem, new_logits, v)
        scale = max(1.0, float(np.max(np.abs(problem.advantages))))
        assert spread <= 1e-9 * scale  # stationarity
        assert np.all(v >= 0)  # dual feasibility
        slack = problem.limits - ref_costs
        assert np.all(slack >= -1e-12)  # primal feasibility
        assert np.all(np.abs(v * slack) <= 1e-9)  # complementary slackness
        assert info.objective == pytest.approx(ref_objective, abs=1e-12)
        assert np.allclose(info.predicted_costs, ref_costs, rtol=0, atol=1e-12)
        # the surrogate constraints hold in floating point, and the reported numbers are those
        # of the returned policy
        assert np.all(info.predicted_costs <= problem.limits)
        assert np.allclose(surrogate_costs(problem, new_logits), info.predicted_costs)
        assert surrogate_objective(problem, new_logits) == pytest.approx(info.objective)
        active += int(np.any(info.multipliers > 0))
    assert active >= 4  # the comparison covered active constraints, not only u* = 0


@pytest.mark.parametrize("n_costs", [1, 2])
def test_strong_duality_and_complementary_slackness(n_costs):
    for inst in _instances(10, seed=20 + n_costs, n_costs=n_costs):
        problem = adaptation_problem(inst.cmdp, inst.start_logits, 0.3, 0.3)
        _, info = solve_adaptation(problem)
        assert info.dual_value == pytest.approx(info.objective, abs=1e-8)
        slack = problem.limits - info.predicted_costs
        assert np.all(np.abs(info.multipliers * slack) < 1e-8)


def test_closed_form_logits_is_proposition_1():
    rng = np.random.default_rng(0)
    f, adv, cadv = rng.normal(size=(3, 2)), rng.normal(size=(3, 2)), rng.normal(size=(2, 3, 2))
    u, lam, lam_c, gamma = np.array([0.5, 2.0]), 0.7, np.array([0.2, 0.4]), 0.9
    eta = lam + (1 - gamma) * (u @ lam_c)
    expected = f + (adv - u[0] * cadv[0] - u[1] * cadv[1]) / eta
    assert np.allclose(closed_form_logits(f, adv, cadv, u, lam, lam_c, gamma), expected)
    # p = 1 accepts a (S, A) cost advantage and scalars
    single = closed_form_logits(f, adv, cadv[0], 0.5, lam, 0.2, gamma)
    assert np.allclose(single, f + (adv - 0.5 * cadv[0]) / (lam + (1 - gamma) * 0.1))


@pytest.mark.parametrize("n_costs", [1, 2])
def test_dual_gradient_and_hessian_match_finite_differences(n_costs):
    rng = np.random.default_rng(n_costs)
    for inst in _instances(6, seed=30 + n_costs, n_costs=n_costs):
        problem = adaptation_problem(
            inst.cmdp, inst.start_logits, 0.5, rng.uniform(0.2, 1, n_costs)
        )
        for _ in range(3):
            u = rng.uniform(0.0, 2.0, n_costs)
            h = 1e-6
            fd = np.array(
                [
                    (dual_value(problem, u + h * e) - dual_value(problem, u - h * e)) / (2 * h)
                    for e in np.eye(n_costs)
                ]
            )
            grad = dual_gradient(problem, u)
            assert np.allclose(grad, fd, rtol=1e-6, atol=1e-8)
            fd_hess = np.array(
                [
                    (dual_gradient(problem, u + h * e) - dual_gradient(problem, u - h * e))
                    / (2 * h)
                    for e in np.eye(n_costs)
                ]
            )
            hess = dual_hessian(problem, u)
            assert np.allclose(hess, fd_hess.T, rtol=1e-5, atol=1e-8)
            assert np.all(np.linalg.eigvalsh(hess) >= -1e-12)


def test_dual_is_convex_along_random_lines():
    rng = np.random.default_rng(5)
    for inst in _instances(8, seed=40, n_costs=2):
        problem = adaptation_problem(inst.cmdp, inst.start_logits, 0.2, 0.3)
        for _ in range(5):
            u0, u1 = rng.uniform(0, 3, 2), rng.uniform(0, 3, 2)
            ts = np.linspace(0, 1, 21)
            g = np.array([dual_value(problem, (1 - t) * u0 + t * u1) for t in ts])
            assert np.all(g[1:-1] <= (1 - ts[1:-1]) * g[0] + ts[1:-1] * g[-1] + 1e-12)
            second = g[:-2] - 2 * g[1:-1] + g[2:]
            assert np.all(second >= -1e-10)


def test_dual_rejects_wrong_multiplier_shape():
    inst = _instances(1, seed=0, n_costs=2)[0]
    problem = adaptation_problem(inst.cmdp, inst.start_logits, 1.0, 1.0)
    with pytest.raises(UserError, match=r"multipliers must have shape \(p,\) = \(2,\)"):
        dual_value(problem, [1.0])


def test_unconstrained_tilt_is_used_when_feasible():
    inst = _instances(1, seed=1, slack=10.0)[0]  # very loose threshold
    new_logits, info = safe_adapt(inst.cmdp, inst.start_logits, 0.5, 0.5)
    assert info.method == "unconstrained" and info.multipliers.tolist() == [0.0]
    ev = evaluate_logits(inst.cmdp, inst.start_logits)
    assert np.allclose(new_logits, inst.start_logits + ev.advantages / 0.5)


def test_scalar_and_per_constraint_coefficients_agree():
    inst = _instances(1, seed=2, n_costs=2)[0]
    a = safe_adapt(inst.cmdp, inst.start_logits, 0.3, 0.4, 0.01)
    b = safe_adapt(inst.cmdp, inst.start_logits, 0.3, [0.4, 0.4], [0.01, 0.01])
    assert np.allclose(a[0], b[0]) and np.allclose(a[1].multipliers, b[1].multipliers)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"kl_coef": 0.0}, "kl_coef must be > 0"),
        ({"cost_kl_coef": -1.0}, "cost_kl_coef must be > 0"),
        ({"cost_kl_coef": [1.0, 2.0, 3.0]}, r"cost_kl_coef must be a scalar or have shape \(p,\)"),
        ({"violation_allowance": -0.1}, "violation_allowance must be >= 0"),
        ({"violation_allowance": np.nan}, "violation_allowance must be finite"),
        ({"logits": np.zeros((1, 1))}, r"logits must have shape \(S, A\)"),
    ],
)
def test_safe_adapt_validates_arguments(kwargs, message):
    inst = _instances(1, seed=3, n_costs=2)[0]
    args = {"logits": inst.start_logits, "kl_coef": 1.0, "cost_kl_coef": 1.0}
    args.update(kwargs)
    with pytest.raises(UserError, match=message):
        safe_adapt(inst.cmdp, args.pop("logits"), **args)


def test_safe_adapt_rejects_unknown_recovery():
    inst = _instances(1, seed=3)[0]
    with pytest.raises(UserError, match="recovery must be one of"):
        safe_adapt(inst.cmdp, inst.start_logits, 1.0, 1.0, recovery="panic")


# ------------------------------------------------------------------ unsafe start: recovery


@pytest.mark.parametrize("n_costs", [1, 2])
def test_unsafe_start_reports_recovery_and_lowers_the_cost(n_costs):
    for inst in _instances(10, seed=50 + n_costs, n_costs=n_costs, slack=-0.05):
        cmdp, logits = inst.cmdp, inst.start_logits
        ev = evaluate_logits(cmdp, logits)
        lam, lam_c = certified_coefs(cmdp, logits)
        new_logits, info = safe_adapt(cmdp, logits, lam, lam_c)
        assert info.status == "recovery"
        assert np.all(info.violated)
        assert np.isinf(info.multipliers).all()
        # the recovery step lowers the (summed) surrogate cost of the violated constraints ...
        assert info.predicted_costs.sum() < ev.cost_returns.sum()
        if n_costs == 1:
            assert info.predicted_costs[0] < ev.cost_returns[0]
        # ... and, with certified λ_c, the true cost too
        new_costs = evaluate_logits(cmdp, new_logits).cost_returns
        assert new_costs.sum() <= info.predicted_costs.sum() + 1e-12


def test_recovery_is_the_infinite_multiplier_limit():
    inst = _instances(1, seed=60, slack=-0.05)[0]
    problem = adaptation_problem(inst.cmdp, inst.start_logits, 0.4, 0.6)
    new_logits, _ = solve_adaptation(problem)
    big = closed_form_logits(
        problem.logits, problem.advantages, problem.cost_advantages, 1e9, 0.4, 0.6, problem.gamma
    )
    assert np.allclose(softmax_policy(new_logits), softmax_policy(big), atol=1e-7)


def test_constrained_recovery_meets_the_surrogate_when_possible():
    met = 0
    for inst in _instances(10, seed=61, slack=-0.01):
        problem = adaptation_problem(inst.cmdp, inst.start_logits, 0.3, 0.3)
        _, min_cost_info = solve_adaptation(problem, recovery="min-cost")
        new_logits, info = solve_adaptation(problem, recovery="constrained")
        assert info.status == "recovery"
        if info.method == "constrained":
            met += 1
            assert info.feasible and np.all(info.predicted_costs <= problem.limits)
            # among surrogate-feasible policies it keeps more of the surrogate objective
            assert info.objective >= min_cost_info.objective - 1e-12
    assert met >= 5


# ------------------------------------------------------------------ coefficients


def test_certified_coefs_formula():
    inst = _instances(1, seed=70, n_costs=2)[0]
    cmdp, logits = inst.cmdp, inst.start_logits
    ev = evaluate_logits(cmdp, logits)
    g = cmdp.gamma
    nu_min = (1 - g) * cmdp.initial.min()
    lam, lam_c = certified_coefs(cmdp, logits)
    assert lam == pytest.approx(2 * g * np.abs(ev.advantages).max() / ((1 - g) * nu_min))
    expected_c = 2 * g * np.abs(ev.cost_advantages).max(axis=(1, 2)) / ((1 - g) ** 2 * nu_min)
    assert np.allclose(lam_c, expected_c) and lam_c.shape == (2,)


def test_certified_coefs_need_full_support_initial_distribution():
    inst = _instances(1, seed=71, n_states=3)[0]
    c = inst.cmdp
    cmdp = TabularCMDP(c.transitions, c.reward, c.costs, [0.5, 0.5, 0.0], c.gamma, c.thresholds)
    with pytest.raises(UserError, match=r"full-support initial distribution .* states \[2\]"):
        certified_coefs(cmdp, inst.start_logits)


def test_certified_coefs_floor_when_advantages_vanish():
    # The reward and cost do not depend on the action: A = A_c = 0.
    s, a = 3, 2
    rng = np.random.default_rng(0)
    cmdp = TabularCMDP(
        np.tile(rng.dirichlet(np.ones(s), size=(s, 1)), (1, a, 1)),
        np.tile(rng.random((s, 1)), (1, a)),
        np.tile(rng.random((1, s, 1)), (1, 1, a)),
        np.full(s, 1 / s),
        0.9,
        [100.0],
    )
    lam, lam_c = certified_coefs(cmdp, np.zeros((s, a)))
    assert 0 < lam <= 1e-9 and np.all((lam_c > 0) & (lam_c <= 1e-9))
    new_logits, info = safe_adapt(cmdp, np.zeros((s, a)), lam, lam_c)
    assert info.status == "ok" and np.all(np.isfinite(new_logits))


def test_tuned_coefs_hit_the_kl_target():
    for inst in _instances(10, seed=80):
        lam, lam_c = tuned_coefs(inst.cmdp, inst.start_logits, target_kl=0.03)
        assert np.all(lam_c == lam)
        _, info = safe_adapt(inst.cmdp, inst.start_logits, lam, lam_c)
        assert info.kl == pytest.approx(0.03, rel=0.021)


def test_tuned_coefs_reject_bad_target():
    inst = _instances(1, seed=81)[0]
    with pytest.raises(UserError, match="target_kl must be a positive number"):
        tuned_coefs(inst.cmdp, inst.start_logits, target_kl=0.0)


# ------------------------------------------------------------------ δ > 0


def test_violation_never_exceeds_allowance_and_reward_grows_with_it():
    deltas = (0.0, 0.02, 0.05, 0.1)
    finals = {d: [] for d in deltas}
    for inst in _instances(25, seed=90, slack=0.0, n_states=(2, 5), n_actions=(2, 4)):
        cmdp = inst.cmdp
        for frac in deltas:
            delta = frac * cmdp.thresholds
            logits = inst.start_logits
            for _ in range(5):
                lam, lam_c = certified_coefs(cmdp, logits)
                # λ_c certified (safety), λ smaller (bigger, uncertified reward steps)
                logits, info = safe_adapt(cmdp, logits, 0.01 * lam, lam_c, delta)
                assert info.status == "ok"
                cost = evaluate_logits(cmdp, logits).cost_returns
                assert np.all(cost <= cmdp.thresholds + delta + 1e-9)
            finals[frac].append(evaluate_logits(cmdp, logits).reward_return)
    means = [np.mean(finals[d]) for d in deltas]
    assert all(b >= a - 1e-12 for a, b in zip(means, means[1:]))
    assert means[-1] > means[0]
