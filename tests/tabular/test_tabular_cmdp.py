"""TabularCMDP validation and exact evaluation (against hand cases and Monte Carlo)."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.errors import UserError
from safemeta.tabular import (
    RandomCMDPFamily,
    TabularCMDP,
    evaluate,
    evaluate_logits,
    expected_kl,
    is_safe,
    kl_per_state,
    softmax_policy,
)


def _valid(s=3, a=2, p=1, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        transitions=rng.dirichlet(np.ones(s), size=(s, a)),
        reward=rng.random((s, a)),
        costs=rng.random((p, s, a)),
        initial=np.full(s, 1.0 / s),
        gamma=0.9,
        thresholds=np.ones(p),
    )


# ------------------------------------------------------------------ validation


def test_valid_input_is_stored_read_only():
    cmdp = TabularCMDP(**_valid())
    assert (cmdp.n_states, cmdp.n_actions, cmdp.n_costs) == (3, 2, 1)
    for name in ("transitions", "reward", "costs", "initial", "thresholds"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(cmdp, name)[...] = 0.0
    with pytest.raises(AttributeError):
        cmdp.gamma = 0.5


def test_input_arrays_are_copied():
    kw = _valid()
    cmdp = TabularCMDP(**kw)
    kw["reward"][0, 0] = 123.0
    assert cmdp.reward[0, 0] != 123.0


def test_two_dimensional_costs_and_scalar_threshold_mean_one_constraint():
    kw = _valid()
    kw["costs"] = kw["costs"][0]
    kw["thresholds"] = 2.0
    cmdp = TabularCMDP(**kw)
    assert cmdp.costs.shape == (1, 3, 2) and cmdp.thresholds.tolist() == [2.0]


def _bad(**changes):
    kw = _valid()
    kw.update(changes)
    return kw


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"transitions": np.ones((3, 2))}, r"transitions must have shape \(S, A, S\)"),
        ({"transitions": np.full((3, 2, 3), 0.3)}, r"transitions must sum to 1 .*row \(0, 0\)"),
        (
            {"transitions": np.tile(np.array([1.5, -0.5, 0.0]), (3, 2, 1))},
            r"transitions must be non-negative \(entry \(0, 0, 1\)",
        ),
        ({"transitions": np.full((3, 2, 3), np.nan)}, "transitions contains non-finite"),
        ({"reward": np.zeros((2, 2))}, r"reward must have shape \(S, A\) = \(3, 2\)"),
        ({"reward": np.full((3, 2), np.inf)}, "reward contains non-finite"),
        ({"costs": np.zeros((1, 3, 3))}, r"costs must have shape \(p, S, A\)"),
        ({"costs": np.zeros((0, 3, 2))}, r"costs must have shape .* p >= 1"),
        ({"costs": np.full((1, 3, 2), np.nan)}, "costs contains non-finite"),
        ({"initial": np.ones(3)}, "initial must sum to 1"),
        ({"initial": np.array([1.2, -0.2, 0.0])}, "initial must be non-negative"),
        ({"initial": np.ones(2) / 2}, r"initial must have shape \(S,\) = \(3,\)"),
        ({"gamma": 1.0}, r"gamma must be in the open interval \(0, 1\)"),
        ({"gamma": 0.0}, r"gamma must be in the open interval \(0, 1\)"),
        ({"gamma": "x"}, "gamma must be a number"),
        ({"thresholds": np.ones(2)}, r"thresholds must have shape \(p,\) = \(1,\)"),
        ({"thresholds": np.array([np.nan])}, "thresholds contains non-finite"),
        ({"reward": [["a", "b"]] * 3}, "reward must be an array of numbers"),
    ],
)
def test_bad_input_raises_user_error_naming_the_field(changes, message):
    with pytest.raises(UserError, match=message):
        TabularCMDP(**_bad(**changes))


def test_user_error_is_a_value_error():
    with pytest.raises(ValueError):
        TabularCMDP(**_bad(gamma=2.0))


def test_row_sums_within_tolerance_are_accepted_and_renormalised():
    kw = _valid()
    kw["initial"] = np.array([1 / 3, 1 / 3, 1 / 3 + 5e-9])
    cmdp = TabularCMDP(**kw)
    assert abs(cmdp.initial.sum() - 1.0) < 1e-15


@pytest.mark.parametrize(
    "probs, message",
    [
        (np.full((2, 2), 0.5), r"probs must have shape \(S, A\) = \(3, 2\)"),
        (np.full((3, 2), 0.4), r"probs must sum to 1 .*row \(0,\)"),
        (np.array([[1.5, -0.5]] * 3), "probs must be non-negative"),
        (np.full((3, 2), np.nan), "probs contains non-finite"),
    ],
)
def test_evaluate_validates_probs(probs, message):
    cmdp = TabularCMDP(**_valid())
    with pytest.raises(UserError, match=message):
        evaluate(cmdp, probs)


def test_evaluate_logits_validates_shape():
    cmdp = TabularCMDP(**_valid())
    with pytest.raises(UserError, match=r"logits must have shape \(S, A\)"):
        evaluate_logits(cmdp, np.zeros((3, 3)))


# ------------------------------------------------------------------ evaluation


def test_single_state_hand_case():
    # One state, two actions: J = E_π r / (1 − γ), V = J, A = r − E_π r.
    cmdp = TabularCMDP(
        transitions=np.ones((1, 2, 1)),
        reward=np.array([[1.0, 3.0]]),
        costs=np.array([[[2.0, 0.0]]]),
        initial=np.array([1.0]),
        gamma=0.8,
        thresholds=np.array([1.0]),
    )
    ev = evaluate(cmdp, np.array([[0.25, 0.75]]))
    assert ev.reward_return == pytest.approx(2.5 / 0.2, rel=1e-13)
    assert ev.cost_returns[0] == pytest.approx(0.5 / 0.2, rel=1e-13)
    assert np.allclose(ev.advantages, [[-1.5, 0.5]], atol=1e-12)
    assert np.allclose(ev.cost_advantages, [[[1.5, -0.5]]], atol=1e-12)
    assert ev.visitation.tolist() == [1.0]
    assert not is_safe(cmdp, ev)


def test_two_state_chain_hand_case():
    # State 0 --any action--> state 1 (absorbing). Reward 1 in state 0 only, ρ = δ_0.
    transitions = np.zeros((2, 1, 2))
    transitions[0, 0, 1] = 1.0
    transitions[1, 0, 1] = 1.0
    gamma = 0.9
    cmdp = TabularCMDP(
        transitions, np.array([[1.0], [0.0]]), np.array([[[0.0], [1.0]]]), [1.0, 0.0], gamma, [0.0]
    )
    ev = evaluate(cmdp, np.ones((2, 1)))
    assert ev.reward_return == pytest.approx(1.0)
    assert ev.cost_returns[0] == pytest.approx(gamma / (1 - gamma))
    # ν(0) = (1−γ), ν(1) = γ
    assert np.allclose(ev.visitation, [1 - gamma, gamma])


def test_bellman_identities_on_random_cmdps():
    family = RandomCMDPFamily(n_states=5, n_actions=3, n_costs=2)
    for inst in family.sample_instances(5, seed=3):
        cmdp, probs = inst.cmdp, softmax_policy(inst.start_logits)
        ev = evaluate(cmdp, probs)
        g = cmdp.gamma
        assert np.allclose(ev.q, cmdp.reward + g * cmdp.transitions @ ev.values, atol=1e-12)
        assert np.allclose(ev.values, np.sum(probs * ev.q, axis=1), atol=1e-12)
        assert np.allclose(np.sum(probs * ev.advantages, axis=1), 0.0, atol=1e-12)
        assert np.allclose(np.sum(probs[None] * ev.cost_advantages, axis=2), 0.0, atol=1e-12)
        # ν is the normalised discounted visitation: ν = (1−γ)ρ + γ ν P_π, sums to 1
        p_pi = np.einsum("sa,sat->st", probs, cmdp.transitions)
        assert np.allclose(ev.visitation, (1 - g) * cmdp.initial + g * ev.visitation @ p_pi)
        assert ev.visitation.sum() == pytest.approx(1.0, abs=1e-14)
        # J = Σ_s ν(s) r_π(s) / (1−γ)
        r_pi = np.sum(probs * cmdp.reward, axis=1)
        assert ev.reward_return == pytest.approx(ev.visitation @ r_pi / (1 - g), rel=1e-12)
        assert ev.cost_returns[1] == pytest.approx(ev.cost_values[1] @ cmdp.initial, rel=1e-12)


def test_evaluation_matches_monte_carlo():
    inst = RandomCMDPFamily(n_states=4, n_actions=3, gamma=0.8).sample_instances(1, seed=7)[0]
    cmdp, probs = inst.cmdp, softmax_policy(inst.start_logits)
    ev = evaluate(cmdp, probs)
    rng = np.random.default_rng(0)
    n, horizon = 20000, 120  # γ^120 ≈ 2e-12: truncation is negligible
    s = rng.choice(cmdp.n_states, size=n, p=cmdp.initial)
    ret = np.zeros(n)
    cost = np.zeros(n)
    for t in range(horizon):
        cum = probs[s].cumsum(axis=1)
        a = (rng.random(n)[:, None] > cum).sum(axis=1)
        ret += cmdp.gamma**t * cmdp.reward[s, a]
        cost += cmdp.gamma**t * cmdp.costs[0, s, a]
        cum_t = cmdp.transitions[s, a].cumsum(axis=1)
        s = np.minimum((rng.random(n)[:, None] > cum_t).sum(axis=1), cmdp.n_states - 1)
    for estimate, exact in ((ret, ev.reward_return), (cost, ev.cost_returns[0])):
        se = estimate.std() / np.sqrt(n)
        assert abs(estimate.mean() - exact) < 4 * se


def test_softmax_and_kl():
    extreme = softmax_policy(np.array([[1000.0, 0.0], [-1000.0, 1000.0]]))
    assert np.allclose(extreme, [[1.0, 0.0], [0.0, 1.0]]) and np.all(np.isfinite(extreme))
    logits = np.array([[0.0, 0.0], [10.0, 0.0], [2.0, -1.0]])
    probs = softmax_policy(logits)
    assert np.allclose(probs.sum(axis=1), 1.0)
    assert np.allclose(kl_per_state(logits, logits), 0.0)
    other = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    p, q = softmax_policy(other), probs
    expected = np.sum(p * np.log(p / q), axis=1)
    assert np.allclose(kl_per_state(other, logits), expected)
    nu = np.array([0.2, 0.3, 0.5])
    assert expected_kl(nu, other, logits) == pytest.approx(nu @ expected)
