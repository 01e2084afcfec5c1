"""The estimator: wiring of critics, GAE and episode statistics into the AdaptationBatch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import t as student_t

from safemeta.errors import UserError
from safemeta.policies import GaussianMLPPolicy
from safemeta.rollouts import (
    AdaptationBatch,
    EpisodeBatch,
    LinearFeatureCritic,
    Sampler,
    discounted_returns,
    estimate,
    gae,
)


def hand_batch(T=6, E=3, p=2, seed=0, gamma=0.9):
    g = torch.Generator().manual_seed(seed)
    lengths = torch.tensor([T, 2, 4][:E])
    mask = (torch.arange(T)[:, None] < lengths[None, :]).float()
    m3 = mask[..., None]
    return EpisodeBatch(
        obs=torch.randn(T, E, 2, generator=g) * m3,
        actions=torch.randn(T, E, 1, generator=g) * m3,
        log_probs=torch.randn(T, E, generator=g) * mask,
        rewards=torch.randn(T, E, generator=g, dtype=torch.float64) * mask,
        costs=torch.rand(T, E, p, generator=g, dtype=torch.float64) * m3,
        mask=mask,
        task_index=2,
        task_id="hand",
        gamma=gamma,
    )


class ZeroCritic:
    def fit(self, obs, mask, targets):
        self.k = targets.shape[-1]

    def predict(self, obs):
        return torch.zeros(*obs.shape[:2], self.k, dtype=torch.float64)


def test_zero_critic_lambda_one_gives_rewards_and_costs_to_go():
    b = hand_batch()
    est = estimate(b, lam=1.0, critic=ZeroCritic())
    assert isinstance(est, AdaptationBatch)
    N = b.num_steps
    assert est.num_samples == N == 6 + 2 + 4
    rtg = discounted_returns(b.rewards, b.mask, 0.9)
    ctg = discounted_returns(b.costs, b.mask, 0.9)
    assert torch.allclose(est.advantages.double(), b.flat(rtg), atol=1e-6)
    assert torch.allclose(est.cost_advantages.double(), b.flat(ctg), atol=1e-6)
    assert est.cost_advantages.shape == (N, 2)


def test_flat_fields_are_aligned_and_typed():
    b = hand_batch()
    est = estimate(b)
    assert torch.equal(est.obs, b.flat(b.obs)) and est.obs.dtype == torch.float32
    assert torch.equal(est.actions, b.flat(b.actions))
    assert torch.equal(est.log_probs, b.flat(b.log_probs))
    assert torch.equal(est.time_steps, b.flat(b.time_steps()))
    assert est.advantages.dtype == est.cost_advantages.dtype == torch.float32
    assert (est.task_index, est.task_id, est.gamma, est.lam) == (2, "hand", 0.9, 0.95)
    assert est.num_episodes == 3 and est.num_costs == 2


def test_advantages_are_gae_of_the_linear_critic():
    b = hand_batch(T=40, E=3)
    est = estimate(b, lam=0.7)
    signals = torch.cat([b.rewards[..., None], b.costs], dim=2)
    critic = LinearFeatureCritic()
    critic.fit(b.obs, b.mask, discounted_returns(signals, b.mask, b.gamma))
    adv, _ = gae(signals, critic.predict(b.obs), b.mask, b.gamma, 0.7)
    assert torch.allclose(est.advantages, b.flat(adv[..., 0]).float(), atol=1e-5)
    assert torch.allclose(est.cost_advantages, b.flat(adv[..., 1:]).float(), atol=1e-5)
    for key in (
        "explained_variance_reward",
        "explained_variance_cost0",
        "explained_variance_cost1",
    ):
        assert est.diagnostics[key] <= 1.0


def test_episode_returns_and_cost_returns():
    b = hand_batch()
    est = estimate(b)
    w = 0.9 ** np.arange(6)
    m = b.mask.numpy()
    er = (w[:, None] * m * b.rewards.numpy()).sum(0)
    ec = (w[:, None, None] * m[..., None] * b.costs.numpy()).sum(0)
    assert np.allclose(est.episode_rewards.numpy(), er)
    assert np.allclose(est.episode_costs.numpy(), ec)
    assert est.reward_return == pytest.approx(er.mean())
    assert np.allclose(est.cost_returns.numpy(), ec.mean(0))
    assert np.allclose(b.episode_rewards().numpy(), er)
    assert np.allclose(b.episode_costs().numpy(), ec)
    assert np.allclose(b.episode_costs(gamma=1.0).numpy(), (m[..., None] * b.costs.numpy()).sum(0))
    # an explicit γ overrides the batch's
    assert not np.allclose(estimate(b, gamma=0.5).episode_rewards.numpy(), er)


def test_cost_return_ucb():
    b = hand_batch()
    est = estimate(b)
    ec = est.episode_costs.numpy()
    q = student_t.ppf(0.9, 2)
    expected = ec.mean(0) + q * ec.std(0, ddof=1) / math.sqrt(3)
    ucb = est.cost_return_ucb(0.9)
    assert np.allclose(ucb.numpy(), expected)
    assert torch.all(ucb >= est.cost_returns)
    assert torch.all(est.cost_return_ucb(0.99) > ucb)
    with pytest.raises(UserError, match="confidence"):
        est.cost_return_ucb(1.0)
    one = estimate(hand_batch(E=1))
    with pytest.raises(UserError, match="at least 2 episodes"):
        one.cost_return_ucb()


def test_normalize_advantages_only_affects_reward_advantages():
    b = hand_batch(T=30)
    raw, norm = estimate(b), estimate(b, normalize_advantages=True)
    assert abs(float(norm.advantages.mean())) < 1e-5
    assert float(norm.advantages.std()) == pytest.approx(1.0, abs=1e-4)
    assert not torch.allclose(raw.advantages, norm.advantages)
    assert torch.equal(raw.cost_advantages, norm.cost_advantages)


def test_bad_arguments():
    b = hand_batch()
    with pytest.raises(UserError, match="gamma"):
        estimate(b, gamma=1.5)
    with pytest.raises(UserError, match="lam"):
        estimate(b, lam=-0.1)


@pytest.mark.parametrize("critic", ["linear", "mlp"])
def test_estimate_on_sampled_batches(make_family, toy_tasks, critic):
    fam = make_family(horizon=25)
    pol = GaussianMLPPolicy(4, 2, hidden_sizes=(8,))
    batches = Sampler(fam, 4, seed=0).sample(toy_tasks, pol)
    for b in batches:
        est = estimate(b, lam=0.95, critic=critic)
        assert est.obs.shape == (100, 4) and est.advantages.shape == (100,)
        assert est.cost_advantages.shape == (100, 2) and est.episode_costs.shape == (4, 2)
        assert torch.isfinite(est.advantages).all() and torch.isfinite(est.cost_advantages).all()
        assert est.gamma == fam.gamma


def test_after_puts_the_earlier_episodes_first_and_refuses_other_shapes():
    first, second = hand_batch(E=2, seed=1), hand_batch(E=3, seed=2)
    joined = second.after(first)
    assert joined.num_episodes == 5 and joined.task_id == second.task_id
    for f in ("obs", "actions", "log_probs", "rewards", "costs", "mask"):
        torch.testing.assert_close(getattr(joined, f)[:, :2], getattr(first, f))
        torch.testing.assert_close(getattr(joined, f)[:, 2:], getattr(second, f))
    torch.testing.assert_close(
        joined.episode_costs(), torch.cat([first.episode_costs(), second.episode_costs()])
    )
    with pytest.raises(ValueError, match="horizon"):
        second.after(hand_batch(T=4, E=2))
    with pytest.raises(ValueError, match="number of costs"):
        second.after(hand_batch(E=2, p=1))
