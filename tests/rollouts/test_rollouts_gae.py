"""GAE and discounted returns against analytic cases and a reference recursion."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safemeta.rollouts import discounted_returns, gae


def reference_gae(r, v, m, gamma, lam):
    """Textbook backward recursion over steps (slow, obviously correct)."""
    T = r.shape[0]
    adv = np.zeros_like(r)
    nxt_adv = np.zeros_like(r[0])
    for t in reversed(range(T)):
        m_next = m[t + 1] if t + 1 < T else np.zeros_like(m[0])
        v_next = v[t + 1] if t + 1 < T else np.zeros_like(v[0])
        if r.ndim == 3:
            m_next, mt = m_next[:, None], m[t][:, None]
        else:
            mt = m[t]
        delta = r[t] + gamma * m_next * v_next - v[t]
        nxt_adv = (delta + gamma * lam * m_next * nxt_adv) * mt
        adv[t] = nxt_adv
    return adv


def random_case(rng, T, E, k=None):
    shape = (T, E) if k is None else (T, E, k)
    r, v = rng.normal(size=shape), rng.normal(size=shape)
    lengths = rng.integers(1, T + 1, size=E)
    m = (np.arange(T)[:, None] < lengths[None, :]).astype(float)
    return r, v, m


def test_lambda_one_is_discounted_return_minus_value():
    rng = np.random.default_rng(0)
    r, v, m = random_case(rng, 7, 3)
    gamma = 0.9
    adv, ret = gae(r, v, m, gamma, 1.0)
    G = np.zeros_like(r)
    for e in range(3):
        n = int(m[:, e].sum())
        for t in range(n):
            G[t, e] = sum(gamma**k * r[t + k, e] for k in range(n - t))
    assert np.allclose(adv.numpy(), (G - v) * m)
    assert np.allclose(ret.numpy(), G * m)
    assert np.allclose(discounted_returns(r, m, gamma).numpy(), G)


def test_lambda_zero_is_td_error():
    rng = np.random.default_rng(1)
    r, v, m = random_case(rng, 6, 4)
    gamma = 0.8
    adv, _ = gae(r, v, m, gamma, 0.0)
    v_next = np.vstack([v[1:] * m[1:], np.zeros((1, 4))])
    assert np.allclose(adv.numpy(), (r + gamma * v_next - v) * m)


def test_hand_case_with_termination():
    # one episode alive for 2 of 3 steps; γ = 0.5, λ = 0.5
    r = np.array([[1.0], [2.0], [100.0]])
    v = np.array([[0.5], [1.0], [100.0]])
    m = np.array([[1.0], [1.0], [0.0]])
    adv, ret = gae(r, v, m, 0.5, 0.5)
    d1 = 2.0 - 1.0  # terminal after step 1: no bootstrap
    d0 = 1.0 + 0.5 * 1.0 - 0.5
    a1, a0 = d1, d0 + 0.25 * d1
    assert np.allclose(adv.numpy()[:, 0], [a0, a1, 0.0])
    assert np.allclose(ret.numpy()[:, 0], [a0 + 0.5, a1 + 1.0, 0.0])
    assert discounted_returns(r, m, 0.5).numpy()[0, 0] == pytest.approx(1.0 + 0.5 * 2.0)


def test_horizon_end_is_terminal():
    r, v = np.ones((3, 1)), np.full((3, 1), 7.0)
    adv, _ = gae(r, v, np.ones((3, 1)), 0.9, 1.0)
    G = np.array([1 + 0.9 + 0.81, 1 + 0.9, 1.0])
    assert np.allclose(adv.numpy()[:, 0], G - 7.0)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 10_000),
    T=st.integers(1, 12),
    E=st.integers(1, 4),
    k=st.sampled_from([None, 1, 3]),
    gamma=st.floats(0.0, 1.0),
    lam=st.floats(0.0, 1.0),
)
def test_matches_reference_recursion(seed, T, E, k, gamma, lam):
    r, v, m = random_case(np.random.default_rng(seed), T, E, k)
    adv, ret = gae(torch.tensor(r), torch.tensor(v), torch.tensor(m), gamma, lam)
    ref = reference_gae(r, v, m, gamma, lam)
    assert adv.shape == r.shape and adv.dtype == torch.float64
    assert np.allclose(adv.numpy(), ref, atol=1e-9)
    mm = m if k is None else m[:, :, None]
    assert np.allclose(ret.numpy(), (ref + v) * mm, atol=1e-9)


def test_bad_inputs():
    r = np.zeros((3, 2))
    with pytest.raises(ValueError, match="non-increasing"):
        gae(r, r, np.array([[1, 1], [0, 1], [1, 1]]), 0.9, 0.9)
    with pytest.raises(ValueError, match="shape"):
        gae(r, np.zeros((3, 3)), np.ones((3, 2)), 0.9, 0.9)
    with pytest.raises(ValueError, match="mask"):
        gae(r, r, np.ones((2, 2)), 0.9, 0.9)
