"""Exact values and edge cases of the certificate's small functions (``certificate.py``): the α
spending, the Student-t and empirical-Bernstein bounds, the episode cost range and the clipping.
Written against the surviving mutants of ``make mutation FILES=src/safemeta/adaptation/
certificate.py``: each assertion pins a value a mutant changed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from safemeta.adaptation import certificate as cert


# --- spent_alpha ---------------------------------------------------------------------------
def test_basel_spending_is_exact_and_sums_to_alpha():
    a = 0.05
    for k in (1, 2, 7):
        assert cert.spent_alpha(a, k) == pytest.approx(a * 6 / (math.pi**2 * k * k), rel=1e-15)
    total = sum(cert.spent_alpha(a, k) for k in range(1, 200001))
    assert total == pytest.approx(a, rel=1e-4) and total < a


def test_uniform_spending_splits_alpha_over_the_planned_steps_only():
    assert cert.spent_alpha(0.1, 1, "uniform", planned_steps=1) == pytest.approx(0.1)
    assert cert.spent_alpha(0.1, 2, "uniform", planned_steps=1) == 0.0
    assert cert.spent_alpha(0.1, 3, "uniform", planned_steps=4) == pytest.approx(0.025)
    assert cert.spent_alpha(0.1, 4, "uniform", planned_steps=4) == pytest.approx(0.025)
    assert cert.spent_alpha(0.1, 5, "uniform", planned_steps=4) == 0.0
    with pytest.raises(ValueError, match="planned_steps >= 1"):
        cert.spent_alpha(0.1, 1, "uniform")  # the default plan (0) is not a plan
    with pytest.raises(ValueError, match="planned_steps >= 1"):
        cert.spent_alpha(0.1, 1, "uniform", planned_steps=0)


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5])
def test_spent_alpha_refuses_alpha_outside_the_open_unit_interval(alpha):
    with pytest.raises(ValueError, match="alpha must be in"):
        cert.spent_alpha(alpha, 1)


def test_spent_alpha_counts_steps_from_one_and_names_unknown_spending():
    with pytest.raises(ValueError, match="counted from 1"):
        cert.spent_alpha(0.05, 0)
    assert cert.spent_alpha(0.05, 1) > 0
    with pytest.raises(ValueError, match="spending must be one of"):
        cert.spent_alpha(0.05, 1, "linear")


# --- the Student-t and Bernstein bounds ------------------------------------------------------
def test_student_t_upper_is_mean_plus_t_quantile_times_standard_error_from_two_values():
    x = np.array([1, 4])  # integers on purpose: the bound is computed in float64
    q = stats.t.ppf(0.9, 1)
    expected = 2.5 + q * np.std([1.0, 4.0], ddof=1) / math.sqrt(2)
    assert cert.student_t_upper(x, 0.1) == pytest.approx(expected, rel=1e-12)
    cols = np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 4.0]])
    up = cert.student_t_upper(cols, 0.05)
    q3 = stats.t.ppf(0.95, 2)
    np.testing.assert_allclose(
        up, cols.mean(0) + q3 * cols.std(0, ddof=1) / math.sqrt(3), rtol=1e-12
    )
    with pytest.raises(ValueError, match="Student-t bound needs at least 2 values"):
        cert.student_t_upper(np.array([1.0]), 0.05)
    inf = cert.student_t_upper(cols, 0.0)
    assert inf.shape == (2,) and np.all(np.isinf(inf))


def test_bernstein_upper_is_maurer_pontil_with_a_range_per_column():
    x = np.array([[0.0, 0.0], [1.0, 2.0], [0.5, 4.0]])
    a, R = 0.1, np.array([1.0, 10.0])
    L = math.log(2 / a)
    expected = x.mean(0) + np.sqrt(2 * x.var(0, ddof=1) * L / 3) + 7 * R * L / (3 * 2)
    np.testing.assert_allclose(cert.bernstein_upper(x, a, R), expected, rtol=1e-12)
    two = np.array([1, 3])
    e2 = 2.0 + math.sqrt(2 * 2.0 * L / 2) + 7 * 2.0 * L / 3
    assert cert.bernstein_upper(two, a, 2.0) == pytest.approx(e2, rel=1e-12)
    with pytest.raises(ValueError, match="empirical Bernstein bound needs at least 2 values"):
        cert.bernstein_upper(np.array([[1.0, 2.0]]), a, R)
    inf = cert.bernstein_upper(x, 0.0, R)
    assert inf.shape == (2,) and np.all(np.isinf(inf))


# --- the episode cost range ------------------------------------------------------------------
def test_episode_cost_range_without_early_stops_is_the_bounds_times_the_discount_sum():
    g, H = 0.9, 4
    h = 1 + 0.9 + 0.81 + 0.729
    r = cert.episode_cost_range([[0.0, 1.0], [0.5, 2.0], [-1.0, -0.25]], g, H, early_stop=False)
    np.testing.assert_allclose(r, [[0, h], [0.5 * h, 2 * h], [-h, -0.25 * h]], rtol=1e-12)


def test_episode_cost_range_with_early_stops_takes_the_shortest_episode_where_it_binds():
    g, H = 0.9, 4
    h = 1 + 0.9 + 0.81 + 0.729
    r = cert.episode_cost_range([[0.0, 1.0], [0.5, 2.0], [-1.0, -0.25]], g, H)
    # a positive lower bound is reached by a one-step episode; a negative upper bound likewise
    np.testing.assert_allclose(r, [[0, h], [0.5, 2 * h], [-h, -0.25]], rtol=1e-12)
    flat = cert.episode_cost_range([0.0, 1.0], 1.0, 3)  # a flat pair, gamma = 1 allowed
    np.testing.assert_allclose(flat, [[0.0, 3.0]])


@pytest.mark.parametrize(
    "bounds, gamma, horizon",
    [
        ([[1.0, 0.0]], 0.9, 4),
        ([[0.0, np.inf]], 0.9, 4),
        ([[np.nan, 1.0]], 0.9, 4),
        ([[0.0, 1.0]], 0.9, 0),
        ([[0.0, 1.0]], 0.0, 4),
        ([[0.0, 1.0]], 1.01, 4),
    ],
)
def test_episode_cost_range_refuses_bad_bounds_horizons_and_discounts(bounds, gamma, horizon):
    with pytest.raises(ValueError, match="step bounds must be|need horizon"):
        cert.episode_cost_range(bounds, gamma, horizon)


def test_clip_to_range_clips_each_constraint_to_its_own_interval():
    v = np.array([[-1.0, 5.0], [0.5, -3.0], [2.0, 1.0]])
    out = cert.clip_to_range(v, [0.0, 1.0, -2.0, 2.0])  # flat (low, high) pairs
    np.testing.assert_array_equal(out, [[0.0, 2.0], [0.5, -2.0], [1.0, 1.0]])
    assert out.dtype == np.float64
    np.testing.assert_array_equal(cert.clip_to_range([3, -3], [[0, 1], [0, 1]]), [1.0, 0.0])


# --- the betting bound: shapes, validation, affine equivariance -------------------------------
def _draws(n=40, p=2, seed=0):
    return np.random.default_rng(seed).beta(2.0, 5.0, size=(n, p))


def test_betting_upper_is_affine_equivariant_in_its_range():
    z = _draws()
    base = cert.betting_upper(z, 0.05, (0.0, 1.0))
    for lo, s in ((0.0, 0.5), (-2.0, 0.25), (3.0, 7.0)):  # widths below and above 1
        out = cert.betting_upper(lo + s * z, 0.05, (lo, lo + s))
        np.testing.assert_allclose(out, lo + s * base, rtol=1e-9, atol=1e-9)
    assert np.all(base >= z.mean(0))


def test_betting_upper_shapes_one_pair_for_all_columns_and_one_dimensional_input():
    z = _draws()
    both = cert.betting_upper(z, 0.05, [[0.0, 1.0], [0.0, 1.0]])
    np.testing.assert_array_equal(cert.betting_upper(z, 0.05, (0.0, 1.0)), both)
    one = cert.betting_upper(z[:, 1], 0.05, (0.0, 1.0))
    assert np.ndim(one) == 0 and float(one) == pytest.approx(float(both[1]), rel=1e-12)
    inf1 = cert.betting_upper(z[:, 0], 0.0, (0.0, 1.0))
    assert np.ndim(inf1) == 0 and np.isinf(inf1)
    inf2 = cert.betting_upper(z, 0.0, (0.0, 1.0))
    assert inf2.shape == (2,) and np.all(np.isinf(inf2))
    flat = cert.betting_upper(np.full((5, 1), 2.0), 0.05, (2.0, 2.0))  # a degenerate range
    np.testing.assert_array_equal(flat, [2.0])


def test_betting_upper_refuses_bad_ranges_empty_samples_and_bets_outside_zero_one():
    z = _draws()
    with pytest.raises(ValueError, match="value_range must be"):
        cert.betting_upper(z, 0.05, [[0.0, 1.0]] * 3)
    with pytest.raises(ValueError, match="at least 1 value"):
        cert.betting_upper(np.zeros((0, 2)), 0.05, (0.0, 1.0))
    for bet in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match=r"max_bet must be in \(0, 1\)"):
            cert.betting_upper(z, 0.05, (0.0, 1.0), max_bet=bet)


# --- mean_upper / mean_lower --------------------------------------------------------------
@pytest.mark.parametrize("bound", ["bernstein", "betting"])
def test_mean_upper_repeats_one_pair_and_handles_one_dimensional_values(bound):
    x = 4.0 * _draws(seed=1)
    both = cert.mean_upper(x, 0.05, bound, [[0.0, 4.0], [0.0, 4.0]])
    np.testing.assert_array_equal(cert.mean_upper(x, 0.05, bound, (0.0, 4.0)), both)
    one = cert.mean_upper(x[:, 0], 0.05, bound, (0.0, 4.0))
    assert np.ndim(one) == 0 and float(one) == pytest.approx(float(both[0]), rel=1e-12)
    assert np.all(both <= 4.0) and np.all(both >= x.mean(0))


@pytest.mark.parametrize("bound", ["bernstein", "betting"])
def test_mean_lower_is_the_upper_bound_of_the_negated_values_and_range(bound):
    x = 4.0 * _draws(seed=2)  # in [0, 4]; an asymmetric range on purpose
    low = cert.mean_lower(x, 0.05, bound, [[0.0, 4.0], [0.0, 4.0]])
    up_neg = cert.mean_upper(-x, 0.05, bound, [[-4.0, 0.0], [-4.0, 0.0]])
    np.testing.assert_allclose(low, -up_neg, rtol=1e-12)
    assert np.all(low <= x.mean(0)) and np.all(low >= 0.0)


# --- flat option pairs ------------------------------------------------------------------------
def test_flat_pairs_accepts_equal_ends_and_checks_every_pair():
    from safemeta.errors import UserError

    np.testing.assert_array_equal(cert.flat_pairs([1.0, 1.0], 1, "k"), [[1.0, 1.0]])
    np.testing.assert_array_equal(cert.flat_pairs([0, 1, 2, 3], 2, "k"), [[0, 1], [2, 3]])
    for bad in ([0.0, 1.0, 2.0, 1.0], [2.0, 1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, np.inf, 0, 1]):
        with pytest.raises(UserError, match="k must be 4 finite numbers"):
            cert.flat_pairs(bad, 2, "k")


# --- the safety test at its boundaries --------------------------------------------------------
def test_safety_test_passes_a_change_exactly_equal_to_the_allowance():
    terms = np.full((6, 1), 0.5)  # zero spread: the t bound is the mean itself
    out = cert.safety_test(terms, np.array([0.5]), np.array([1.0]), 0.05)
    assert out.passed and out.change_bound[0] == 0.5 and out.allowed[0] == 0.5
    assert not cert.safety_test(terms + 1e-9, np.array([0.5]), np.array([1.0]), 0.05).passed


def test_safety_test_with_a_range_passes_constraints_that_no_policy_can_violate_and_clips():
    terms = np.array([[5.0, 0.0], [6.0, 0.0], [7.0, 0.0]])
    # constraint 0: its episode cost can never exceed 1.0 = ℓ_0, so any change passes
    out = cert.safety_test(
        terms, np.array([0.2, 0.1]), np.array([1.0, 1.0]), 0.05, value_range=[[0, 1], [0, 3]]
    )
    assert out.passed
    np.testing.assert_allclose(out.cost_bound, [1.0, 0.1])  # 0.2 + ~7.x clipped to 1.0
    tight = cert.safety_test(
        terms, np.array([0.2, 0.1]), np.array([0.999, 1.0]), 0.05, value_range=[[0, 1], [0, 3]]
    )
    assert not tight.passed
    neg = cert.safety_test(
        np.full((4, 1), -2.0), np.array([0.5]), np.array([1.0]), 0.05, value_range=[0.0, 3.0]
    )
    np.testing.assert_allclose(neg.cost_bound, [0.0])  # a negative cost bound moved up to 0


# --- the importance variables' ranges ---------------------------------------------------------
def _episodes(T=5, n=30, p=2, seed=3, lo=-1.0, hi=3.0):
    rng = np.random.default_rng(seed)
    lr = rng.normal(0.0, 0.4, size=(T, n))
    costs = rng.uniform(lo, hi, size=(T, n, p))
    mask = np.ones((T, n))
    mask[3:, :10] = 0.0  # some episodes end early
    return lr, costs, mask


@pytest.mark.parametrize("rho_max", [2.0, 3.0])
@pytest.mark.parametrize("bounds", [(-1.0, 3.0), (0.5, 3.0), (-2.0, -0.5)])
def test_importance_ranges_are_the_documented_ones_and_hold_every_value(rho_max, bounds):
    lo_b, hi_b = bounds
    lr, costs, mask = _episodes(lo=lo_b, hi=hi_b)
    g = 0.9
    h = sum(g**t for t in range(5))
    cbar, cmin = max(hi_b, 0.0), min(lo_b, 0.0)
    x, rx = cert.importance_cost_terms(lr, costs, mask, g, bounds, rho_max)
    np.testing.assert_allclose(rx, [[h * (cbar - rho_max * (cbar - cmin)), h * cbar]] * 2)
    assert np.all(x >= rx[:, 0] - 1e-9) and np.all(x <= rx[:, 1] + 1e-9)
    dterms, rd = cert.importance_change_terms(lr, costs, mask, g, bounds, rho_max)
    span = cbar - cmin
    np.testing.assert_allclose(rd, [[-h * (rho_max - 1.0) * span, h * span]] * 2)
    assert np.all(dterms >= rd[:, 0] - 1e-9) and np.all(dterms <= rd[:, 1] + 1e-9)
    # one pair for both costs is the same as a pair per cost
    d2, _ = cert.importance_change_terms(lr, costs, mask, g, [bounds, bounds], rho_max)
    np.testing.assert_array_equal(dterms, d2)


def test_importance_step_bounds_are_checked_and_may_be_degenerate():
    lr, costs, mask = _episodes()
    with pytest.raises(ValueError, match="step_bounds must be 2 finite pairs"):
        cert.importance_change_terms(lr, costs, mask, 0.9, [[0, 1], [0, 1], [0, 1]], 2.0)
    with pytest.raises(ValueError, match="step_bounds must be 2 finite pairs"):
        cert.importance_change_terms(lr, costs, mask, 0.9, [[0, 1], [2, 1]], 2.0)
    const = np.full_like(costs, 1.0)
    full = np.ones_like(mask)
    d, r = cert.importance_change_terms(lr, const, full, 0.9, [[1.0, 1.0], [1.0, 1.0]], 2.0)
    # a constant cost at its upper bound over the whole horizon: no change whatever the ratios
    np.testing.assert_allclose(d, 0.0, atol=1e-12)
    # an early end is charged at the upper bound for the π_θ-trajectories that live longer
    d_end, _ = cert.importance_change_terms(lr, const, mask, 0.9, [[1.0, 1.0], [1.0, 1.0]], 2.0)
    assert np.any(np.abs(d_end[:10]) > 1e-3) and np.allclose(d_end[10:], 0.0, atol=1e-12)


def _betting_reference(x, alpha, low, high, hedge=0.75, max_bet=0.5):
    """An independent scalar implementation of the documented hedged betting bound."""
    z = [(v - low) / (high - low) for v in x]
    lam, s, ss, var = [], 0.0, 0.0, 0.25  # var: the running variance after j - 1 values
    for j, zj in enumerate(z, start=1):
        prev_var = var
        lam.append(math.sqrt(2 * math.log(1 / alpha) / (prev_var * j * math.log(1 + j))))
        s += zj
        mu = (0.5 + s) / (j + 1)
        ss += (zj - mu) ** 2
        var = (0.25 + ss) / (j + 1)

    def log_capital(m):
        total = 0.0
        for lj, zj in zip(lam, z):
            b = min(lj, max_bet) if hedge is None else min(lj, hedge / max(1 - m, 1e-12))
            total += math.log1p(b * (m - zj))
        return total

    target = math.log(1 / alpha)
    if log_capital(1.0) < target:
        return high
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if log_capital(mid) >= target:
            hi = mid
        else:
            lo = mid
    return low + hi * (high - low)


@pytest.mark.parametrize("hedge", [0.75, None])
@pytest.mark.parametrize("seed, n, alpha", [(0, 5, 0.05), (1, 30, 0.1), (2, 80, 0.01)])
def test_betting_upper_matches_an_independent_implementation(hedge, seed, n, alpha):
    x = -1.0 + 3.0 * np.random.default_rng(seed).beta(1.5, 4.0, size=n)
    ours = cert.betting_upper(x, alpha, (-1.0, 2.0), hedge=hedge)
    assert float(ours) == pytest.approx(_betting_reference(x, alpha, -1.0, 2.0, hedge), abs=1e-9)


def test_edge_values_of_the_small_functions():
    # a zero-spread sample at alpha = 0 certifies nothing (+inf, not nan)
    assert np.isinf(cert.student_t_upper(np.ones((4, 1)), 0.0)).all()
    assert np.isinf(cert.bernstein_upper(np.ones((4, 1)), 0.0, 1.0)).all()
    # a degenerate per-step bound and a one-step horizon are valid
    np.testing.assert_allclose(cert.episode_cost_range([[1.0, 1.0]], 0.9, 1), [[1.0, 1.0]])
    # a bound straddling 0: the low end needs the longest episode, the high end too
    h = 1 + 0.5 + 0.25
    np.testing.assert_allclose(cert.episode_cost_range([[-1.0, 3.0]], 0.5, 3), [[-h, 3 * h]])


@pytest.mark.parametrize("bound", ["bernstein", "betting"])
def test_values_outside_the_declared_range_are_refused_rounding_is_not(bound):
    r = [[0.0, 1.0], [-2.0, 10.0]]
    ok = np.array([[0.0, -2.0], [1.0, 10.0], [0.5, 3.0]])
    edge = ok + np.array([[-1e-10, -1e-9], [1e-10, 9e-9], [0.0, 0.0]])  # within the tolerance
    cert.mean_upper(edge, 0.05, bound, r)
    for row, col, v in ((0, 0, -1e-6), (1, 0, 1.0 + 1e-6), (0, 1, -2.0 - 1e-6), (1, 1, 10.1)):
        bad = ok.copy()
        bad[row, col] = v
        with pytest.raises(ValueError, match="declared cost bounds are wrong"):
            cert.mean_upper(bad, 0.05, bound, r)


def test_one_constraint_may_come_without_its_axis():
    terms = np.array([0.1, 0.3, 0.2, 0.4])
    flat = cert.safety_test(terms, np.array([0.2]), np.array([1.0]), 0.05)
    col = cert.safety_test(terms[:, None], np.array([0.2]), np.array([1.0]), 0.05)
    assert flat.passed == col.passed
    np.testing.assert_array_equal(flat.change_bound, col.change_bound)
    lr, costs, mask = _episodes(p=1)
    x2, r2 = cert.importance_change_terms(lr, costs[:, :, 0], mask, 0.9, (-1.0, 3.0), 2.0)
    x3, r3 = cert.importance_change_terms(lr, costs, mask, 0.9, (-1.0, 3.0), 2.0)
    np.testing.assert_array_equal(x2, x3)
    np.testing.assert_array_equal(r2, r3)
