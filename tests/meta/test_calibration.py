"""The calibrated margin: the exact split-conformal quantile, its coverage, the window, p > 1;
the task-level statement: per-task upper bounds and its coverage over tasks (issue 20)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safemeta.meta.calibration import (
    MarginCalibrator,
    conformal_quantile,
    conformal_rank,
    min_scores,
    task_levels,
    task_statement,
    task_upper_bounds,
)
from safemeta.tabular.verify import conformal_quantile as tabular_conformal_quantile


def _by_hand(scores, alpha):
    s = sorted(float(x) for x in scores)
    rank = math.ceil((len(s) + 1) * (1 - alpha))
    return math.inf if rank > len(s) else s[rank - 1]


@pytest.mark.parametrize("alpha", [0.01, 0.05, 0.1, 0.2, 0.5, 0.9])
def test_conformal_quantile_is_the_exact_rank(alpha):
    rng = np.random.default_rng(int(alpha * 1000))
    for n in [0, 1, 2, 3, 4, 5, 9, 10, 18, 19, 20, 50, 99, 100, 101]:
        scores = rng.normal(size=n)
        q = conformal_quantile(scores, alpha)
        assert q == _by_hand(scores, alpha), (alpha, n)
        assert q == tabular_conformal_quantile(scores, alpha)  # the tabular verifier agrees
        # +∞ exactly when the rank exceeds n, and the rank is ⌈(n + 1)(1 − α)⌉
        assert conformal_rank(n, alpha) == math.ceil((n + 1) * (1 - alpha))
        assert math.isinf(q) == (conformal_rank(n, alpha) > n)


def test_min_scores_is_the_first_n_with_a_finite_quantile():
    for alpha in [0.5, 0.3, 0.2, 0.1, 0.05, 0.05 / 3, 0.025, 0.01, 0.9, 1 / 3]:
        n = min_scores(alpha)
        assert math.isfinite(conformal_quantile(np.zeros(n), alpha))
        assert n == 0 or math.isinf(conformal_quantile(np.zeros(n - 1), alpha))
    assert min_scores(0.05) == 19 and min_scores(0.1) == 9 and min_scores(0.2) == 4


def test_rank_rejects_alpha_outside_the_open_interval():
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="alpha"):
            conformal_rank(10, bad)


def test_margin_is_infinite_until_enough_gaps_then_the_quantile_clipped_at_zero():
    cal = MarginCalibrator(1, miss_rate=0.1, window=100)
    assert cal.min_gaps == 9 and not cal.ready
    assert np.isinf(cal.margin()).all()
    gaps = np.linspace(-1.0, 0.5, 9)
    cal.update(np.zeros((8, 1)), gaps[:8, None])
    assert np.isinf(cal.margin()).all() and not cal.ready
    cal.update(np.zeros(1), gaps[8:])
    assert cal.ready
    assert cal.margin() == pytest.approx([0.5])  # rank ⌈10·0.9⌉ = 9: the largest of 9
    # a negative quantile is clipped: the margin never loosens the constraint
    neg = MarginCalibrator(1, miss_rate=0.5)
    neg.update(np.zeros((5, 1)), -np.arange(1.0, 6.0)[:, None])
    assert neg.margin() == pytest.approx([0.0])
    assert _by_hand(-np.arange(1.0, 6.0), 0.5) < 0


def test_gaps_are_realised_minus_predicted_and_non_finite_rows_are_dropped():
    cal = MarginCalibrator(2, miss_rate=0.5)
    cal.update(
        np.array([[1.0, 2.0], [0.0, 0.0], [1.0, np.nan]]), np.array([[1.5, 1.0], [3, 4], [0, 0]])
    )
    assert cal.gaps.tolist() == [[0.5, -1.0], [3.0, 4.0]]
    cal.update(np.array([1.0, 1.0]), np.array([np.inf, 2.0]))
    assert cal.gaps.shape == (2, 2)


def test_window_keeps_the_most_recent_gaps():
    cal = MarginCalibrator(1, miss_rate=0.2, window=5)
    cal.update(np.zeros((3, 1)), np.array([[10.0], [11.0], [12.0]]))
    cal.update(np.zeros((4, 1)), np.array([[0.1], [0.2], [0.3], [0.4]]))
    assert cal.gaps[:, 0].tolist() == [12.0, 0.1, 0.2, 0.3, 0.4]
    # ⌈6·0.8⌉ = 5: the largest of the 5 kept (the old 10 and 11 are gone)
    assert cal.margin() == pytest.approx([12.0])
    cal.update(np.zeros(1), np.array([0.5]))
    assert cal.margin() == pytest.approx([0.5])


def test_miss_rate_is_spent_over_the_constraints():
    """p = 2: each constraint's margin is the quantile at α/2 (a union bound), so
    P(some constraint's gap exceeds its margin) ≤ α."""
    rng = np.random.default_rng(0)
    cal = MarginCalibrator(2, miss_rate=0.1)
    assert cal.level == pytest.approx(0.05) and cal.min_gaps == 19
    gaps = rng.normal(size=(40, 2)) * [1.0, 3.0]
    cal.update(np.zeros((40, 2)), gaps)
    expected = [max(_by_hand(gaps[:, i], 0.05), 0.0) for i in range(2)]
    assert cal.margin() == pytest.approx(expected)


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_coverage_on_exchangeable_gaps(alpha):
    """For exchangeable gaps, a fresh gap exceeds the margin with probability ≤ α (and, for
    continuous gaps, ≥ α − 1/(n+1)): measured over 4,000 calibrations."""
    rng = np.random.default_rng(1)
    n, trials = 39, 4000
    misses = 0
    for _ in range(trials):
        g = rng.standard_t(3, size=n + 1) + 0.3
        cal = MarginCalibrator(1, miss_rate=alpha, window=n)
        cal.update(np.zeros((n, 1)), g[:n, None])
        misses += g[n] > cal.margin()[0]
    rate = misses / trials
    se = math.sqrt(alpha * (1 - alpha) / trials)
    assert rate <= alpha + 3 * se
    assert rate >= alpha - 1 / (n + 1) - 3 * se


def test_state_dict_round_trip_and_bad_arguments():
    cal = MarginCalibrator(2, miss_rate=0.2, window=7)
    cal.update(np.zeros((10, 2)), np.arange(20.0).reshape(10, 2))
    fresh = MarginCalibrator(2)
    fresh.load_state_dict(cal.state_dict())
    assert fresh.miss_rate == 0.2 and fresh.window == 7
    assert np.array_equal(fresh.gaps, cal.gaps) and fresh.gaps.shape == (7, 2)
    assert np.array_equal(fresh.margin(), cal.margin())
    # a state with more gaps than its window keeps the most recent
    state = {"miss_rate": 0.2, "window": 3, "gaps": np.arange(10.0).reshape(5, 2).tolist()}
    fresh.load_state_dict(state)
    assert fresh.gaps.tolist() == [[4.0, 5.0], [6.0, 7.0], [8.0, 9.0]]
    for bad in (0.0, 1.0, -0.5):
        with pytest.raises(ValueError, match="miss_rate"):
            MarginCalibrator(1, miss_rate=bad)
    with pytest.raises(ValueError, match="window"):
        MarginCalibrator(1, window=0)


def test_scores_of_any_shape_are_flattened_and_small_windows_work():
    scores = np.arange(40.0).reshape(20, 2)
    assert conformal_quantile(scores, 0.1) == conformal_quantile(scores.reshape(-1), 0.1) == 36.0
    assert MarginCalibrator(1).window == 500  # the documented default
    one = MarginCalibrator(1, miss_rate=0.5, window=1)
    one.update(np.zeros((3, 1)), np.array([[3.0], [1.0], [2.0]]))
    assert one.gaps.tolist() == [[2.0]] and one.margin() == pytest.approx([2.0])


# --- the task-level statement ---------------------------------------------------------------


def test_task_upper_bound_is_the_student_t_bound_by_hand():
    from scipy.stats import t as student_t

    x = np.array([[0.1, 2.0], [0.4, 1.0], [0.3, 4.0], [0.9, 3.0]])
    u = task_upper_bounds(x, 0.025)
    for i in range(2):
        col = x[:, i]
        sd = math.sqrt(sum((v - col.mean()) ** 2 for v in col) / 3)
        assert u[i] == pytest.approx(col.mean() + student_t.ppf(0.975, 3) * sd / 2, abs=1e-12)
    # one task, 1-d episodes; a list of tasks with different E; fewer than 2 episodes: +∞
    assert task_upper_bounds(x[:, 0], 0.025) == pytest.approx(u[:1])
    both = task_upper_bounds([x, x[:3]], 0.025)
    assert both.shape == (2, 2) and np.allclose(both[0], u)
    assert np.all(np.isinf(task_upper_bounds(np.ones((1, 2)), 0.1)))
    with pytest.raises(ValueError, match="level"):
        task_upper_bounds(x, 0.0)


def test_task_levels_split_the_miss_rate_over_quantile_bounds_and_constraints():
    assert task_levels(0.05, 1) == (0.025, 0.025)
    a, b = task_levels(0.1, 4)
    assert a == pytest.approx(0.0125) and b == pytest.approx(0.0125)
    assert 4 * (a + b) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="miss_rate"):
        task_levels(1.0, 1)


def test_task_statement_is_the_conformal_rank_of_the_upper_bounds():
    rng = np.random.default_rng(3)
    eps = [rng.normal(0.5 + 0.1 * k / 40, 0.2, size=(10, 1)) for k in range(40)]
    st = task_statement(eps, [1.0], 0.05)
    u = task_upper_bounds(eps, 0.025)[:, 0]
    assert st["bound"] == [pytest.approx(_by_hand(u, 0.025))]
    assert st["bound"] == [pytest.approx(u.max())]  # rank ⌈41·0.975⌉ = 40 of 40
    assert st["holds"] is True and st["tasks"] == 40 and st["min_tasks"] == 39
    assert task_statement(eps, [0.5], 0.05)["holds"] is False
    # too few tasks for α_conf: no finite bound, the statement does not hold
    short = task_statement(eps[:38], [100.0], 0.05)
    assert short["bound"] == [math.inf] and short["holds"] is False


def test_task_statement_covers_a_new_tasks_true_cost():
    """P_τ(J_τ > q) ≤ α_task, measured: 2000 repetitions of (40 calibration tasks with 10 noisy
    episodes each, one new task), true costs J_τ ~ N(0.6, 0.1²) or skewed 0.4 + Exp(0.1),
    episode noise sd 0.3. The miss count must pass a one-sided binomial test at α_task
    (p-value ≥ 1e-3)."""
    from scipy.stats import binom

    rng = np.random.default_rng(0)
    reps, n, e = 2000, 40, 10
    draws = (lambda s: rng.normal(0.6, 0.1, s), lambda s: 0.4 + rng.exponential(0.1, s))
    for draw in draws:
        J = draw((reps, n + 1))
        eps = J[:, :n, None] + 0.3 * rng.normal(size=(reps, n, e))
        # every task's bound at once: the columns of an (E, reps·n) array
        u = task_upper_bounds(eps.reshape(-1, e).T, 0.025).reshape(reps, n)
        q = np.array([conformal_quantile(row, 0.025) for row in u])
        for r in range(3):  # the same as task_statement on one repetition
            st = task_statement(list(eps[r, :, :, None]), [10.0], 0.05)
            assert st["bound"] == [pytest.approx(q[r])] and st["holds"]
        misses = int(np.sum(J[:, n] > q))
        assert binom.sf(misses - 1, reps, 0.05) >= 1e-3, misses
