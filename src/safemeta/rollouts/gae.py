"""Discounted sums and generalised advantage estimation (Schulman et al., 2016), time-major.

Shapes: ``T`` steps (the horizon), ``E`` episodes; a *signal* is ``(T, E)`` (the reward) or
``(T, E, k)`` (several at once, e.g. the p costs, or reward and costs stacked). ``mask`` is
``(T, E)``: 1 while episode e is alive at step t, then 0 for the rest of the horizon (a prefix of
ones). The horizon end is terminal (no bootstrap): the returns are the truncated discounted sums
J = Σ_{t<H} γ^t r_t of method.md §1, and the critics carry a time feature so that V_t can know
how much of the horizon is left.

Computed in float64 by a linear filter along time (``scipy.signal.lfilter``), without a Python
loop over steps.
"""

from __future__ import annotations

import numpy as np
import torch


def _as_float64(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _mask_like(mask, shape: tuple[int, ...]) -> np.ndarray:
    m = _as_float64(mask)
    if m.ndim != 2 or m.shape != shape[:2]:
        raise ValueError(f"mask must have shape (T, E) = {shape[:2]}, got {m.shape}")
    if np.any(m[1:] > m[:-1]):
        raise ValueError(
            "mask must be 1 while an episode is alive and 0 after it ends (non-increasing in t)"
        )
    return m.reshape(m.shape + (1,) * (len(shape) - 2))


def _reverse_discounted_cumsum(x: np.ndarray, factor: float) -> np.ndarray:
    """y_t = Σ_{l ≥ 0} factor^l x_{t+l} along axis 0."""
    from scipy.signal import lfilter  # imported on first use: scipy.signal takes ~0.7 s to load

    y = lfilter([1.0], [1.0, -float(factor)], x[::-1], axis=0)[::-1]
    return np.ascontiguousarray(y)


def discounted_returns(signal, mask, gamma: float) -> torch.Tensor:
    """Rewards-to-go G_t = Σ_{l ≥ 0} γ^l m_{t+l} x_{t+l}; shape of ``signal``, float64.

    ``G[0]`` is each episode's discounted return J (per signal). Zero where the mask is 0.
    """
    x = _as_float64(signal)
    m = _mask_like(mask, x.shape)
    return torch.from_numpy(_reverse_discounted_cumsum(x * m, gamma) * m)


def gae(rewards, values, mask, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(γ, λ) advantages Â and λ-returns, for one signal ``(T, E)`` or k at once ``(T, E, k)``.

        δ_t = r_t + γ m_{t+1} V_{t+1} − V_t,      Â_t = Σ_{l ≥ 0} (γλ)^l δ_{t+l}   (alive steps),

    with V_H = 0 at the horizon and m_{t+1} = 0 after the last alive step (terminal). λ = 1 gives
    the Monte-Carlo return minus V_t; λ = 0 gives the TD error δ_t.

    Args:
        rewards: the signal r (reward or costs), ``(T, E)`` or ``(T, E, k)``.
        values: the critic's V(s_t) (or V_{c_i}), same shape.
        mask: ``(T, E)``, 1 while alive (see the module docstring).
        gamma: discount γ. lam: GAE λ ∈ [0, 1].

    Returns:
        ``(advantages, returns)``, float64 tensors of the signal's shape, zero on dead steps;
        ``returns = advantages + values`` on alive steps (the TD(λ) targets).
    """
    r = _as_float64(rewards)
    v = _as_float64(values)
    if v.shape != r.shape:
        raise ValueError(f"values must have the shape of rewards {r.shape}, got {v.shape}")
    m = _mask_like(mask, r.shape)
    v = v * m
    next_v = np.zeros_like(v)
    next_v[:-1] = v[1:]  # already zero past the end of each episode (masked)
    delta = (r + gamma * next_v - v) * m
    adv = _reverse_discounted_cumsum(delta, gamma * lam) * m
    return torch.from_numpy(adv), torch.from_numpy(adv + v)
