"""The tabular softmax policy: analytic log-probabilities and KL, exact sampling, the stacked
actor, and the natural gradient = the closed-form tilt B/η (per-state constants aside)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safemeta.policies import TabularSoftmaxPolicy, categorical_kl, flat_grad
from safemeta.policies.trust_region import conjugate_gradient, fisher_vector_product


def np_log_softmax(z):
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def one_hot(states, n):
    out = torch.zeros(len(states), n)
    out[torch.arange(len(states)), torch.as_tensor(states)] = 1.0
    return out


@settings(derandomize=True, max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(2, 5), st.integers(0, 10_000))
def test_log_prob_and_kl_match_the_analytic_formulas(S, A, seed):
    rng = np.random.default_rng(seed)
    logits_p = rng.normal(size=(S, A)).astype(np.float32)
    logits_q = rng.normal(size=(S, A)).astype(np.float32)
    pol_p, pol_q = TabularSoftmaxPolicy(S, A, logits_p), TabularSoftmaxPolicy(S, A, logits_q)
    states = rng.integers(S, size=20)
    actions = rng.integers(A, size=20)
    obs = one_hot(states, S)
    lp = pol_p.log_prob(obs, torch.as_tensor(actions, dtype=torch.float32)[:, None])
    ref = np_log_softmax(logits_p.astype(np.float64))[states, actions]
    np.testing.assert_allclose(lp.detach().numpy(), ref, rtol=1e-5, atol=1e-5)
    kl = pol_p.dist_kl(pol_p(obs), pol_q(obs)).detach().numpy()
    a, b = np_log_softmax(logits_p.astype(np.float64)), np_log_softmax(logits_q.astype(np.float64))
    ref_kl = (np.exp(a) * (a - b)).sum(axis=1)[states]
    np.testing.assert_allclose(kl, ref_kl, rtol=1e-4, atol=1e-6)
    assert np.all(pol_p.dist_kl(pol_p(obs), pol_p(obs)).detach().numpy() == 0.0)
    ent = pol_p.entropy(obs).detach().numpy()
    np.testing.assert_allclose(ent, -(np.exp(a) * a).sum(axis=1)[states], rtol=1e-5, atol=1e-6)


def test_kl_with_a_zero_probability_action_is_finite():
    log_p = torch.tensor([[0.0, -float("inf")]])
    log_q = torch.log(torch.tensor([[0.5, 0.5]]))
    assert float(categorical_kl(log_p, log_q)) == pytest.approx(np.log(2.0))


def test_act_samples_the_policy_exactly_and_zero_noise_gives_the_mode():
    logits = np.array([[0.0, 1.0, -1.0], [2.0, 0.0, 0.5]], dtype=np.float32)
    pol = TabularSoftmaxPolicy(2, 3, logits)
    n = 200_000
    gen = torch.Generator().manual_seed(0)
    for s in range(2):
        obs = one_hot([s] * n, 2)
        with torch.no_grad():
            a, lp = pol.act(obs, torch.randn(n, 1, generator=gen))
        freq = np.bincount(a[:, 0].long().numpy(), minlength=3) / n
        probs = np.exp(np_log_softmax(logits[s].astype(np.float64)))
        # 5 standard errors of a multinomial frequency
        assert np.all(np.abs(freq - probs) < 5 * np.sqrt(probs * (1 - probs) / n))
        np.testing.assert_allclose(
            lp.numpy(), np.log(probs)[a[:, 0].long().numpy()], rtol=1e-5, atol=1e-6
        )
        a0, _ = pol.act(obs[:1], torch.zeros(1, 1))
        assert int(a0[0, 0]) == int(np.argmax(logits[s]))


def test_stacked_actor_equals_each_policy():
    rng = np.random.default_rng(3)
    pols = [TabularSoftmaxPolicy(4, 3, rng.normal(size=(4, 3))) for _ in range(5)]
    stacked = TabularSoftmaxPolicy.stack_actors(pols)
    obs = torch.stack([one_hot(rng.integers(4, size=7), 4) for _ in range(5)])
    noise = torch.randn(5, 7, 1, generator=torch.Generator().manual_seed(1))
    a, lp = stacked.act(obs, noise)
    for k, p in enumerate(pols):
        ak, lpk = p.act(obs[k], noise[k])
        assert torch.equal(a[k], ak)
        torch.testing.assert_close(lp[k], lpk)
    assert TabularSoftmaxPolicy.stack_actors([pols[0], TabularSoftmaxPolicy(3, 3)]) is None


def test_natural_gradient_is_the_closed_form_tilt():
    """F_ν⁻¹ ∇ E_ν E_π[log π_θ B/η] = B/η + per-state constants (soft policy iteration)."""
    rng = np.random.default_rng(0)
    S, A = 4, 3
    pol = TabularSoftmaxPolicy(S, A, rng.normal(size=(S, A)))
    obs = torch.eye(S)
    b = torch.as_tensor(rng.normal(size=(S, A)), dtype=torch.float32)
    probs = torch.exp(pol(obs)[0]).detach()
    # g = Σ_s ν(s) Σ_a π(a|s) ∇ log π(a|s) B(s, a) with ν uniform over the S states
    logp = pol(obs)[0]
    g = flat_grad((probs * logp * b).sum() / S, list(pol.parameters()))
    x = conjugate_gradient(fisher_vector_product(pol, obs, damping=1e-8), g, iters=60)
    step = x.reshape(S, A)
    centred = step - step.mean(dim=1, keepdim=True)
    target = b - b.mean(dim=1, keepdim=True)
    torch.testing.assert_close(centred, target, rtol=1e-3, atol=1e-3)
