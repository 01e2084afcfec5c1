"""Adaptation rules and K-step adaptation trajectories on tabular CMDPs, evaluated exactly (the
names of :mod:`safemeta.tabular.meta`, which re-exports them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from safemeta.errors import UserError
from safemeta.tabular.adapt import (
    AdaptInfo,
    adaptation_problem,
    certified_coefs,
    solve_adaptation,
    tune_step,
)
from safemeta.tabular.cmdp import (
    Evaluation,
    TabularCMDP,
    _evaluate_unchecked,
    softmax_policy,
    validate_logits,
)

#: Tolerance of the "safe" and "monotone" checks (float rounding, not a modelling slack).
SAFETY_TOLERANCE = 1e-9

COEF_MODES = ("tuned", "certified", "fixed")
MARGIN_SCALES = ("advantage", "threshold", "none")
# --------------------------------------------------------------------------------------------
# Adaptation rules
# --------------------------------------------------------------------------------------------


def margin_scale(cmdp: TabularCMDP, evaluation: Evaluation, kind: str) -> np.ndarray:
    """Per-constraint scale σ_i (p,) of the calibrated margin m_i = q · σ_i.

    ``"threshold"`` (default): σ_i = |d_i|, so m_i is a fixed fraction of the threshold, constant
    along a trajectory and invariant to rescaling the cost; ``"advantage"``:
    σ_i = γ ‖A^{π_k}_{c_i}‖_∞ / (1−γ)², the shape of the second-order term of the
    performance-difference bound (method.md §2) with the step's KL held fixed by the KL rule
    (it changes from step to step); ``"none"``: σ_i = 1 (an absolute margin).
    """
    if kind == "advantage":
        gamma = cmdp.gamma
        return gamma * np.max(np.abs(evaluation.cost_advantages), axis=(1, 2)) / (1 - gamma) ** 2
    if kind == "threshold":
        return np.abs(cmdp.thresholds)
    if kind == "none":
        return np.ones(cmdp.n_costs)
    raise UserError(f"margin_scale must be one of {MARGIN_SCALES}, got {kind!r}")


@dataclasses.dataclass(frozen=True)
class StepRule:
    """How one adaptation step chooses (λ, λ_c) and solves problem (1).

    The three coefficient modes of method.md §2.4: ``coefs="certified"`` (the bound, recomputed
    at every step), ``coefs="tuned"`` (λ = λ_c with E_ν KL ≈ ``target_kl``) and ``"fixed"``
    (``kl_coef``, ``cost_kl_coef`` given). A positive ``margin`` q makes it the ``calibrated``
    mode: each constraint is tightened to d_i + δ_i − q · σ_i (σ from :func:`margin_scale`).
    """

    coefs: str = "tuned"
    """"tuned", "certified" or "fixed"."""
    kl_coef: float | None = None
    """λ for ``coefs="fixed"``."""
    cost_kl_coef: float | Sequence[float] | None = None
    """λ_c for ``coefs="fixed"`` (defaults to ``kl_coef``)."""
    target_kl: float = 0.03
    """The KL target of the tuned rule."""
    violation_allowance: float | Sequence[float] = 0.0
    """δ ≥ 0, scalar or (p,)."""
    margin: float = 0.0
    """q ≥ 0, the normalised calibrated margin (0: no tightening)."""
    margin_scale: str = "threshold"
    """How the margin scales per step: see :func:`margin_scale`."""
    recovery: str = "min-cost"
    """Recovery rule when the start violates a (tightened) constraint; see ``safe_adapt``."""

    def __post_init__(self) -> None:
        if self.coefs not in COEF_MODES:
            raise UserError(f"coefs must be one of {COEF_MODES}, got {self.coefs!r}")
        if self.coefs == "fixed" and self.kl_coef is None:
            raise UserError('coefs="fixed" needs kl_coef (and optionally cost_kl_coef)')
        if not (self.margin >= 0 and np.isfinite(self.margin)):
            raise UserError(f"margin must be a finite number >= 0, got {self.margin!r}")
        if self.margin_scale not in MARGIN_SCALES:
            raise UserError(f"margin_scale must be one of {MARGIN_SCALES}")

    def step(
        self, cmdp: TabularCMDP, logits, evaluation: Evaluation | None = None
    ) -> tuple[np.ndarray, AdaptInfo]:
        """One step from ``logits`` (S, A) on ``cmdp``: returns (new_logits, info)."""
        if evaluation is None:
            evaluation = _evaluate_unchecked(cmdp, softmax_policy(logits))
        problem = adaptation_problem(
            cmdp, logits, 1.0, 1.0, self.violation_allowance, evaluation=evaluation
        )
        if self.margin > 0:
            margin = self.margin * margin_scale(cmdp, evaluation, self.margin_scale)
            problem = problem.with_limits(problem.limits - margin)
        if self.coefs == "tuned":
            tuned = tune_step(problem, self.target_kl, recovery=self.recovery)
            return tuned.new_logits, tuned.info
        if self.coefs == "certified":
            lam, lam_c = certified_coefs(cmdp, logits, evaluation=evaluation)
        else:
            lam = self.kl_coef
            lam_c = self.kl_coef if self.cost_kl_coef is None else self.cost_kl_coef
        return solve_adaptation(problem.with_coefs(lam, lam_c), recovery=self.recovery)


@dataclasses.dataclass(frozen=True, eq=False)
class Trajectory:
    """K adaptation steps π_0 → π_1 → ... → π_K on one task, exactly evaluated. p costs."""

    reward_returns: np.ndarray
    """(K+1,) J(π_k)."""
    cost_returns: np.ndarray
    """(K+1, p) J_{c_i}(π_k)."""
    safe: np.ndarray
    """(K+1,) bool: J_{c_i}(π_k) ≤ d_i + 1e-9 for all i."""
    kl: np.ndarray
    """(K,) E_{ν^{π_k}} KL(π_{k+1} ‖ π_k)."""
    predicted_costs: np.ndarray
    """(K, p) U_i(π_{k+1}) predicted at step k."""
    limits: np.ndarray
    """(K, p) the right-hand sides used at step k (d + δ, minus the margin if calibrated)."""
    kl_coefs: np.ndarray
    """(K,) λ used at step k."""
    statuses: tuple[str, ...]
    """(K,) the status of each step."""
    final_logits: np.ndarray
    """(S, A) logits of π_K."""

    @property
    def monotone(self) -> np.ndarray:
        """(K,) bool: J(π_{k+1}) ≥ J(π_k) − 1e-9."""
        r = self.reward_returns
        return r[1:] >= r[:-1] - SAFETY_TOLERANCE

    @property
    def prediction_gaps(self) -> np.ndarray:
        """(K, p) J_{c_i}(π_{k+1}) − U_i(π_{k+1}): realised minus predicted surrogate cost."""
        return self.cost_returns[1:] - self.predicted_costs


def adaptation_trajectory(
    cmdp: TabularCMDP, logits, rule: StepRule, steps: int
) -> tuple[Trajectory, list[Evaluation]]:
    """Run ``steps`` adaptation steps of ``rule`` from ``logits``; returns (trajectory, evals)
    where ``evals[k]`` is the exact evaluation of π_k (k = 0..K)."""
    if steps < 0:
        raise UserError(f"steps must be >= 0, got {steps}")
    logits = validate_logits(cmdp, logits)
    ev = _evaluate_unchecked(cmdp, softmax_policy(logits))
    evals = [ev]
    infos: list[AdaptInfo] = []
    for _ in range(steps):
        logits, info = rule.step(cmdp, logits, ev)
        ev = _evaluate_unchecked(cmdp, softmax_policy(logits))
        evals.append(ev)
        infos.append(info)
    p = cmdp.n_costs
    costs = np.array([e.cost_returns for e in evals]).reshape(steps + 1, p)
    traj = Trajectory(
        reward_returns=np.array([e.reward_return for e in evals]),
        cost_returns=costs,
        safe=np.all(costs <= cmdp.thresholds + SAFETY_TOLERANCE, axis=1),
        kl=np.array([i.kl for i in infos]),
        predicted_costs=np.array([i.predicted_costs for i in infos]).reshape(steps, p),
        limits=np.array([i.limits for i in infos]).reshape(steps, p),
        kl_coefs=np.array([i.kl_coef for i in infos]),
        statuses=tuple(i.status for i in infos),
        final_logits=np.array(logits),
    )
    return traj, evals
