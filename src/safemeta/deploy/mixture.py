"""A deployed per-episode mixture of policies (``safe-pce``'s π_k = α·π_l + (1−α)·π_s).

:class:`MixturePolicy` is a :class:`~safemeta.deploy.Policy` holding several component policies
and their weights. It draws **one component per episode** (call :meth:`MixturePolicy.new_episode`
at every reset; the first ``predict`` of a fresh policy draws one) and acts with it for the whole
episode: a batch of observations passed to ``predict`` belongs to the current episode. The file
written by ``save`` is a ``safemeta-policy-1`` file of class ``EpisodeMixture`` that carries each
component's own state (architecture, weights, spaces) and the weights; ``Policy.load`` reads it
back as a ``MixturePolicy`` (``torch.load(weights_only=True)`` as always).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.deploy.adapted import AdaptedPolicy
from safemeta.deploy.policy import (
    POLICY_FORMAT,
    Policy,
    _plain,
    _spaces_state,
    _torch,
    register_state_loader,
)
from safemeta.errors import UserError

MIXTURE_CLASS = "EpisodeMixture"

__all__ = ["MIXTURE_CLASS", "MixturePolicy"]


class MixturePolicy(AdaptedPolicy):
    """Components π_1..π_n with weights w (≥ 0, summing to 1), one drawn per episode.

    Args:
        components: the component :class:`Policy` objects (same observation and action sizes).
        weights: w, one per component.
        metadata: plain values (the adaptation diagnostics live under ``"adaptation"``).
        seed: seed of the policy's generator (episode draws and action noise).

    Attributes:
        components: the component policies.
        weights: w.
        episode_component: the index acting in the current episode (None before the first
            draw).
    """

    def __init__(
        self,
        components: Sequence[Policy],
        weights: Sequence[float],
        *,
        metadata: dict[str, Any] | None = None,
        seed: int = 0,
    ):
        torch = _torch()
        comps = list(components)
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if not comps or len(comps) != w.shape[0]:
            raise UserError(
                f"a mixture needs one weight per component; got {len(comps)} components and "
                f"{w.shape[0]} weights"
            )
        if np.any(w < 0) or not np.all(np.isfinite(w)) or abs(w.sum() - 1.0) > 1e-6:
            raise UserError(f"mixture weights must be >= 0 and sum to 1, got {w.tolist()}")
        first = comps[0]
        for c in comps[1:]:
            if (c.obs_dim, c.act_dim) != (first.obs_dim, first.act_dim):
                raise UserError("the components of a mixture need the same obs_dim and act_dim")
        self.components = comps
        self.weights = w / w.sum()
        self.module = first.module
        self.obs_dim, self.act_dim = first.obs_dim, first.act_dim
        self.action_low, self.action_high = first.action_low.copy(), first.action_high.copy()
        self.metadata = _plain(dict(metadata or {}))
        self._generator = torch.Generator().manual_seed(int(seed))
        self._rng = np.random.default_rng(int(seed))
        self.episode_component: int | None = None

    def new_episode(self, seed: int | None = None) -> int:
        """Draw the component of the next episode (one draw per episode); returns its index."""
        rng = self._rng if seed is None else np.random.default_rng(int(seed))
        self.episode_component = int(rng.choice(len(self.components), p=self.weights))
        return self.episode_component

    def predict(self, obs, deterministic: bool = False, seed: int | None = None) -> np.ndarray:
        """The current episode's component acts (see :meth:`Policy.predict`)."""
        if self.episode_component is None:
            self.new_episode()
        comp = self.components[self.episode_component]
        if seed is None and not deterministic:
            comp._generator = self._generator
        return comp.predict(obs, deterministic=deterministic, seed=seed)

    def export(self, path, format: str = "torchscript"):
        raise UserError(
            "a mixture policy draws a component per episode and has no single network to "
            "export; export a component instead (policy.components[i].export(path))"
        )

    def to_state(self) -> dict[str, Any]:
        return {
            "format": POLICY_FORMAT,
            "class": MIXTURE_CLASS,
            "components": [c.to_state() for c in self.components],
            "weights": self.weights.tolist(),
            "spaces": _spaces_state(self),
            "metadata": self.metadata,
        }

    @classmethod
    def from_mixture_state(cls, state: dict, *, seed: int = 0, where: str = "the policy"):
        """The :class:`MixturePolicy` of a :meth:`to_state` mapping."""
        parts = state.get("components")
        weights = state.get("weights")
        if not isinstance(parts, list) or not isinstance(weights, list) or not parts:
            raise UserError(f"{where} is a mixture without components or weights; it is corrupted")
        comps = [Policy.from_state(p, seed=seed, where=f"{where} (component {i})")
                 for i, p in enumerate(parts)]  # fmt: skip
        return cls(comps, weights, metadata=dict(state.get("metadata") or {}), seed=seed)

    @classmethod
    def from_actor(cls, actor, *, action_low, action_high, metadata, seed: int = 0):
        """The deployed form of a :class:`~safemeta.meta.policy_cover.EpisodeMixture`."""
        safe = Policy(actor.safe, action_low=action_low, action_high=action_high)
        if actor.candidate is None or actor.alpha <= 0.0:
            comps, weights = [safe], [1.0]
        else:
            cand = Policy(actor.candidate, action_low=action_low, action_high=action_high)
            comps, weights = [cand, safe], [actor.alpha, 1.0 - actor.alpha]
        meta = dict(metadata)
        meta["mixture"] = {
            "components": ["candidate", "safe"][-len(comps) :],
            "candidate": actor.candidate_id,
            "alpha": float(actor.alpha),
        }
        return cls(comps, weights, metadata=meta, seed=seed)

    def __repr__(self) -> str:
        w = ", ".join(f"{x:.3g}" for x in self.weights)
        return f"MixturePolicy(components={len(self.components)}, weights=[{w}])"


# A policy file of class EpisodeMixture reads back (``Policy.load``) as a MixturePolicy.
register_state_loader(MIXTURE_CLASS, MixturePolicy.from_mixture_state)
