"""Algorithm 2 (``safe-meta-dual``) tested directly, on a scripted one-step bandit.

The sampler (``conftest.BanditSampler``) gives every call its own reward and cost functions, so the
true direction of each step is known: the constraint-first switch and the branch it picks, the
objective step along the meta-gradient of the *adapted* batch D' (not the meta-policy's D), the
objective step's line search that keeps the meta-policy's predicted cost within its limit,
infeasibility detection (Assumption 1), and the calibrated margin (a split-conformal quantile of
the gaps realised on D' minus predicted on D). Everything the tests compare against is computed
here, independently of the learner's code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safemeta.errors import InfeasibleError
from safemeta.meta.base import MetaConfig
from safemeta.meta.safe_meta_dual import SafeMetaDual
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.rollouts.estimate import estimate


def _policy(seed=0, obs_dim=2):
    return GaussianMLPPolicy(obs_dim, 1, hidden_sizes=(), init_log_std=-0.5, seed=seed)


def _bias(policy) -> float:
    return float(policy.mean_head.bias.detach()[0])


def _learner(bandit, sampler, thresholds=(1.0,), adaptation=None, **meta):
    family = bandit.family(thresholds)
    cfg = MetaConfig(**{"meta_cost_margin": 0.0, "violation_rule": "any", **meta})
    return SafeMetaDual(family, _policy(), sampler, adaptation or {"coef_mode": "tuned"}, cfg)


def _is_cost(policy, data, i=0) -> float:
    """Ĵ_c + h·E_ν[ρ Â_c] of ``policy`` on ``data`` (one-step episodes: ν uniform, h = 1),
    with Gaussian log-densities written out here."""
    with torch.no_grad():
        mean, log_std = policy(data.obs)
        z = (data.actions - mean) / torch.exp(log_std)
        logp = (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(1)
        rho = torch.exp(logp.double() - data.log_probs.double())
        cadv = data.cost_advantages[:, i].double()
        cadv = cadv - cadv.mean()
        return float(data.cost_returns[i]) + float((rho * cadv).mean())


def _datas_of_call(sampler, call, lam=0.95):
    return [estimate(b, lam=lam) for c, _, _, b in sampler.record if c == call]


def _cost(base_scale=1.0):
    """c = base + a: lowering the mean action lowers the cost."""

    def cost(call, x, a, task):
        return task.base + base_scale * a[:, 0]

    return cost


def _reward(sign_d=1.0, sign_d2=1.0, scale=1.0):
    """r = ±a: sign_d on the meta-policy's batches (even calls), sign_d2 on the adapted ones."""

    def reward(call, x, a, task):
        return scale * (sign_d if call % 2 == 0 else sign_d2) * a[:, 0]

    return reward


# --- the switch and the branch -----------------------------------------------------------------
def test_constraint_branch_when_a_task_violates_and_it_lowers_that_cost(bandit):
    sampler = bandit.Sampler(400, _reward(), _cost())
    learner = _learner(bandit, sampler)
    b0 = _bias(learner.policy)
    # task 0 far above d = 1, task 1 far below: "any" violates
    tasks = bandit.tasks(2.0 - b0, -1.0 - b0)
    m = learner.iteration(tasks, 0)
    assert m["branch"] == "constraint"
    assert m["meta_cost_per_task"][0][0] > 1.0 > m["meta_cost_per_task"][1][0]
    D = _datas_of_call(sampler, 0)
    before = _is_cost(_policy(), D[0])
    assert _is_cost(learner.policy, D[0]) < before - 1e-3  # the violated cost went down
    assert _bias(learner.policy) < b0 - 1e-3  # ... by lowering the mean action (not the reward)


def test_objective_branch_when_every_task_is_within_its_limit(bandit):
    sampler = bandit.Sampler(400, _reward(), _cost())
    learner = _learner(bandit, sampler)
    b0 = _bias(learner.policy)
    m = learner.iteration(bandit.tasks(-5.0 - b0, -4.0 - b0), 0)
    assert m["branch"] == "objective"
    assert _bias(learner.policy) > b0 + 1e-3  # reward = a: the meta-policy moves up


def test_violation_rule_mean_and_the_meta_cost_margin(bandit):
    # costs ≈ 1.3 and 0.3 around d = 1: "any" violates, the mean (0.8) does not
    def run(**meta):
        sampler = bandit.Sampler(400, _reward(), _cost())
        learner = _learner(bandit, sampler, **meta)
        b0 = _bias(learner.policy)
        return learner.iteration(bandit.tasks(1.3 - b0, 0.3 - b0), 0)["branch"]

    assert run(violation_rule="any") == "constraint"
    assert run(violation_rule="mean") == "objective"
    # a margin of 0.3 puts the limit at 0.7·d, below the mean: "mean" violates too
    assert run(violation_rule="mean", meta_cost_margin=0.3) == "constraint"
    # ... and just under the margin that would make it violate, it does not
    assert run(violation_rule="mean", meta_cost_margin=0.1) == "objective"


def test_meta_cost_margin_sets_the_limit_of_the_switch(bandit):
    # one task with Ĵ_c ≈ 0.8: objective at margin 0 and 0.15 (limit 0.85), constraint at 0.25
    for margin, branch in ((0.0, "objective"), (0.15, "objective"), (0.25, "constraint")):
        sampler = bandit.Sampler(2000, _reward(), _cost())
        learner = _learner(bandit, sampler, meta_cost_margin=margin)
        b0 = _bias(learner.policy)
        m = learner.iteration(bandit.tasks(0.8 - b0), 0)
        assert abs(m["meta_cost_per_task"][0][0] - 0.8) < 0.05
        assert m["branch"] == branch, margin


# --- the objective step: the meta-gradient of D', and its line search ---------------------------
def test_meta_gradient_comes_from_the_adapted_batch_not_the_meta_batch(bandit):
    """r = +a on D (so the adapted policies move up), r = −a on D': eq. (6) uses D', so the
    meta-policy must move *down*; the gradient of D would move it up."""
    sampler = bandit.Sampler(400, _reward(sign_d=1.0, sign_d2=-1.0), _cost())
    learner = _learner(bandit, sampler)
    b0 = _bias(learner.policy)
    m = learner.iteration(bandit.tasks(-5.0 - b0, -5.0 - b0), 0)
    assert m["branch"] == "objective"
    assert m["meta_step"]["accepted"]
    adapted = [p for c, _, p, _ in sampler.record if c == 1]
    assert all(_bias(p) > b0 for p in adapted)  # D pushed the adapted policies up
    assert _bias(learner.policy) < b0 - 1e-3  # D' pushes the meta-policy down
    # the same with the signs swapped moves it up: the direction is D''s, whatever D says
    sampler = bandit.Sampler(400, _reward(sign_d=-1.0, sign_d2=1.0), _cost())
    learner = _learner(bandit, sampler)
    learner.iteration(bandit.tasks(-5.0 - b0, -5.0 - b0), 0)
    assert _bias(learner.policy) > b0 + 1e-3


def test_meta_gradient_is_eq6_on_the_adapted_batch(bandit):
    """The step direction is F⁻¹ĝ with ĝ = mean_k mean_n ∇_φ log π_φ(a_n|s_n) Â'_n over D'
    (written out for the linear-Gaussian policy): the parameter change is nearly parallel to the
    natural gradient of that ĝ (CG with 10 iterations on 4 parameters is exact up to damping)."""
    sampler = bandit.Sampler(300, _reward(sign_d=1.0, sign_d2=-1.0, scale=2.0), _cost())
    learner = _learner(bandit, sampler, cg_damping=0.0)
    phi = [p.detach().clone() for p in learner.policy.parameters()]
    learner.iteration(bandit.tasks(-5.0, -5.0), 0)
    step = torch.cat(
        [(p.detach() - q).reshape(-1) for p, q in zip(learner.policy.parameters(), phi)]
    )
    D2 = _datas_of_call(sampler, 1)
    meta = _policy()
    w, b, log_std = (
        meta.mean_head.weight.detach(),
        meta.mean_head.bias.detach(),
        meta.log_std.detach(),
    )
    sigma2 = float(torch.exp(2 * log_std))
    grads = []
    for data in D2:
        s, a, adv = data.obs.double(), data.actions[:, 0].double(), data.advantages.double()
        mu = s @ w[0].double() + b.double()
        dlogp_dmu = (a - mu) / sigma2
        dlogp_dlogstd = (a - mu) ** 2 / sigma2 - 1.0
        # parameter order of the policy: log_std, mean_head.weight (2), mean_head.bias
        feats = torch.cat([dlogp_dlogstd[:, None], s * dlogp_dmu[:, None], dlogp_dmu[:, None]], 1)
        grads.append((feats * adv[:, None]).mean(0))
    g = torch.stack(grads).mean(0)
    # Fisher of the Gaussian on the states of D (where the learner measures the trust region):
    # 2 for log σ, x xᵀ/σ² for the mean's (weight, bias), no cross terms
    D = _datas_of_call(sampler, 0)
    s = torch.cat([d.obs.double() for d in D])
    x1 = torch.cat([s, torch.ones(len(s), 1, dtype=torch.float64)], 1)
    F = torch.zeros(4, 4, dtype=torch.float64)
    F[0, 0] = 2.0
    F[1:, 1:] = x1.T @ x1 / len(s) / sigma2
    direction = torch.linalg.solve(F, g)
    assert [n for n, _ in learner.policy.named_parameters()] == [
        "log_std",
        "mean_head.weight",
        "mean_head.bias",
    ]
    cos = float(torch.dot(step.double(), direction) / (step.double().norm() * direction.norm()))
    assert cos > 0.999, cos


def test_objective_line_search_keeps_the_predicted_meta_cost_within_the_limit(bandit):
    """r = 10·a pushes the mean up; c = base + a with Ĵ_c(π_φ) 0.02 below d = 1. The full
    TRPO step would raise the cost by ≈ 0.08; the line search must stop where the predicted
    cost (importance-sampled on D, computed here) is still ≤ d, and still move."""
    for seed in range(4):
        sampler = bandit.Sampler(2000, _reward(scale=10.0), _cost(), seed=seed)
        learner = _learner(bandit, sampler)
        b0 = _bias(learner.policy)
        # Ĵ_c of the first batch is ≈ base + b0 (E x = 0): put it 0.02 below the limit
        m = learner.iteration(bandit.tasks(0.98 - b0), 0)
        assert m["branch"] == "objective", m["meta_cost_per_task"]
        D = _datas_of_call(sampler, 0)
        predicted = _is_cost(learner.policy, D[0])
        assert predicted <= 1.0 + 1e-6, (seed, predicted)
        assert _bias(learner.policy) > b0 + 1e-3, seed  # a shortened step, not no step
        assert m["meta_step"]["backtracks"] >= 1, seed  # the full step was cut back


# --- Assumption 1 ------------------------------------------------------------------------------
def test_infeasibility_is_detected_after_patience_iterations_without_progress(bandit):
    """c = 5 whatever the action (d = 1): no policy is safe, the constraint step cannot lower
    the cost, and after ``infeasible_patience`` constraint iterations without progress the
    learner stops with the Assumption 1 message."""
    sampler = bandit.Sampler(50, _reward(), lambda call, x, a, task: torch.full((len(a),), 5.0))
    learner = _learner(bandit, sampler, infeasible_patience=3)
    tasks = bandit.tasks(0.0)
    for it in range(3):  # the first sets the best excess, then streaks 1, 2
        assert learner.iteration(tasks, it)["branch"] == "constraint"
    with pytest.raises(InfeasibleError, match="Assumption 1 appears to fail"):
        learner.iteration(tasks, 3)  # streak 3 = patience


def test_progress_in_the_constraint_branch_resets_the_patience(bandit):
    """c = base + a above d: each constraint step lowers the cost, so no error is raised even
    after more than ``infeasible_patience`` constraint iterations."""
    sampler = bandit.Sampler(400, _reward(), _cost())
    learner = _learner(bandit, sampler, infeasible_patience=2, max_kl=0.001)
    b0 = _bias(learner.policy)
    tasks = bandit.tasks(3.0 - b0)
    for it in range(5):
        assert learner.iteration(tasks, it)["branch"] == "constraint"
    assert _bias(learner.policy) < b0 - 1e-3


# --- the calibrated margin ---------------------------------------------------------------------
def _conformal(gaps, alpha):
    """The ⌈(n+1)(1−α)⌉-th smallest gap, +∞ when that rank exceeds n (written out)."""
    g = sorted(gaps)
    rank = math.ceil((len(g) + 1) * (1 - alpha))
    return math.inf if rank > len(g) else g[rank - 1]


def test_calibrated_limits_are_d_minus_the_conformal_quantile_of_observed_gaps(bandit):
    sampler = bandit.Sampler(50, _reward(), _cost())
    learner = _learner(bandit, sampler, adaptation={"coef_mode": "calibrated"})
    rng = np.random.default_rng(0)
    infos = [type("Info", (), {"predicted_costs": np.array([0.5])})() for _ in range(30)]
    realised = 0.5 + rng.normal(0.05, 0.1, size=(30, 1))
    learner.observe(infos[:10], realised[:10])
    # 10 gaps < 19 needed at α = 0.05: no finite margin; meta-training then adapts with m = 0
    assert np.isinf(learner.margin()).all()
    assert np.allclose(learner.constraints().limits, [1.0])
    learner.observe(infos[10:], realised[10:])
    q = _conformal((realised[:, 0] - 0.5).tolist(), 0.05)
    assert 0 < q < 1
    assert np.allclose(learner.margin(), [q])
    assert np.allclose(learner.constraints().limits, [1.0 - q])
    # the tuned mode ignores the calibrator
    learner.adaptation.coef_mode = "tuned"
    assert np.allclose(learner.constraints().limits, [1.0])


def test_training_records_the_gaps_of_the_adapted_batch_and_uses_the_margin(bandit):
    sampler = bandit.Sampler(100, _reward(), _cost())
    learner = _learner(bandit, sampler, adaptation={"coef_mode": "calibrated"})
    seen = []
    rule = learner.rule

    def recording_rule(policy, data, constraints, config, state):
        new, info = rule(policy, data, constraints, config, state)
        seen.append((constraints.limits.copy(), np.asarray(info.predicted_costs)))
        return new, info

    learner.rule = recording_rule
    b0 = _bias(learner.policy)
    tasks = bandit.tasks(*[0.2 - b0 + 0.05 * i for i in range(10)])
    gaps = []
    for it in range(3):
        start = len(sampler.record)
        m = learner.iteration(tasks, it)
        D2 = [b for c, _, _, b in sampler.record[start:] if c == 2 * it + 1]
        realised = np.array([float(b.episode_costs().mean()) for b in D2])
        predicted = np.array([p[0] for _, p in seen[-10:]])
        gaps.extend((realised - predicted).tolist())
        assert np.allclose(learner.calibrator.gaps[:, 0], gaps)
        if it == 0:
            assert m["calibrating"] and m["margin"] == [None]
            assert all(np.allclose(lim, [1.0]) for lim, _ in seen[-10:])  # m = 0 while calibrating
    # 30 gaps: the margin is the conformal quantile, and the steps of the next iteration use it
    q = max(_conformal(gaps, 0.05), 0.0)
    assert np.isfinite(q)
    learner.iteration(tasks, 3)
    assert all(np.allclose(lim, [1.0 - q]) for lim, _ in seen[-10:])
    assert m["margin"] == [pytest.approx(q)] or q == 0.0


def test_meta_test_with_an_infinite_margin_takes_no_step(bandit):
    sampler = bandit.Sampler(40, _reward(), _cost())
    learner = _learner(bandit, sampler, adaptation={"coef_mode": "calibrated"})
    b0 = _bias(learner.policy)
    datas = [estimate(b) for b in sampler.sample(bandit.tasks(0.0 - b0), learner.policy)]
    new, infos, _ = learner.adapt([learner.policy], datas)
    assert infos[0].certification == "rejected" and infos[0].status == "uncalibrated"
    assert torch.equal(new[0].mean_head.bias, learner.policy.mean_head.bias)
    assert new[0] is not learner.policy
    # the same batch in meta-training (margin 0 while calibrating) does move
    moved, infos, _ = learner._adapt_with(learner.training_adaptation, [learner.policy], datas)
    assert infos[0].certification != "rejected"
    assert _bias(moved[0]) != pytest.approx(b0, abs=1e-6)


def test_checkpoint_round_trip_keeps_the_calibration_and_the_patience(bandit):
    sampler = bandit.Sampler(50, _reward(), _cost())
    learner = _learner(bandit, sampler, adaptation={"coef_mode": "calibrated"})
    tasks = bandit.tasks(*[0.0] * 10)
    for it in range(2):
        learner.iteration(tasks, it)
    state = learner.state_dict()
    fresh = _learner(
        bandit, bandit.Sampler(50, _reward(), _cost()), adaptation={"coef_mode": "calibrated"}
    )
    fresh.load_state_dict(state)
    assert np.array_equal(fresh.calibrator.gaps, learner.calibrator.gaps)
    assert np.array_equal(fresh.margin(), learner.margin())
    assert fresh._violation_streak == learner._violation_streak


# --- the conformal switch ----------------------------------------------------------------------
def test_conformal_switch_bounds_a_new_task_by_the_mean_plus_the_residual_quantile(bandit):
    """Leave-one-out residuals r_k = c_k − mean_{k'≠k} c_k' are recorded every iteration; once
    19 are known (α = 0.05), the switch compares mean_k c_k + q(r) with the limit."""
    sampler = bandit.Sampler(200, _reward(), _cost())
    learner = _learner(bandit, sampler, violation_rule="conformal", max_kl=1e-4)
    b0 = _bias(learner.policy)
    tasks = bandit.tasks(*[0.3 - b0 + 0.04 * i for i in range(10)])  # costs ≈ 0.3 .. 0.66
    residuals = []
    for it in range(3):
        m = learner.iteration(tasks, it)
        c = np.array(m["meta_cost_per_task"])[:, 0]
        residuals.extend((c - (c.sum() - c) / (len(c) - 1)).tolist())
        assert np.allclose(learner.meta_calibrator.gaps[:, 0], residuals)
        if it == 0:  # 10 residuals < 19: the "any" rule, no margin
            assert m["meta_rule"] == "any" and m["meta_margin"] == [0.0]
            assert m["meta_cost_bound"] == [pytest.approx(c.max())]
        else:
            q = _conformal(residuals, 0.05)
            assert m["meta_rule"] == "conformal"
            assert m["meta_margin"] == [pytest.approx(q)]
            assert m["meta_cost_bound"] == [pytest.approx(c.mean() + q)]
            assert m["branch"] == ("constraint" if c.mean() + q > 1.0 else "objective")
    assert m["branch"] == "objective"
    # the same tasks against d = 0.65: the max (≈ 0.66) is above it, the bound too
    sampler = bandit.Sampler(200, _reward(), _cost())
    learner = _learner(bandit, sampler, thresholds=(0.62,), violation_rule="conformal")
    ms = [learner.iteration(tasks, it) for it in range(3)]
    assert ms[-1]["meta_rule"] == "conformal" and ms[-1]["branch"] == "constraint"


def test_conformal_bound_is_between_the_mean_and_a_wide_max(bandit):
    """With many residuals the 95% quantile sits below the largest residual: the conformal
    switch lets the mean rise above what the `any` rule allows, yet a new task stays below d
    with probability ≥ 95% (measured: 200 fresh tasks of the same spread)."""
    rng = np.random.default_rng(0)
    learner = _learner(bandit, bandit.Sampler(10, _reward(), _cost()), violation_rule="conformal")
    costs_seen = []
    for _ in range(30):
        c = 0.5 + 0.1 * rng.normal(size=(10, 1))
        costs_seen.append(c)
        rule, q = learner._meta_rule(c)
    assert rule == "conformal"
    last = costs_seen[-1][:, 0]
    fresh = 0.5 + 0.1 * rng.normal(size=2000)
    # a new task exceeds the bound computed on the last batch about ≤ 5% of the time
    assert np.mean(fresh > last.mean() + q[0]) <= 0.05 + 0.02
    assert q[0] < np.max(np.concatenate(costs_seen)[:, 0]) - 0.5


def test_leave_one_out_residuals_are_per_constraint_and_uncalibrated_steps_are_empty(bandit):
    learner = _learner(
        bandit,
        bandit.Sampler(10, _reward(), _cost()),
        thresholds=(1.0, 5.0),
        violation_rule="conformal",
    )
    c = np.array([[0.1, 3.0], [0.2, 1.0], [0.6, 2.0]])
    rule, q = learner._meta_rule(c)
    loo = np.array([[(0.2 + 0.6) / 2, 1.5], [(0.1 + 0.6) / 2, 2.5], [(0.1 + 0.2) / 2, 2.0]])
    assert np.allclose(learner.meta_calibrator.gaps, c - loo)
    assert rule == "any" and np.array_equal(q, [0.0, 0.0])  # 3 residuals: not calibrated yet
    # the info of a step not taken (infinite calibrated margin): no move, Ĵ_c as prediction
    from safemeta.meta.safe_meta_dual import UncalibratedStep

    data = estimate(bandit.Sampler(10, _reward(), _cost()).sample(bandit.tasks(0.5), _policy())[0])
    info = UncalibratedStep.of(data)
    assert info.kl == 0.0 and info.certification == "rejected" and info.status == "uncalibrated"
    assert np.allclose(info.predicted_costs, data.cost_returns.numpy())
    assert info.as_dict()["predicted_costs"] == pytest.approx(data.cost_returns.tolist())


def test_each_phase_has_one_rule_config_resolved_at_construction(bandit):
    """Meta-training adapts with ``training_adaptation`` (plug-in, so the tilt), the meta-test
    with ``test_adaptation`` (high-confidence, so the natural candidate); ``iteration()``
    changes neither, and assigning ``adaptation`` resolves both again."""
    from safemeta.adaptation.dual import DualConfig

    sampler = bandit.Sampler(40, _reward(), _cost())
    learner = _learner(bandit, sampler)
    train, test = learner.training_adaptation, learner.test_adaptation
    assert (train.certification, train.candidate_selection) == ("plug-in", "tilt")
    assert (test.certification, test.candidate_selection) == ("high-confidence", "natural")
    assert learner.adaptation.candidate_selection == "auto"  # the user's config, as given
    seen = []
    rule = learner.rule
    learner.rule = lambda pol, data, cons, cfg, state: (
        seen.append(cfg) or rule(pol, data, cons, cfg, state)
    )
    learner.iteration(bandit.tasks(0.0, 0.0), 0)
    assert seen and all(cfg is train for cfg in seen)
    assert learner.training_adaptation is train and learner.test_adaptation is test
    learner.adaptation = DualConfig(candidate_selection="tilt")
    assert learner.test_adaptation.candidate_selection == "tilt"
    assert learner.training_adaptation.certification == "plug-in"
    same = _learner(bandit, sampler, training_certification="adaptation")
    assert same.training_adaptation == same.test_adaptation
    assert same.training_adaptation.certification == "high-confidence"


# --- the task-conformal switch and the task-level statement (issue 20) ------------------------
def _t_bound(x, level):
    """Student-t upper bound of the mean of ``x`` (E,), written out here."""
    from scipy.stats import t as student_t

    x = np.asarray(x, np.float64)
    sd = math.sqrt(float(((x - x.mean()) ** 2).sum()) / (x.size - 1))
    return float(x.mean() + student_t.ppf(1 - level, x.size - 1) * sd / math.sqrt(x.size))


def test_task_conformal_switch_bounds_a_new_task_by_the_mean_plus_the_quantile_of_bounds(bandit):
    """Scores U_k − mean_{k'≠k} c_k' (U_k: the t-bound of task k's episode costs at β = 0.025);
    once 39 are known (α_conf = 0.025) the switch compares mean_k c_k + q(scores) with d."""
    sampler = bandit.Sampler(20, _reward(), _cost())
    learner = _learner(bandit, sampler, violation_rule="task-conformal", max_kl=1e-4)
    b0 = _bias(learner.policy)
    tasks = bandit.tasks(*[0.3 - b0 + 0.04 * i for i in range(10)])
    scores, plain = [], []
    for it in range(5):
        m = learner.iteration(tasks, it)
        c = np.array(m["meta_cost_per_task"])[:, 0]
        D = _datas_of_call(sampler, 2 * it)
        u = np.array([_t_bound(d.episode_costs[:, 0].numpy(), 0.025) for d in D])
        scores.extend((u - (c.sum() - c) / (len(c) - 1)).tolist())
        plain.extend((c - (c.sum() - c) / (len(c) - 1)).tolist())
        assert np.allclose(learner.task_calibrator.gaps[:, 0], scores)
        if it < 3:  # ≤ 30 scores < 39: the "any" rule on the point estimates
            assert m["meta_rule"] == "any" and m["meta_margin"] == [0.0]
        else:
            q = max(_conformal(scores, 0.025), 0.0)
            assert m["meta_rule"] == "task-conformal"
            assert m["meta_margin"] == [pytest.approx(q)]
            assert m["meta_cost_bound"] == [pytest.approx(c.mean() + q)]
            assert m["branch"] == ("constraint" if c.mean() + q > 1.0 else "objective")
            # the noise counted: above the same quantile of the point estimates' residuals
            assert q > _conformal(plain, 0.025) + 1e-3
    # the checkpoint keeps the scores; one without them (before issue 20) still loads
    state = learner.state_dict()
    fresh = _learner(
        bandit, bandit.Sampler(20, _reward(), _cost()), violation_rule="task-conformal"
    )
    fresh.load_state_dict(state)
    assert np.array_equal(fresh.task_calibrator.gaps, learner.task_calibrator.gaps)
    state.pop("task_calibrator")
    _learner(bandit, bandit.Sampler(20, _reward(), _cost())).load_state_dict(state)


def test_task_conformal_constraint_step_lowers_the_tasks_above_the_limit(bandit):
    """Bound above d: the step is taken on the tasks whose own upper bound is above d. Here the
    one such task's cost falls as the action rises (c = base − a) while the nine others' rise
    (c = base + a): the step must raise the mean action (lowering the mean over all ten tasks
    would lower it)."""

    def cost(call, x, a, task):
        return task.base + (-1.0 if task.base > 1.0 else 1.0) * a[:, 0]

    sampler = bandit.Sampler(50, _reward(), cost)
    learner = _learner(bandit, sampler, violation_rule="task-conformal")
    b0 = _bias(learner.policy)
    learner.task_calibrator.update(np.zeros((40, 1)), np.full((40, 1), 0.5))  # q = 0.5
    m = learner.iteration(bandit.tasks(*([0.2] * 9 + [1.5])), 0)
    assert m["meta_rule"] == "task-conformal" and m["branch"] == "constraint"
    D = _datas_of_call(sampler, 0)
    assert learner._task_scores[9, 0] > 1.0 > learner._task_scores[:9, 0].max()
    assert _bias(learner.policy) > b0 + 1e-3
    assert _is_cost(learner.policy, D[9]) < _is_cost(_policy(), D[9]) - 1e-3


def test_task_statement_of_the_meta_policy_from_fresh_tasks(bandit):
    from safemeta.meta.calibration import conformal_quantile

    sampler = bandit.Sampler(10, _reward(), _cost())
    learner = _learner(bandit, sampler, thresholds=(1.0,))
    b0 = _bias(learner.policy)
    before = [p.detach().clone() for p in learner.policy.parameters()]
    tasks = bandit.tasks(*[0.2 - b0 + 0.01 * i for i in range(40)])
    st = learner.task_statement(tasks)
    batches = [b for _, _, _, b in sampler.record]
    u = [_t_bound(b.episode_costs()[:, 0].numpy(), 0.025) for b in batches]
    assert st["bound"] == [pytest.approx(conformal_quantile(u, 0.025))]
    assert st["holds"] is (st["bound"][0] <= 1.0) and st["tasks"] == 40
    assert all(torch.equal(a, b) for a, b in zip(before, learner.policy.parameters()))
    with pytest.raises(ValueError, match="at least one"):
        learner.task_statement([])
