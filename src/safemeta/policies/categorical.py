"""Tabular softmax policies for discrete actions: π_θ(a|s) = softmax(θ[s])_a.

The policy class of the tabular CMDPs of ``safemeta.tabular``, for the sample-based pipeline
(sampler → estimator → rule) on task families with one-hot observations and discrete actions
(e.g. ``safemeta.tasks.exact``). It offers the same distribution interface as
:class:`~safemeta.policies.GaussianMLPPolicy`, so every adaptation rule runs on it unchanged:

- ``forward(obs) -> (log_probs,)``: the per-state log-probabilities, ``(N, A)``, for observations
  ``(N, S)``; with one-hot observations row n is log softmax(θ[s_n]). (A non-one-hot observation
  x gives softmax(xᵀθ): the class is then the linear-softmax one; tables are the one-hot case.)
- ``dist_log_prob(params, actions)``: log π(a_n|s_n) for actions stored as floats ``(N, 1)``
  holding the action index (the sampler's action buffers are float);
- ``dist_kl(params_p, params_q)``: Σ_a p_a (log p_a − log q_a) per state, analytic.

Sampling (the sampler's :class:`~safemeta.rollouts.Actor` protocol): ``act(obs, noise)`` maps
the standard normal ε of shape ``(N, 1)`` to u = Φ(ε) ∈ (0, 1) and returns the inverse-CDF action
min{a : Σ_{b ≤ a} π(b|s) ≥ u}: exactly distributed as π(.|s), a deterministic function of (s, ε)
as the protocol asks. ε = 0 exactly (the sampler's ``deterministic=True``) gives the mode
argmax_a π(a|s) instead of the median.

The natural gradient of this class is the tabular soft policy-iteration step: for the tilt
π ∝ π_k exp(B/η) the Newton step of E_ν KL(π_θ ‖ π) at θ_k is θ_k + B/η up to per-state
constants (the closed form of method.md §2.1), which is why the ``natural`` projection of rule
``dual`` reproduces the exact tabular adaptation in the large-batch limit (tested).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

_SQRT2 = math.sqrt(2.0)


def categorical_log_prob(log_probs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log π(a_n|s_n) from per-state log-probabilities ``(N, A)`` and actions ``(N,)`` or
    ``(N, 1)`` holding action indices (floats are rounded), shape ``(N,)``."""
    idx = actions.reshape(actions.shape[0], -1)[:, 0]
    idx = torch.round(idx).to(torch.int64).clamp(0, log_probs.shape[-1] - 1)
    return log_probs.gather(-1, idx[:, None]).squeeze(-1)


def categorical_kl(log_p: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """Per-state KL(p ‖ q) = Σ_a p_a (log p_a − log q_a) from log-probabilities ``(N, A)``,
    shape ``(N,)``; differentiable in both. Actions with p_a = 0 contribute 0."""
    p = torch.exp(log_p)
    diff = torch.where(p > 0, log_p - log_q, torch.zeros_like(log_p))
    return (p * diff).sum(-1)


def _inverse_cdf(probs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Action indices ``(..., )`` from probabilities ``(..., A)`` and ε ``(..., 1)``."""
    u = 0.5 * (1.0 + torch.erf(noise[..., 0].to(probs.dtype) / _SQRT2))
    cdf = torch.cumsum(probs, dim=-1)
    idx = (cdf < u[..., None]).sum(-1)
    idx = idx.clamp(max=probs.shape[-1] - 1)
    mode = probs.argmax(-1)
    return torch.where(noise[..., 0] == 0, mode, idx)


#: widening of :meth:`TabularSoftmaxPolicy.log_ratio_bounds` (the certificate's per-sample
#: log-ratios come from float32 log-probabilities, off by ~1e-6 from the float64 table's)
LOG_RATIO_PAD = 1e-4


class TabularSoftmaxPolicy(nn.Module):
    """π_θ(a|s) = exp θ[s, a] / Σ_b exp θ[s, b] on one-hot states (a table of logits).

    Args:
        n_states: S (the observation size; observations are one-hot rows).
        n_actions: A.
        logits: initial table θ, shape ``(S, A)`` (default zeros: the uniform policy).

    ``act_dim`` is 1: an action is one float holding the index (see the module docstring).
    """

    act_dim = 1

    def __init__(self, n_states: int, n_actions: int, logits=None):
        super().__init__()
        if int(n_states) < 1 or int(n_actions) < 1:
            raise ValueError(f"n_states and n_actions must be >= 1, got {n_states}, {n_actions}")
        self.n_states, self.n_actions = int(n_states), int(n_actions)
        self.obs_dim = self.n_states
        table = torch.zeros(self.n_states, self.n_actions, dtype=torch.float32)
        if logits is not None:
            arr = torch.as_tensor(np.array(logits, dtype=np.float32))
            if arr.shape != table.shape:
                raise ValueError(f"logits must have shape {tuple(table.shape)}, got {arr.shape}")
            table = arr.clone()
        self.logits = nn.Parameter(table)

    # --- distribution interface (as GaussianMLPPolicy) -------------------------------------
    @staticmethod
    def dist_log_prob(params: tuple[torch.Tensor, ...], actions: torch.Tensor) -> torch.Tensor:
        """log π(a_n|s_n) from ``params = forward(obs)`` = (log-probabilities,), ``(N,)``."""
        return categorical_log_prob(params[0], actions)

    @staticmethod
    def dist_kl(params_p: tuple[torch.Tensor, ...], params_q: tuple[torch.Tensor, ...]):
        """Per-state KL(p ‖ q) from two parameter tuples of ``forward``, ``(N,)``."""
        return categorical_kl(params_p[0], params_q[0])

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor]:
        """``(log π(.|s_n),)``: one ``(N, A)`` tensor for ``obs`` of shape ``(N, S)``."""
        z = obs.to(self.logits.dtype) @ self.logits
        return (torch.log_softmax(z, dim=-1),)

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π_θ(a_n|s_n), ``(N,)``."""
        return categorical_log_prob(self(obs)[0], actions)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """H(π_θ(.|s_n)) in nats, ``(N,)``."""
        lp = self(obs)[0]
        return -(torch.exp(lp) * lp).sum(-1)

    def kl_to(self, obs: torch.Tensor, other_log_probs: torch.Tensor) -> torch.Tensor:
        """KL(π_θ(.|s_n) ‖ q_n) for per-state log-probabilities ``other_log_probs`` ``(N, A)``."""
        return categorical_kl(self(obs)[0], other_log_probs)

    def probs(self) -> np.ndarray:
        """The policy table π(a|s), ``(S, A)`` float64 (for exact evaluation)."""
        with torch.no_grad():
            return torch.softmax(self.logits.double(), dim=-1).numpy()

    # --- sampling -------------------------------------------------------------------------
    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions ``(N, 1)`` (float indices) and log-probabilities ``(N,)`` from ε ``(N, 1)``."""
        lp = self(obs)[0]
        idx = _inverse_cdf(torch.exp(lp), noise)
        logp = lp.gather(-1, idx[:, None]).squeeze(-1)
        return idx[:, None].to(obs.dtype), logp

    @classmethod
    def stack_actors(cls, policies: Sequence[TabularSoftmaxPolicy]):
        """One actor for K tables of the same shape (the sampler's fast path), else ``None``."""
        if not policies or any(type(p) is not cls for p in policies):
            return None
        shape = (policies[0].n_states, policies[0].n_actions)
        if any((p.n_states, p.n_actions) != shape for p in policies):
            return None
        return StackedTabularActor(policies)

    def log_ratio_bounds(self, other: TabularSoftmaxPolicy) -> tuple[float, float]:
        """[min, max] over every state s and action a of log π_self(a|s) − log π_other(a|s)
        (float64, from both tables), widened by :data:`LOG_RATIO_PAD` for the float32 rounding
        of the per-sample log-probabilities the certificate computes. min ≤ 0 ≤ max (both are
        distributions). Bounds the per-step importance ratio of *every* trajectory, visited or
        not: the certificate's importance test uses them to narrow the range of its variable.
        """
        if not isinstance(other, TabularSoftmaxPolicy) or (
            (other.n_states, other.n_actions) != (self.n_states, self.n_actions)
        ):
            raise ValueError("log_ratio_bounds needs another table of the same shape")
        with torch.no_grad():
            diff = torch.log_softmax(self.logits.double(), -1) - torch.log_softmax(
                other.logits.double(), -1
            )
        lo, hi = float(diff.min()), float(diff.max())
        return min(lo, 0.0) - LOG_RATIO_PAD, max(hi, 0.0) + LOG_RATIO_PAD

    # --- copies ---------------------------------------------------------------------------
    def clone(self) -> TabularSoftmaxPolicy:
        """An independent deep copy."""
        return copy.deepcopy(self)

    def extra_repr(self) -> str:
        return f"n_states={self.n_states}, n_actions={self.n_actions}"


class StackedTabularActor:
    """K tables acting at once: ``act`` takes ``obs`` ``(K, n, S)`` and ``noise`` ``(K, n, 1)``
    and returns actions ``(K, n, 1)`` and log-probabilities ``(K, n)``, equal to each policy's
    :meth:`TabularSoftmaxPolicy.act` on its slice. Parameters are copied at construction."""

    def __init__(self, policies: Sequence[TabularSoftmaxPolicy]):
        with torch.no_grad():
            self.logits = torch.stack([p.logits.detach().clone() for p in policies])  # (K, S, A)

    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.bmm(obs.to(self.logits.dtype), self.logits)  # (K, n, A)
        lp = torch.log_softmax(z, dim=-1)
        idx = _inverse_cdf(torch.exp(lp), noise)
        logp = lp.gather(-1, idx[..., None]).squeeze(-1)
        return idx[..., None].to(obs.dtype), logp
