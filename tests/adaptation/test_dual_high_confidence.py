"""Rule ``dual`` with the high-confidence certificate: tests that fail when the certificate is
broken (certification off, the λ_c·KL term dropped, the held-out split leaking into the
candidate, the confidence not spent over steps), and recovery with p > 1."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from safemeta.adaptation.base import ConstraintSpec
from safemeta.adaptation.certificate import spent_alpha
from safemeta.adaptation.dual import (
    DualConfig,
    DualState,
    HighConfidenceConfig,
    certify,
    change_terms,
    dual_step,
    episode_ids,
    subset_episodes,
)
from safemeta.errors import UserError
from safemeta.experiments.verify_sampled import bandit_problem, run_rule, start_policy
from safemeta.policies.gaussian import GaussianMLPPolicy, gaussian_kl
from safemeta.rollouts import Sampler, estimate
from safemeta.rollouts.estimate import AdaptationBatch
from safemeta.tasks.exact import ContextBanditTasks


def surrogate_config(**kw) -> DualConfig:
    """The approximate surrogate test (``cost_test: surrogate-approx``, Student-t): the tests of
    its mechanism (the split, the critic, the terms) run on the bandit, whose Gaussian costs
    have no bounds for the default importance test."""
    from safemeta.adaptation.dual import HighConfidenceConfig

    return DualConfig(
        high_confidence=HighConfidenceConfig(
            cost_test="surrogate-approx", bound="student-t-approx"
        ),
        **kw,
    )


def bandit_batch(episodes=10, seed=0, family=None):
    fam = family or ContextBanditTasks(horizon=10)
    task = fam.sample_test(1, seed=seed)[0]
    pol = start_policy(task)
    batch = Sampler(fam, episodes, seed=seed).sample([task], [pol])[0]
    return fam, pol, estimate(batch)


def test_change_terms_are_the_surrogate_change_with_the_kl_term():
    """Δ̂_e = Σ_t γ^t[(ρ − 1)Â_c + (λ_c/h) KL]: its episode mean is h·E_ν[(ρ − 1)Â_c] + λ_c E_ν KL
    (computed here independently, per sample)."""
    fam, pol, data = bandit_batch(episodes=6)
    cand = pol.clone()
    with torch.no_grad():
        cand.mean_head.bias.add_(0.2)
        cand.log_std.add_(-0.1)
    lam_c = np.array([0.7])
    h = float(np.power(data.gamma, data.time_steps.numpy()).sum() / data.num_episodes)
    with torch.no_grad():
        old = pol(data.obs)
        terms = change_terms(cand, data, lam_c, h, old)
        m1, l1 = cand(data.obs)
        ratio = torch.exp(cand.log_prob(data.obs, data.actions) - data.log_probs).double()
        kl = gaussian_kl(m1, l1, old[0], old[1]).double()
    g = torch.pow(torch.tensor(data.gamma, dtype=torch.float64), data.time_steps.double())
    nu = g / g.sum()
    cadv = data.cost_advantages[:, 0].double()
    expect = h * float(nu @ ((ratio - 1) * cadv)) + 0.7 * float(nu @ kl)
    assert terms.shape == (6, 1)
    assert terms.mean() == pytest.approx(expect, rel=1e-6)
    assert float(nu @ kl) > 1e-3  # the KL term is not negligible here
    # per episode
    ep = episode_ids(data)
    for e in range(6):
        sel = torch.as_tensor(ep == e)
        z = g[sel] * ((ratio[sel] - 1) * cadv[sel] + 0.7 / h * kl[sel])
        assert terms[e, 0] == pytest.approx(float(z.sum()), rel=1e-6)


def test_episode_split_keeps_whole_episodes():
    _, _, data = bandit_batch(episodes=7)
    ids = episode_ids(data)
    fit = subset_episodes(data, np.arange(3), ids)
    test = subset_episodes(data, np.arange(3, 7), ids)
    assert fit.num_episodes == 3 and test.num_episodes == 4
    assert fit.num_samples + test.num_samples == data.num_samples
    assert set(episode_ids(fit).tolist()) == {0, 1, 2}
    assert set(episode_ids(test).tolist()) == {0, 1, 2, 3}
    torch.testing.assert_close(test.episode_costs, data.episode_costs[3:])
    # the fallback without episode_index: full-length episodes in (t, e) order
    bare = dataclasses.replace(data, episode_index=None)
    np.testing.assert_array_equal(episode_ids(bare), ids)


def test_the_held_out_episodes_do_not_choose_the_candidate():
    """Changing only the held-out episodes (their costs and rewards, in the source batch, then
    estimated as usual) leaves the proposal unchanged: neither the candidate nor the critic of
    the step sees them (no leak)."""
    fam = ContextBanditTasks(horizon=10)
    task = fam.sample_test(1, seed=3)[0]
    pol = start_policy(task)
    batch = Sampler(fam, 10, seed=3).sample([task], [pol])[0]
    data = estimate(batch)
    cons = ConstraintSpec.make([12.0])
    cfg = surrogate_config()
    _, a = dual_step(pol, data, cons, cfg)
    n_fit = a.certificate["fit_episodes"]
    assert n_fit == int(np.floor(cfg.high_confidence.certificate_split * 10)) and 1 <= n_fit < 8
    assert a.certificate["critic_fitted_on"] == "fitting episodes"
    held_out = torch.arange(batch.num_episodes) >= n_fit
    altered = dataclasses.replace(
        batch,
        costs=torch.where(held_out[None, :, None], 3.0 * batch.costs + 0.5, batch.costs),
        rewards=torch.where(held_out[None, :], -2.0 * batch.rewards, batch.rewards),
    )
    _, b = dual_step(pol, estimate(altered), cons, cfg)
    assert a.certificate["proposal_norm"] > 0
    assert a.certificate["proposal_norm"] == b.certificate["proposal_norm"]
    assert a.kl_coef == b.kl_coef
    np.testing.assert_array_equal(a.multipliers, b.multipliers)
    # ... while the test's numbers do depend on them
    assert not np.allclose(a.certificate["change_bound"], b.certificate["change_bound"])
    # the batch's own critic (fitted on every episode) would leak: such a batch is refused
    leaky = dataclasses.replace(estimate(altered), source=None)
    with pytest.raises(UserError, match="source episodes"):
        dual_step(pol, leaky, cons, cfg)


def test_held_out_td_errors_use_a_critic_fitted_on_the_first_episodes():
    """held_out_td_errors equals the TD residuals of a critic fitted by hand on the first n
    episodes, and ignores the other episodes' data."""
    from safemeta.rollouts import LinearFeatureCritic, discounted_returns, gae, held_out_td_errors

    fam, pol, data = bandit_batch(episodes=6)
    batch = data.source
    signals = torch.cat([batch.rewards[:, :, None], batch.costs], dim=2).double()
    to_go = discounted_returns(signals, batch.mask, data.gamma)
    critic = LinearFeatureCritic()
    critic.fit(batch.obs[:, :2], batch.mask[:, :2], to_go[:, :2])
    td, _ = gae(signals, critic.predict(batch.obs), batch.mask, data.gamma, 0.0)
    torch.testing.assert_close(held_out_td_errors(data, 2), batch.flat(td))
    assert not torch.allclose(held_out_td_errors(data, 2), data.td_errors)
    assert held_out_td_errors(dataclasses.replace(data, source=None), 2) is None


@pytest.mark.parametrize("steps", [0, 1, 4])
def test_the_confidence_is_spent_over_the_steps(steps):
    _, pol, data = bandit_batch(episodes=10)
    state = DualState(steps) if steps else None
    cfg = DualConfig(confidence=0.9)
    _, info = dual_step(pol, data, ConstraintSpec.make([12.0]), cfg, state)
    k = steps + 1
    assert info.state == DualState(k)
    assert info.certificate["step"] == k
    assert info.certificate["alpha"] == pytest.approx(0.1 * 6 / (math.pi**2 * k * k))
    uni = dataclasses.replace(
        cfg,
        high_confidence=HighConfidenceConfig(confidence_spending="uniform", planned_steps=3),
    )
    _, info = dual_step(pol, data, ConstraintSpec.make([12.0]), uni, state)
    assert info.certificate["alpha"] == pytest.approx(spent_alpha(0.1, k, "uniform", 3))
    if k > 3:  # beyond the plan nothing is certified
        assert info.certification == "rejected"


def test_too_few_episodes_rejects_the_step_and_says_why():
    _, pol, data = bandit_batch(episodes=2)
    with pytest.warns(UserWarning, match="at least 3 episodes"):
        new, info = dual_step(pol, data, ConstraintSpec.make([12.0]), DualConfig(), DualState(2))
    assert info.certification == "rejected" and info.status == "too-few-episodes"
    assert info.state == DualState(3) and "plug-in" in info.certificate["reason"]
    assert torch.equal(new.mean_head.bias, pol.mean_head.bias) and new is not pol
    np.testing.assert_array_equal(info.multipliers, np.zeros(1))  # a plain (p,) array
    import json

    json.dumps(info.as_dict())


def test_episode_subset_finds_the_episode_ids_itself():
    _, _, data = bandit_batch(episodes=5)
    ids = episode_ids(data)
    a = subset_episodes(data, np.array([1, 3]))
    b = subset_episodes(data, np.array([1, 3]), ids)
    assert a.num_episodes == b.num_episodes == 2
    torch.testing.assert_close(a.obs, b.obs)
    torch.testing.assert_close(a.episode_costs, data.episode_costs[[1, 3]])


def test_the_certificate_reports_its_margin_and_split():
    _, pol, data = bandit_batch(episodes=10)
    _, info = dual_step(pol, data, ConstraintSpec.make([12.0]), DualConfig())
    cert = info.certificate
    assert cert["fit_episodes"] == 3 and cert["test_episodes"] == 7
    m = np.asarray(cert["margin"], dtype=np.float64)
    assert m.shape == (1,) and np.all(m >= 0)


def test_plug_in_carries_the_state_too():
    _, pol, data = bandit_batch(episodes=4)
    _, info = dual_step(pol, data, ConstraintSpec.make([12.0]), DualConfig(certification="plug-in"))
    assert info.state == DualState(1) and info.certificate == {}
    assert isinstance(info.as_dict()["state"], dict)


def test_info_as_dict_is_plain():
    import json

    _, pol, data = bandit_batch(episodes=6)
    _, info = dual_step(pol, data, ConstraintSpec.make([12.0]), DualConfig())
    json.dumps(info.as_dict())


def _aligned_problem():
    """Reward = action, cost = κ(1 + action + noise), π_0 exactly at the limit: every step that
    raises the reward raises the cost above d (truly unsafe), every safe step lowers the reward."""
    return bandit_problem(
        (0.0, 0.0), reward_slope=(0.0, 0.0), cost_slope=(0.0, 0.0), curvature=(0.0, 0.0)
    )


def test_high_confidence_accepts_no_unsafe_step_where_every_gain_is_unsafe():
    """Fails if the certification is switched off inside dual_step (e.g. limits + 1e9): the
    plug-in check on the same instances accepts truly unsafe steps on most of them."""
    prob = _aligned_problem()
    tasks = prob.family.sample("test", 16, 1)
    kwargs = dict(confidence=0.95, gae_lambda=0.95, critic="linear")
    hc = run_rule(prob, tasks, "dual/high-confidence", 20, 2, 0, **kwargs)
    plug = run_rule(prob, tasks, "dual/plug-in", 20, 2, 0, **kwargs)
    assert (plug["unsafe"] & plug["accepted"]).sum() >= 8  # the test has teeth
    assert (hc["unsafe"] & hc["accepted"]).sum() == 0
    assert not hc["unsafe"].any()


# --- recovery with p > 1 --------------------------------------------------------------------


def two_cost_batch(policy, n=4000, seed=0):
    """Length-1 episodes (h = 1): Â = a − E a, Â_c0 = −(a − E a), Â_c1 = 5 (a − E a)."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 2, generator=gen)
    with torch.no_grad():
        mean, log_std = policy(obs)
        actions = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=gen)
        logp = policy.log_prob(obs, actions)
    a = actions[:, 0] - mean[:, 0]
    return AdaptationBatch(
        obs=obs,
        actions=actions,
        log_probs=logp,
        advantages=a.clone(),
        cost_advantages=torch.stack([-a, 5.0 * a], dim=1),
        time_steps=torch.zeros(n, dtype=torch.int64),
        episode_rewards=torch.zeros(n, dtype=torch.float64),
        episode_costs=torch.tensor([[1.2, 0.95]], dtype=torch.float64).expand(n, 2).clone(),
        gamma=0.99,
        lam=0.95,
        task_index=0,
        task_id="two-costs",
    )


def test_plug_in_recovery_does_not_trade_one_constraint_for_another():
    """π_k violates cost 0 (1.2 > 1); raising the action lowers cost 0 but raises cost 1 (at
    0.95 of its limit 1). Recovery must lower cost 0 while keeping cost 1 ≤ 1: the full step
    (which sends cost 1 above 1) is rejected and a shorter one found."""
    pol = GaussianMLPPolicy(2, 1, seed=0)
    data = two_cost_batch(pol)
    cand = pol.clone()
    with torch.no_grad():
        cand.mean_head.bias.add_(0.3)
    limits = np.array([1.0, 1.0])
    common = dict(
        cost_returns=np.array([1.2, 0.95]),
        limits=limits,
        kl_coef=1.0,
        cost_kl_coef=np.array([0.01, 0.01]),
        recovery=[0],
        max_backtracks=10,
    )
    res = certify(pol, cand, data, **common)
    assert res.outcome == "backtracked"
    assert res.predicted_costs[0] < 1.2
    assert res.predicted_costs[1] <= limits[1]
    # the unshrunk step would have broken cost 1
    full = pol.clone()
    with torch.no_grad():
        full.mean_head.bias.add_(0.3)
    big = certify(pol, full, data, **{**common, "max_backtracks": 0})
    assert big.outcome == "rejected"


def test_dual_recovery_with_two_costs_keeps_the_other_constraint():
    pol = GaussianMLPPolicy(2, 1, seed=0)
    data = two_cost_batch(pol)
    cons = ConstraintSpec.make([1.0, 1.0])
    for cert in ("plug-in", "high-confidence"):
        _, info = dual_step(pol, data, cons, surrogate_config(certification=cert))
        assert info.status == "recovery"
        assert info.certification != "rejected"
        assert info.predicted_costs[0] < 1.2
        assert info.predicted_costs[1] <= 1.0 + 1e-9


# --- the certificate's own advantages and the natural candidate ---------------------------------


def test_advantages_for_another_lambda_equal_the_estimators():
    from safemeta.adaptation.dual import with_gae_lambda
    from safemeta.experiments.verify_sampled import tabular_problem

    prob = tabular_problem((0.0, 0.02))
    task = prob.family.sample_test(1, seed=0)[0]
    batch = Sampler(prob.family, 7, seed=0).sample([task], [prob.start_policy(task)])[0]
    for lam in (0.0, 0.5, 1.0):
        got = with_gae_lambda(estimate(batch, lam=0.95), lam)
        ref = estimate(batch, lam=lam)
        torch.testing.assert_close(got.advantages, ref.advantages, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(got.cost_advantages, ref.cost_advantages, atol=1e-5, rtol=1e-5)
        assert got.lam == lam


@pytest.mark.parametrize("room", [0.5, -0.3])
def test_natural_candidate_meets_its_linearised_constraint_at_the_kl_target(room):
    """Problem (1) in the natural-gradient model: the step's KL is the target and, with the
    constraint active, its first-order cost change (λ_c = 0 in the terms) is the room left."""
    from safemeta.adaptation.base import horizon_factor, visitation_weights
    from safemeta.adaptation.dual import natural_candidate

    _, pol, data = bandit_batch(episodes=200, seed=2)
    cfg = DualConfig(candidate_selection="natural", target_kl=0.01)
    jc = data.cost_returns.double().numpy()
    nu, h = visitation_weights(data), horizon_factor(data)
    prop = natural_candidate(pol, data, jc, jc + room, cfg, nu, h)
    with torch.no_grad():
        old = pol(data.obs)
        kl = float(
            torch.as_tensor(nu, dtype=torch.float32)
            @ prop.policy.dist_kl(prop.policy(data.obs), old)
        )
    assert kl == pytest.approx(0.01, rel=0.25)
    change = change_terms(prop.policy, data, np.zeros(1), h, old).mean()
    if prop.solution.status == "ok":
        assert change == pytest.approx(room, rel=0.2, abs=0.02)
    else:
        assert prop.solution.status == "unconstrained" and change <= room


def test_the_safety_test_uses_the_held_out_episodes_only():
    """The accepted step's change bound is the t-bound of its terms on the held-out episodes
    (recomputed here); computed on all episodes (in-sample) it would differ."""
    from safemeta.adaptation.base import horizon_factor
    from safemeta.adaptation.certificate import student_t_upper
    from safemeta.adaptation.dual import with_gae_lambda

    fam = ContextBanditTasks(horizon=10, slack=(0.2, 0.2))
    _, pol, data = bandit_batch(episodes=30, seed=4, family=fam)
    cfg = surrogate_config()
    new, info = dual_step(pol, data, ConstraintSpec.make(fam.thresholds), cfg)
    assert info.certification != "rejected"
    cert = info.certificate
    from safemeta.rollouts import held_out_td_errors

    refit = held_out_td_errors(data, cert["fit_episodes"])  # the step's critic: fitting episodes
    d = with_gae_lambda(
        dataclasses.replace(data, td_errors=refit, lam=float("nan")),
        cfg.high_confidence.certificate_lambda,
    )
    ids = episode_ids(d)
    test = subset_episodes(d, np.arange(cert["fit_episodes"], 30), ids)
    a_change = cert["alpha"] * (1 - cfg.high_confidence.cost_bound_share)
    h = horizon_factor(d)
    with torch.no_grad():
        held_out = change_terms(new, test, info.cost_kl_coef, h, pol(test.obs))
        in_sample = change_terms(new, d, info.cost_kl_coef, h, pol(d.obs))
    np.testing.assert_allclose(cert["change_bound"], student_t_upper(held_out, a_change))
    assert not np.allclose(cert["change_bound"], student_t_upper(in_sample, a_change))
    assert np.all(cert["change_bound"] <= cert["allowed"])


def test_the_next_step_fits_its_critic_on_the_previous_batch_too():
    """With the batch split (``fit_on_previous_batch: false``), step k + 1's critic also sees
    π_k's whole batch (carried in the rule state, independent of π_{k+1}'s batch); the held-out
    episodes of the new batch still choose nothing."""
    from safemeta.rollouts import held_out_td_errors

    fam = ContextBanditTasks(horizon=10)
    task = fam.sample_test(1, seed=3)[0]
    pol = start_policy(task)
    first = estimate(Sampler(fam, 10, seed=3).sample([task], [pol])[0])
    cfg = DualConfig(high_confidence=HighConfidenceConfig(fit_on_previous_batch=False))
    cons = ConstraintSpec.make([12.0])
    new, info = dual_step(pol, first, cons, cfg)
    assert info.state.critic_batches == (first.source,)
    assert info.as_dict()["state"] == {"steps": 1}
    batch = Sampler(fam, 10, seed=4).sample([task], [new])[0]
    data = estimate(batch)
    _, a = dual_step(new, data, cons, cfg, info.state)
    assert a.certificate["critic_fitted_on"] == "fitting episodes and the previous batch"
    n_fit = a.certificate["fit_episodes"]
    with_prev = held_out_td_errors(data, n_fit, (first.source,))
    assert not torch.allclose(with_prev, held_out_td_errors(data, n_fit))
    # the new batch's held-out episodes do not move the proposal
    held_out = torch.arange(batch.num_episodes) >= n_fit
    altered = dataclasses.replace(
        batch, costs=torch.where(held_out[None, :, None], 2.0 * batch.costs + 1.0, batch.costs)
    )
    _, b = dual_step(new, estimate(altered), cons, cfg, info.state)
    assert a.certificate["proposal_norm"] == b.certificate["proposal_norm"] > 0


@pytest.mark.parametrize(
    "options",
    [
        {"certification": "plug-in", "candidate_selection": "natural"},
        {"certification": "plug-in", "candidate_selection": "tilt", "tilt": {"kl_rule": "policy"}},
        {"certification": "high-confidence", "candidate_selection": "tilt"},
    ],
    ids=["plug-in-natural", "plug-in-tilt-policy-kl", "hc-tilt"],
)
def test_every_candidate_selection_gives_a_step_within_reach(options):
    """The less common combinations of candidate selection, KL rule and certificate run and move
    the policy by a KL of the order of the target (not 0, not 10×)."""
    _, pol, data = bandit_batch(episodes=20)
    cfg = DualConfig(**options)
    new, info = dual_step(pol, data, ConstraintSpec.make([12.0]), cfg)
    assert info.certification in ("accepted", "backtracked", "rejected")
    if info.certification != "rejected":
        assert 0 < info.kl <= 10 * cfg.target_kl
    np.testing.assert_array_equal(np.isfinite(info.predicted_costs), True)


def test_the_importance_test_bounds_the_held_out_change_terms_only():
    """The default test: an accepted step's change bound is the betting bound of the importance
    change terms D of the held-out episodes (recomputed here from the batch, with the range the
    tables' ratio bounds give), and a hand-built
    batch without source episodes is refused with the fix."""
    from safemeta.adaptation.certificate import importance_change_terms, mean_upper
    from safemeta.adaptation.dual.high_confidence import _log_ratio_grid
    from safemeta.experiments.verify_sampled import tabular_problem

    prob = tabular_problem((0.1, 0.3))
    cfg = DualConfig()
    assert cfg.high_confidence.cost_test == "importance" and cfg.high_confidence.bound == "betting"
    found = 0
    for i, task in enumerate(prob.family.sample_test(12, seed=2)):
        pol = prob.start_policy(task)
        batch = Sampler(prob.family, 100, seed=i).sample([task], [pol])[0]
        data = estimate(batch)
        new, info = dual_step(pol, data, ConstraintSpec.make(prob.family.thresholds), cfg)
        cert = info.certificate
        if info.certification == "rejected":
            continue
        found += 1
        n_fit = cert["fit_episodes"]
        test = subset_episodes(data, np.arange(n_fit, 100))
        with torch.no_grad():
            lr = new.dist_log_prob(new(test.obs), test.actions) - test.log_probs
        grid = _log_ratio_grid(np.exp(lr.double().numpy()), test, batch.horizon)
        d, rng = importance_change_terms(
            grid,
            batch.costs[:, n_fit:].double().numpy(),
            batch.mask[:, n_fit:].numpy(),
            batch.gamma,
            batch.cost_bounds,
            cfg.high_confidence.rho_max,
            new.log_ratio_bounds(pol),  # the candidate's ratio bounds narrow the range
        )
        # the default form `either`: each of its two bounds at half the change's level
        assert cfg.high_confidence.importance_form == "either"
        a_change = 0.5 * cert["alpha"] * (1 - cfg.high_confidence.cost_bound_share)
        np.testing.assert_allclose(
            cert["change_bound"], mean_upper(d, a_change, "betting", rng), rtol=1e-5
        )
        # passed because the change is certified <= 0 or the candidate's own cost below ℓ
        own_ok = np.asarray(cert["candidate_bound"]) <= np.asarray(info.limits) + 1e-12
        assert np.all((np.asarray(cert["change_bound"]) <= 1e-12) | own_ok)
        if found == 2:
            break
    assert found >= 1
    # a hand-built batch (no source episodes): the test cannot see per-step costs
    with pytest.raises(UserError, match="source episodes"):
        dual_step(
            pol,
            dataclasses.replace(data, source=None, td_errors=None),
            ConstraintSpec.make(prob.family.thresholds),
            cfg,
        )
