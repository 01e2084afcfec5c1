"""Rollouts and estimation (the ``rollouts`` layer): one sampler, one estimator, critics.

Needs the ``torch`` extra. Imports only ``safemeta.tasks`` below it; policies enter through the
:class:`Actor` protocol. Public API (kept stable):

- :class:`Sampler` (the local back-end), :class:`SamplerBackend`, :class:`Actor`,
  :class:`EpisodeBatch`;
- :func:`estimate` → :class:`AdaptationBatch` (what the adaptation rules consume), and
  :func:`held_out_td_errors` (its critic refitted on some of the episodes);
- :func:`gae`, :func:`discounted_returns`;
- critics :class:`LinearFeatureCritic` (default), :class:`MLPCritic`, :func:`make_critic`,
  protocol :class:`Critic`.

Typical use::

    sampler = Sampler(family, episodes_per_task=10, seed=0)
    batches = sampler.sample(tasks, policy)            # one EpisodeBatch per task
    data = [estimate(b, lam=0.95) for b in batches]    # AdaptationBatch per task
"""

from safemeta.errors import require

require("torch", "torch", "rollouts and estimation")

from safemeta.rollouts.batch import EpisodeBatch  # noqa: E402
from safemeta.rollouts.critics import (  # noqa: E402
    Critic,
    LinearFeatureCritic,
    MLPCritic,
    make_critic,
)
from safemeta.rollouts.estimate import AdaptationBatch, estimate, held_out_td_errors  # noqa: E402
from safemeta.rollouts.gae import discounted_returns, gae  # noqa: E402
from safemeta.rollouts.sampler import Actor, EnvCache, Sampler, SamplerBackend  # noqa: E402

__all__ = [
    "Actor",
    "AdaptationBatch",
    "Critic",
    "EnvCache",
    "EpisodeBatch",
    "LinearFeatureCritic",
    "MLPCritic",
    "Sampler",
    "SamplerBackend",
    "discounted_returns",
    "estimate",
    "gae",
    "held_out_td_errors",
    "make_critic",
]
