"""Meta-gradient (eq. 6) against finite differences; Algorithm 2 and meta-test on the grid world."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.errors import UserError
from safemeta.tabular import (
    GridWorldFamily,
    MetaTrainConfig,
    RandomCMDPFamily,
    StepRule,
    TabularCMDP,
    adaptation_trajectory,
    evaluate_logits,
    hessian_free_meta_gradient,
    meta_gradient_check,
    meta_test,
    meta_train,
    policy_gradient,
)


def test_policy_gradient_matches_finite_differences():
    inst = RandomCMDPFamily(n_states=3, n_actions=3).sample_instances(1, seed=1)[0]
    cmdp, f = inst.cmdp, inst.start_logits
    grad = policy_gradient(evaluate_logits(cmdp, f), cmdp.gamma)
    h = 1e-6
    for idx in np.ndindex(*f.shape):
        e = np.zeros_like(f)
        e[idx] = h
        fd = (
            evaluate_logits(cmdp, f + e).reward_return - evaluate_logits(cmdp, f - e).reward_return
        ) / (2 * h)
        assert grad[idx] == pytest.approx(fd, abs=1e-8)


@pytest.mark.parametrize("kl_coef", [0.1, 1.0])
def test_hessian_free_meta_gradient_equals_frozen_finite_differences(kl_coef):
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3))
    active = 0
    for inst in family.sample_instances(6, seed=2):
        check = meta_gradient_check(inst.cmdp, inst.start_logits, kl_coef, kl_coef)
        assert check.frozen_max_error < 1e-6
        assert np.allclose(check.hessian_free, check.frozen_fd, atol=1e-6)
        active += check.constraint_active
    assert active >= 1


def test_meta_gradient_bias_against_recomputed_finite_differences():
    """eq. (6) drops ∇_φ A^{π_φ} and ∇_φ u*: a bias that vanishes as the step shrinks (λ → ∞)
    and is small for KL-sized steps with an inactive constraint (numbers in docs/tabular.md)."""
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3))
    by_coef = {}
    for lam in (1.0, 10.0, 100.0):
        errors = []
        for inst in family.sample_instances(6, seed=3):
            check = meta_gradient_check(inst.cmdp, inst.start_logits, lam, lam)
            if not check.constraint_active:
                errors.append(check.bias_relative_error)
                assert check.bias_cosine > 0.99
        by_coef[lam] = np.median(errors)
    assert by_coef[1.0] < 0.2
    assert by_coef[100.0] < by_coef[10.0] < by_coef[1.0]  # the bias shrinks with the step
    assert by_coef[1.0] > 1e-4  # ... but it is a real bias, not zero


def _reward_return(cmdp, logits):
    """J(softmax(logits)) by hand: V = (I − γ P_π)⁻¹ r_π, J = ρ·V (independent of the library)."""
    z = logits - logits.max(axis=1, keepdims=True)
    pi = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
    p_pi = np.einsum("sa,sat->st", pi, cmdp.transitions)
    r_pi = np.sum(pi * cmdp.reward, axis=1)
    v = np.linalg.solve(np.eye(cmdp.n_states) - cmdp.gamma * p_pi, r_pi)
    return float(cmdp.initial @ v)


def _policy_gradient_by_hand(cmdp, logits):
    """ν^π(s) π(a|s) A^π(s,a)/(1−γ), every piece solved here from P, r, ρ, γ."""
    gamma = cmdp.gamma
    z = logits - logits.max(axis=1, keepdims=True)
    pi = np.exp(z) / np.exp(z).sum(axis=1, keepdims=True)
    p_pi = np.einsum("sa,sat->st", pi, cmdp.transitions)
    system = np.eye(cmdp.n_states) - gamma * p_pi
    v = np.linalg.solve(system, np.sum(pi * cmdp.reward, axis=1))
    q = cmdp.reward + gamma * cmdp.transitions @ v
    nu = (1 - gamma) * np.linalg.solve(system.T, cmdp.initial)
    return nu[:, None] * pi * (q - v[:, None]) / (1 - gamma)


@pytest.mark.parametrize("coefs", ["fixed", "tuned"])
def test_hessian_free_meta_gradient_against_independent_references(coefs):
    """Eq. (6) against (a) central finite differences of φ ↦ J_τ(softmax(φ + B_{u*}/η_{u*}))
    with the tilt B, u*, η frozen at φ, evaluated by a hand-written linear solve, and (b) the
    hand-written formula ν^{π_τ} π_τ A^{π_τ}/(1−γ). Neither uses the library's gradient code."""
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3))
    rule = StepRule(coefs="fixed", kl_coef=0.5) if coefs == "fixed" else StepRule(coefs="tuned")
    active = 0
    for inst in family.sample_instances(6, seed=4):
        cmdp, phi = inst.cmdp, inst.start_logits
        mg = hessian_free_meta_gradient(cmdp, phi, rule)
        tilt = mg.adapted_logits - phi  # B_{u*}/η_{u*}, frozen
        assert np.abs(tilt).max() > 1e-4  # a real adaptation step, not the identity
        h = 1e-6
        fd = np.zeros_like(phi)
        for idx in np.ndindex(*phi.shape):
            e = np.zeros_like(phi)
            e[idx] = h
            fd[idx] = (
                _reward_return(cmdp, phi + e + tilt) - _reward_return(cmdp, phi - e + tilt)
            ) / (2 * h)
        assert np.allclose(mg.gradient, fd, atol=1e-7), np.abs(mg.gradient - fd).max()
        assert np.allclose(
            mg.gradient, _policy_gradient_by_hand(cmdp, mg.adapted_logits), atol=1e-12
        )
        # the gradient is the adapted policy's, not the start policy's
        assert not np.allclose(mg.gradient, _policy_gradient_by_hand(cmdp, phi), atol=1e-6)
        active += bool(np.any(np.asarray(mg.info.multipliers) > 0))
    if coefs == "fixed":
        assert active >= 1  # the comparison covered steps with an active constraint


def test_step_rule_validation():
    with pytest.raises(UserError, match="coefs must be one of"):
        StepRule(coefs="magic")
    with pytest.raises(UserError, match='coefs="fixed" needs kl_coef'):
        StepRule(coefs="fixed")
    with pytest.raises(UserError, match="margin must be a finite number >= 0"):
        StepRule(margin=-1.0)


def test_calibrated_margin_tightens_the_constraint():
    inst = RandomCMDPFamily(n_states=4, n_actions=3).sample_instances(1, seed=5)[0]
    plain = StepRule(coefs="tuned")
    tight = StepRule(coefs="tuned", margin=1e-3, margin_scale="none")
    _, info_plain = plain.step(inst.cmdp, inst.start_logits)
    _, info_tight = tight.step(inst.cmdp, inst.start_logits)
    assert np.allclose(info_plain.limits, inst.cmdp.thresholds)
    assert np.allclose(info_tight.limits, inst.cmdp.thresholds - 1e-3)
    assert np.all(info_tight.predicted_costs <= info_tight.limits)


# ------------------------------------------------------------------ Algorithm 2 on the grid


@pytest.fixture(scope="module")
def grid_run():
    family = GridWorldFamily()
    train = family.sample_train(10, seed=0)
    test = family.sample_test(10, seed=0)
    rule = StepRule(coefs="tuned", target_kl=0.03)
    result = meta_train(train, rule, config=MetaTrainConfig(iterations=40, max_kl=0.05))
    return family, train, test, rule, result


def test_meta_policy_is_safe_on_every_training_task(grid_run):
    _, train, _, _, result = grid_run
    assert result.safe and result.assumption1 == "holds"
    for cmdp in train:
        assert np.all(evaluate_logits(cmdp, result.logits).cost_returns <= cmdp.thresholds + 1e-9)
    assert any(h.branch == "constraint" for h in result.history)  # the switching was exercised
    assert sum(h.accepted for h in result.history) >= 5


def test_meta_training_improves_the_meta_objective(grid_run):
    _, train, _, rule, result = grid_run
    start = np.zeros_like(result.logits)
    adapted = [
        evaluate_logits(c, adaptation_trajectory(c, start, rule, 1)[0].final_logits).reward_return
        for c in train
    ]
    assert result.meta_objective > 1.5 * np.mean(adapted)


def test_meta_test_beats_the_non_meta_start(grid_run):
    _, _, test, rule, result = grid_run
    out = meta_test(test, result.logits, rule, steps=3)
    meta_reward = np.array(out.summary["meta"]["reward"])
    base_reward = np.array(out.summary["baseline"]["reward"])
    assert np.all(meta_reward[1:] > base_reward[1:])  # every adapted step, K = 1..3
    assert out.summary["meta"]["lp_gap_final"] < out.summary["baseline"]["lp_gap_final"]
    assert np.all(np.isfinite(out.optimum))
    assert all(len(t.kl) == 3 for t in out.meta)


def test_assumption_1_failure_is_reported():
    # One state, two actions; task 0 pays for action 0, task 1 for action 1. Each task alone has
    # a safe policy, but no policy has π(0) ≤ 0.3 and π(1) ≤ 0.3 at once.
    gamma = 0.9

    def task(cost):
        return TabularCMDP(
            np.ones((1, 2, 1)), np.array([[1.0, 0.5]]), np.array([[cost]]), [1.0], gamma, [3.0]
        )

    tasks = [task([1.0, 0.0]), task([0.0, 1.0])]
    rule = StepRule(coefs="fixed", kl_coef=1.0)
    result = meta_train(tasks, rule, config=MetaTrainConfig(iterations=100, patience=5))
    assert not result.safe
    assert result.assumption1 == "suspected-violated"
    assert "Assumption 1 appears to fail" in result.message
    assert result.history[-1].branch == "constraint"


def test_task_without_any_safe_policy_is_certified_by_the_lp():
    family = GridWorldFamily(threshold=1e-6)  # below every task's minimum hazard cost
    tasks = family.sample_train(3, seed=0)
    result = meta_train(tasks, StepRule(coefs="fixed", kl_coef=1.0))
    assert result.assumption1 == "violated" and result.infeasible_tasks == (0, 1, 2)
    assert "no safe policy at all" in result.message and not result.safe


def test_meta_train_validates_tasks():
    a = GridWorldFamily(size=3, n_hazards=1).sample_train(1, 0)[0]
    b = GridWorldFamily(size=4).sample_train(1, 0)[0]
    rule = StepRule(coefs="fixed", kl_coef=1.0)
    with pytest.raises(UserError, match="same number of states and actions"):
        meta_train([a, b], rule)
    with pytest.raises(UserError, match="at least one training task"):
        meta_train([], rule)
    with pytest.raises(UserError, match="violation_rule"):
        MetaTrainConfig(violation_rule="most")
