"""Value critics: the linear feature baseline is exact on linear values; the MLP learns."""

from __future__ import annotations

import pytest
import torch

from safemeta.errors import UserError
from safemeta.rollouts import Critic, LinearFeatureCritic, MLPCritic, make_critic


def data(T=30, E=5, d=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(T, E, d, generator=g)
    lengths = torch.tensor([T, T - 3, T, 10, T] * E)[:E]
    mask = (torch.arange(T)[:, None] < lengths[None, :]).float()
    return obs, mask, g


def test_linear_critic_recovers_exactly_linear_values():
    obs, mask, g = data()
    critic = LinearFeatureCritic(reg_coeff=1e-10)
    phi = critic.features(obs)  # (T, E, 2d + 4)
    assert phi.shape == (30, 5, 10)
    w = torch.randn(10, 2, generator=g, dtype=torch.float64)
    targets = phi @ w  # k = 2 value functions, exactly linear in the features
    garbage = torch.where(mask[..., None] > 0, targets, torch.full_like(targets, 1e6))
    critic.fit(obs, mask, garbage)  # dead steps must not influence the fit
    pred = critic.predict(obs)
    assert pred.shape == (30, 5, 2) and pred.dtype == torch.float64
    assert torch.allclose(pred, targets, atol=1e-6)
    assert torch.allclose(critic.coef, w, atol=1e-5)


def test_linear_features_layout_and_time_feature():
    obs = torch.tensor([[[2.0]], [[-20.0]]])  # T = 2, E = 1, d = 1
    phi = LinearFeatureCritic(obs_clip=10.0, horizon=4).features(obs)
    assert phi[0, 0].tolist() == [2.0, 4.0, 0.0, 0.0, 0.0, 1.0]
    assert phi[1, 0].tolist() == [-10.0, 100.0, 0.25, 0.0625, 0.015625, 1.0]


def test_linear_critic_is_deterministic_and_regularised():
    obs, mask, g = data(T=4, E=1, d=6)  # fewer samples than features: needs the ridge
    targets = torch.randn(4, 1, 1, generator=g, dtype=torch.float64)
    a, b = LinearFeatureCritic(), LinearFeatureCritic()
    a.fit(obs, mask, targets)
    b.fit(obs, mask, targets)
    assert torch.equal(a.predict(obs), b.predict(obs))
    assert torch.isfinite(a.predict(obs)).all()


def test_mlp_critic_fits_a_nonlinear_value_and_is_seeded():
    obs, mask, _ = data(T=50, E=8, d=2, seed=1)
    targets = (torch.sin(2 * obs[..., :1]) + obs[..., 1:] ** 2).double() * 10 + 3
    alive = mask > 0

    def mse(c):
        return float((c.predict(obs) - targets)[alive].pow(2).mean())

    c = MLPCritic(epochs=40, seed=0)
    c.fit(obs, mask, targets)
    baseline = float((targets[alive] - targets[alive].mean()).pow(2).mean())
    assert mse(c) < 0.2 * baseline
    c2 = MLPCritic(epochs=40, seed=0)
    c2.fit(obs, mask, targets)
    assert torch.equal(c.predict(obs), c2.predict(obs))
    c3, c4 = MLPCritic(epochs=1, seed=1), MLPCritic(epochs=1, seed=0)
    c3.fit(obs, mask, targets)
    c4.fit(obs, mask, targets)
    assert not torch.equal(c3.predict(obs), c4.predict(obs))


def test_make_critic():
    assert isinstance(make_critic("linear"), LinearFeatureCritic)
    assert isinstance(make_critic("mlp", epochs=2), MLPCritic)
    c = LinearFeatureCritic()
    assert make_critic(c) is c and isinstance(c, Critic)
    with pytest.raises(UserError, match="unknown critic"):
        make_critic("quadratic")
    with pytest.raises(RuntimeError, match="fit"):
        LinearFeatureCritic().predict(torch.zeros(2, 1, 1))
