"""Constraint-Rectified Policy Optimization (rule ``crpo``): Xu, Liang, Lan, ICML 2021.

One step from the batch of π_k = π_θk on task τ. With Ĵ_{c_i}(π_k) the estimated costs, limits
ℓ_i = d_i + δ_i − m_i and the tolerance η:

- if some Ĵ_{c_i} > ℓ_i + η (the constraint is "rectified" first): take the most violated i (the
  largest excess relative to |ℓ_i|) and make a natural-gradient step that *decreases* its
  surrogate cost C_i(θ) = Ĵ_{c_i} + h·E_w[ρ_θ Â_{c_i}];
- otherwise a natural-gradient step that *increases* the reward surrogate L(θ) = E_w[ρ_θ Â].

The natural-gradient step is TRPO's: x = √(2δ_KL / ĝᵀH⁻¹ĝ) H⁻¹ĝ (conjugate gradient on
Fisher-vector products of E_w KL(π_k ‖ π_θ)), followed by a backtracking line search that asks for
E_w KL(π_k ‖ π_θ) ≤ δ_KL and an improvement of the chosen surrogate.

Departures from the paper: CRPO's analysis uses natural policy gradient with a fixed step size
and tabular/linear function approximation; here (as in its deep-RL experiments) the step is a
TRPO trust-region step on a Gaussian MLP, with the shared estimator's GAE advantages and the
finite-horizon factor h. With several violated constraints the paper takes any one; this takes
the most violated (deterministic).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate_option,
    register_step_rule,
    ucb_confidence_option,
    visitation_option,
    without_batched_key,
)
from safemeta.adaptation.batched import FisherSolve
from safemeta.adaptation.line_search import (
    TrustRegionOptions,
    fisher_subsample,
    line_search,
    line_search_evaluator,
    surrogate_inputs,
    within_trust_region,
)
from safemeta.adaptation.pg import (
    StepInfo,
    log_ratio,
)
from safemeta.config import option
from safemeta.policies.params import flat_grad
from safemeta.policies.trust_region import conjugate_gradient


@dataclasses.dataclass
class _Tolerance:
    """CRPO's own first option (a base class, so that it comes before the trust-region ones)."""

    tolerance: float = option(
        0.0, "η: a constraint counts as violated when Ĵ_c > limit + η (cost units).", low=0.0
    )


@dataclasses.dataclass
class CRPOConfig(TrustRegionOptions, _Tolerance):
    """Hyperparameters of the ``crpo`` step (Xu, Liang, Lan 2021)."""

    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    visitation: str = visitation_option()

    upgrade_keys = staticmethod(without_batched_key)  # the `batched` option of earlier versions


@dataclasses.dataclass(frozen=True)
class CRPOStepInfo(StepInfo):
    """Diagnostics of one ``crpo`` step.

    ``branch``: ``reward`` or ``cost``; ``constraint``: the index i of the cost step (−1 for a
    reward step); ``certification``: the line search's outcome (``accepted``, ``backtracked``,
    ``rejected``); ``kl`` = E_w KL(π_{k+1} ‖ π_k); ``predicted_costs`` (p,) the surrogate costs
    of π_{k+1}; ``predicted_objective`` E_w[ρ Â]; ``cost_returns`` Ĵ_c(π_k); ``limits`` (p,).
    """

    branch: str
    constraint: int
    certification: str
    backtracks: int
    kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    seconds: dict


def crpo_branch(cost_returns, limits, tolerance: float) -> int:
    """Which step CRPO takes: the index of the most violated constraint, or −1 (reward step).

    A constraint is violated when Ĵ_{c_i} > ℓ_i + η; among those, the largest excess relative to
    max(|ℓ_i|, 1e-8) is chosen.
    """
    jc = np.asarray(cost_returns, np.float64)
    lim = np.asarray(limits, np.float64)
    excess = jc - lim
    violated = excess > tolerance
    if not np.any(violated):
        return -1
    rel = np.where(violated, excess / np.maximum(np.abs(lim), 1e-8), -np.inf)
    return int(np.argmax(rel))


def natural_direction(fvp, grad: torch.Tensor, max_kl: float, cg_iters: int):
    """TRPO's full step √(2δ_KL / xᵀHx)·x with x = H⁻¹ grad, or None if it is not defined."""
    x = conjugate_gradient(fvp, grad, iters=cg_iters)
    return _scaled(x, fvp, max_kl)


def _scaled(x: torch.Tensor, fvp, max_kl: float):
    shs = float(x @ fvp(x))
    if not (math.isfinite(shs) and shs > 0):
        return None
    return math.sqrt(2.0 * max_kl / shs) * x


def natural_direction_gen(policy, obs, weights, damping: float, grad, max_kl: float, cg_iters):
    """:func:`natural_direction` with the Fisher matrix of ``weighted_fvp(policy, obs, weights,
    damping)``, as a step generator (the solve yielded; ``safemeta.adaptation.batched``)."""
    sol = yield FisherSolve(policy, obs, weights, damping, grad[None], cg_iters)
    return _scaled(sol.x[0], sol.fvp, max_kl)


def crpo_step_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: CRPOConfig | None = None,
    state=None,
    clock=time.perf_counter,
):
    """One CRPO step (see the module docstring) as a step generator (its Fisher solve
    yielded, see ``safemeta.adaptation.batched``); returns ``(new_policy, info)``.

    ``policy`` (π_k) is left unchanged; ``state`` is unused (the step is memoryless); ``clock``
    times the ``seconds`` diagnostics. :func:`crpo_step` runs it on one task, ``adapt_tasks``
    on every task at once (both built by ``register_step_rule``).
    """
    del state
    cfg = config or CRPOConfig()
    t0 = clock()
    w, adv, cadv, h, jc, limits = surrogate_inputs(data, constraints, cfg)
    i = crpo_branch(jc, limits, cfg.tolerance)

    params = list(policy.parameters())
    wr = w * torch.exp(log_ratio(policy, data)).to(w.dtype)
    # ascend the chosen surrogate: the reward, or minus the violated cost
    target = wr @ adv if i < 0 else -h * (wr @ cadv[:, i])
    grad = flat_grad(target, params)
    fobs, fw = fisher_subsample(data, w, cfg.fisher_samples)
    step = yield from natural_direction_gen(
        policy, fobs, fw, cfg.fisher_damping, grad, cfg.max_kl, cfg.cg_iters
    )
    t1 = clock()
    evaluate = line_search_evaluator(policy, data, w, adv, cadv, jc, h)
    base = evaluate(policy)

    def accept(d) -> bool:
        if not within_trust_region(d, cfg.max_kl):
            return False
        if i < 0:
            return d.objective > base.objective
        return bool(d.costs[i] < base.costs[i])

    if step is None:
        step = torch.zeros_like(grad)
    ls = line_search(
        policy, step.detach(), accept, evaluate, cfg.max_backtracks, cfg.backtrack_ratio
    )
    d = ls.diagnostics
    info = CRPOStepInfo(
        branch="reward" if i < 0 else "cost",
        constraint=i,
        certification=ls.outcome,
        backtracks=ls.backtracks,
        **d.predicted(),
        cost_returns=jc,
        limits=limits,
        seconds={"direction_seconds": t1 - t0, "line_search_seconds": clock() - t1},
    )
    return ls.policy, info


crpo_step = register_step_rule("crpo", crpo_step_gen, CRPOConfig)
"""Rule ``crpo``, one task: ``crpo_step(policy, data, constraints, config=None, state=None)
-> (new_policy, info)``, the step generator :func:`crpo_step_gen` run to its end (its Fisher solves
solved task after task; ``adapt_tasks`` runs many tasks in lockstep)."""
