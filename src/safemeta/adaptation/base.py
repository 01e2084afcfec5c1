"""What every one-step adaptation rule consumes and returns, and the registry of rules.

A rule is a pure function ``rule(policy, data, constraints, config, state) -> (new_policy, info)``:
it never touches an environment, a file or a logger. ``data`` is one task's batch, collected by
``policy`` (π_k) and estimated by the shared estimator; ``constraints`` holds d, δ and an
optional safety margin m; ``state`` carries what a rule keeps between steps on the same task
(e.g. PPO-Lagrangian's multiplier), or None.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from safemeta.errors import UserError


@dataclasses.dataclass(frozen=True)
class AdaptationData:
    """One task's batch from π_k, flat over the N alive steps of E episodes.

    Attributes:
        obs: (N, obs_dim) float32.
        actions: (N, act_dim) float32, the unclipped samples.
        log_probs: (N,) log π_k(a_n|s_n) at collection time.
        advantages: (N,) Â (reward), GAE, not normalised.
        cost_advantages: (N, p) Â_{c_i}.
        timesteps: (N,) int64, t of each sample within its episode (for the γ^t visitation).
        num_episodes: E.
        gamma: γ.
        horizon: H (episodes are truncated at H steps).
        reward_return: Ĵ(π_k), mean discounted episode reward.
        cost_returns: Ĵ_{c_i}(π_k), (p,), mean discounted episode cost.
        episode_costs: (E, p) discounted cost of each episode (for confidence bounds).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    cost_advantages: torch.Tensor
    timesteps: torch.Tensor
    num_episodes: int
    gamma: float
    horizon: int
    reward_return: float
    cost_returns: np.ndarray
    episode_costs: np.ndarray

    @property
    def num_samples(self) -> int:
        return int(self.obs.shape[0])

    @property
    def num_costs(self) -> int:
        return int(self.cost_advantages.shape[1])

    def visitation_weights(self, mode: str = "discounted") -> np.ndarray:
        """Sample weights ν_n summing to 1: γ^{t_n} (discounted visitation) or uniform, (N,)."""
        t = self.timesteps.detach().cpu().numpy().astype(np.float64)
        if mode == "discounted":
            w = np.power(self.gamma, t)
        elif mode == "uniform":
            w = np.ones_like(t)
        else:
            raise UserError(f"visitation must be 'discounted' or 'uniform', got {mode!r}")
        return w / w.sum()

    def horizon_factor(self) -> float:
        """h = (1/E) Σ_n γ^{t_n}: the factor of E_ν[A] in J(π') − J(π) ≈ h·E_ν[A].

        For full episodes of length H this is Σ_{t<H} γ^t = (1 − γ^H)/(1 − γ) (→ 1/(1−γ)).
        """
        t = self.timesteps.detach().cpu().numpy().astype(np.float64)
        return float(np.power(self.gamma, t).sum() / max(self.num_episodes, 1))

    def cost_upper_bound(self, confidence: float) -> np.ndarray:
        """One-sided upper confidence bound on J_{c_i}(π_k) over episodes (Student t), (p,)."""
        from scipy import stats

        e = self.episode_costs.shape[0]
        mean = self.episode_costs.mean(axis=0)
        if e < 2:
            return mean
        std = self.episode_costs.std(axis=0, ddof=1)
        return mean + stats.t.ppf(confidence, df=e - 1) * std / np.sqrt(e)


@dataclasses.dataclass(frozen=True)
class ConstraintSpec:
    """The constraints of one task: J_{c_i}(π) ≤ d_i (+ δ_i allowed during adaptation).

    Attributes:
        thresholds: d, shape (p,).
        violation_allowance: δ ≥ 0, shape (p,) (0: strict anytime safety).
        margin: m ≥ 0, shape (p,): a calibrated safety margin; constraints become d + δ − m.
    """

    thresholds: np.ndarray
    violation_allowance: np.ndarray
    margin: np.ndarray

    @staticmethod
    def make(thresholds, violation_allowance=0.0, margin=0.0) -> ConstraintSpec:
        d = np.asarray(thresholds, dtype=np.float64).reshape(-1)
        p = d.shape[0]

        def per(x, name):
            arr = np.asarray(x, dtype=np.float64).reshape(-1)
            if arr.shape == (1,):
                arr = np.full(p, arr[0])
            if arr.shape != (p,):
                raise UserError(
                    f"{name} must be a scalar or one value per constraint ({p}), got {arr.shape[0]}"
                )
            if np.any(arr < 0) or not np.all(np.isfinite(arr)):
                raise UserError(f"{name} must be finite and non-negative, got {arr.tolist()}")
            return arr

        return ConstraintSpec(
            d, per(violation_allowance, "violation_allowance"), per(margin, "margin")
        )

    @property
    def limits(self) -> np.ndarray:
        """d + δ − m: the right-hand side of the constraints used by the step."""
        return self.thresholds + self.violation_allowance - self.margin


Rule = Callable[..., tuple[Any, Any]]
_RULES: dict[str, tuple[Rule, type | None]] = {}


def register_rule(name: str, rule: Rule, config_cls: type | None = None) -> None:
    """Register an adaptation rule and its config dataclass under ``name``."""
    _RULES[name] = (rule, config_cls)


def get_rule(name: str) -> tuple[Rule, type | None]:
    _load()
    if name not in _RULES:
        raise UserError(f"unknown adaptation rule '{name}'; choose one of {sorted(_RULES)}")
    return _RULES[name]


def rules() -> list[str]:
    _load()
    return sorted(_RULES)


def _load() -> None:
    import importlib

    for mod in ("safemeta.adaptation.dual",):
        importlib.import_module(mod)
