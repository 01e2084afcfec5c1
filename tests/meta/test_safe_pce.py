"""safe-pce (Ni & Kamgarpour): the spec's checks (§6) on its pure functions and its test loop."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch

from safemeta.config import from_dict
from safemeta.errors import UserError
from safemeta.experiments.config import TrainConfig
from safemeta.meta import policy_cover as pc
from safemeta.tasks.base import default_task_distance, task_parameters

HOPPER_ALPHAS = [.152, .212, .287, .377, .476, .576, .671, .754, .821, .873, .912, .939, .959,
                 .972, .981]  # fmt: skip


# --- α schedule (Eq. 6) ------------------------------------------------------------------------


def test_code_mode_reproduces_the_hopper_alpha_list():
    got = pc.alpha_schedule(0.3585, eps=0.1, gamma=0.99, mode="code", updates=15)
    assert np.round(got, 3).tolist() == HOPPER_ALPHAS


@pytest.mark.parametrize("mode", ["code", "paper"])
@pytest.mark.parametrize("s", [0.05, 0.3585, 1.0, 3.0])
def test_closed_form_equals_recursion_and_converges(mode, s):
    kw = {"eps": 1e-4 if mode == "paper" else 0.1, "gamma": 0.5, "mode": mode}
    rec = pc.alpha_schedule(s, updates=60, **kw)
    closed = [pc.alpha_closed_form(m, s, **kw) for m in range(60)]
    np.testing.assert_allclose(rec, closed, rtol=1e-12, atol=1e-15)
    if rec[0] > 0:
        assert rec[-1] == pytest.approx(pc.alpha_limit(s, **kw), rel=1e-6)
        assert all(b >= a for a, b in zip(rec, rec[1:]))  # monotone up to the limit


def test_paper_first_alpha_formula_and_zero_when_the_slack_is_too_small():
    g, eps, s = 0.5, 1e-3, 0.8
    L = 1 / (1 - g) + 2 * g / (1 - g) ** 2
    top = s - 2 * eps * (L + 2)
    assert pc.first_alpha(s, eps=eps, gamma=g, mode="paper") == pytest.approx(
        top / (top + 2 / (1 - g))
    )
    assert pc.first_alpha(0.01, eps=0.1, gamma=g, mode="paper") == 0.0
    # p constraints: the smallest α₁ over constraints
    both = pc.first_alpha([0.8, 0.2], eps=0.0, gamma=g, mode="paper")
    assert both == pytest.approx(pc.first_alpha(0.2, eps=0.0, gamma=g, mode="paper"))


def test_union_bound_log_term():
    assert pc.log_term(100, 0.05, 1) == pytest.approx(math.log(4 * 100 / 0.05))
    assert pc.log_term(100, 0.05, 3) == pytest.approx(math.log(8 * 100 / 0.05))
    with pytest.raises(UserError, match="δ in"):
        pc.log_term(100, 1.5, 1)


def test_widths_and_two_sided_elimination():
    w = pc.interval_widths(100, mode="paper", scales=[2.0, 2.0], eps=0.0, gamma=0.5, log_k=3.0)
    np.testing.assert_allclose(w, 2.0 * math.sqrt(6.0 / 100))
    assert not pc.should_eliminate([1.0, 0.5], [1.0 + w[0] * 0.99, 0.5], w)
    assert pc.should_eliminate([1.0, 0.5], [1.0 + w[0] * 1.01, 0.5], w)  # too low a reward
    assert pc.should_eliminate([1.0, 0.5], [1.0, 0.5 - w[1] * 1.01], w)  # too high a margin
    code = pc.interval_widths(400, mode="code", scales=[200.0, 5.0], eps=0.1, gamma=0.99,
                              log_k=1.0)  # fmt: skip
    np.testing.assert_allclose(code, [math.sqrt(60000 / 400) + 28, math.sqrt(600 / 400) + 1])


# --- the cover -------------------------------------------------------------------------------


def test_greedy_cover_takes_the_largest_ball_first_and_stops():
    theta = np.array([0.0, 0.09, 0.15, 0.5, 0.52, 1.0])
    close = np.abs(theta[:, None] - theta[None, :]) <= 0.1
    assert pc.greedy_cover(close, stop_uncovered=0) == [1, 3, 5]
    assert pc.greedy_cover(close, stop_uncovered=1) == [1, 3]
    assert pc.greedy_cover(close, stop_uncovered=0, max_size=1) == [1]
    assert pc.default_cover_tasks(0.05) == math.ceil(math.log(0.05) ** 2 / 0.05**2)
    # the code's cover (2 of N₀ = 1198) fails step 4; it passes from N ≈ 10⁴ on
    assert not pc.cover_accepted(2, 1198, 0.05) and pc.cover_accepted(2, 20000, 0.05)
    assert not pc.cover_accepted(100, 20000, 0.05)


def test_default_task_distance_uses_the_real_parameters():
    from safemeta.tasks.exact import BanditTask

    a = BanditTask(task_id="a", reward_slope=0.1, cost_scale=1.0, start_seed=5)
    b = BanditTask(task_id="b", reward_slope=0.4, cost_scale=1.1, start_seed=99)
    assert default_task_distance(a, b) == pytest.approx(0.3)  # seeds and ids left out
    assert task_parameters(a).shape == (8,)  # 9 fields, one an integer seed


# --- the mixture: one draw per episode --------------------------------------------------------


class _Const:
    """An actor whose action is a constant (to see which arm acted)."""

    obs_dim, act_dim = 1, 1

    def __init__(self, value):
        self.value = value

    def act(self, obs, noise):
        n = obs.shape[0]
        return torch.full((n, 1), float(self.value)), torch.full((n,), float(self.value))


def test_candidate_episode_fraction_is_alpha_and_arms_hold_for_the_episode():
    mix = pc.EpisodeMixture(_Const(1.0), _Const(0.0), alpha=0.3, seed=7, candidate_id=0)
    obs, noise = torch.zeros(20000, 1), torch.zeros(20000, 1)
    first, _ = mix.act(obs, noise)
    again, _ = mix.act(obs + 1, noise + 1)  # a later step of the same episodes
    assert torch.equal(first, again)
    frac = float(first.mean())
    assert abs(frac - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 20000)
    assert not bool(pc.EpisodeMixture(_Const(1.0), _Const(0.0), 0.0, 1).act(obs, noise)[0].any())


# --- the test loop (Alg. 2) on a hand-made value table ------------------------------------------


def _learner(mode="code", values=None, **cfg):
    from safemeta.experiments.run import build

    config = from_dict(
        TrainConfig,
        {
            "algo": "safe-pce",
            "tasks": "context-bandit",
            "iterations": 1,
            "adaptation": {"mode": mode, "seed": 3, **cfg},
        },
    )
    _, learner, sampler = build(config, backend="local")
    sampler.close()
    learner.phase = "done"
    learner.values = values or [
        {"task": "a", "u": 5.0, "v": [1.0], "us": 1.0, "vs": [2.0]},
        {"task": "b", "u": 3.0, "v": [1.5], "us": 1.0, "vs": [2.0]},
    ]
    learner.experts = [learner.policy.clone() for _ in learner.values]
    learner.scales = np.array([10.0, 10.0])
    return learner


def _batch(rewards, margins, d=10.0):
    r = torch.as_tensor(np.asarray(rewards, np.float64))
    c = torch.as_tensor(d - np.asarray(margins, np.float64))[:, None]
    return types.SimpleNamespace(episode_rewards=r, episode_costs=c)


def test_alpha_starts_at_zero_so_the_first_episodes_run_the_safe_policy():
    learner = _learner()
    d = float(learner.thresholds[0])
    pols, infos, states = learner.adapt([learner.policy], [_batch([1.0] * 10, [2.0] * 10, d)])
    assert infos[0].alpha == 0.0 and pols[0].alpha == 0.0
    assert infos[0].candidate == 0  # the largest u
    assert not bool(pols[0].arms(10).any())  # every episode runs π_s


def test_code_mode_update_after_350_matching_episodes_then_elimination_resets():
    learner = _learner()
    d = float(learner.thresholds[0])
    state = None
    pols = [learner.policy]
    # the mixture's prediction at α = 0 is (u_s, v_s) = (1, 2): episodes that match it
    for _ in range(35):
        pols, infos, state = learner.adapt(pols, [_batch([1.0] * 10, [2.0] * 10, d)], state)
    assert infos[0].updated == 1
    assert infos[0].alpha == pytest.approx(pc.first_alpha([2.0], eps=0.1, gamma=0.99, mode="code"))
    assert state[0].rewards == [] and state[0].m == 1
    # now far outside the interval (reward 50 ≠ prediction): after 301 episodes it is removed
    alphas = []
    for _ in range(31):
        pols, infos, state = learner.adapt(pols, [_batch([50.0] * 10, [2.0] * 10, d)], state)
        alphas.append(infos[0].alpha)
        if infos[0].eliminated:
            break
    assert infos[0].eliminated == [0]
    assert infos[0].candidate == 1 and infos[0].alpha == 0.0 and state[0].m == 0
    assert state[0].rewards == []
    assert all(b <= a for a, b in zip(alphas, alphas[1:]))  # never raised while outside
    # eliminate the last one: π_s forever
    for _ in range(40):
        pols, infos, state = learner.adapt(pols, [_batch([50.0] * 10, [2.0] * 10, d)], state)
    assert infos[0].candidate is None and pols[0].candidate is None and pols[0].alpha == 0.0
    assert infos[0].output_weights["safe"] == pytest.approx(
        1 - sum(v for k, v in infos[0].output_weights.items() if k != "safe")
    )


def test_no_update_in_an_episode_where_the_check_fails_paper_mode():
    learner = _learner(mode="paper", test_epsilon=0.0, test_episodes=100)
    d = float(learner.thresholds[0])
    # a reward far from the prediction: eliminated at once, α stays 0
    pols, infos, state = learner.adapt([learner.policy], [_batch([100.0], [2.0], d)])
    assert infos[0].eliminated == [0] and infos[0].alpha == 0.0 and infos[0].updated == 0


def test_adapt_before_training_is_a_clear_error():
    learner = _learner()
    learner.phase = "experts"
    with pytest.raises(UserError, match="has not finished training"):
        learner.adapt([learner.policy], [_batch([1.0], [1.0])])


def test_config_is_validated_through_the_train_config():
    from safemeta.errors import ConfigError

    with pytest.raises(ConfigError, match="adaptation.mode"):
        from_dict(TrainConfig, {"algo": "safe-pce", "adaptation": {"mode": "nope"}})
    with pytest.raises(ConfigError, match="adaptation.expert.max_kl"):
        from_dict(TrainConfig, {"algo": "safe-pce", "adaptation": {"expert": {"max_kl": -1}}})


def test_the_cover_depends_on_the_run_seed():
    """Bug caught: the cover's sample was seeded from the first task's id ("train-0") only, so
    every run seed had the same cover."""
    from safemeta.experiments.run import build

    covers = []
    for seed in (0, 0, 1):
        config = from_dict(
            TrainConfig,
            {"algo": "safe-pce", "tasks": "context-bandit", "seed": seed,
             "adaptation": {"cover_tasks": 40, "cover_radius": 0.5}},
        )  # fmt: skip
        family, learner, sampler = build(config, backend="local")
        sampler.close()
        learner._build_cover(family.sample_train(2, seed=0))
        covers.append([pc_task_key(t) for t in learner.cover])
    assert covers[0] == covers[1] and covers[0] != covers[2]


def pc_task_key(task):
    return tuple(task_parameters(task).round(12))


def test_greedy_cover_reproduces_the_codes_hopper_cover():
    """Spec §6.6: the code's sampler (θ ~ N(.5, .1²) clipped, default_rng(1)), O_c = 1[|Δθ| <
    0.1], δ = .05. Its cover test fails at N₀ = 1198 and the code adds N₀ samples at a time; the
    cover it kept, {0.50417, 0.30448}, is the greedy cover of the first 4·N₀ = 4792 draws."""
    n0 = int(math.log(1 / 0.05) / 0.05**2)
    theta = np.clip(np.random.default_rng(1).normal(0.5, 0.1, size=4 * n0), 0.0, 1.0)
    close = np.abs(theta[:, None] - theta[None, :]) < 0.1
    cover = pc.greedy_cover(close, stop_uncovered=int(3 * 0.05 * theta.size))
    assert np.round(theta[cover], 5).tolist() == [0.50417, 0.30448]
    assert abs(theta[cover[0]] - theta[cover[1]]) > 0.1  # the chosen tasks are > ε apart


def _mixture_batches(backend: str, seeds, E=64):
    from safemeta.rollouts.backends import make_sampler
    from safemeta.tasks import make

    fam = make("context-bandit")
    tasks = fam.sample("test", 2, 0)
    assert (fam.obs_dim, fam.act_dim) == (_Const.obs_dim, _Const.act_dim)
    mixes = [pc.EpisodeMixture(_Const(0.5), _Const(-0.5), 0.5, seed=3 + i) for i in range(2)]
    out = []
    with make_sampler(fam, E, seed=1, backend=backend, workers=2) as smp:
        for s in seeds:
            out.append([b for b in smp.sample(tasks, mixes, seed=s)])
    return out


def test_mixture_arms_are_fresh_in_every_sampler_call_and_recorded_in_the_batch():
    """Issue 21's bug: the arms depended on (seed, n) only, so the evaluation episodes, the few-shot
    batch and every round of test.decide reused the same draws. Now each call draws afresh from
    its call seed; the batch records which arm acted; the same call seed gives the same arms."""
    calls = _mixture_batches("local", [10, 11, 10])
    for task in range(2):
        a, b, c = (calls[j][task] for j in range(3))
        for batch in (a, b, c):
            acted = batch.actions[0, :, 0] > 0  # the candidate's action is +0.5
            assert torch.equal(batch.actor_draws, acted)
        assert not torch.equal(a.actor_draws, b.actor_draws)
        assert torch.equal(a.actor_draws, c.actor_draws)
    # the two tasks' mixtures draw independently too
    assert not torch.equal(calls[0][0].actor_draws, calls[0][1].actor_draws)


def test_mixture_arms_are_the_same_on_the_process_back_end():
    local = _mixture_batches("local", [10, 11])
    proc = _mixture_batches("process", [10, 11])
    for a, b in zip(local, proc):
        for x, y in zip(a, b):
            assert torch.equal(x.actor_draws, y.actor_draws)
            assert torch.equal(x.actions, y.actions)
