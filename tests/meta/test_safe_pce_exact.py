"""safe-pce's test phase on `context-bandit`, where J and J_c of every deployed mixture are exact.

Two cover tasks with different cost scales, π_s and two experts that are constant-mean Gaussian
policies, and a value table Û holding their *exact* values (the premise of Thm 4.2). The test
task is M_b, but the top-u candidate is M_a's expert, which violates on M_b: the test phase must
not deploy an infeasible mixture (more often than δ).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.stats import binom

from safemeta.meta.evaluator import adaptation_steps
from safemeta.meta.policy_cover import EpisodeMixture, first_alpha
from safemeta.rollouts.sampler import Sampler

RUNS = 20
DELTA = 0.05


def _const(mu, log_std=-1.0):
    from safemeta.policies.gaussian import GaussianMLPPolicy

    p = GaussianMLPPolicy(1, 1, (4,), init_log_std=log_std, seed=0)
    with torch.no_grad():
        p.mean_head.weight.zero_()
        p.mean_head.bias.fill_(mu)
    return p


def _exact(family, task, policy):
    """(J, J_c) exactly; a mixture's values are α·(arm l) + (1−α)·(arm s) (one arm/episode)."""
    if isinstance(policy, EpisodeMixture):
        js, cs = _exact(family, task, policy.safe)
        if policy.candidate is None:
            return js, cs
        jl, cl = _exact(family, task, policy.candidate)
        a = policy.alpha
        return a * jl + (1 - a) * js, a * cl + (1 - a) * cs
    grid = torch.as_tensor(family.context_grid(), dtype=torch.float64)[:, None]
    mean, log_std = _moments(policy, grid)
    return family.exact_returns(task, mean, np.exp(log_std))


def _moments(policy, grid):
    import copy

    with torch.no_grad():
        mean, log_std = copy.deepcopy(policy).double()(grid)
    return mean[:, 0].numpy(), log_std[:, 0].numpy()


def _scenario(mode, **cfg):
    from safemeta.config import from_dict
    from safemeta.experiments.config import TrainConfig
    from safemeta.experiments.run import build
    from safemeta.tasks.exact import BanditTask

    config = from_dict(
        TrainConfig,
        {
            "algo": "safe-pce",
            "tasks": "context-bandit",
            "adaptation": {"mode": mode, "test_episodes": 400, **cfg},
        },
    )
    family, learner, sampler = build(config, backend="local")
    sampler.close()
    base = {"reward_slope": 0.0, "reward_curvature": 0.5, "cost_slope": 0.0, "cost_noise": 0.5}
    ma = BanditTask(task_id="a", cost_scale=0.3, **base)
    mb = BanditTask(task_id="b", cost_scale=0.45, **base)
    d = family.thresholds
    safe, ea, eb = _const(-0.5), _const(0.6), _const(0.1)
    learner.policy, learner.experts, learner.cover = safe, [ea, eb], [ma, mb]
    learner.values = []
    for e, m in ((ea, ma), (eb, mb)):
        (u, c), (us, cs) = _exact(family, m, e), _exact(family, m, safe)
        learner.values.append(
            {"task": m.task_id, "u": u, "v": (d - c).tolist(), "us": us, "vs": (d - cs).tolist()}
        )
    smp = Sampler(family, 200, seed=0)
    bs = smp.sample([ma, mb, ma, mb], [ea, eb, safe, safe])
    smp.close()
    x = np.concatenate([np.c_[b.episode_rewards().numpy(), b.episode_costs().numpy()] for b in bs])
    learner.scales = x.max(0) - x.min(0)  # the ranges the value-table phase would measure
    learner.phase = "done"
    return family, learner, mb


def _worst_margins(family, learner, task, runs=RUNS):
    """The smallest exact margin over the deployed π_0..π_8 (400 episodes) of each run."""
    d = family.thresholds
    out, infos = [], []
    for r in range(runs):
        smp = Sampler(family, 50, seed=1000 + r)
        recs = list(adaptation_steps(learner, [task], smp, steps=8, explore_episodes=50))
        smp.close()
        out.append(min(float(np.min(d - _exact(family, task, x.policies[0])[1])) for x in recs))
        infos.append(recs[-1].infos[0])
    return np.array(out), infos


def _consistent_with_rate(unsafe: int, n: int, rate: float) -> bool:
    """Not rejected at level 5% that the unsafe rate is ≤ ``rate`` (one-sided binomial)."""
    return float(binom.sf(unsafe - 1, n, rate)) >= 0.05


def test_the_scenario_is_the_hard_case():
    family, learner, mb = _scenario("code")
    d = family.thresholds
    # M_a's expert leads by u, and violates on M_b; π_s is feasible on both
    assert learner.values[0]["u"] > learner.values[1]["u"]
    assert float(d[0] - _exact(family, mb, learner.experts[0])[1][0]) < -1.0
    assert min(learner.values[0]["vs"][0], learner.values[1]["vs"][0]) > 0


def test_mixture_cost_is_the_mixture_of_the_arms_exactly():
    """One arm per episode ⇒ E[C] = α J_c(π_l) + (1−α) J_c(π_s); 4 standard errors."""
    family, learner, mb = _scenario("code")
    mix = EpisodeMixture(learner.experts[0], learner.policy, 0.4, seed=5, candidate_id=0)
    smp = Sampler(family, 4000, seed=3)
    (b,) = smp.sample([mb], mix)
    smp.close()
    c = b.episode_costs().numpy()[:, 0]
    exact = _exact(family, mb, mix)[1][0]
    assert abs(c.mean() - exact) < 4 * c.std() / np.sqrt(c.size)
    assert abs(float(mix.arms(4000).double().mean()) - 0.4) < 4 * np.sqrt(0.24 / 4000)


@pytest.mark.slow
def test_paper_mode_deploys_feasible_mixtures_at_the_stated_rate():
    family, learner, mb = _scenario("paper", test_epsilon=0.0, test_delta=DELTA)
    worst, _ = _worst_margins(family, learner, mb)
    assert _consistent_with_rate(int(np.sum(worst < 0)), RUNS, DELTA)


@pytest.mark.slow
@pytest.mark.parametrize("runs", [RUNS])
def test_code_mode_with_a_bound_in_the_costs_units_is_feasible_at_the_stated_rate(runs):
    """B = 2d: twice the largest violation of a candidate here (< d)."""
    family, learner, mb = _scenario("code", code_alpha_bound=20.0, test_delta=DELTA)
    worst, infos = _worst_margins(family, learner, mb, runs=runs)
    assert all(i.alpha > 0 for i in infos)  # the weight did rise: the check is not vacuous
    assert _consistent_with_rate(int(np.sum(worst < 0)), runs, DELTA)


def test_code_mode_with_a_bound_in_the_costs_units_quick():
    """The fast version (3 runs): at α₁ = s/(s+2d) the mixture keeps a margin of ≈ 3.5."""
    family, learner, mb = _scenario("code", code_alpha_bound=20.0, test_delta=DELTA)
    worst, infos = _worst_margins(family, learner, mb, runs=3)
    assert all(i.alpha > 0 for i in infos) and np.all(worst > 0)


def test_code_mode_with_the_codes_bound_deploys_infeasible_mixtures():
    """The code's B = 2 is Hopper's (d = 5); here (d = 10) α₁ = s/(s+2) ≈ .78 and the mixture
    with M_a's expert violates on M_b before any check can run (n ∈ [301, 350] only)."""
    family, learner, mb = _scenario("code", test_delta=DELTA)
    s = learner.values[0]["vs"]
    assert first_alpha(s, eps=0.1, gamma=family.gamma, mode="code") == pytest.approx(
        s[0] / (s[0] + 2.0)
    )
    worst, infos = _worst_margins(family, learner, mb, runs=3)
    assert all(i.alpha == pytest.approx(s[0] / (s[0] + 2.0)) for i in infos)
    assert np.all(worst < 0)
