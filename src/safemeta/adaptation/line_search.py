"""What the trust-region rules ``cpo`` and ``crpo`` share: their common options, the inputs of
their surrogates, the Fisher matrix's subsample of states and the backtracking line search.

Both rules solve for a step x at θ_k in the trust region ½ xᵀHx ≤ δ_KL (H the Fisher matrix of
E_w KL(π_k ‖ π_θ), estimated on an evenly spaced subsample of states), then :func:`line_search`
tries θ_k + β^j x and keeps the first trial its rule's acceptance test passes (each trial's
first-order :class:`~safemeta.adaptation.pg.Diagnostics` from :func:`line_search_evaluator`).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate,
    horizon_factor,
)
from safemeta.adaptation.pg import centred_advantages, check_costs, diagnostics, sample_weights
from safemeta.config import fraction_option, option
from safemeta.policies.params import flat_params, set_flat_params


@dataclasses.dataclass
class TrustRegionOptions:
    """The options of the trust-region step that ``cpo`` and ``crpo`` share (their configs' base).

    The step x solves its sub-problem in the trust region ½ xᵀHx ≤ δ_KL (H the Fisher matrix,
    estimated on ``fisher_samples`` states, by conjugate gradient), then a backtracking line
    search tries θ_k + β^j x.
    """

    max_kl: float = option(
        0.01, "δ_KL: trust-region radius on E_w KL(π_k ‖ π_θ).", low=0.0, low_open=True
    )
    cg_iters: int = option(10, "Conjugate-gradient iterations.", low=1)
    fisher_samples: int = option(
        1024, "States (evenly spaced) on which the Fisher matrix is estimated.", low=1
    )
    fisher_damping: float = option(0.01, "Damping added to the Fisher matrix.", low=0.0)
    max_backtracks: int = option(10, "Backtracking steps of the line search.", low=0)
    backtrack_ratio: float = fraction_option(0.8, "β: shrink factor per backtrack.")


def surrogate_inputs(data: AdaptationData, constraints: ConstraintSpec, cfg):
    """What the surrogates of a trust-region step (``cpo``, ``crpo``) are made of, after
    checking one threshold per cost: ``(w, Â, Â_c, h, Ĵ_c, limits)``, the sample weights of
    ``cfg.visitation``, the advantages centred under them, the horizon factor, the cost estimate
    of ``cfg.cost_estimate`` and the limits d + δ − m."""
    check_costs(data, constraints)
    w = sample_weights(data, cfg.visitation)
    adv, cadv = centred_advantages(data, w)
    jc = cost_estimate(data, cfg.cost_estimate, cfg.ucb_confidence)
    return w, adv, cadv, horizon_factor(data), jc, constraints.limits


def fisher_subsample(data: AdaptationData, w: torch.Tensor, samples: int):
    """Evenly spaced states (at most about ``samples``) and their renormalised weights."""
    stride = max(1, data.obs.shape[0] // int(samples))
    ws = w[::stride]
    return data.obs[::stride], ws / ws.sum()


def line_search_evaluator(policy, data: AdaptationData, weights, adv, cadv, cost_returns, h):
    """``evaluate(candidate) -> Diagnostics`` of a trial policy against π_k = ``policy`` (whose
    distribution on the batch is computed once), for :func:`line_search`."""
    with torch.no_grad():
        old = policy(data.obs)

    def evaluate(candidate):
        return diagnostics(candidate, data, weights, adv, cadv, cost_returns, h, old)

    return evaluate


def within_trust_region(d, max_kl: float) -> bool:
    """Whether a trial's E_w KL(π_k ‖ π_θ) (``d.kl_old_new``) is finite and at most δ_KL."""
    return math.isfinite(d.kl_old_new) and d.kl_old_new <= max_kl


@dataclasses.dataclass(frozen=True)
class LineSearch:
    """Outcome of :func:`line_search`: the accepted policy, its diagnostics, what happened."""

    policy: object
    outcome: str
    backtracks: int
    diagnostics: object


def line_search(policy, step, accept, evaluate, max_backtracks: int, ratio: float) -> LineSearch:
    """Try θ_k + β^j·step, j = 0..max_backtracks; the first ``accept(diagnostics)`` wins.

    ``evaluate(candidate) -> diagnostics``; outcome ``accepted`` (j = 0), ``backtracked``
    (j > 0) or ``rejected`` (π_k kept: a clone with θ_k).
    """
    phi = flat_params(policy)
    new = policy.clone()
    for j in range(int(max_backtracks) + 1):
        set_flat_params(new, phi + ratio**j * step)
        diag = evaluate(new)
        if accept(diag):
            return LineSearch(new, "accepted" if j == 0 else "backtracked", j, diag)
    set_flat_params(new, phi)
    return LineSearch(new, "rejected", int(max_backtracks) + 1, evaluate(new))
