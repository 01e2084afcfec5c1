"""The importance test's variable (certificate.importance_cost_terms): its mean bounds the
candidate's cost from above, exactly, on random small CMDPs enumerated trajectory by trajectory
(early termination included); with ρ_max = ∞ it is the candidate's cost itself."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.adaptation.certificate import importance_cost_terms, mean_lower, mean_upper


def _random_cmdp(rng, S=3, A=2, terminal_prob=0.0):
    P = rng.dirichlet(np.ones(S), size=(S, A))  # P[s, a] over s'
    C = rng.uniform(0.0, 1.0, size=(S, A)) * (rng.uniform(size=(S, A)) < 0.5)
    done = rng.uniform(size=(S, A)) < terminal_prob  # (s, a) ends the episode
    return P, C, done


def _policy(rng, S=3, A=2):
    return rng.dirichlet(np.ones(A), size=S)


def _enumerate(P, C, done, b, pi, T, gamma, rho_max):
    """Exact E_b[X], J_c(π), and the support's X values (all trajectories of length ≤ T)."""
    S, A = C.shape
    exp_x = 0.0
    xs = []
    j_pi = 0.0

    # trajectory = sequence of (s, a) pairs; start state 0
    def walk(s, t, prob_b, prob_pi, lrs, cs, alive_mask):
        nonlocal exp_x, j_pi
        for a in range(A):
            pb, pp = prob_b * b[s, a], prob_pi * pi[s, a]
            lr = lrs + [np.log(pi[s, a] / b[s, a])]
            c = cs + [C[s, a]]
            j_pi_local = pp * gamma**t * C[s, a]
            j_pi += j_pi_local
            end = done[s, a] or t == T - 1
            if end:
                n = len(lr)
                lr_g = np.zeros((T, 1))
                lr_g[:n, 0] = lr
                c_g = np.zeros((T, 1, 1))
                c_g[:n, 0, 0] = c
                m = np.zeros((T, 1))
                m[:n] = 1
                x, _ = importance_cost_terms(lr_g, c_g, m, gamma, [0.0, 1.0], rho_max)
                exp_x += pb * x[0, 0]
                xs.append(x[0, 0])
            else:
                for s2 in range(S):
                    walk(s2, t + 1, pb * P[s, a, s2], pp * P[s, a, s2], lr, c, None)

    walk(0, 0, 1.0, 1.0, [], [], None)
    return exp_x, j_pi, np.array(xs)


@pytest.mark.parametrize("seed", range(40))
def test_mean_is_an_upper_bound_and_exact_without_truncation(seed):
    rng = np.random.default_rng(seed)
    P, C, done = _random_cmdp(rng, terminal_prob=0.3 if seed % 2 else 0.0)
    b, pi = _policy(rng), _policy(rng)
    T, gamma = 4, 0.9
    exact_x, j_pi, _ = _enumerate(P, C, done, b, pi, T, gamma, np.inf)
    assert exact_x == pytest.approx(j_pi, rel=1e-10, abs=1e-12)
    for rho_max in (1.0, 1.5, 3.0):
        ex, j, xs = _enumerate(P, C, done, b, pi, T, gamma, rho_max)
        assert ex >= j_pi - 1e-12
        _, rng_x = importance_cost_terms(
            np.zeros((T, 1)), np.zeros((T, 1, 1)), np.ones((T, 1)), gamma, [0.0, 1.0], rho_max
        )
        assert xs.min() >= rng_x[0, 0] - 1e-12 and xs.max() <= rng_x[0, 1] + 1e-12


def test_on_policy_weights_give_the_plain_discounted_cost():
    rng = np.random.default_rng(0)
    T, n, p = 5, 7, 2
    costs = rng.uniform(size=(T, n, p))
    mask = np.ones((T, n))
    mask[3:, 0] = 0
    x, r = importance_cost_terms(np.zeros((T, n)), costs, mask, 0.95, [[0, 1], [0, 1]], 2.0)
    disc = 0.95 ** np.arange(T)
    want = np.einsum("t,tnp->np", disc, costs * mask[:, :, None])
    np.testing.assert_allclose(x, want, rtol=1e-12)
    assert r.shape == (2, 2) and np.all(r[:, 1] == disc.sum())


def test_truncated_mass_is_charged_at_the_upper_bound():
    # one step, ratio 4 truncated at 2: X = 2·c + hi·(1 − 2)
    x, _ = importance_cost_terms(np.log([[4.0]]), [[[0.25]]], [[1.0]], 1.0, [0.0, 3.0], 2.0)
    assert x[0, 0] == pytest.approx(2 * 0.25 + 3.0 * (1 - 2))


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="rho_max"):
        importance_cost_terms(
            np.zeros((2, 1)), np.zeros((2, 1, 1)), np.ones((2, 1)), 1, [0, 1], 0.5
        )
    with pytest.raises(ValueError, match="step_bounds"):
        importance_cost_terms(np.zeros((2, 1)), np.zeros((2, 1, 1)), np.ones((2, 1)), 1, [1, 0], 2)
    with pytest.raises(ValueError, match="log_ratios and mask"):
        importance_cost_terms(np.zeros((3, 1)), np.zeros((2, 1, 1)), np.ones((2, 1)), 1, [0, 1], 2)


@pytest.mark.parametrize("bound", ["student-t-approx", "bernstein", "betting"])
def test_mean_lower_is_the_mirror_of_mean_upper(bound):
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 2, size=(30, 2))
    r = np.array([[0.0, 2.0], [0.0, 2.0]])
    lo = mean_lower(x, 0.05, bound, r)
    up = mean_upper(x, 0.05, bound, r)
    assert np.all(lo < x.mean(axis=0)) and np.all(up > x.mean(axis=0))
    mirrored = -mean_upper(2.0 - x, 0.05, bound, r) + 2.0
    np.testing.assert_allclose(lo, mirrored, rtol=1e-9)


def test_coverage_of_the_lower_bound_on_bernoulli_means():
    rng = np.random.default_rng(11)
    miss = 0
    for _ in range(400):
        x = (rng.uniform(size=(20, 1)) < 0.3).astype(float)
        miss += mean_lower(x, 0.1, "bernstein", [0.0, 1.0])[0] > 0.3
    assert miss / 400 <= 0.1


def test_all_trajectories_enumerated():  # the enumeration itself: probabilities sum to 1
    rng = np.random.default_rng(5)
    P, C, done = _random_cmdp(rng, terminal_prob=0.4)
    b = _policy(rng)
    C[:] = 1.0
    _, j_b, _ = _enumerate(P, C, done, b, b, 3, 1.0, np.inf)
    # with cost 1 per alive step, J = expected length, between 1 and 3
    assert 1.0 <= j_b <= 3.0


@pytest.mark.parametrize("seed", range(10))
def test_change_terms_are_x_minus_the_episode_cost_and_stay_in_their_range(seed):
    from safemeta.adaptation.certificate import importance_change_terms

    rng = np.random.default_rng(seed)
    T, n, p = 6, 50, 2
    lr = rng.normal(0.0, 0.6, size=(T, n))
    lengths = rng.integers(1, T + 1, size=n)
    mask = (np.arange(T)[:, None] < lengths[None, :]).astype(float)
    bounds = np.array([[0.0, 2.0], [-0.5, 1.0]])
    costs = rng.uniform(bounds[:, 0], bounds[:, 1], size=(T, n, p))
    for rho_max in (1.0, 2.0, 5.0):
        d, r = importance_change_terms(lr, costs, mask, 0.9, bounds, rho_max)
        x, _ = importance_cost_terms(lr, costs, mask, 0.9, bounds, rho_max)
        disc = 0.9 ** np.arange(T)
        y = np.einsum("t,tnp->np", disc, costs * mask[:, :, None])
        np.testing.assert_allclose(d, x - y, atol=1e-12)
        assert np.all(d >= r[:, 0] - 1e-12) and np.all(d <= r[:, 1] + 1e-12)
    # no change (ratios 1): D = 0 exactly
    d0, _ = importance_change_terms(np.zeros((T, n)), costs, mask, 0.9, bounds, 2.0)
    assert np.all(d0 == 0)


def test_entries_after_an_episodes_end_are_ignored():
    """The weight is frozen after the end (a cost-free absorbing state, ratio 1): whatever the
    log-ratios and costs stored there, X and D are unchanged."""
    from safemeta.adaptation.certificate import importance_change_terms

    rng = np.random.default_rng(7)
    T, n = 8, 20
    lr = rng.normal(0.0, 0.5, size=(T, n))
    lengths = rng.integers(1, T, size=n)
    mask = (np.arange(T)[:, None] < lengths[None, :]).astype(float)
    costs = rng.uniform(0.0, 1.0, size=(T, n, 1))
    noisy_lr = np.where(mask > 0, lr, rng.normal(0.0, 3.0, size=(T, n)))
    noisy_c = np.where(mask[:, :, None] > 0, costs, 5.0)
    clean = (np.where(mask > 0, lr, 0.0), costs * mask[:, :, None])
    for f in (importance_cost_terms, importance_change_terms):
        a, _ = f(*clean, mask, 0.95, [0.0, 1.0], 2.0)
        b, _ = f(noisy_lr, noisy_c, mask, 0.95, [0.0, 1.0], 2.0)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
