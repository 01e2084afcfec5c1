"""``high_confidence.fit_on_previous_batch`` (the default): from the second step on, the
high-confidence step chooses its candidate on the previous step's batch and tests it on every
episode of the new one; the bound on J_c(π_k) uses the new batch only. Whenever the state
carries a previous batch of the same horizon and costs (a state belongs to its adaptation);
otherwise the batch is split."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.certificate import spent_alpha, student_t_upper
from safemeta.adaptation.dual import DualState, HighConfidenceConfig, dual_step
from safemeta.experiments.verify_sampled import start_policy
from safemeta.policies.params import flat_params
from safemeta.rollouts import Sampler, estimate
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


def _two_batches(e_prev=6, e_now=5, seed=0):
    fam = ContextBanditTasks(horizon=10)
    task = fam.sample_test(1, seed=seed)[0]
    pol = start_policy(task)
    sampler = Sampler(fam, e_prev, seed=seed)
    prev = sampler.sample([task], [pol])[0]
    now = Sampler(fam, e_now, seed=seed + 1).sample([task], [pol])[0]
    return fam, pol, prev, estimate(now)


def test_second_step_fits_on_the_previous_batch_and_bounds_jc_on_the_new_one():
    fam, pol, prev, data = _two_batches()
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64))
    cfg = DualConfig()
    state = DualState(1, prev)
    _, info = dual_step(pol, data, cons, cfg, state)
    cert = info.certificate
    assert cert["fit_on_previous_batch"] is True
    assert cert["fit_episodes"] == prev.num_episodes == 6
    assert cert["test_episodes"] == data.num_episodes == 5
    assert cert["critic_fitted_on"] == "the previous batch"
    hc = cfg.high_confidence
    alpha = spent_alpha(1.0 - cfg.confidence, 2, hc.confidence_spending, hc.planned_steps)
    a_cost = alpha * hc.cost_bound_share / data.num_costs
    ub = student_t_upper(data.episode_costs.double().numpy(), a_cost)
    np.testing.assert_allclose(cert["cost_bound"], ub, rtol=1e-12)
    np.testing.assert_allclose(info.cost_returns, data.episode_costs.double().numpy().mean(0))
    # the next step's state carries this batch only (not the joined one)
    assert info.state.critic_batches[0].num_episodes == 5
    assert info.state.steps == 2


@pytest.mark.parametrize("why", ["option off", "no batch", "other costs", "other horizon"])
def test_the_batch_is_split_unless_the_state_has_a_usable_previous_batch(why):
    fam, pol, prev, data = _two_batches()
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64))
    cfg = DualConfig(
        high_confidence=HighConfidenceConfig(fit_on_previous_batch=why != "option off")
    )
    if why == "other costs":  # a batch of another family (two cost signals)
        prev = dataclasses.replace(prev, costs=torch.cat([prev.costs, prev.costs], dim=-1))
    if why == "other horizon":
        prev = dataclasses.replace(
            prev,
            **{
                f: getattr(prev, f)[:-1]
                for f in ("obs", "actions", "log_probs", "rewards", "costs", "mask")
            },
        )
    state = DualState(1, None if why == "no batch" else prev)
    _, info = dual_step(pol, data, cons, cfg, state)
    assert info.certificate["fit_on_previous_batch"] is False
    assert info.certificate["fit_episodes"] == 1  # ⌊0.3 · 5⌋ of this batch
    assert info.certificate["test_episodes"] == 4


def test_a_state_belongs_to_its_adaptation_whatever_the_policys_parameters():
    """The state is not matched to a policy by its parameters (no ``torch.equal``): passed
    with another policy it still gives its previous batch, which only chooses the candidate
    (the test episodes are this batch's either way). The earlier three-argument form still
    works; its parameters are ignored with a DeprecationWarning."""
    fam, pol, prev, data = _two_batches()
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64))
    other = pol.clone()
    with torch.no_grad():
        other.mean_head.bias.add_(1e-3)
    with pytest.warns(DeprecationWarning, match="policy_params"):
        legacy = DualState(1, (prev,), flat_params(pol).detach() + 1.0)
    assert legacy.previous_batch is prev and legacy.critic_batches == (prev,)
    for policy, state in ((other, DualState(1, prev)), (pol, legacy)):
        _, info = dual_step(policy, data, cons, DualConfig(), state)
        assert info.certificate["fit_on_previous_batch"] is True
        assert info.certificate["fit_episodes"] == prev.num_episodes


@pytest.mark.parametrize("limit", ["unreachable", "loose"])
def test_a_step_returns_the_state_its_next_step_fits_on(limit):
    """End to end, after a rejected step (π unchanged) and after an accepted one."""
    fam, pol, prev, data = _two_batches(e_prev=5, e_now=5, seed=3)
    p = data.num_costs
    cons = ConstraintSpec.make(np.full(p, -1e6 if limit == "unreachable" else 1e6))
    cfg = DualConfig()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        new, info = dual_step(pol, estimate(prev), cons, cfg, None)
        assert info.certificate["fit_on_previous_batch"] is False  # step 1: nothing earlier
        if limit == "unreachable":
            assert info.certification == "rejected"
            assert torch.equal(flat_params(new), flat_params(pol))
        else:
            assert info.certification in ("accepted", "backtracked")
        _, info2 = dual_step(new, data, cons, cfg, info.state)
        assert info2.certificate["fit_on_previous_batch"] is True
        assert info2.certificate["fit_episodes"] == 5
        assert info2.certificate["test_episodes"] == 5


def test_the_new_batch_does_not_move_the_candidate():
    """Fitting on the previous batch: the candidate (its proposal) is a function of the earlier
    episodes only, so the test episodes — every episode of the new batch — choose nothing."""
    fam, pol, prev, data = _two_batches(e_prev=8, e_now=6, seed=5)
    cons = ConstraintSpec.make(np.asarray(fam.thresholds, dtype=np.float64) + 2.0)
    cfg = DualConfig()
    state = DualState(1, prev)
    _, a = dual_step(pol, data, cons, cfg, state)
    src = data.source
    altered = dataclasses.replace(src, costs=2.0 * src.costs + 1.0, rewards=-src.rewards)
    _, b = dual_step(pol, estimate(altered), cons, cfg, state)
    assert a.certificate["fit_on_previous_batch"] and b.certificate["fit_on_previous_batch"]
    assert a.certificate["proposal_norm"] == b.certificate["proposal_norm"] > 0
    # ... while the test (and the bound on J_c) sees them
    assert not np.allclose(a.certificate["cost_bound"], b.certificate["cost_bound"])
