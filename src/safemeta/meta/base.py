"""What every meta-learner shares: its config, its interface, and the registry.

A meta-learner owns the meta-policy π_φ and runs one meta-iteration at a time on tasks handed to
it; sampling goes through the one shared sampler, estimation through the one shared estimator,
and the adaptation at meta-test through its adaptation rule (so the evaluator is the same for all
algorithms).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

from safemeta.config import option
from safemeta.errors import UserError


@dataclasses.dataclass
class MetaConfig:
    """Outer-loop hyperparameters shared by the meta-learners."""

    max_kl: float = option(
        0.01, "Trust-region radius of the meta-policy update (mean KL).", low=0.0, low_open=True
    )
    cg_iters: int = option(10, "Conjugate-gradient iterations of the TRPO step.", low=1)
    cg_damping: float = option(0.1, "Damping of the Fisher-vector products.", low=0.0)
    line_search_steps: int = option(10, "Backtracking steps of the TRPO line search.", low=0)
    violation_rule: str = option(
        "any",
        "When the meta-policy counts as violating (Algorithm 2's switch): `any` training task's "
        "Ĵ_c above its limit, or the `mean` over tasks.",
        choices=("any", "mean"),
    )
    meta_cost_margin: float = option(
        0.3,
        "The meta-policy is kept below (1 − margin)·d on training tasks, so that it stays safe "
        "on held-out tasks (π_0 of the anytime-safety claim).",
        low=0.0,
        high=1.0,
        high_open=True,
    )
    infeasible_patience: int = option(
        50,
        "Stop with an 'Assumption 1 fails' error after this many consecutive constraint-branch "
        "iterations without lowering the meta-policy's cost.",
        low=1,
    )
    calibration_miss_rate: float = option(
        0.05,
        "α of the calibrated margin (coef_mode `calibrated`).",
        low=0.0,
        high=1.0,
        low_open=True,
        high_open=True,
    )
    calibration_window: int = option(500, "Most recent (predicted, realised) gaps kept.", low=1)


class MetaLearner(Protocol):
    """The interface of a meta-learner (see :class:`~safemeta.meta.safe_meta_dual.SafeMetaDual`)."""

    name: str
    policy: Any

    def iteration(self, tasks, iteration: int) -> dict[str, Any]:
        """One meta-iteration on ``tasks``; returns the metrics to log."""

    def adapt(self, policies, datas, state=None):
        """Adapt each task's policy from its batch: returns (new_policies, infos, state)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


_LEARNERS: dict[str, Callable[..., MetaLearner]] = {}


def register_learner(name: str, factory: Callable[..., MetaLearner]) -> None:
    _LEARNERS[name] = factory


def learners() -> list[str]:
    _load()
    return sorted(_LEARNERS)


def get_learner(name: str) -> Callable[..., MetaLearner]:
    _load()
    if name not in _LEARNERS:
        raise UserError(f"unknown algorithm '{name}'; choose one of {', '.join(sorted(_LEARNERS))}")
    return _LEARNERS[name]


def _load() -> None:
    import importlib

    for mod in (
        "safemeta.meta.safe_meta_dual",
        "safemeta.meta.maml",
        "safemeta.meta.meta_cpo",
        "safemeta.meta.meta_crpo",
    ):
        importlib.import_module(mod)
