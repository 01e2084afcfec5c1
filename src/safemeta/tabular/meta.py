"""Exact tabular meta-learning: adaptation rules, trajectories, Algorithm 2 and meta-test.

method.md §3. The meta-policy π_φ (softmax logits φ, shape (S, A), shared by all tasks) is
trained for problem (2),

    max_φ  E_τ[ J_τ(A^s(π_φ, Λ, Δ, τ)) ]   s.t.  J_{c_i,τ}(π_φ) ≤ d_{i,τ} for every training τ, i,

by Algorithm 2 with exact evaluation: if π_φ violates a training task's constraint, a trust-region
step that decreases the violated cost; else a trust-region step along the Hessian-free
meta-gradient (eq. 6), tabular form ∂/∂φ_{s,a} = ν^{π_τ}(s) π_τ(a|s) A^{π_τ}(s,a)/(1−γ) averaged
over tasks. Meta-test runs K adaptation steps from π_φ on held-out tasks.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from safemeta.errors import UserError
from safemeta.seeding import rng as make_rng
from safemeta.tabular.adapt import AdaptInfo
from safemeta.tabular.cmdp import (
    Evaluation,
    TabularCMDP,
    _evaluate_unchecked,
    expected_kl,
    softmax_policy,
    validate_logits,
)
from safemeta.tabular.lp import min_cost, solve_constrained_optimum
from safemeta.tabular.trajectory import (  # noqa: F401 - the names of this module before the split
    COEF_MODES,
    MARGIN_SCALES,
    SAFETY_TOLERANCE,
    StepRule,
    Trajectory,
    adaptation_trajectory,
    margin_scale,
)

#: Relative tolerance on the LP's minimum cost (HiGHS' feasibility tolerance is ~1e-7).
_LP_TOL = 1e-7


# --------------------------------------------------------------------------------------------
# Gradients
# --------------------------------------------------------------------------------------------


def policy_gradient(evaluation: Evaluation, gamma: float, signal: np.ndarray | None = None):
    """∂J(π_f)/∂f(s,a) = ν^π(s) π(a|s) A^π(s,a) / (1−γ) for softmax logits f; shape (S, A).

    ``signal`` replaces A^π by another advantage (e.g. ``evaluation.cost_advantages[i]``).
    """
    adv = evaluation.advantages if signal is None else signal
    return evaluation.visitation[:, None] * evaluation.probs * adv / (1.0 - gamma)


@dataclasses.dataclass(frozen=True, eq=False)
class MetaGradient:
    """The Hessian-free meta-gradient of J_τ(A^s(π_φ)) on one task (eq. 6)."""

    gradient: np.ndarray
    """(S, A) ν^{π_τ}(s) π_τ(a|s) A^{π_τ}(s,a) / (1−γ)."""
    adapted_logits: np.ndarray
    """(S, A) logits of π_τ = A^s(π_φ)."""
    adapted: Evaluation
    """Exact evaluation of π_τ."""
    info: AdaptInfo
    """The adaptation step's info."""


def hessian_free_meta_gradient(
    cmdp: TabularCMDP, logits, rule: StepRule, evaluation: Evaluation | None = None
) -> MetaGradient:
    """Eq. (6), tabular: treat B, u*, η as constants, so ∂ logits_τ / ∂φ = I and
    ∇_φ J_τ(π_τ) = ν^{π_τ} π_τ A^{π_τ} / (1−γ) (the policy gradient at the adapted policy)."""
    new_logits, info = rule.step(cmdp, logits, evaluation)
    adapted = _evaluate_unchecked(cmdp, softmax_policy(new_logits))
    return MetaGradient(policy_gradient(adapted, cmdp.gamma), new_logits, adapted, info)


@dataclasses.dataclass(frozen=True, eq=False)
class MetaGradientCheck:
    """The Hessian-free meta-gradient against two finite-difference gradients (S, A)."""

    hessian_free: np.ndarray
    """(S, A) eq. (6)."""
    frozen_fd: np.ndarray
    """(S, A) central differences of φ ↦ J_τ(softmax(φ + B_{u*}/η_{u*})), B, u*, η frozen at φ."""
    recomputed_fd: np.ndarray
    """(S, A) central differences of φ ↦ J_τ(A^s(π_φ)), everything recomputed (the exact
    meta-gradient up to O(h²))."""
    frozen_max_error: float
    """max |hessian_free − frozen_fd|."""
    bias_relative_error: float
    """‖hessian_free − recomputed_fd‖ / ‖recomputed_fd‖ (Frobenius)."""
    bias_cosine: float
    """cos∠(hessian_free, recomputed_fd)."""
    multipliers: np.ndarray
    """(p,) u* at φ."""
    constraint_active: bool
    """u* > 0 at φ."""
    kl: float
    """E_ν KL(π_τ ‖ π_φ) of the adaptation step at φ."""
    step: float
    """The finite-difference step h."""


def meta_gradient_check(
    cmdp: TabularCMDP,
    logits,
    kl_coef: float,
    cost_kl_coef,
    violation_allowance=0.0,
    *,
    step: float = 1e-5,
) -> MetaGradientCheck:
    """Compare eq. (6) with frozen and fully recomputed central finite differences (h = step).

    The coefficients (λ, λ_c) are fixed (not re-tuned per φ), so the recomputed map
    φ ↦ A^s(π_φ) is the one eq. (6) approximates: its only dropped terms are ∇_φ A^{π_φ},
    ∇_φ A^{π_φ}_c and ∇_φ u* (and ∇_φ ν^{π_φ} inside the dual).
    """
    logits = validate_logits(cmdp, logits)
    rule = StepRule(
        coefs="fixed",
        kl_coef=kl_coef,
        cost_kl_coef=cost_kl_coef,
        violation_allowance=violation_allowance,
    )
    mg = hessian_free_meta_gradient(cmdp, logits, rule)
    tilt = mg.adapted_logits - logits

    def frozen(phi):
        return _evaluate_unchecked(cmdp, softmax_policy(phi + tilt)).reward_return

    def recomputed(phi):
        new_logits, _ = rule.step(cmdp, phi)
        return _evaluate_unchecked(cmdp, softmax_policy(new_logits)).reward_return

    fd_frozen = np.zeros_like(logits)
    fd_full = np.zeros_like(logits)
    for idx in np.ndindex(*logits.shape):
        e = np.zeros_like(logits)
        e[idx] = step
        fd_frozen[idx] = (frozen(logits + e) - frozen(logits - e)) / (2 * step)
        fd_full[idx] = (recomputed(logits + e) - recomputed(logits - e)) / (2 * step)
    hf = mg.gradient
    norm_full = float(np.linalg.norm(fd_full))
    denom = float(np.linalg.norm(hf)) * norm_full
    return MetaGradientCheck(
        hessian_free=hf,
        frozen_fd=fd_frozen,
        recomputed_fd=fd_full,
        frozen_max_error=float(np.max(np.abs(hf - fd_frozen))),
        bias_relative_error=float(np.linalg.norm(hf - fd_full) / norm_full) if norm_full else 0.0,
        bias_cosine=float(np.sum(hf * fd_full) / denom) if denom else 1.0,
        multipliers=mg.info.multipliers,
        constraint_active=bool(np.any(mg.info.multipliers > 0)),
        kl=mg.info.kl,
        step=step,
    )


# --------------------------------------------------------------------------------------------
# Algorithm 2: exact meta-training
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MetaTrainConfig:
    """Hyperparameters of exact tabular meta-training (Algorithm 2)."""

    iterations: int = 60
    """T, the number of meta-iterations."""
    tasks_per_iteration: int | None = None
    """Tasks sampled per iteration (None: every training task, a deterministic full batch)."""
    max_kl: float = 0.02
    """Trust region of the outer step: E_ν̄ KL(π_φ' ‖ π_φ) ≤ max_kl (ν̄: mean visitation of π_φ)."""
    backtrack: float = 0.5
    """Line-search shrink factor."""
    max_backtracks: int = 12
    """Line-search trials per iteration."""
    fisher_damping: float = 1e-3
    """Damping of the per-state Fisher blocks (relative to max ν̄ / A)."""
    violation_rule: str = "any"
    """"any": the constraint branch runs if any sampled task violates any constraint;
    "mean": if the task-mean of J_{c_i} − d_i is positive for some i."""
    violation_tolerance: float = 1e-9
    """A task violates constraint i when J_{c_i}(π_φ) > d_i + tolerance."""
    safe_line_search: bool = False
    """Reward branch: accept only steps that keep π_φ safe on the sampled tasks."""
    patience: int = 10
    """Consecutive failed constraint-branch iterations before Assumption 1 is reported failed;
    consecutive failed reward-branch iterations before training stops as converged."""
    seed: int = 0
    """Seed of the task sampling (``safemeta.seeding.rng(seed, "meta-train", t)``)."""

    def __post_init__(self) -> None:
        if self.violation_rule not in ("any", "mean"):
            raise UserError(f'violation_rule must be "any" or "mean", got {self.violation_rule!r}')
        if self.iterations < 0 or self.max_kl <= 0 or not (0 < self.backtrack < 1):
            raise UserError("iterations >= 0, max_kl > 0 and 0 < backtrack < 1 are required")


@dataclasses.dataclass(frozen=True)
class MetaIteration:
    """One meta-iteration's record."""

    branch: str
    """"constraint" or "reward"."""
    accepted: bool
    """The line search found an acceptable step."""
    meta_objective: float
    """mean_τ J_τ(A^s(π_φ)) at the iteration's start (NaN in the constraint branch)."""
    max_violation: float
    """max over sampled tasks and constraints of J_{c_i}(π_φ) − d_i."""
    step_kl: float
    """E_ν̄ KL(π_φ' ‖ π_φ) of the accepted step (0 if none)."""


@dataclasses.dataclass(frozen=True, eq=False)
class MetaTrainResult:
    """Result of :func:`meta_train`."""

    logits: np.ndarray
    """(S, A) the meta-policy: the best iterate safe on every training task (by meta-objective),
    or the last iterate when none was safe."""
    safe: bool
    """π_φ is safe on every training task."""
    meta_objective: float
    """mean over training tasks of J_τ(A^s(π_φ)) for the returned φ."""
    assumption1: str
    """"holds" (a common safe policy was found), "violated" (some task's own minimum cost exceeds
    its threshold: certified by the LP) or "suspected-violated" (the constraint branch never
    produced a policy safe on every training task)."""
    message: str
    """A one-line summary."""
    infeasible_tasks: tuple[int, ...]
    """Indices of training tasks with min_π J_{c_i} > d_i for some i."""
    history: tuple[MetaIteration, ...]


def _fisher_direction(
    grad: np.ndarray, probs: np.ndarray, nu: np.ndarray, damping: float
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the block-diagonal Fisher system F d = grad (per state F_s = ν̄_s (diag π_s −
    π_s π_sᵀ) + ε I). Returns (d, F d without damping)."""
    n_actions = probs.shape[1]
    blocks = nu[:, None, None] * (
        np.einsum("sa,ab->sab", probs, np.eye(n_actions)) - np.einsum("sa,sb->sab", probs, probs)
    )
    eps = damping * max(float(nu.max()), 1e-12) / n_actions
    d = np.linalg.solve(blocks + eps * np.eye(n_actions), grad[..., None])[..., 0]
    return d, np.einsum("sab,sb->sa", blocks, d)


def _violations(cmdps: Sequence[TabularCMDP], evals: Sequence[Evaluation]) -> np.ndarray:
    return np.array([e.cost_returns - c.thresholds for c, e in zip(cmdps, evals)])  # (n, p)


def meta_train(
    tasks: Sequence[TabularCMDP],
    rule: StepRule,
    init_logits=None,
    config: MetaTrainConfig | None = None,
) -> MetaTrainResult:
    """Algorithm 2 (method.md §3) with exact evaluation on tabular ``tasks`` (same S, A).

    Per iteration, on the sampled tasks: if π_φ violates (``config.violation_rule``), a
    natural-gradient trust-region step along −mean ∇_φ J_{c_i,τ}(π_φ) over the violated (τ, i),
    accepted when the total violation Σ max(0, J_{c_i} − d_i) decreases; else a trust-region
    step along the mean Hessian-free meta-gradient, accepted when the exact meta-objective
    increases (and, with ``safe_line_search``, π_φ stays safe). Both use the block-diagonal
    Fisher of π_φ under the mean visitation ν̄ and backtracking on the exact E_ν̄ KL.
    """
    config = config or MetaTrainConfig()
    tasks = list(tasks)
    if not tasks:
        raise UserError("meta_train needs at least one training task")
    shape = (tasks[0].n_states, tasks[0].n_actions)
    if any((t.n_states, t.n_actions) != shape for t in tasks):
        raise UserError("all training tasks must share the same number of states and actions")
    phi = np.zeros(shape) if init_logits is None else validate_logits(tasks[0], init_logits)
    phi = np.array(phi, dtype=np.float64)

    infeasible = tuple(
        k
        for k, t in enumerate(tasks)
        if any(
            min_cost(t, i) > t.thresholds[i] + max(config.violation_tolerance, _LP_TOL * abs(d))
            for i, d in enumerate(t.thresholds)
        )
    )
    if infeasible:
        ev = [_evaluate_unchecked(t, softmax_policy(phi)) for t in tasks]
        return MetaTrainResult(
            logits=phi,
            safe=bool(np.all(_violations(tasks, ev) <= config.violation_tolerance)),
            meta_objective=float("nan"),
            assumption1="violated",
            message=(
                f"Assumption 1 fails: training tasks {list(infeasible)} have no safe policy at all "
                "(their minimum cost exceeds the threshold); no common safe meta-policy exists"
            ),
            infeasible_tasks=infeasible,
            history=(),
        )

    def meta_objective(phi_, sample):
        total = 0.0
        for t in sample:
            new_logits, _ = rule.step(t, phi_)
            total += _evaluate_unchecked(t, softmax_policy(new_logits)).reward_return
        return total / len(sample)

    history: list[MetaIteration] = []
    best_phi, best_obj = None, -np.inf
    failures = reward_failures = 0
    stalled = False
    for it in range(config.iterations):
        if config.tasks_per_iteration is None or config.tasks_per_iteration >= len(tasks):
            sample = tasks
        else:
            gen = make_rng(config.seed, "meta-train", it)
            pick = gen.choice(len(tasks), size=config.tasks_per_iteration, replace=False)
            sample = [tasks[int(k)] for k in pick]
        probs = softmax_policy(phi)
        evals = [_evaluate_unchecked(t, probs) for t in sample]
        viol = _violations(sample, evals)
        nu_bar = np.mean([e.visitation for e in evals], axis=0)
        tol = config.violation_tolerance
        if config.violation_rule == "any":
            violating = viol > tol
        else:
            violating = np.broadcast_to(viol.mean(axis=0) > tol, viol.shape) & (viol > tol)
        max_violation = float(viol.max())

        if np.any(violating):
            branch = "constraint"
            grad = np.zeros(shape)
            for k, i in zip(*np.nonzero(violating)):
                ev = evals[k]
                grad -= policy_gradient(ev, sample[k].gamma, ev.cost_advantages[i])
            grad /= np.count_nonzero(violating)
            total_violation = float(np.maximum(viol, 0).sum())

            def accept(phi_new, sample=sample, total_violation=total_violation):
                ev_new = [_evaluate_unchecked(t, softmax_policy(phi_new)) for t in sample]
                return float(np.maximum(_violations(sample, ev_new), 0).sum()) < total_violation

            objective = float("nan")
        else:
            branch = "reward"
            grad = np.zeros(shape)
            objective = 0.0
            for t, ev in zip(sample, evals):
                mg = hessian_free_meta_gradient(t, phi, rule, ev)
                grad += mg.gradient
                objective += mg.adapted.reward_return
            grad /= len(sample)
            objective /= len(sample)
            if len(sample) == len(tasks) and objective > best_obj:
                best_phi, best_obj = phi.copy(), objective

            def accept(phi_new, sample=sample, objective=objective):
                if config.safe_line_search:
                    ev_new = [_evaluate_unchecked(t, softmax_policy(phi_new)) for t in sample]
                    if np.any(_violations(sample, ev_new) > config.violation_tolerance):
                        return False
                return meta_objective(phi_new, sample) > objective

        direction, f_dir = _fisher_direction(grad, probs, nu_bar, config.fisher_damping)
        quad = float(np.sum(direction * f_dir))
        accepted, step_kl = False, 0.0
        if quad > 0 and np.all(np.isfinite(direction)):
            alpha = np.sqrt(2.0 * config.max_kl / quad)
            for _ in range(config.max_backtracks):
                phi_new = phi + alpha * direction
                kl = expected_kl(nu_bar, phi_new, phi)
                if kl <= config.max_kl and accept(phi_new):
                    phi, accepted, step_kl = phi_new, True, kl
                    break
                alpha *= config.backtrack
        history.append(MetaIteration(branch, accepted, objective, max_violation, step_kl))
        if accepted:
            failures = reward_failures = 0
        elif branch == "constraint":
            failures += 1
            if failures >= config.patience:
                stalled = True
                break
        else:
            reward_failures += 1
            if reward_failures >= config.patience:
                break  # converged: no acceptable meta-gradient step

    # Final: evaluate on all training tasks; prefer the best safe full-batch iterate.
    def full_objective(phi_):
        return meta_objective(phi_, tasks)

    def safe_on_all(phi_):
        ev = [_evaluate_unchecked(t, softmax_policy(phi_)) for t in tasks]
        return bool(np.all(_violations(tasks, ev) <= config.violation_tolerance))

    candidates = [phi] + ([best_phi] if best_phi is not None else [])
    safe_cands = [(full_objective(c), k, c) for k, c in enumerate(candidates) if safe_on_all(c)]
    if safe_cands:
        obj, _, final = max(safe_cands, key=lambda x: (x[0], -x[1]))
        return MetaTrainResult(
            logits=final,
            safe=True,
            meta_objective=obj,
            assumption1="holds",
            message=(
                f"meta-policy safe on all {len(tasks)} training tasks; meta-objective {obj:.6g}"
            ),
            infeasible_tasks=(),
            history=tuple(history),
        )
    why = (
        f"the constraint branch failed {config.patience} times in a row"
        if stalled
        else f"no iterate in {len(history)} iterations was safe on every training task"
    )
    return MetaTrainResult(
        logits=phi,
        safe=False,
        meta_objective=full_objective(phi),
        assumption1="suspected-violated",
        message=(
            f"Assumption 1 appears to fail: {why}; no common safe meta-policy was found "
            "(loosen the thresholds, use fewer or more similar tasks, or run longer)"
        ),
        infeasible_tasks=(),
        history=tuple(history),
    )


# --------------------------------------------------------------------------------------------
# Meta-test
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class MetaTestResult:
    """K adaptation steps from the meta-policy (and from a baseline start) on held-out tasks."""

    meta: tuple[Trajectory, ...]
    """One trajectory per test task, from the meta-policy."""
    baseline: tuple[Trajectory, ...]
    """One trajectory per test task, from the baseline (non-meta) start."""
    optimum: np.ndarray
    """(n,) J* of each task's constrained optimum (LP); NaN where the LP is infeasible."""
    summary: dict
    """Plain numbers: per-step means of J, safe fractions, mean KL, gaps to the LP optimum."""


def _trajectory_summary(trajs: Sequence[Trajectory], optimum: np.ndarray) -> dict:
    rewards = np.array([t.reward_returns for t in trajs])  # (n, K+1)
    safe = np.array([t.safe for t in trajs])
    kl = np.array([t.kl for t in trajs])
    return {
        "reward": rewards.mean(axis=0).tolist(),
        "safe_fraction": safe.mean(axis=0).tolist(),
        "mean_kl": kl.mean(axis=0).tolist() if kl.size else [],
        "lp_gap_final": float(np.nanmean(optimum - rewards[:, -1])),
        "all_safe": bool(safe.all()),
    }


def meta_test(
    tasks: Sequence[TabularCMDP],
    meta_logits,
    rule: StepRule,
    steps: int = 5,
    baseline_logits=None,
) -> MetaTestResult:
    """Meta-test: run ``steps`` adaptation steps of ``rule`` on every test task from
    ``meta_logits`` and from ``baseline_logits`` (default: the uniform policy, logits 0), and
    compare both to each task's constrained optimum J* (occupancy LP)."""
    tasks = list(tasks)
    if not tasks:
        raise UserError("meta_test needs at least one test task")
    base = (
        np.zeros_like(np.asarray(meta_logits, dtype=float))
        if baseline_logits is None
        else baseline_logits
    )
    meta = tuple(adaptation_trajectory(t, meta_logits, rule, steps)[0] for t in tasks)
    baseline = tuple(adaptation_trajectory(t, base, rule, steps)[0] for t in tasks)
    optimum = np.array([solve_constrained_optimum(t).reward_return for t in tasks])
    summary = {
        "tasks": len(tasks),
        "steps": steps,
        "lp_optimum": float(np.nanmean(optimum)),
        "meta": _trajectory_summary(meta, optimum),
        "baseline": _trajectory_summary(baseline, optimum),
    }
    return MetaTestResult(meta, baseline, optimum, summary)


def measure_meta_gradient_bias(
    instances: int = 30,
    kl_coefs: Sequence[float] = (0.1, 1.0, 10.0),
    seed: int = 0,
    *,
    n_states: int | tuple[int, int] = (2, 4),
    n_actions: int | tuple[int, int] = (2, 3),
    step: float = 1e-5,
) -> list[dict]:
    """Measure the bias of eq. (6) on small random CMDPs (the numbers in docs/tabular.md).

    For each of ``instances`` CMDPs of :class:`~safemeta.tabular.tasks.RandomCMDPFamily` (γ 0.9,
    thresholds 2% above the random start's cost; ``"test"`` stream of ``seed``) and each
    λ = λ_c in ``kl_coefs``, runs :func:`meta_gradient_check` at the start logits. Returns one
    row per (instance, λ): kl_coef, constraint_active, kl (the step's E_ν KL),
    frozen_max_error, bias_relative_error, bias_cosine.
    """
    from safemeta.tabular.tasks import RandomCMDPFamily

    family = RandomCMDPFamily(n_states=n_states, n_actions=n_actions)
    rows = []
    for k, inst in enumerate(family.sample_instances(instances, seed, "test")):
        for lam in kl_coefs:
            check = meta_gradient_check(inst.cmdp, inst.start_logits, lam, lam, step=step)
            rows.append(
                {
                    "instance": k,
                    "kl_coef": float(lam),
                    "constraint_active": check.constraint_active,
                    "kl": check.kl,
                    "frozen_max_error": check.frozen_max_error,
                    "bias_relative_error": check.bias_relative_error,
                    "bias_cosine": check.bias_cosine,
                }
            )
    return rows
