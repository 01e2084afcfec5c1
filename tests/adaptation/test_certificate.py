"""The maths of the high-confidence safety test (``safemeta.adaptation.certificate``): bound
coverage on known distributions, the spending sequence, fixed-sequence testing, the test's
decision rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import t as student_t

from safemeta.adaptation.certificate import (
    allowed_change,
    bernstein_upper,
    fixed_sequence,
    safety_test,
    spent_alpha,
    student_t_upper,
)


@pytest.mark.parametrize("n", [3, 5, 20])
@pytest.mark.parametrize("alpha", [0.05, 0.01])
def test_student_t_bound_has_exact_coverage_on_normal_data(n, alpha):
    rng = np.random.default_rng(1000 * n + int(1000 * alpha))
    reps = 40_000
    x = rng.normal(2.0, 3.0, size=(n, reps))
    miss = np.mean(student_t_upper(x, alpha) < 2.0)
    se = math.sqrt(alpha * (1 - alpha) / reps)
    # exact for normal data: the miss rate is α (a z-quantile, a two-sided t or a wrong ddof fail)
    assert abs(miss - alpha) < 4.5 * se, (miss, alpha)


def test_student_t_bound_formula():
    x = np.array([[1.0, 0.0], [2.0, 0.0], [4.0, 3.0]])
    q = student_t.ppf(0.9, 2)
    expect = x.mean(0) + q * x.std(0, ddof=1) / math.sqrt(3)
    np.testing.assert_allclose(student_t_upper(x, 0.1), expect)
    assert np.all(np.isinf(student_t_upper(x, 0.0)))
    with pytest.raises(ValueError):
        student_t_upper(x[:1], 0.1)


@pytest.mark.parametrize("p", [0.05, 0.5])
def test_bernstein_bound_covers_bounded_data(p):
    rng = np.random.default_rng(7)
    reps, n, alpha = 20_000, 40, 0.05
    x = (rng.random((n, reps)) < p).astype(float)
    miss = np.mean(bernstein_upper(x, alpha, 1.0) < p)
    assert miss <= alpha  # valid for any distribution on [0, 1] (conservative)
    one = x[:, 0]
    lt = math.log(2 / alpha)
    expect = one.mean() + math.sqrt(2 * one.var(ddof=1) * lt / n) + 7 * lt / (3 * (n - 1))
    assert bernstein_upper(one[:, None], alpha, 1.0)[0] == pytest.approx(expect)


def test_basel_spending_sums_to_at_most_alpha_over_any_number_of_steps():
    a = [spent_alpha(0.05, k) for k in range(1, 100_001)]
    assert sum(a) <= 0.05 and sum(a) > 0.05 * 0.9999
    assert a[0] == pytest.approx(0.05 * 6 / math.pi**2)
    assert all(x > y for x, y in zip(a, a[1:]))


def test_uniform_spending_and_errors():
    assert [spent_alpha(0.06, k, "uniform", 3) for k in (1, 2, 3, 4)] == [0.02, 0.02, 0.02, 0.0]
    for bad in (
        lambda: spent_alpha(0.05, 0),
        lambda: spent_alpha(1.5, 1),
        lambda: spent_alpha(0.05, 1, "uniform", 0),
        lambda: spent_alpha(0.05, 1, "other"),
    ):
        with pytest.raises(ValueError):
            bad()


def test_allowed_change_and_the_decision_rule():
    np.testing.assert_allclose(allowed_change([0.8, 1.2], [1.0, 1.0]), [0.2, 0.0])
    rng = np.random.default_rng(0)
    terms = np.column_stack([rng.normal(-1.0, 0.01, 10), rng.normal(0.05, 0.01, 10)])
    r = safety_test(terms, np.array([1.5, 0.5]), np.array([1.0, 1.0]), 0.05)
    # constraint 0: UCB_J above ℓ, so only a decrease passes (Δ ≈ −1 does); constraint 1 may
    # rise by 0.5 (Δ ≈ 0.05 does)
    assert r.passed
    np.testing.assert_allclose(r.allowed, [0.0, 0.5])
    np.testing.assert_allclose(r.cost_bound, [1.5, 0.5] + r.change_bound)
    r2 = safety_test(terms, np.array([1.5, 0.97]), np.array([1.0, 1.0]), 0.05)
    assert not r2.passed  # constraint 1 may now rise by 0.03 only
    # one passing constraint does not make the test pass
    assert not safety_test(terms[:, ::-1], np.array([1.5, 0.5]), np.ones(2), 0.05).passed
    assert not safety_test(terms, np.array([1.5, np.inf]), np.ones(2), 0.05).passed


def test_fixed_sequence_stops_at_the_first_failure():
    calls = []

    def test(c):
        calls.append(c)
        return safety_test(np.array([[c - 2.0], [c - 2.1], [c - 1.9]]), [0.0], [1.0], 0.05)

    passed, failed = fixed_sequence([0.5, 1.0, 4.0, 1.5], test)
    assert [c for c, _ in passed] == [0.5, 1.0] and failed is not None
    assert calls == [0.5, 1.0, 4.0]  # 1.5 would pass but comes after a failure


@settings(derandomize=True, max_examples=25, deadline=None)
@given(
    st.floats(-0.5, 0.5),  # first-order change per unit step
    st.floats(0.0, 0.5),  # second-order term
    st.floats(0.2, 2.0),  # per-episode noise per unit step
    st.integers(3, 30),  # held-out episodes
)
def test_fixed_sequence_over_step_sizes_controls_the_error_at_the_full_level(m, k, s, n):
    """Candidates β ∈ {1/8, …, 4} along one direction with true change β m + β² k and
    per-episode noise β s Z (the same Z for all β, as for one batch): the probability that the
    passing prefix holds a truly bad candidate (true change > 0, allowed = 0) is ≤ α."""
    alpha, reps = 0.05, 4000
    betas = np.array([0.125, 0.25, 0.5, 1.0, 2.0, 4.0])
    rng = np.random.default_rng(abs(hash((round(m, 6), round(k, 6), round(s, 6), n))) % 2**32)
    z = rng.normal(size=(reps, n))
    q = student_t.ppf(1 - alpha, n - 1)
    mean_z, sd_z = z.mean(1), z.std(1, ddof=1)
    true = betas * m + betas**2 * k
    # UCB of the terms β(m + s Z) + β² k for every β at once (the prefix logic of fixed_sequence)
    ucb = (betas[None] * (m + s * (mean_z[:, None] + q * sd_z[:, None] / math.sqrt(n)))) + (
        betas**2 * k
    )[None]
    passes = ucb <= 0.0
    prefix = np.cumprod(passes, axis=1).astype(bool)
    error = np.any(prefix & (true > 0)[None], axis=1).mean()
    assert error <= alpha + 4 * math.sqrt(alpha * (1 - alpha) / reps)
