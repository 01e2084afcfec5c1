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


# --- a scripted one-step bandit sampler (Algorithm 2 and evaluator tests) -------------------------
class BanditSampler:
    """A stand-in for the shared sampler: one-step episodes of a contextual bandit.

    Each call draws, for every task, E contexts x ~ U[−1, 1]^obs_dim and actions a ~ π(·|x) of
    that task's policy, then asks ``reward_fn(call, x, a, task)`` (E,) and
    ``cost_fn(call, x, a, task)`` (E, p) for the signals: the call index lets a test give the
    meta-policy's batch D (call 0 of an iteration) and the adapted batch D' (call 1) different
    rewards. Every call is recorded (``self.record``: (call, task, policy, batch)).
    """

    def __init__(self, episodes, reward_fn, cost_fn, *, seed=0, gamma=0.99, obs_dim=2):
        self.episodes_per_task = int(episodes)
        self.reward_fn, self.cost_fn = reward_fn, cost_fn
        self.seed, self.gamma, self.obs_dim = int(seed), float(gamma), int(obs_dim)
        self.calls = 0
        self.record: list = []
        self.backend = "bandit"

    def sample(self, tasks, policies):
        from safemeta.rollouts.batch import EpisodeBatch

        if not isinstance(policies, (list, tuple)):
            policies = [policies] * len(tasks)
        out = []
        for i, (task, pol) in enumerate(zip(tasks, policies)):
            gen = torch.Generator().manual_seed(self.seed * 100_003 + self.calls * 1009 + i)
            dtype = next(pol.parameters()).dtype
            E = self.episodes_per_task
            x = torch.rand(E, self.obs_dim, generator=gen, dtype=dtype) * 2 - 1
            with torch.no_grad():
                mean, log_std = pol(x)
                a = mean + torch.exp(log_std) * torch.randn(mean.shape, generator=gen, dtype=dtype)
                logp = pol.log_prob(x, a)
            r = torch.as_tensor(self.reward_fn(self.calls, x, a, task), dtype=torch.float64)
            c = torch.as_tensor(self.cost_fn(self.calls, x, a, task), dtype=torch.float64)
            batch = EpisodeBatch(
                obs=x[None].float(),
                actions=a[None].float(),
                log_probs=logp[None].float(),
                rewards=r.reshape(1, E),
                costs=c.reshape(1, E, -1),
                mask=torch.ones(1, E),
                task_index=i,
                task_id=getattr(task, "task_id", str(i)),
                gamma=self.gamma,
                task=task,
            )
            self.record.append((self.calls, task, pol, batch))
            out.append(batch)
        self.calls += 1
        return out

    def close(self):
        pass


def bandit_family(thresholds=(1.0,), gamma=0.99):
    """What the learners and the evaluator read from a family (thresholds d, p, γ)."""
    import types

    import numpy as np

    d = np.asarray(thresholds, dtype=np.float64)
    return types.SimpleNamespace(thresholds=d, num_costs=d.shape[0], gamma=gamma, name="bandit")


def bandit_tasks(*bases):
    """Tasks with a per-task cost offset ``base`` (tuple of p floats or one float)."""
    import types

    return [types.SimpleNamespace(task_id=f"t{i}", base=b) for i, b in enumerate(bases)]


@pytest.fixture()
def bandit():
    """The bandit helpers above (``bandit.Sampler``, ``bandit.family``, ``bandit.tasks``)."""
    import types

    return types.SimpleNamespace(
        Sampler=BanditSampler, family=bandit_family, tasks=bandit_tasks, linear_policy=linear_policy
    )
