"""Tiny problems with fixed batches for the meta-gradient tests (float64, linear policies)."""

from __future__ import annotations

import pytest
import torch

from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.rollouts.estimate import AdaptationBatch


@pytest.fixture(autouse=True)
def _one_thread():
    """Small models: one intra-op thread is fastest and does not fight over shared cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def linear_policy(seed=0, obs_dim=2, act_dim=1, log_std=-0.5, hidden=()):
    """π(a|s) = N(W s + b, σ²): a linear-Gaussian policy (4 parameters for 2 → 1), float64."""
    return GaussianMLPPolicy(
        obs_dim, act_dim, hidden_sizes=hidden, init_log_std=log_std, seed=seed
    ).double()


def batch(policy, n, seed, *, cost_returns=(0.0,), cost_coef=((1.0, 0.5),), task_index=0):
    """Episodes of length 1 with actions from ``policy``; the advantages are smooth non-linear
    functions of (s, a), so that the surrogates have non-trivial Hessians:

        Â = a₀ − μ₀ + 0.3 s₀ a₀²,   Â_{c_i} = α_i (a₀ − μ₀) + β_i s₁ a₀.
    """
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, policy.obs_dim, generator=gen, dtype=torch.float64)
    with torch.no_grad():
        mean, log_std = policy(obs)
        noise = torch.randn(mean.shape, generator=gen, dtype=torch.float64)
        actions = mean + torch.exp(log_std) * noise
        logp = policy.log_prob(obs, actions)
    a, mu = actions[:, 0], mean[:, 0]
    adv = a - mu + 0.3 * obs[:, 0] * a**2
    cadv = torch.stack([al * (a - mu) + be * obs[:, 1] * a for al, be in cost_coef], 1)
    return AdaptationBatch(
        obs=obs,
        actions=actions,
        log_probs=logp,
        advantages=adv,
        cost_advantages=cadv,
        time_steps=torch.zeros(n, dtype=torch.int64),
        episode_rewards=torch.zeros(n, dtype=torch.float64),
        episode_costs=torch.tensor(cost_returns, dtype=torch.float64).expand(n, -1).clone(),
        gamma=0.99,
        lam=0.95,
        task_index=task_index,
        task_id=f"toy{task_index}",
    )


@pytest.fixture()
def toy():
    """The helpers above, as a fixture (``toy.linear_policy``, ``toy.batch``)."""
    import types

    return types.SimpleNamespace(linear_policy=linear_policy, batch=batch)
