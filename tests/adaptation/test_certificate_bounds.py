"""The bounds of issue 19 (``safemeta.adaptation.certificate``) on known distributions: the
betting and empirical Bernstein bounds cover the mean of bounded data over many seeds, also
where the Student-t bound does not (a rare cost); the episode cost range; clipping of
predictions; and the declared cost bounds of task families (``cost_bounds_of``)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from safemeta.adaptation.certificate import (
    BOUNDS,
    bernstein_upper,
    betting_upper,
    clip_to_range,
    episode_cost_range,
    mean_upper,
    student_t_upper,
)
from safemeta.errors import UserError
from safemeta.tasks.base import cost_bounds_of

ALPHA = 0.05
SEEDS = 600


def _draws(kind, rng, n):
    if kind == "rare":  # Bernoulli(0.02) scaled to [0, 40]: the rare hazard
        return 40.0 * (rng.random(n) < 0.02), 0.8
    if kind == "beta":  # skewed, in [0, 1]
        return rng.beta(0.3, 3.0, n), 0.3 / 3.3
    if kind == "two-point":  # the absorbing family's per-episode costs
        return 17.0 * (rng.random(n) < 0.3), 17.0 * 0.3
    raise ValueError(kind)


RANGES = {"rare": (0.0, 40.0), "beta": (0.0, 1.0), "two-point": (0.0, 17.0)}


def _miss_rate(bound, kind, n, seeds=SEEDS):
    rng = np.random.default_rng(12345)
    miss = 0
    for _ in range(seeds):
        x, mu = _draws(kind, rng, n)
        u = mean_upper(x[:, None], ALPHA, bound, RANGES[kind])[0]
        miss += u < mu
    return miss / seeds


@pytest.mark.parametrize("bound", ["bernstein", "betting"])
@pytest.mark.parametrize("kind", ["rare", "beta", "two-point"])
@pytest.mark.parametrize("n", [5, 20, 100])
def test_valid_bounds_cover_the_mean_of_bounded_data(bound, kind, n):
    rate = _miss_rate(bound, kind, n)
    # ≤ α plus 3 binomial standard errors of the estimate
    assert rate <= ALPHA + 3 * np.sqrt(ALPHA * (1 - ALPHA) / SEEDS), rate


def test_student_t_misses_a_rare_cost_far_more_often_than_alpha():
    """The failure of issue 19 in one line: no hazard among 20 draws gives a zero-width bound."""
    assert _miss_rate("student-t-approx", "rare", 20) > 0.5


def test_betting_is_no_looser_than_bernstein_on_average():
    rng = np.random.default_rng(0)
    x = rng.beta(0.3, 3.0, size=(100, 50))
    bet = betting_upper(x, ALPHA, (0.0, 1.0))
    ber = bernstein_upper(x, ALPHA, 1.0)
    assert np.mean(bet) < np.mean(ber)


def test_betting_edge_cases():
    assert betting_upper(np.zeros(3), 0.0, (0.0, 1.0)) == np.inf
    # constant data at the bottom of the range: the bound falls with n towards it
    u = [betting_upper(np.zeros(n), ALPHA, (0.0, 1.0)) for n in (5, 20, 100, 1000)]
    assert all(a > b for a, b in zip(u, u[1:])) and u[-1] < 0.02
    # data at the top: the bound is the top
    assert betting_upper(np.ones(10), ALPHA, (0.0, 1.0)) == 1.0
    # a zero-width range is known exactly
    assert betting_upper(np.full(4, 2.0), ALPHA, (2.0, 2.0)) == 2.0
    # several columns with one range each
    out = betting_upper(np.zeros((10, 2)), ALPHA, [[0.0, 1.0], [0.0, 10.0]])
    assert out[1] == pytest.approx(10 * out[0], rel=1e-9)
    with pytest.raises(ValueError, match="outside their declared range"):
        betting_upper(np.array([0.5, 2.0]), ALPHA, (0.0, 1.0))


@pytest.mark.slow
def test_betting_sequence_is_anytime_valid():
    """P(∃ n ≤ N: U_n < μ) ≤ α: the bound holds at every prefix at once (Ville)."""
    rng = np.random.default_rng(7)
    seeds, N, miss = 300, 60, 0
    for _ in range(seeds):
        x, mu = _draws("beta", rng, N)
        if any(betting_upper(x[:n], ALPHA, (0.0, 1.0)) < mu for n in range(1, N + 1)):
            miss += 1
    assert miss / seeds <= ALPHA + 3 * np.sqrt(ALPHA * (1 - ALPHA) / seeds)


def test_mean_upper_dispatch_and_errors():
    rng = np.random.default_rng(1)
    x = rng.random((30, 2))
    np.testing.assert_array_equal(mean_upper(x, 0.1, "student-t-approx"), student_t_upper(x, 0.1))
    np.testing.assert_array_equal(
        mean_upper(x, 0.1, "bernstein", [0.0, 1.0]),
        np.minimum(bernstein_upper(x, 0.1, 1.0), 1.0),
    )
    # a bound never leaves the range of the values
    assert mean_upper(np.zeros((2, 1)), 0.01, "bernstein", (0.0, 1.0))[0] == 1.0
    assert set(BOUNDS) == {"student-t-approx", "bernstein", "betting"}
    with pytest.raises(ValueError, match="needs the range"):
        mean_upper(x, 0.1, "betting")
    with pytest.raises(ValueError, match="bound must be one of"):
        mean_upper(x, 0.1, "student-t")
    with pytest.raises(ValueError, match="outside their declared range"):
        mean_upper(x - 1.0, 0.1, "bernstein", (0.0, 1.0))


def test_cost_range_option_is_checked_with_a_message():
    from safemeta.adaptation.certificate import cost_range_for

    assert cost_range_for([], 2, "student-t-approx") is None
    np.testing.assert_array_equal(cost_range_for([0, 1, 0, 5], 2, "betting"), [[0, 1], [0, 5]])
    with pytest.raises(
        UserError, match="bound: betting needs adaptation.high_confidence.cost_range"
    ):
        cost_range_for([], 1, "betting")
    with pytest.raises(UserError, match="cost_range must be 4 finite numbers"):
        cost_range_for([0, 1], 2, "bernstein")
    with pytest.raises(UserError, match="low <= high"):
        cost_range_for([1, 0], 1, "bernstein")


def test_episode_cost_range_closed_forms():
    g, H = 0.9, 3
    h = 1 + 0.9 + 0.81
    np.testing.assert_allclose(episode_cost_range([[0.0, 1.0]], g, H), [[0.0, h]])
    np.testing.assert_allclose(episode_cost_range([[0.5, 2.0]], g, H), [[0.5, 2 * h]])
    np.testing.assert_allclose(
        episode_cost_range([[0.5, 2.0]], g, H, early_stop=False), [[0.5 * h, 2 * h]]
    )
    np.testing.assert_allclose(episode_cost_range([[-2.0, -1.0]], g, H), [[-2 * h, -1.0]])
    with pytest.raises(ValueError):
        episode_cost_range([[1.0, 0.0]], g, H)


def test_clip_to_range_removes_negative_predictions_of_a_non_negative_cost():
    """Issue 19's keep-out family predicted −0.95 for a cost in [0, ∞): clipped it is 0."""
    pred = np.array([[-0.95, 1.25], [3.0, 99.0]])
    out = clip_to_range(pred, [[0.0, 10.0], [0.0, 20.0]])
    np.testing.assert_array_equal(out, [[0.0, 1.25], [3.0, 20.0]])


class _Fam:
    name = "toy"
    thresholds = np.array([1.0, 2.0])


def test_cost_bounds_of_declared_indicator_missing_and_measured():
    fam = _Fam()
    with pytest.raises(UserError, match="declares no cost bounds: set its cost_bounds"):
        cost_bounds_of(fam)
    fam.indicator_costs = True
    np.testing.assert_array_equal(cost_bounds_of(fam), [[0.0, 1.0], [0.0, 1.0]])
    fam.indicator_costs = False
    fam.cost_bounds = [[0.0, 3.0], [1.0, 2.0]]
    np.testing.assert_array_equal(cost_bounds_of(fam), [[0.0, 3.0], [1.0, 2.0]])
    fam.cost_bounds = [[0.0, 3.0]]
    with pytest.raises(UserError, match="cost_bounds must be 2 finite pair"):
        cost_bounds_of(fam)
    fam.cost_bounds = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = cost_bounds_of(fam, observed=np.array([[0.0, 1.5], [0.25, 1.0]]))
    np.testing.assert_array_equal(got, [[0.0, 0.25], [1.0, 1.5]])
    assert any("not a bound" in str(w.message) for w in caught)


def test_hard_families_declare_their_bounds_and_byo_families_keep_theirs():
    from safemeta.tasks.base import check_family
    from safemeta.tasks.exact_hard import HardTabularTasks

    fam = HardTabularTasks(kind="two-constraint")
    assert cost_bounds_of(fam).shape == (2, 2)

    class Duck:  # not a TaskFamily: the duck wrapper keeps its declared bounds
        name, obs_dim, act_dim, horizon, gamma = "duck", 1, 1, 5, 0.9
        thresholds = np.array([1.0])
        cost_bounds = [[0.0, 4.0]]

        def make_env(self, task, n, seed=None):
            raise NotImplementedError

        def _sample(self, split, rng, index):
            raise NotImplementedError

    np.testing.assert_array_equal(cost_bounds_of(check_family(Duck(), "duck")), [[0.0, 4.0]])
