"""Gaussian MLP policies and the analytic diagonal-Gaussian KL."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import Independent, Normal, kl_divergence

from safemeta.policies import GaussianMLPPolicy, gaussian_kl, gaussian_log_prob


def params(seed: int, n: int = 4, d: int = 3):
    g = torch.Generator().manual_seed(seed)
    mp, mq = torch.randn(n, d, generator=g), torch.randn(n, d, generator=g)
    lp, lq = 0.5 * torch.randn(n, d, generator=g), 0.5 * torch.randn(n, d, generator=g)
    return mp.double(), lp.double(), mq.double(), lq.double()


def test_gaussian_kl_matches_monte_carlo():
    mp, lp, mq, lq = params(0)
    g = torch.Generator().manual_seed(1)
    M = 200_000
    x = mp + torch.exp(lp) * torch.randn(M, *mp.shape, generator=g, dtype=torch.float64)
    log_ratio = gaussian_log_prob(mp, lp, x) - gaussian_log_prob(mq, lq, x)  # (M, N)
    mc, se = log_ratio.mean(0), log_ratio.std(0) / math.sqrt(M)
    kl = gaussian_kl(mp, lp, mq, lq)
    assert kl.shape == (4,)
    assert torch.all((kl - mc).abs() < 4 * se + 1e-3), (kl, mc, se)


def test_gaussian_kl_matches_torch_distributions_and_is_zero_on_itself():
    mp, lp, mq, lq = params(2)
    ref = kl_divergence(Independent(Normal(mp, lp.exp()), 1), Independent(Normal(mq, lq.exp()), 1))
    assert torch.allclose(gaussian_kl(mp, lp, mq, lq), ref, atol=1e-10)
    assert torch.allclose(gaussian_kl(mp, lp, mp, lp), torch.zeros(4, dtype=torch.float64))


@settings(max_examples=50, deadline=None, derandomize=True)
@given(st.integers(0, 10_000))
def test_gaussian_kl_nonnegative_and_asymmetric_formula(seed):
    mp, lp, mq, lq = params(seed, n=2, d=2)
    kl = gaussian_kl(mp, lp, mq, lq)
    assert torch.all(kl >= -1e-12)
    # one dimension by hand
    a = gaussian_kl(mp[:, :1], lp[:, :1], mq[:, :1], lq[:, :1])
    sp, sq = lp[:, 0].exp(), lq[:, 0].exp()
    hand = torch.log(sq / sp) + (sp**2 + (mp[:, 0] - mq[:, 0]) ** 2) / (2 * sq**2) - 0.5
    assert torch.allclose(a, hand, atol=1e-10)


@pytest.mark.parametrize("state_dependent", [False, True])
def test_log_prob_entropy_kl_against_torch_distributions(state_dependent):
    pol = GaussianMLPPolicy(5, 3, state_dependent_std=state_dependent, seed=3)
    with torch.no_grad():  # make the distribution state-dependent and non-trivial
        pol.mean_head.weight.normal_(generator=torch.Generator().manual_seed(0))
        if state_dependent:
            pol.log_std_head.weight.normal_(0, 0.3, generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(7, 5, generator=g)
    actions = torch.randn(7, 3, generator=g)
    mean, log_std = pol(obs)
    assert mean.shape == log_std.shape == (7, 3)
    dist = Normal(mean, log_std.exp())
    assert torch.allclose(pol.log_prob(obs, actions), dist.log_prob(actions).sum(-1), atol=1e-5)
    assert torch.allclose(pol.entropy(obs), dist.entropy().sum(-1), atol=1e-5)
    om, ol = torch.randn(7, 3, generator=g), 0.3 * torch.randn(7, 3, generator=g)
    ref = kl_divergence(Independent(dist, 1), Independent(Normal(om, ol.exp()), 1))
    assert torch.allclose(pol.kl_to(obs, om, ol), ref, atol=1e-5)
    if state_dependent:
        assert not torch.allclose(log_std[0], log_std[1])


@pytest.mark.parametrize("state_dependent", [False, True])
def test_act_is_reparameterised_with_consistent_log_probs(state_dependent):
    pol = GaussianMLPPolicy(4, 2, init_log_std=0.3, state_dependent_std=state_dependent)
    g = torch.Generator().manual_seed(0)
    obs, noise = torch.randn(6, 4, generator=g), torch.randn(6, 2, generator=g)
    actions, log_probs = pol.act(obs, noise)
    mean, log_std = pol(obs)
    assert torch.allclose(actions, mean + log_std.exp() * noise, atol=1e-6)
    assert torch.allclose(log_probs, pol.log_prob(obs, actions), atol=1e-5)
    a0, _ = pol.act(obs, torch.zeros_like(noise))
    assert torch.allclose(a0, mean)


def test_sample_uses_the_generator_and_has_the_right_moments():
    pol = GaussianMLPPolicy(3, 2, init_log_std=-1.0, seed=1)
    obs = torch.zeros(50_000, 3)
    a = pol.sample(obs, torch.Generator().manual_seed(5))
    b = pol.sample(obs, torch.Generator().manual_seed(5))
    c = pol.sample(obs, torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    mean, _ = pol(obs[:1])
    assert torch.allclose(a.mean(0), mean[0], atol=0.01)
    assert torch.allclose(a.std(0), torch.full((2,), math.exp(-1.0)), rtol=0.02)
    assert not a.requires_grad
    assert torch.equal(pol.sample(obs[:3], deterministic=True), pol(obs[:3])[0].detach())
    with pytest.raises(ValueError, match="Generator"):
        pol.sample(obs[:3])
    r = pol.rsample(obs[:3], torch.Generator().manual_seed(0))
    r.sum().backward()
    assert pol.log_std.grad is not None and pol.mean_head.bias.grad is not None


def test_initialisation_is_seeded_small_and_leaves_global_rng_alone():
    state = torch.get_rng_state()
    p1, p2, p3 = (GaussianMLPPolicy(6, 2, seed=s) for s in (0, 0, 1))
    assert torch.equal(state, torch.get_rng_state())
    for a, b in zip(p1.parameters(), p2.parameters()):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(p1.parameters(), p3.parameters()))
    obs = torch.randn(100, 6, generator=torch.Generator().manual_seed(0))
    mean, log_std = p1(obs)
    assert mean.abs().max() < 0.1
    assert torch.allclose(log_std, torch.tensor(-0.5))
    w = p1.body[0].weight  # (64, 6): orthogonal columns, gain √2
    assert torch.allclose(w.T @ w, 2.0 * torch.eye(6), atol=1e-5)
    sd = GaussianMLPPolicy(6, 2, init_log_std=-1.2, state_dependent_std=True)
    assert torch.allclose(sd(obs)[1], torch.tensor(-1.2))


def test_snapshot_does_not_alias_parameters():
    pol = GaussianMLPPolicy(3, 2)
    obs = torch.zeros(4, 3)
    with torch.no_grad():
        _, old_log_std = pol(obs)
        pol.log_std.add_(1.0)
    assert torch.allclose(old_log_std, torch.tensor(-0.5))


def test_clone_is_independent():
    pol = GaussianMLPPolicy(3, 1)
    twin = pol.clone()
    with torch.no_grad():
        twin.log_std.add_(1.0)
        twin.mean_head.bias.add_(1.0)
    assert torch.allclose(pol.log_std, torch.tensor(-0.5))
    assert torch.all(pol.mean_head.bias == 0)
    assert twin.hidden_sizes == pol.hidden_sizes and twin.obs_dim == 3


@pytest.mark.parametrize("state_dependent", [False, True])
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_stacked_actor_equals_each_policy(state_dependent, activation):
    pols = [
        GaussianMLPPolicy(
            4,
            2,
            hidden_sizes=(8, 5),
            activation=activation,
            state_dependent_std=state_dependent,
            init_log_std=-0.1 * k,
            seed=k,
        )
        for k in range(3)
    ]
    for k, p in enumerate(pols):
        with torch.no_grad():
            p.mean_head.bias.fill_(0.3 * k)
    stacked = GaussianMLPPolicy.stack_actors(pols)
    g = torch.Generator().manual_seed(0)
    obs, noise = torch.randn(3, 6, 4, generator=g), torch.randn(3, 6, 2, generator=g)
    with torch.no_grad():
        a, lp = stacked.act(obs, noise)
        for k, p in enumerate(pols):
            ak, lpk = p.act(obs[k], noise[k])
            assert torch.allclose(a[k], ak, atol=1e-5)
            assert torch.allclose(lp[k], lpk, atol=1e-5)


def test_stack_actors_refuses_mixed_architectures():
    a, b = GaussianMLPPolicy(4, 2, hidden_sizes=(8,)), GaussianMLPPolicy(4, 2, hidden_sizes=(9,))
    assert GaussianMLPPolicy.stack_actors([a, b]) is None
    assert GaussianMLPPolicy.stack_actors([a, a.clone()]) is not None


def test_bad_arguments():
    with pytest.raises(ValueError, match="activation"):
        GaussianMLPPolicy(2, 2, activation="sigmoidish")
    with pytest.raises(ValueError):
        GaussianMLPPolicy(0, 2)


def test_float32_batch_shapes():
    pol = GaussianMLPPolicy(3, 2, hidden_sizes=())
    obs = torch.from_numpy(np.ones((5, 3), dtype=np.float32))
    assert pol.log_prob(obs, torch.zeros(5, 2)).shape == (5,)
    assert pol.entropy(obs).shape == (5,)
