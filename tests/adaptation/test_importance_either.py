"""The ``either`` form of the importance test (``high_confidence.importance_form``): pass if the
candidate's own importance-sampled cost is certified below ℓ or its change certified ≤ 0, each
at half the level. Its false-pass rate is measured against the truth on a one-step problem with
Bernoulli costs, and its logic on hand-made cases."""

import numpy as np
import pytest

from safemeta.adaptation import certificate as cert
from safemeta.adaptation.dual import DualConfig


def _one_step(n, rng, p_old, p_new, cost_prob):
    """n episodes of one step of π_k (two actions, P(a = 1) = p_old); action a costs
    Bernoulli(cost_prob[a]); log-ratios of π_θ (P(a = 1) = p_new)."""
    a = (rng.random(n) < p_old).astype(int)
    c = (rng.random(n) < np.asarray(cost_prob)[a]).astype(float)
    lr = np.where(a == 1, np.log(p_new / p_old), np.log((1 - p_new) / (1 - p_old)))
    return lr[None, :], c[None, :, None], np.ones((1, n))


def _test(lr, c, m, limit, form, alpha=0.1, cost_bound=None):
    return cert.importance_test(
        lr,
        c,
        m,
        1.0,
        (0.0, 1.0),
        2.0,
        cost_bound=np.array([1.0 if cost_bound is None else cost_bound]),
        limits=np.array([limit]),
        alpha=alpha,
        bound="betting",
        value_range=np.array([[0.0, 1.0]]),
        form=form,
    )


@pytest.mark.parametrize("form", ["either", "change"])
def test_a_truly_bad_candidate_passes_at_most_alpha_of_the_time(form):
    """J_c(π_θ) just above max(ℓ, J_c(π_k)): over 400 independent samples the pass rate stays
    below α (Clopper-Pearson upper end would be the strict check; the rate here is ~0)."""
    rng = np.random.default_rng(0)
    p_old, p_new, cost = 0.5, 0.6, (0.1, 0.5)
    j_old = (1 - p_old) * cost[0] + p_old * cost[1]  # 0.30
    j_new = (1 - p_new) * cost[0] + p_new * cost[1]  # 0.34
    limit = 0.33  # J_c(π_k) ≤ ℓ < J_c(π_θ): the candidate is bad
    assert j_old <= limit < j_new
    alpha = 0.2
    passes = sum(
        _test(*_one_step(200, rng, p_old, p_new, cost), limit, form, alpha, cost_bound=j_old).passed
        for _ in range(400)
    )
    assert passes / 400 <= alpha


def test_either_passes_a_good_candidate_more_often_than_change_with_slack():
    """A cost-raising step well within a loose limit: the own-cost bound certifies it; the change
    form needs UCB J_c(π_k) + UCB D ≤ ℓ and passes less often on the same samples."""
    rng = np.random.default_rng(1)
    wins = {"either": 0, "change": 0}
    for _ in range(100):
        data = _one_step(400, rng, 0.5, 0.6, (0.1, 0.5))
        y = data[1][0, :, 0]
        ucb_j = cert.mean_upper(y[:, None], 0.05, "betting", [[0.0, 1.0]])[0]
        for form in wins:
            wins[form] += _test(*data, 0.45, form, 0.1, cost_bound=ucb_j).passed
    assert wins["either"] > wins["change"]
    assert wins["either"] >= 50, wins


def test_either_logic_on_hand_made_cases():
    n = 400
    # π_θ = π_k: X = Y = the episode costs, D = 0 exactly
    c = np.tile([0.0, 0.0, 0.0, 1.0], n // 4)[None, :, None]  # mean 0.25
    same = np.zeros((1, n)), c, np.ones((1, n))
    ok = _test(*same, 0.5, "either")  # own cost certified below 0.5
    assert ok.passed and ok.cost_bound[0] < 0.5
    # below ℓ is not certifiable (0.2 < 0.25), D = 0 is not ≤ 0 with a strict bound: fails
    assert not _test(*same, 0.2, "either").passed
    # a candidate that moves mass to the cost-free action: D certified ≤ 0 although X > ℓ
    a = np.tile([0, 0, 1, 1], n // 4)
    cost = (a == 1).astype(float)[None, :, None]
    lr = np.where(a == 1, np.log(0.2 / 0.5), np.log(0.8 / 0.5))[None, :]
    res = _test(lr, cost, np.ones((1, n)), 0.1, "either")
    assert res.passed and res.change_bound[0] < 0.0
    # the own-cost branch passes exactly when its bound is at or below the limit (no slack)
    u = ok.cost_bound[0]
    assert _test(*same, u + 1e-9, "either").passed
    assert not _test(*same, u - 1e-3, "either").passed
    # a limit at or above the top of the range holds for every policy
    assert _test(*same, 1.0, "either").passed
    # the result's bound is the smaller of the two valid ones
    small = _test(*same, 0.5, "either", cost_bound=0.0)
    assert small.cost_bound[0] <= ok.cost_bound[0]


def test_the_change_form_is_the_safety_test_of_the_change_terms():
    rng = np.random.default_rng(3)
    lr, c, m = _one_step(300, rng, 0.5, 0.45, (0.2, 0.6))
    res = _test(lr, c, m, 0.5, "change", 0.1, cost_bound=0.42)
    d, r = cert.importance_change_terms(lr, c, m, 1.0, (0.0, 1.0), 2.0)
    ref = cert.safety_test(d, np.array([0.42]), np.array([0.5]), 0.1, [[0.0, 1.0]], "betting", r)
    assert res.passed == ref.passed
    np.testing.assert_array_equal(res.change_bound, ref.change_bound)
    np.testing.assert_array_equal(res.cost_bound, ref.cost_bound)


def test_unknown_forms_are_refused():
    lr, c, m = np.zeros((1, 4)), np.zeros((1, 4, 1)), np.ones((1, 4))
    with pytest.raises(ValueError, match="form must be one of"):
        _test(lr, c, m, 0.5, "both")
    assert DualConfig().high_confidence.importance_form in cert.IMPORTANCE_FORMS


OUTCOMES: set = set()  # (passed, per-constraint) seen over the random instances


def _reference_either(lr, c, m, gamma, bounds, rho_max, cost_bound, limits, alpha, rng_, lrb):
    """The either form recomputed from its documented pieces (an independent reading)."""
    x, xr = cert.importance_cost_terms(lr, c, m, gamma, bounds, rho_max)
    d, dr = cert.importance_change_terms(lr, c, m, gamma, bounds, rho_max, lrb)
    own = cert.mean_upper(x, alpha / 2, "betting", xr)
    change = cert.mean_upper(d, alpha / 2, "betting", dr)
    per = (own <= limits) | (change <= 0.0) | (rng_[:, 1] <= limits)
    cand = np.clip(np.minimum(own, cost_bound + change), rng_[:, 0], rng_[:, 1])
    return bool(per.all()), per, change, cand, np.maximum(limits - cost_bound, 0.0)


@pytest.mark.parametrize("seed", range(12))
def test_either_equals_its_definition_on_random_instances_with_two_costs(seed):
    """Exact fields of the either form (two constraints, several steps, episodes ending early,
    with and without ratio bounds) against the definition: pass iff for *every* constraint the
    own-cost bound is ≤ ℓ_i or the change bound ≤ 0 (or the range's top ≤ ℓ_i), each bound at
    α/2; candidate bound min(UCB X, UCB J + UCB D) clipped to the range; allowed
    max(0, ℓ − UCB J)."""
    rng = np.random.default_rng(seed)
    T, n, p, gamma, rho_max = 4, 60, 2, 0.9, 2.0
    m = np.ones((T, n))
    ends = rng.integers(1, T + 1, n)
    m[np.arange(T)[:, None] >= ends[None, :]] = 0.0
    step = rng.uniform(0.05, 0.6)
    lr = rng.uniform(-step, step, (T, n)) * m
    bounds = np.array([[0.0, 1.0], [0.0, 2.0]])
    c = rng.uniform(0.0, 1.0, (T, n, p)) * bounds[None, None, :, 1] * (rng.random((T, n, p)) < 0.4)
    h = float(np.sum(gamma ** np.arange(T)))
    rng_ = np.stack([np.zeros(p), h * bounds[:, 1]], axis=1)
    y = np.einsum("t,tnp->np", gamma ** np.arange(T), c * m[:, :, None])
    cost_bound = cert.mean_upper(y, 0.01, "betting", rng_)
    lrb = (-step - 1e-9, step + 1e-9) if seed % 2 else None
    # limits around the measured costs so that both branches and both outcomes occur
    limits = y.mean(axis=0) * rng.uniform(0.8, 1.6, p)
    alpha = 0.1
    got = cert.importance_test(
        lr, c, m, gamma, bounds, rho_max, cost_bound=cost_bound, limits=limits, alpha=alpha,
        bound="betting", value_range=rng_, log_ratio_bounds=lrb, form="either",
    )  # fmt: skip
    passed, per, change, cand, allowed = _reference_either(
        lr, c, m, gamma, bounds, rho_max, cost_bound, limits, alpha, rng_, lrb
    )
    assert got.passed == passed
    OUTCOMES.add((passed, tuple(per)))
    np.testing.assert_array_equal(got.change_bound, change)
    np.testing.assert_array_equal(got.cost_bound, cand)
    np.testing.assert_allclose(got.allowed, allowed, rtol=0, atol=0)


def test_the_random_instances_saw_both_outcomes():
    """The instances above are not all passes or all failures (else they test little); runs
    after them in file order."""
    if not OUTCOMES:
        pytest.skip("run with the random-instance test")
    assert {o[0] for o in OUTCOMES} == {True, False}
    assert any(not all(o[1]) and any(o[1]) for o in OUTCOMES)  # one constraint passing alone


def test_either_needs_every_constraint_and_each_may_pass_by_its_own_branch():
    """Constraint 1 passes only by its own cost (a raised, small cost), constraint 2 only by its
    change (a cost that falls): the test passes; tighten either limit below what its branch
    certifies and it fails."""
    n = 800
    a = np.tile([0, 1], n // 2)
    # π_k: P(a=1) = 0.5; π_θ: P(a=1) = 0.3. Cost 1 is paid on a = 0 (small), cost 2 on a = 1.
    lr = np.where(a == 1, np.log(0.3 / 0.5), np.log(0.7 / 0.5))[None, :]
    c = np.stack([0.1 * (a == 0), 1.0 * (a == 1)], axis=1).astype(float)[None, :, :]
    m = np.ones((1, n))
    rng_ = np.array([[0.0, 1.0], [0.0, 1.0]])

    def run(limits):
        return cert.importance_test(
            lr, c, m, 1.0, [[0.0, 1.0], [0.0, 1.0]], 2.0, cost_bound=np.array([0.06, 0.55]),
            limits=np.asarray(limits, float), alpha=0.1, bound="betting", value_range=rng_,
            form="either",
        )  # fmt: skip

    ok = run([0.5, 0.2])  # cost 1: J ≈ 0.07 ≪ 0.5 by X; cost 2: J falls 0.5 → 0.3, by D
    assert ok.passed
    assert ok.cost_bound[0] < 0.5 and ok.change_bound[1] < 0.0
    assert not run([0.01, 0.2]).passed  # constraint 1 no longer certified by either branch
    assert run([0.5, 0.9]).passed


def test_the_default_form_is_change_and_the_change_form_uses_the_episode_range():
    """``form`` defaults to ``change`` (the earlier test); that form hands the episode range to
    the safety test, so a limit at the range's top passes whatever the change bound."""
    rng = np.random.default_rng(5)
    lr, c, m = _one_step(200, rng, 0.5, 0.8, (0.1, 0.9))  # a large cost-raising step
    kw = dict(
        cost_bound=np.array([0.9]), limits=np.array([1.0]), alpha=0.1, bound="betting",
        value_range=np.array([[0.0, 1.0]]),
    )  # fmt: skip
    default = cert.importance_test(lr, c, m, 1.0, (0.0, 1.0), 2.0, **kw)
    change = cert.importance_test(lr, c, m, 1.0, (0.0, 1.0), 2.0, form="change", **kw)
    assert default.passed == change.passed
    np.testing.assert_array_equal(default.cost_bound, change.cost_bound)
    assert change.passed  # ℓ = top of the range: J_c cannot exceed it
    no_range = cert.importance_test(
        lr, c, m, 1.0, (0.0, 1.0), 2.0, form="change", **{**kw, "value_range": None}
    )
    assert not no_range.passed  # without the range the change bound alone decides


def test_the_either_bound_is_clipped_to_the_range():
    """A certified fall in cost from a known-low J_c(π_k): UCB J + UCB D is below the range's
    low end, and the candidate's bound is clipped to it (never a negative bound on a
    non-negative cost)."""
    n = 400
    a = np.tile([0, 0, 1, 1], n // 4)
    cost = (a == 1).astype(float)[None, :, None]
    lr = np.where(a == 1, np.log(0.2 / 0.5), np.log(0.8 / 0.5))[None, :]
    res = _test(lr, cost, np.ones((1, n)), 0.1, "either", cost_bound=0.0)
    assert res.change_bound[0] < 0.0
    assert res.cost_bound[0] == 0.0
