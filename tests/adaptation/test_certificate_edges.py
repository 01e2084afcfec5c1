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
