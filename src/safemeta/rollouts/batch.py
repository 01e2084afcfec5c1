"""The episode batch: whole episodes of one policy on one task, time-major."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
import torch


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeBatch:
    """``E`` episodes of one policy π_k on one task τ, each ``T = horizon`` steps, time-major.

    Step t of episode e is the transition (s_t, a_t, r_t, c_t); entries after the episode ended
    (``mask == 0``) are zero and carry no information.

    Attributes:
        obs: s_t, ``(T, E, obs_dim)`` float32.
        actions: a_t, ``(T, E, act_dim)`` float32: the policy's *unclipped* samples (the
            environment clips); ``log_probs`` refer to these.
        log_probs: log π_k(a_t|s_t), ``(T, E)`` float32.
        rewards: r_τ(s_t, a_t), ``(T, E)`` float64.
        costs: c_{i,τ}(s_t, a_t), ``(T, E, p)`` float64.
        mask: ``(T, E)`` float32, 1 while the episode is alive at step t (a prefix of ones).
        task_index: position of the task in the sampler call.
        task_id: the task's id (for logs and error messages).
        gamma: the family's discount γ (the default for the discounted sums below).
        task: the task spec itself (not compared, not shown in the repr).
        cost_bounds: the family's declared per-step bounds [low_i, high_i] of every cost,
            ``(p, 2)`` float64 (set by the samplers from :attr:`TaskFamily.cost_bounds` or
            ``indicator_costs``; None when the family declares none): what the importance test
            of the high-confidence certificate needs (not compared, not shown in the repr).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    rewards: torch.Tensor
    costs: torch.Tensor
    mask: torch.Tensor
    task_index: int
    task_id: str
    gamma: float
    task: Any = dataclasses.field(default=None, repr=False)
    cost_bounds: Any = dataclasses.field(default=None, repr=False, compare=False)
    actor_draws: Any = dataclasses.field(default=None, repr=False, compare=False)
    """Per-episode draws of the actor that ran, ``(E,)``, when it makes any (the arm of each episode
    of ``safe-pce``'s mixture, True = the candidate acted); None otherwise. Set by the sampler."""

    # --- combining ------------------------------------------------------------------------
    def after(self, earlier: EpisodeBatch) -> EpisodeBatch:
        """``earlier``'s episodes followed by this batch's (same horizon and costs; the task
        fields are this batch's)."""
        if earlier.horizon != self.horizon or earlier.num_costs != self.num_costs:
            raise ValueError("batches to join need the same horizon and number of costs")
        fields = ("obs", "actions", "log_probs", "rewards", "costs", "mask")
        return dataclasses.replace(
            self, **{f: torch.cat([getattr(earlier, f), getattr(self, f)], dim=1) for f in fields}
        )

    # --- sizes ----------------------------------------------------------------------------
    @property
    def horizon(self) -> int:
        """T, the number of time steps stored per episode."""
        return int(self.mask.shape[0])

    @property
    def num_episodes(self) -> int:
        """E."""
        return int(self.mask.shape[1])

    @property
    def num_costs(self) -> int:
        """p."""
        return int(self.costs.shape[-1])

    @property
    def num_steps(self) -> int:
        """Number of alive steps N = Σ mask (the number of samples for estimation)."""
        return int(self.mask.sum())

    @property
    def alive(self) -> torch.Tensor:
        """``(T, E)`` bool: the mask as booleans."""
        return self.mask > 0

    @property
    def episode_lengths(self) -> torch.Tensor:
        """``(E,)`` int64: alive steps per episode."""
        return self.alive.sum(0)

    # --- flat views -----------------------------------------------------------------------
    @functools.cached_property
    def flat_index(self) -> torch.Tensor:
        """``(N,)`` int64: positions t·E + e of the alive entries in a flattened ``(T·E, ...)``."""
        return torch.nonzero(self.mask.reshape(-1) > 0).squeeze(1)

    def flat(self, x: torch.Tensor) -> torch.Tensor:
        """The alive entries of a time-major ``(T, E, ...)`` tensor, as ``(N, ...)``.

        Order: by time step, then episode (row-major over (t, e)); the same for every tensor,
        so ``flat(obs)[n]``, ``flat(actions)[n]`` and ``flat(log_probs)[n]`` belong together.
        (A gather with a cached index: boolean-mask indexing is much slower in torch.)
        """
        T, E = self.mask.shape
        return x.reshape(T * E, *x.shape[2:]).index_select(0, self.flat_index)

    def time_steps(self) -> torch.Tensor:
        """``(T, E)`` int64: the time index t of every entry (use ``flat`` for alive ones)."""
        t = torch.arange(self.horizon, dtype=torch.int64)
        return t[:, None].expand(self.horizon, self.num_episodes)

    # --- returns --------------------------------------------------------------------------
    def _discounted(self, x: torch.Tensor, gamma: float | None) -> torch.Tensor:
        g = self.gamma if gamma is None else float(gamma)
        w = torch.pow(
            torch.tensor(g, dtype=torch.float64), torch.arange(self.horizon, dtype=torch.float64)
        )
        m = self.mask.to(torch.float64)
        if x.dim() == 3:
            return ((w[:, None] * m)[:, :, None] * x).sum(0)
        return (w[:, None] * m * x).sum(0)

    def episode_rewards(self, gamma: float | None = None) -> torch.Tensor:
        """Discounted return Σ_t γ^t r_t of each episode, ``(E,)`` float64 (γ = ``self.gamma``
        by default; pass ``gamma=1.0`` for the undiscounted sum)."""
        return self._discounted(self.rewards, gamma)

    def episode_costs(self, gamma: float | None = None) -> torch.Tensor:
        """Discounted cost Σ_t γ^t c_{i,t} of each episode and cost, ``(E, p)`` float64."""
        return self._discounted(self.costs, gamma)


def with_family_cost_bounds(batches: list[EpisodeBatch], family) -> list[EpisodeBatch]:
    """``batches`` with ``cost_bounds`` set to the declared per-step cost bounds: the task
    spec's own ``cost_bounds`` where it has them (a per-task bound), else ``family``'s
    (:func:`safemeta.tasks.base.declared_cost_bounds`); unchanged when neither declares any."""
    from safemeta.tasks.base import declared_cost_bounds

    family_bounds = declared_cost_bounds(family)
    out = []
    for b in batches:
        own = getattr(b.task, "cost_bounds", None)
        bounds = family_bounds if own is None else np.asarray(own, np.float64).reshape(-1, 2)
        out.append(b if bounds is None else dataclasses.replace(b, cost_bounds=bounds))
    return out
