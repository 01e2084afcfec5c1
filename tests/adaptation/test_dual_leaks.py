"""The leaks of the high-confidence certificate closed (issue 19, item 3) and its predictions
kept in the known cost range: each test fails on the code before the fix."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec, horizon_factor
from safemeta.adaptation.certificate import safety_test, spent_alpha, student_t_upper
from safemeta.adaptation.dual import (
    DualState,
    HighConfidenceConfig,
    change_terms,
    dual_step,
)
from safemeta.errors import UserError
from safemeta.experiments.verify_sampled import start_policy
from safemeta.rollouts import Sampler, estimate
from safemeta.rollouts.split import certificate_split
from safemeta.tasks.exact import ContextBanditTasks


def DualConfig(**kw):  # noqa: N802 - the rule's config with the approximate surrogate test
    """``DualConfig(**kw)`` with ``cost_test: surrogate-approx`` and the Student-t bound (the
    defaults before issue 19; no test here sets another bound): this module tests that test's
    mechanism on batches (hand-built, or the bandit's Gaussian costs) that the default
    importance test cannot use (no source episodes or no cost bounds)."""
    import dataclasses as _dc

    from safemeta.adaptation.dual import DualConfig as _DualConfig

    cfg = _DualConfig(**kw)
    hc = _dc.replace(cfg.high_confidence, cost_test="surrogate-approx", bound="student-t-approx")
    return _dc.replace(cfg, high_confidence=hc)


def bandit(episodes=10, seed=3, horizon=10):
    fam = ContextBanditTasks(horizon=horizon)
    task = fam.sample_test(1, seed=seed)[0]
    pol = start_policy(task)
    batch = Sampler(fam, episodes, seed=seed).sample([task], [pol])[0]
    return pol, batch


def truncated(batch, episodes, length):
    """``batch`` with the given episodes ended after ``length`` steps (an early termination)."""
    alive = torch.arange(batch.mask.shape[0])[:, None] < length
    cut = torch.zeros(batch.mask.shape[1], dtype=torch.bool)
    cut[list(episodes)] = True
    keep = torch.where(cut[None, :], alive, torch.ones_like(alive)).to(batch.mask.dtype)
    mask = batch.mask * keep
    return dataclasses.replace(
        batch,
        mask=mask,
        rewards=batch.rewards * mask,
        costs=batch.costs * mask[:, :, None],
    )


# --- 1. the horizon factor h from the fitting episodes ----------------------------------------


def test_held_out_lengths_do_not_move_the_candidate():
    """Ending only held-out episodes early changes neither h nor the candidate (before the fix
    h = Σγ^t/E over every episode, so the proposal moved)."""
    pol, batch = bandit()
    cons = ConstraintSpec.make([12.0])
    cfg = DualConfig()
    _, a = dual_step(pol, estimate(batch), cons, cfg)
    n_fit = a.certificate["fit_episodes"]
    short = truncated(batch, range(n_fit, batch.num_episodes), 3)
    _, b = dual_step(pol, estimate(short), cons, cfg)
    assert b.certificate["fit_episodes"] == n_fit
    assert a.certificate["proposal_norm"] > 0
    assert b.certificate["proposal_norm"] == a.certificate["proposal_norm"]
    assert b.kl_coef == a.kl_coef
    np.testing.assert_array_equal(b.cost_kl_coef, a.cost_kl_coef)
    # the test statistic uses h of the fitting episodes: its change bound is the one computed
    # by hand with h_fit, not with h over every episode (which the short held-out ones lower)
    new, info = dual_step(pol, estimate(short), cons, cfg)
    assert info.certification in ("accepted", "backtracked")
    hc = cfg.high_confidence
    split = certificate_split(estimate(short), hc.certificate_split, hc.certificate_lambda)
    a_change = info.certificate["alpha"] * (1.0 - hc.cost_bound_share)
    with torch.no_grad():
        old = pol(split.test.obs)
    h_fit, h_all = horizon_factor(split.fit), horizon_factor(split.data)
    assert h_all < h_fit - 1e-3
    by_hand = {
        h: student_t_upper(change_terms(new, split.test, info.cost_kl_coef, h, old), a_change)
        for h in (h_fit, h_all)
    }
    np.testing.assert_allclose(info.certificate["change_bound"], by_hand[h_fit], rtol=1e-12)
    assert not np.allclose(by_hand[h_all], by_hand[h_fit], rtol=1e-6)


def test_fit_horizon_factor_exact():
    """h of the fitting episodes, exactly: Σ_{t<T} γ^t averaged over the fitting lengths; with
    every episode full length, bitwise the earlier value (h over all episodes)."""
    from safemeta.adaptation.dual.high_confidence import fit_horizon_factor

    _, batch = bandit(episodes=6, horizon=5)
    data = estimate(batch)
    split = certificate_split(data, 0.5, 0.5)
    g = data.gamma
    full = sum(g**t for t in range(5))
    assert fit_horizon_factor(split.data, split.fit) == horizon_factor(split.data)
    assert fit_horizon_factor(split.data, split.fit) == pytest.approx(full, rel=1e-12)
    # fitting episodes of lengths 2 and 5, 5 (episode 0 cut); the held-out ones cut to 1
    short = truncated(truncated(batch, [0], 2), [3, 4, 5], 1)
    split = certificate_split(estimate(short), 0.5, 0.5)
    assert split.n_fit == 3
    expect = ((1 + g) + 2 * full) / 3
    assert fit_horizon_factor(split.data, split.fit) == pytest.approx(expect, rel=1e-12)
    assert horizon_factor(split.data) != pytest.approx(expect, rel=1e-6)  # the leak it closes


# --- 2. no source episodes: refused ---------------------------------------------------------


def test_batch_without_source_is_refused():
    pol, batch = bandit()
    data = estimate(batch)
    cons = ConstraintSpec.make([12.0])
    for bad in (
        dataclasses.replace(data, source=None),
        dataclasses.replace(data, critic_spec=None),
    ):
        with pytest.raises(UserError, match="source episodes.*rollouts.estimate.*plug-in"):
            dual_step(pol, bad, cons, DualConfig())
    # the plug-in certificate does not split, so it still takes the batch
    _, info = dual_step(
        pol, dataclasses.replace(data, source=None), cons, DualConfig(certification="plug-in")
    )
    assert info.certification in ("accepted", "backtracked", "rejected")


# --- 3. the spending belongs to the adaptation ---------------------------------------------


def test_dropping_the_state_is_refused():
    """A policy returned by a high-confidence step, passed back with state=None, would restart
    the spending at k = 1: refused; with the state the step returned, k = 2 and α_2 is spent."""
    pol, batch = bandit()
    cons = ConstraintSpec.make([12.0])
    cfg = DualConfig()
    new, info = dual_step(pol, estimate(batch), cons, cfg)
    assert info.certificate["step"] == 1
    _, batch2 = bandit(seed=4)
    with pytest.raises(UserError, match="step 1 of a high-confidence adaptation.*info.state"):
        dual_step(new, estimate(batch2), cons, cfg)
    with pytest.raises(UserError, match="state=None"):
        dual_step(new.clone(), estimate(batch2), cons, cfg, None)  # a copy is still adapted
    _, info2 = dual_step(new, estimate(batch2), cons, cfg, info.state)
    assert info2.certificate["step"] == 2
    assert info2.certificate["alpha"] == spent_alpha(1.0 - cfg.confidence, 2)
    # α_1 + α_2 + ... ≤ 1 − confidence only when k counts up: a restart would spend α_1 twice
    assert info.certificate["alpha"] + info2.certificate["alpha"] <= 1.0 - cfg.confidence
    # a deliberately new adaptation from the adapted policy says so
    _, fresh = dual_step(new, estimate(batch2), cons, cfg, DualState())
    assert fresh.certificate["step"] == 1


def test_the_evaluator_carries_the_state():
    """adaptation_steps (the meta-test and deployment loop) passes each step's state to the
    next: the certificate spends α_1, α_2, α_3 on one task."""
    from safemeta.meta.evaluator import adaptation_steps
    from safemeta.meta.safe_meta_dual import SafeMetaDual

    fam = ContextBanditTasks(horizon=10)
    tasks = fam.sample_test(1, seed=1)
    sampler = Sampler(fam, 10, seed=0)
    learner = SafeMetaDual(fam, start_policy(tasks[0]), sampler)
    steps = [
        r.infos[0].certificate["step"]
        for r in adaptation_steps(learner, tasks, sampler, steps=3, explore_episodes=10)
        if r.infos
    ]
    assert steps == [1, 2, 3]


# --- 4. predictions in the known cost range -------------------------------------------------


def test_safety_test_clips_to_the_range():
    """The candidate's bound is clipped to the range (a negative upper bound of a non-negative
    cost is raised to 0, one above the range's top lowered to it); a constraint whose range
    lies below its limit passes whatever the change bound."""
    terms = np.array([[-3.0], [-2.9], [-3.1]])
    r = np.array([[0.0, 10.0]])
    plain = safety_test(terms, np.array([1.0]), np.array([5.0]), 0.05)
    assert plain.cost_bound[0] < 0  # the unclipped bound: negative
    clipped = safety_test(terms, np.array([1.0]), np.array([5.0]), 0.05, r)
    assert clipped.cost_bound[0] == 0.0 and clipped.passed == plain.passed
    big = np.array([[40.0], [41.0], [39.0]])
    assert not safety_test(big, np.array([1.0]), np.array([12.0]), 0.05).passed
    ok = safety_test(big, np.array([1.0]), np.array([12.0]), 0.05, r)
    assert ok.passed and ok.cost_bound[0] == 10.0
    # never a pass where the range's top is above the limit and the change bound fails
    assert not safety_test(big, np.array([1.0]), np.array([9.0]), 0.05, r).passed


def test_predicted_costs_stay_in_the_declared_range(monkeypatch):
    """A candidate whose estimated cost change is below −Ĵ_c (a biased critic, issue 19's
    keep-out family) is predicted at the range's low end, never at a negative cost; without a
    declared range the prediction is left as it is."""
    import safemeta.adaptation.dual.high_confidence as hc_mod

    pol, batch = bandit()
    data = estimate(batch)
    cons = ConstraintSpec.make([12.0])
    orig = hc_mod._change_terms_from
    # every change estimate lowered by 100 (> any episode cost here): a badly biased estimate
    monkeypatch.setattr(hc_mod, "_change_terms_from", lambda *a: orig(*a) - 100.0)
    _, a = dual_step(pol, data, cons, DualConfig())
    assert a.certification in ("accepted", "backtracked")
    assert a.predicted_costs[0] < 0  # the unclipped prediction of a non-negative cost
    top = float(data.episode_costs.max()) + 1.0
    cfg = DualConfig(high_confidence=HighConfidenceConfig(cost_range=[0.0, top]))
    _, b = dual_step(pol, data, cons, cfg)
    assert b.certification == a.certification
    assert b.predicted_costs[0] == 0.0
    assert 0.0 <= b.certificate["cost_bound"][0] <= top
    np.testing.assert_array_equal(b.certificate["cost_bound"], a.certificate["cost_bound"])
