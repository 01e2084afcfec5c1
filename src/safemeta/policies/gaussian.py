"""Diagonal Gaussian MLP policies π_θ(a|s) = N(μ_θ(s), diag σ_θ(s)²) and their analytic KL.

Shapes: ``N`` states, ``obs_dim`` observation size, ``act_dim`` action size. Observations are
float32 tensors of shape ``(N, obs_dim)``; everything returned per state has shape ``(N,)``.

Initialisation (deterministic, from ``seed``; the global torch RNG is neither read nor advanced):
hidden layers orthogonal with gain √2, biases zero; the mean head orthogonal with gain 0.01, so the
initial mean is ≈ 0 for every state and the initial policy is ≈ N(0, exp(init_log_std)²)
everywhere (as in CleanRL / OpenAI baselines' PPO). With ``state_dependent_std`` the log-std head
starts with zero weights and bias ``init_log_std``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU}
_FUNCTIONAL = {"tanh": torch.tanh, "relu": torch.relu, "elu": F.elu, "gelu": F.gelu}
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

#: Bounds applied to a state-dependent log-std (as in Stable-Baselines3); a state-independent
#: log-std is a free parameter and is not clamped (clamping would zero its gradient).
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def gaussian_kl(
    mean_p: torch.Tensor,
    log_std_p: torch.Tensor,
    mean_q: torch.Tensor,
    log_std_q: torch.Tensor,
) -> torch.Tensor:
    """Per-state KL(p ‖ q) of diagonal Gaussians, summed over action dimensions.

    KL = Σ_j [ log σ_q,j − log σ_p,j + (σ_p,j² + (μ_p,j − μ_q,j)²) / (2 σ_q,j²) − 1/2 ].

    Args:
        mean_p: mean of p, shape ``(N, act_dim)``.
        log_std_p: log-std of p, shape ``(N, act_dim)`` or broadcastable to it.
        mean_q: mean of q, same shape as ``mean_p``.
        log_std_q: log-std of q, same shape as ``log_std_p``.

    Returns:
        ``(N,)`` tensor of KL(p(.|s_n) ‖ q(.|s_n)) in nats; differentiable in all arguments.
    """
    var_ratio = torch.exp(2.0 * (log_std_p - log_std_q))
    mahalanobis = ((mean_p - mean_q) * torch.exp(-log_std_q)).pow(2)
    per_dim = 0.5 * (var_ratio + mahalanobis - 1.0) - (log_std_p - log_std_q)
    return per_dim.sum(-1)


def gaussian_log_prob(
    mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor
) -> torch.Tensor:
    """log N(actions; mean, diag exp(log_std)²) summed over the last dimension: shape ``(N,)``."""
    z = (actions - mean) * torch.exp(-log_std)
    return -(0.5 * z.pow(2) + log_std + _HALF_LOG_2PI).sum(-1)


class GaussianMLPPolicy(nn.Module):
    """π_θ(a|s) = N(μ_θ(s), diag σ²): an MLP mean and a (state-independent by default) log-std.

    Args:
        obs_dim: observation size.
        act_dim: action size.
        hidden_sizes: widths of the hidden layers of the mean network (and of the log-std network
            when ``state_dependent_std``; both share the body).
        activation: ``"tanh"`` (default), ``"relu"``, ``"elu"`` or ``"gelu"``.
        init_log_std: initial log σ (same for every action dimension).
        state_dependent_std: if true, log σ(s) is a linear head on the shared body, clamped to
            ``[LOG_STD_MIN, LOG_STD_MAX]``; otherwise log σ is one free parameter vector.
        seed: seed of the (deterministic) initialisation.

    Actions are not squashed or clipped: the environment clips (see ``safemeta.tasks``), and the
    log-probabilities refer to the unclipped samples.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int] = (64, 64),
        activation: str = "tanh",
        init_log_std: float = -0.5,
        state_dependent_std: bool = False,
        *,
        seed: int = 0,
    ):
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"unknown activation '{activation}'; choose one of {sorted(_ACTIVATIONS)}"
            )
        if int(obs_dim) < 1 or int(act_dim) < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {obs_dim}, {act_dim}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.activation = activation
        self.init_log_std = float(init_log_std)
        self.state_dependent_std = bool(state_dependent_std)

        gen = torch.Generator().manual_seed(int(seed))
        layers: list[nn.Module] = []
        width = self.obs_dim
        for h in self.hidden_sizes:
            layers += [_linear(width, h, math.sqrt(2.0), gen), _ACTIVATIONS[activation]()]
            width = h
        self.body = nn.Sequential(*layers)  # Linear, activation, Linear, activation, ...
        self._activation_fn = _FUNCTIONAL[activation]
        # the Linear layers of ``body`` (a plain tuple: the modules stay registered in ``body``)
        self._hidden_layers = tuple(m for m in self.body if isinstance(m, nn.Linear))
        self.mean_head = _linear(width, self.act_dim, 0.01, gen)
        if self.state_dependent_std:
            self.log_std_head = _linear(width, self.act_dim, 0.0, gen)
            with torch.no_grad():
                self.log_std_head.bias.fill_(self.init_log_std)
            self.log_std = None
        else:
            self.log_std_head = None
            self.log_std = nn.Parameter(torch.full((self.act_dim,), self.init_log_std))

    # --- distribution ---------------------------------------------------------------------
    # The distribution interface every policy class offers to the rules and learners:
    # ``forward(obs)`` returns the per-state distribution parameters (a tuple), and the two static
    # methods below evaluate log-probabilities and KLs from such tuples, so that rules never
    # assume a particular family (see also ``safemeta.policies.categorical``).
    @staticmethod
    def dist_log_prob(params: tuple[torch.Tensor, ...], actions: torch.Tensor) -> torch.Tensor:
        """log π(a_n|s_n) from ``params = forward(obs)`` = (μ, log σ), shape ``(N,)``."""
        mean, log_std = params
        return gaussian_log_prob(mean, log_std, actions)

    @staticmethod
    def dist_kl(params_p: tuple[torch.Tensor, ...], params_q: tuple[torch.Tensor, ...]):
        """Per-state KL(p ‖ q) from two parameter tuples of ``forward``, shape ``(N,)``."""
        return gaussian_kl(params_p[0], params_p[1], params_q[0], params_q[1])

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """μ_θ(s) and log σ_θ(s), both ``(N, act_dim)``, for ``obs`` of shape ``(N, obs_dim)``.

        Neither output aliases a parameter, so a snapshot stays valid when θ changes in place.
        """
        # Functional calls instead of ``self.body(obs)``: the same maths with less per-module
        # overhead, which matters for the small per-step batches of the sampler.
        h = obs
        for layer in self._hidden_layers:
            h = self._activation_fn(F.linear(h, layer.weight, layer.bias))
        mean = F.linear(h, self.mean_head.weight, self.mean_head.bias)
        if self.log_std_head is not None:
            log_std = F.linear(h, self.log_std_head.weight, self.log_std_head.bias)
            log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        else:
            # a copy, not a view: a snapshot taken under no_grad must not follow later
            # in-place updates of the parameter (e.g. the "old" policy in a line search)
            log_std = self.log_std.expand_as(mean).clone()
        return mean, log_std

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """log π_θ(a_n|s_n), shape ``(N,)``; ``actions`` of shape ``(N, act_dim)``."""
        mean, log_std = self(obs)
        return gaussian_log_prob(mean, log_std, actions)

    def entropy(self, obs: torch.Tensor) -> torch.Tensor:
        """Differential entropy H(π_θ(.|s_n)) in nats, shape ``(N,)``."""
        _, log_std = self(obs)
        return (log_std + 0.5 + _HALF_LOG_2PI).sum(-1)

    def kl_to(
        self, obs: torch.Tensor, other_mean: torch.Tensor, other_log_std: torch.Tensor
    ) -> torch.Tensor:
        """KL(π_θ(.|s_n) ‖ N(other_mean_n, diag exp(other_log_std_n)²)), shape ``(N,)``.

        With the data-collecting policy's parameters as ``other`` this is the KL(π ‖ π_φ) of the
        paper's problem (1); differentiable in θ.
        """
        mean, log_std = self(obs)
        return gaussian_kl(mean, log_std, other_mean, other_log_std)

    # --- sampling -------------------------------------------------------------------------
    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised actions a = μ(s) + σ(s)·ε and their log-probabilities.

        Args:
            obs: ``(N, obs_dim)``.
            noise: ε ~ N(0, I) of shape ``(N, act_dim)`` (zeros give the mean action).

        Returns:
            ``actions`` ``(N, act_dim)`` and ``log_probs`` ``(N,)`` = log π_θ(a_n|s_n), computed
            from ε without a second pass. This is the sampler's policy protocol
            (``safemeta.rollouts.Actor``).
        """
        mean, log_std = self(obs)
        actions = torch.addcmul(mean, torch.exp(log_std), noise)
        log_probs = -(0.5 * noise.pow(2) + log_std + _HALF_LOG_2PI).sum(-1)
        return actions, log_probs

    def sample(
        self,
        obs: torch.Tensor,
        generator: torch.Generator | None = None,
        *,
        deterministic: bool = False,
    ) -> torch.Tensor:
        """Actions a ~ π_θ(.|s), shape ``(N, act_dim)``, without gradient.

        ``generator`` is the explicit source of randomness (a fresh unseeded one is *not* made:
        pass one unless ``deterministic``, which returns the mean μ_θ(s)).
        """
        with torch.no_grad():
            return self.rsample(obs, generator, deterministic=deterministic)

    def rsample(
        self,
        obs: torch.Tensor,
        generator: torch.Generator | None = None,
        *,
        deterministic: bool = False,
    ) -> torch.Tensor:
        """Reparameterised a = μ_θ(s) + σ_θ(s)·ε, differentiable in θ; see :meth:`sample`."""
        mean, log_std = self(obs)
        if deterministic:
            return mean
        if generator is None:
            raise ValueError("pass a torch.Generator (there is no global RNG in safemeta)")
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + torch.exp(log_std) * noise

    @classmethod
    def stack_actors(cls, policies: Sequence[GaussianMLPPolicy]) -> StackedGaussianActor | None:
        """One actor for K policies of the same architecture (the sampler's fast path), or
        ``None`` if they differ. See :class:`StackedGaussianActor`."""
        if not policies or any(type(p) is not cls for p in policies):
            return None
        first = policies[0]._architecture()
        if any(p._architecture() != first for p in policies):
            return None
        return StackedGaussianActor(policies)

    def _architecture(self) -> tuple:
        return (
            self.obs_dim,
            self.act_dim,
            self.hidden_sizes,
            self.activation,
            self.state_dependent_std,
        )

    # --- copies ---------------------------------------------------------------------------
    def clone(self) -> GaussianMLPPolicy:
        """An independent deep copy (parameters, buffers and configuration)."""
        return copy.deepcopy(self)

    def extra_repr(self) -> str:
        return (
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, hidden_sizes={self.hidden_sizes}, "
            f"activation='{self.activation}', state_dependent_std={self.state_dependent_std}"
        )


class StackedGaussianActor:
    """K policies of one architecture acting at once: one batched forward (``baddbmm``) instead
    of K forwards, for the sampler when every task has its own adapted policy.

    The parameters are copied (stacked) at construction: build it after the last update and do
    not reuse it after the policies change. ``act`` takes ``obs`` of shape ``(K, n, obs_dim)``
    and ``noise`` ``(K, n, act_dim)`` (slice k for policy k) and returns actions
    ``(K, n, act_dim)`` and log-probabilities ``(K, n)``, equal (to rounding) to calling each
    policy's :meth:`GaussianMLPPolicy.act` on its slice.
    """

    def __init__(self, policies: Sequence[GaussianMLPPolicy]):
        first = policies[0]
        self.num_policies = len(policies)
        self.activation = _FUNCTIONAL[first.activation]
        self.state_dependent_std = first.state_dependent_std
        with torch.no_grad():

            def stack(get):
                return torch.stack([get(p).detach() for p in policies])

            hidden = [i for i, m in enumerate(first.body) if isinstance(m, nn.Linear)]
            self.weights = [stack(lambda p, i=i: p.body[i].weight.t()) for i in hidden]
            self.biases = [stack(lambda p, i=i: p.body[i].bias[None]) for i in hidden]
            self.mean_w = stack(lambda p: p.mean_head.weight.t())
            self.mean_b = stack(lambda p: p.mean_head.bias[None])
            if self.state_dependent_std:
                self.std_w = stack(lambda p: p.log_std_head.weight.t())
                self.std_b = stack(lambda p: p.log_std_head.bias[None])
            else:
                self.log_std = stack(lambda p: p.log_std[None])  # (K, 1, act_dim)

    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = obs
        for w, b in zip(self.weights, self.biases):
            h = self.activation(torch.baddbmm(b, h, w))
        mean = torch.baddbmm(self.mean_b, h, self.mean_w)
        if self.state_dependent_std:
            log_std = torch.baddbmm(self.std_b, h, self.std_w).clamp(LOG_STD_MIN, LOG_STD_MAX)
        else:
            log_std = self.log_std.expand_as(mean)
        actions = torch.addcmul(mean, torch.exp(log_std), noise)
        log_probs = -(0.5 * noise.pow(2) + log_std + _HALF_LOG_2PI).sum(-1)
        return actions, log_probs


def _linear(n_in: int, n_out: int, gain: float, gen: torch.Generator) -> nn.Linear:
    """An ``nn.Linear`` initialised orthogonally with ``gain`` from ``gen`` (bias 0).

    ``skip_init`` avoids the default initialisation, which would draw from the global RNG.
    """
    layer = torch.nn.utils.skip_init(nn.Linear, n_in, n_out)
    with torch.no_grad():
        if gain == 0.0:
            layer.weight.zero_()
        else:
            nn.init.orthogonal_(layer.weight, gain=gain, generator=gen)
        layer.bias.zero_()
    return layer
