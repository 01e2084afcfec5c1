"""The method's practical adaptation step for neural policies (method.md §2.3): rule ``dual``.

One step of problem (1) from a batch of π_k on task τ:

1. **Estimate** — done by the shared estimator (``AdaptationData``): Â, Â_{c_i}, Ĵ_{c_i}(π_k);
   ``cost_estimate="ucb"`` replaces Ĵ_c by an upper confidence bound over episodes.
2. **Dual** — the sample dual ĝ(u) of :mod:`safemeta.adaptation.dual_math` over the batch with the
   discounted visitation as base measure, minimised over u ≥ 0 (log-space, p ≥ 1). In the
   ``tuned`` / ``calibrated`` modes λ = λ_c (times ``cost_kl_ratio``) is first chosen so that the
   tilt's KL equals ``target_kl`` (the paper's KL ≈ 0.03 rule).
3. **Project** the non-parametric π_{u*} ∝ π_k exp(B_{u*}/η) onto the Gaussian class, θ starting at
   φ: ``projection="kl"`` minimises E_ν KL(π_θ ‖ π_{u*}) = E_ν KL(π_θ‖π_k) − E_ν E_{π_k}[ρ_θ B/η] +
   const (analytic Gaussian KL, importance-sampled linear term; this is maximising the Lagrangian
   of (1) at u* over the policy class); ``projection="likelihood"`` minimises the weighted
   negative log-likelihood −Σ_n w_n log π_θ(a_n|s_n) (the MPO/AWR M-step).
4. **Certify**. By default (``certification="high-confidence"``, :func:`high_confidence_step`)
   the candidate is chosen on part of the episodes — by :func:`natural_candidate`, problem (1)
   over the policy class in its natural-gradient model — and tested on the held-out episodes
   by :mod:`safemeta.adaptation.certificate`, with the confidence spent over the steps (the
   rule ``state``) and constraints; the step size is the largest multiple of the proposal
   that passes. ``certification="plug-in"`` (:func:`certify`, the pre-issue-10 check) scores
   it on the same batch: Û_i(θ) = Ĵ_{c_i} + h·E_ν[ρ_θ Â_{c_i}] + λ_{c_i} E_ν KL(π_θ‖π_k) must
   be ≤ d_i + δ_i − m_i and the surrogate objective E_ν[ρ_θ Â] − λ E_ν KL must be ≥ 0;
   otherwise backtrack θ ← φ + β^j (θ − φ); if no j works, keep π_k. When π_k itself violates
   (Ĵ_c > d + δ − m), the step is a recovery step (the violated costs minimised subject to the
   other constraints), and certification asks that the violated costs decrease while no other
   constraint leaves its limit.

The advantages are centred under the base measure (E_ν Â = E_ν Â_c = 0), so that the surrogate of
π_k itself equals Ĵ_c exactly, as in the exact problem (E_{π_k} A^{π_k} = 0).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import torch
from scipy.optimize import brentq

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    batched_option,
    certification_option,
    confidence_option,
    cost_estimate,
    cost_estimate_option,
    horizon_factor,
    register_rule,
    ucb_confidence_option,
    visitation_option,
    visitation_weights,
)
from safemeta.adaptation.batched import FisherSolve, batched_rule, run_serial
from safemeta.adaptation.certificate import (
    BOUNDS,
    SPENDING,
    allowed_change,
    cost_range_for,
    fixed_sequence,
    mean_upper,
    safety_test,
    spent_alpha,
    t_quantile,
)
from safemeta.adaptation.dual_math import (
    DualProblem,
    DualSolution,
    fixed_coef_natural_multipliers,
    solve_dual,
)
from safemeta.config import option
from safemeta.errors import UserError
from safemeta.policies.params import flat_grad, flat_params, set_flat_params
from safemeta.rollouts.estimate import held_out_td_errors


@dataclasses.dataclass
class DualConfig:
    """Hyperparameters of the ``dual`` adaptation step (problem (1), method.md §2.3)."""

    coef_mode: str = option(
        "tuned",
        "How λ, λ_c are set: `tuned` (λ = λ_c chosen per step so the KL ≈ target_kl, the "
        "paper's rule; the default since the high-confidence certificate: on point-circle the "
        "calibrated margin on top of it rejected most steps), `calibrated` (tuned, plus "
        "constraints tightened by the calibrated margin m), `fixed` (kl_coef and "
        "cost_kl_coef as given, e.g. certified bounds).",
        choices=("tuned", "calibrated", "fixed"),
    )
    kl_coef: float = option(
        1.0, "λ: KL coefficient of the objective (mode `fixed`).", low=0.0, low_open=True
    )
    cost_kl_coef: float = option(
        1.0, "λ_c: KL coefficient of every constraint (mode `fixed`).", low=0.0, low_open=True
    )
    cost_kl_ratio: float = option(
        1.0, "λ_c / λ in the tuned modes (the paper uses 1).", low=0.0, low_open=True
    )
    target_kl: float = option(
        0.03, "Target E_ν KL(π_{k+1} ‖ π_k) of one step in the tuned modes.", low=0.0, low_open=True
    )
    violation_allowance: float = option(
        0.0, "δ: allowed constraint violation during adaptation (0 = anytime safety).", low=0.0
    )
    kl_rule: str = option(
        "tilt",
        "What the KL target of the tuned modes applies to: `tilt` (the non-parametric π_u*; "
        "the projected step is then ≈ 5–10× smaller) or `policy` (the step itself, "
        "E_ν KL(π_{k+1}‖π_k) ≈ target_kl as in the paper: the tilt's target is raised once by "
        "the measured projected/tilt ratio and λ re-tuned). `tilt` is the default by "
        "measurement: with `policy` the larger steps mispredict costs more, the calibrated "
        "margin grows, and the quick demo's reward fell over the steps (see the docs).",
        choices=("tilt", "policy"),
    )
    max_tilt_kl: float = option(
        1.0,
        "Largest KL of the tilt π_u* that the `policy` KL rule may ask for.",
        low=0.0,
        low_open=True,
    )
    projection: str = option(
        "natural",
        "Projection of the closed-form policy onto the Gaussian class: `natural` (one Newton "
        "step of min_θ E_ν KL(π_θ‖π_u*) at φ: θ = φ + F⁻¹∇E_ν[ρ_θ B/η], conjugate gradient), "
        "`kl` (Adam on E_ν KL(π_θ‖π_u*), FOCOPS form) or `likelihood` (Adam on the weighted "
        "negative log-likelihood).",
        choices=("natural", "kl", "likelihood"),
    )
    projection_steps: int = option(
        10, "Full-batch Adam steps (`kl`, `likelihood`) or CG iterations (`natural`).", low=1
    )
    fisher_samples: int = option(
        512, "States (evenly spaced) on which the Fisher matrix is estimated (`natural`).", low=1
    )
    fisher_damping: float = option(0.01, "Damping of the Fisher matrix (`natural`).", low=0.0)
    fisher_weighting: str = option(
        "visitation",
        "Weights of the Fisher matrix's states (`natural`): `visitation` (the base measure ν "
        "of the projection objective E_ν KL, so the step is its Newton step: on a tabular "
        "softmax policy exactly the closed form f + B/η) or `uniform` (every sampled state "
        "alike; the pre-issue-10 behaviour).",
        choices=("visitation", "uniform"),
    )
    projection_lr: float = option(
        0.01, "Adam learning rate of the projection.", low=0.0, low_open=True
    )
    max_backtracks: int = option(10, "Backtracking steps of the certification.", low=0)
    backtrack_ratio: float = option(
        0.5, "β: shrink factor per backtrack.", low=0.0, high=1.0, low_open=True, high_open=True
    )
    require_improvement: bool = option(
        True, "Certification also asks that the surrogate objective be ≥ 0 (monotonicity)."
    )
    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    visitation: str = visitation_option()
    certification: str = certification_option()
    confidence: float = confidence_option()
    confidence_spending: str = option(
        "basel",
        "How 1 − confidence is spent over the steps k = 1, 2, ... of one adaptation: `basel` "
        "(α_k = α·6/(π²k²), valid for any number of steps) or `uniform` (α/K for "
        "`planned_steps` = K steps; later steps are not certified).",
        choices=SPENDING,
    )
    planned_steps: int = option(
        0, "K of the `uniform` spending (steps per adaptation); unused by `basel`.", low=0
    )
    certificate_split: float = option(
        0.3,
        "Fraction of the episodes (rounded down, at least 1) that choose the candidate; the "
        "rest (at least 2) are held out for the safety test (high-confidence only).",
        low=0.0,
        high=1.0,
        low_open=True,
        high_open=True,
    )
    fit_on_previous_batch: bool = option(
        True,
        "High-confidence only: from the second step of an adaptation on, choose the candidate "
        "on the previous step's batch (π_{k−1}'s episodes, independent of this batch; π_k's "
        "own after a rejected step) and test it on all of this batch's episodes, instead of "
        "splitting this batch (measured on verify-sampled and the meta-test: "
        "docs/concepts.md).",
    )
    cost_bound_share: float = option(
        0.2,
        "Share of each step's α spent on the upper bound of J_c(π_k); the rest bounds the "
        "cost change of the candidate (high-confidence only).",
        low=0.0,
        high=1.0,
        low_open=True,
        high_open=True,
    )
    width_inflation: float = option(
        2.0,
        "Candidate selection aims below the limit by this many predicted confidence widths "
        "(Thomas et al. 2019 use 2; high-confidence only).",
        low=0.0,
    )
    margin_iterations: int = option(
        2,
        "Re-solves of the candidate with the limit lowered by its predicted width "
        "(high-confidence only).",
        low=0,
    )
    min_step_scale: float = option(
        0.125,
        "Smallest multiple β of the proposed step tested by the certificate (the sequence "
        "β = min, 2·min, ... ≤ max is tested in increasing order, stopping at the first "
        "failure; high-confidence only).",
        low=0.0,
        low_open=True,
    )
    certificate_lambda: float = option(
        0.5,
        "GAE λ of the advantages that the high-confidence step chooses and tests its candidate "
        "with (recomputed from the batch's TD residuals; a lower λ has less variance and more "
        "critic bias). Batches without TD residuals use their own advantages.",
        low=0.0,
        high=1.0,
    )
    candidate_selection: str = option(
        "auto",
        "How the candidate step is chosen: `tilt` (the sample dual of problem (1) on the "
        "batch, then the projection), `natural` (problem (1) over the policy class in its "
        "natural-gradient model: the multipliers are set by the projected policy's own "
        "importance-sampled constraint, which is linear in the advantages; `projection` and "
        "`kl_rule` are then unused) or `auto` (`natural` with the high-confidence "
        "certificate, `tilt` with plug-in, by measurement: see docs/concepts.md).",
        choices=("auto", "tilt", "natural"),
    )
    max_step_scale: float = option(
        4.0,
        "Largest multiple β of the proposed step tested by the certificate (the step grows "
        "beyond the proposal while the certificate passes).",
        low=0.0,
        low_open=True,
    )
    bound: str = option(
        "student-t-approx",
        "The upper bound on J_c(π_k) of the high-confidence test: `student-t-approx` (the "
        "Student-t bound, approximate: exact only for normal episode costs; unsound for rare "
        "costs, issue 19), `bernstein` (empirical Bernstein) or `betting` (a betting "
        "confidence sequence), both valid for episode costs in `cost_range`. The cost-change "
        "bound stays Student-t (approximate) in every setting.",
        choices=BOUNDS,
    )
    cost_range: list[float] = option(
        default_factory=list,
        help="The range of one episode's discounted cost per constraint, flattened: "
        "[low_1, high_1, low_2, high_2, ...] (from the family's declared cost bounds: "
        "safemeta.adaptation.certificate.episode_cost_range); needed by `bound: bernstein` "
        "and `bound: betting`; empty: unknown.",
    )
    batched: bool = batched_option()


@dataclasses.dataclass(frozen=True)
class DualState:
    """What rule ``dual`` carries between the steps of one adaptation on one task.

    Attributes:
        steps: the number of steps taken so far (the next one is k = steps + 1; the
            high-confidence certificate spends α_k at step k).
        critic_batches: the episodes of the previous step's batch (π_{k−1}'s, independent of
            π_k's batch): the high-confidence step fits its critic on them together with its
            own fitting episodes (not compared, not shown).
        policy_params: the flat parameters of the policy the step returned: with
            ``fit_on_previous_batch`` the next step reuses ``critic_batches`` as its fitting
            data only if its policy is this one (a state passed with another policy, or from
            another adaptation, falls back to splitting the batch).
    """

    steps: int = 0
    critic_batches: tuple = dataclasses.field(default=(), compare=False, repr=False)
    policy_params: torch.Tensor | None = dataclasses.field(default=None, compare=False, repr=False)


@dataclasses.dataclass(frozen=True)
class DualStepInfo:
    """Diagnostics of one ``dual`` step.

    Attributes:
        status: the dual's status (``ok``, ``unconstrained``, ``recovery``).
        certification: ``accepted`` (the projected step passed), ``backtracked`` (a shrunk step
            passed), ``rejected`` (no step passed: π_{k+1} = π_k).
        backtracks: number of shrink steps taken.
        multipliers: u* (p,).
        kl_coef, cost_kl_coef: λ and λ_c (p,) used.
        kl: E_ν KL(π_{k+1} ‖ π_k), analytic.
        weight_kl: KL of the non-parametric tilt π_{u*} on the batch.
        predicted_costs: Û_i(π_{k+1}) (p,), the certified surrogate costs.
        predicted_objective: surrogate objective of π_{k+1}.
        cost_returns: Ĵ_c(π_k) used (p,) (mean or UCB); ``limits``: d + δ − m (p,).
        seconds: wall time of the dual, projection and certification parts.
        state: the rule state after this step (:class:`DualState`).
        certificate: the high-confidence test's numbers (empty for ``plug-in``): ``step`` k,
            ``alpha`` α_k, ``cost_bound`` UCB(J_c(π_k)) (p,), ``allowed`` the allowed cost
            change (p,), ``change_bound`` UCB of the accepted step's cost change (p,),
            ``step_scale`` β of the accepted step (0 if rejected), ``tested_scales`` the β
            that passed, ``fit_episodes`` and ``test_episodes``.
    """

    status: str
    certification: str
    backtracks: int
    multipliers: np.ndarray
    kl_coef: float
    cost_kl_coef: np.ndarray
    kl: float
    weight_kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    seconds: dict
    state: DualState | None = None
    certificate: dict = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
        out["seconds"] = dict(self.seconds)
        # the state's plain part (its critic batches are episodes, not diagnostics)
        out["state"] = None if self.state is None else {"steps": int(self.state.steps)}
        out["certificate"] = {
            k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.certificate.items()
        }
        return out


def _problem(data, cost_returns, limits, kl_coef, cost_kl_coef, nu, h) -> DualProblem:
    adv = data.advantages.detach().double().cpu().numpy()
    cadv = data.cost_advantages.detach().double().cpu().numpy()
    adv = adv - nu @ adv
    cadv = cadv - nu @ cadv
    return DualProblem.build(adv, cadv, cost_returns, limits, kl_coef, cost_kl_coef, h, nu)


def tune_kl_coef(
    data_problem,
    target_kl: float,
    ratio: float,
    lo: float = 1e-6,
    hi: float = 1e6,
    *,
    allow_infeasible_start: bool = False,
) -> tuple[float, DualSolution]:
    """λ (with λ_c = ratio·λ) such that the solved tilt's KL equals ``target_kl``.

    The tilt's KL decreases as λ grows; Brent's method on log λ. Returns (λ, solution).
    ``allow_infeasible_start`` is passed to :func:`solve_dual`.
    """

    def solve(log_lam: float) -> DualSolution:
        lam = float(np.exp(log_lam))
        prob = dataclasses.replace(
            data_problem,
            kl_coef=lam,
            cost_kl_coef=np.full(data_problem.num_constraints, ratio * lam),
        )
        return solve_dual(prob, tol=1e-8, allow_infeasible_start=allow_infeasible_start)

    def f(log_lam: float) -> float:
        return np.log(max(solve(log_lam).kl, 1e-300)) - np.log(target_kl)

    a, b = np.log(lo), np.log(hi)
    fa, fb = f(a), f(b)
    if fa <= 0:  # even the smallest λ moves less than the target: take it
        return lo, solve(a)
    if fb >= 0:
        return hi, solve(b)
    log_lam = brentq(f, a, b, xtol=0.01, rtol=1e-6, maxiter=60)
    return float(np.exp(log_lam)), solve(log_lam)


def _surrogates(policy, data, nu_t, adv_t, cadv_t, old_dist, h):
    """(objective part E_ν[ρÂ], cost parts E_ν[ρÂ_c] (p,), E_ν KL) of ``policy``, no grad."""
    with torch.no_grad():
        params = policy(data.obs)
        logp = policy.dist_log_prob(params, data.actions)
        ratio = torch.exp(logp - data.log_probs)
        kl = policy.dist_kl(params, old_dist)
        w = nu_t * ratio
        return (
            float(w @ adv_t),
            (w @ cadv_t).double().cpu().numpy(),
            float(nu_t @ kl),
        )


@dataclasses.dataclass(frozen=True)
class Certification:
    """Outcome of :func:`certify`: the accepted policy and its certified surrogates."""

    policy: object
    outcome: str
    backtracks: int
    predicted_costs: np.ndarray
    predicted_objective: float
    kl: float


def certify(
    policy,
    candidate,
    data: AdaptationData,
    *,
    cost_returns: np.ndarray,
    limits: np.ndarray,
    kl_coef: float,
    cost_kl_coef: np.ndarray,
    h_factor: float | None = None,
    nu_t: torch.Tensor | None = None,
    advantages: torch.Tensor | None = None,
    cost_advantages: torch.Tensor | None = None,
    recovery: list[int] | None = None,
    require_improvement: bool = True,
    max_backtracks: int = 10,
    backtrack_ratio: float = 0.5,
    old_dist: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Certification:
    """Certify ``candidate`` against π_k = ``policy`` by importance sampling (method.md §2.3.4).

    Û_i(θ) = Ĵ_{c_i} + h·E_ν[ρ_θ Â_{c_i}] + λ_{c_i} E_ν KL(π_θ‖π_k) must be ≤ ``limits`` and the
    objective E_ν[ρ_θ Â] − λ E_ν KL ≥ 0 (if ``require_improvement``); in recovery mode (the
    indices V of the violated constraints given) the violated surrogate costs must decrease in
    sum and none of them may increase (Û_i ≤ Ĵ_{c_i}, i ∈ V), and every other constraint must
    stay within its limit (Û_j ≤ ℓ_j, j ∉ V): recovery never trades one constraint for another. The
    step is shrunk θ ← φ + β^j (θ − φ), j = 0..max_backtracks; if none passes, π_k is kept
    (outcome ``rejected``). ``candidate`` is modified in place and returned in the result.
    Advantages default to the data's, centred under ν.
    """
    if nu_t is None:
        nu_t = torch.as_tensor(visitation_weights(data), dtype=data.obs.dtype)
    if advantages is None:
        advantages = data.advantages - nu_t @ data.advantages
    if cost_advantages is None:
        cost_advantages = data.cost_advantages - nu_t @ data.cost_advantages
    h = horizon_factor(data) if h_factor is None else h_factor
    if old_dist is None:
        with torch.no_grad():
            old_dist = policy(data.obs)
    jc = np.asarray(cost_returns, dtype=np.float64)
    lam_c = np.asarray(cost_kl_coef, dtype=np.float64)
    phi = flat_params(policy).detach()
    theta = flat_params(candidate).detach()
    for j in range(max_backtracks + 1):
        set_flat_params(candidate, phi + backtrack_ratio**j * (theta - phi))
        obj_lin, cost_lin, kl = _surrogates(
            candidate, data, nu_t, advantages, cost_advantages, old_dist, h
        )
        costs = jc + h * cost_lin + lam_c * kl
        objective = obj_lin - kl_coef * kl
        if recovery:
            viol = np.zeros(len(jc), dtype=bool)
            viol[list(recovery)] = True
            ok = bool(
                np.sum(costs[viol]) < np.sum(jc[viol])
                and np.all(costs[viol] <= jc[viol])
                and np.all(costs[~viol] <= np.asarray(limits)[~viol])
            )
        else:
            ok = bool(np.all(costs <= limits)) and (objective >= 0.0 or not require_improvement)
        if ok:
            return Certification(
                candidate,
                "accepted" if j == 0 else "backtracked",
                j,
                costs,
                float(objective),
                float(kl),
            )
    set_flat_params(candidate, phi)
    return Certification(candidate, "rejected", max_backtracks + 1, jc.copy(), 0.0, 0.0)


@dataclasses.dataclass
class _Proposal:
    """A candidate π_θ and what produced it (steps 2–3 of the module docstring)."""

    policy: object
    problem: DualProblem | None
    solution: object  # DualSolution, or _NaturalSolution for candidate_selection `natural`
    kl_coef: float
    cost_kl_coef: np.ndarray


@dataclasses.dataclass(frozen=True)
class _NaturalSolution:
    """The multipliers of problem (1) solved in the natural-gradient model of the class."""

    status: str
    multipliers: np.ndarray
    kl: float
    violated: tuple[int, ...] = ()


@dataclasses.dataclass(frozen=True, eq=False)
class NaturalMoments:
    """What :func:`natural_candidate` needs from φ and the batch, whatever the limits.

    ``g`` (P,) and ``B`` (P, p): the gradients of E_ν[ρ_θ Â] and h·E_ν[ρ_θ Â_{c_i}] at φ;
    ``v`` = F⁻¹g, ``W`` = F⁻¹B (conjugate gradient); ``q`` = gᵀv, ``r`` = Bᵀv (p,),
    ``S`` = BᵀW (p, p); ``fvp`` the damped Fisher-vector product at φ.
    """

    g: torch.Tensor
    B: torch.Tensor
    v: torch.Tensor
    W: torch.Tensor
    q: float
    r: np.ndarray
    S: np.ndarray
    fvp: object


def natural_moments_gen(policy, data, cfg: DualConfig, nu, h):
    """Step generator (``safemeta.adaptation.batched``) of :class:`NaturalMoments`: the
    gradients at φ, then one Fisher solve for g and the p columns of B."""
    dtype = data.obs.dtype
    w = torch.as_tensor(nu, dtype=dtype)
    adv = data.advantages.to(dtype)
    cadv = data.cost_advantages.to(dtype)
    adv, cadv = adv - w @ adv, cadv - w @ cadv
    params = list(policy.parameters())  # π_k is never modified by the step
    logp = policy.log_prob(data.obs, data.actions)
    p = cadv.shape[1]
    g = flat_grad(w @ (logp * adv), params, retain_graph=True)
    B = torch.stack(
        [flat_grad(h * (w @ (logp * cadv[:, i])), params, retain_graph=True) for i in range(p)],
        dim=1,
    )
    stride = max(1, data.obs.shape[0] // cfg.fisher_samples)
    ws = w[::stride]
    rhs = torch.stack([g] + [B[:, i] for i in range(p)])
    sol = yield FisherSolve(
        policy, data.obs[::stride], ws / ws.sum(), cfg.fisher_damping, rhs, cfg.projection_steps
    )
    v = sol.x[0]
    W = torch.stack([sol.x[1 + i] for i in range(p)], 1)
    q = float(g @ v)
    r = (B.T @ v).double().cpu().numpy()
    S = (B.T @ W).double().cpu().numpy()
    return NaturalMoments(g, B, v, W, q, r, S, sol.fvp)


def natural_candidate(
    policy, data, jc, limits, cfg: DualConfig, nu, h, moments: NaturalMoments | None = None
):
    """Problem (1) over the policy class itself, to second order in θ = φ + x:

        max_x  gᵀx − (λ/2) xᵀF x   s.t.  Ĵ_{c_i} + h b_iᵀx + (λ_{c_i}/2) xᵀF x ≤ ℓ_i,

    with g = ∇_θ E_ν[ρ_θ Â], b_i = ∇_θ E_ν[ρ_θ Â_{c_i}] at φ and F the ν-weighted Fisher matrix
    (the Hessian of E_ν KL). Its solution is x = F⁻¹(g − Σ_i u_i h b_i)/(λ + Σ_i u_i λ_{c_i}) —
    the same family as the natural projection of the tilt π_u (method.md §2.1), but u is set by
    the constraint *of the projected policy*, whose first-order terms are linear in the
    advantages (unbiased under noise), instead of by the non-parametric tilt on the samples
    (whose weights exp(B_n/η) are nonlinear in the noisy Â_n and chase noise). The KL rule
    fixes ½xᵀFx = ``target_kl`` (the trust region), solved in closed form by
    :func:`safemeta.adaptation.cpo.solve_cpo_subproblem`; λ = λ*/(1 + ratio Σu) from its KL
    multiplier λ*, λ_c = ``cost_kl_ratio``·λ. With ``coef_mode: fixed`` λ and λ_c are the
    given ``kl_coef`` and ``cost_kl_coef`` and u minimises the model's dual
    (:func:`~safemeta.adaptation.dual_math.fixed_coef_natural_multipliers`), with no KL
    target. Infeasible: the recovery direction of the violated costs (scaled to the trust
    region ``target_kl``, in every mode). ``moments``: :func:`natural_moments_gen`'s
    result for (``policy``, ``data``) if already known (they do not depend on the limits).
    """
    from safemeta.adaptation.cpo import solve_cpo_subproblem

    m = run_serial(natural_moments_gen(policy, data, cfg, nu, h)) if moments is None else moments
    g, B, v, W, q, r, S, fvp = m.g, m.B, m.v, m.W, m.q, m.r, m.S, m.fvp
    p = B.shape[1]
    new = policy.clone()
    excess = np.asarray(jc, np.float64) - np.asarray(limits, np.float64)
    tol = 1e-10 if g.dtype == torch.float64 else 1e-6
    need = excess > 0
    fixed = None
    if cfg.coef_mode == "fixed":  # λ, λ_c as given: the multipliers from the model's dual
        lam_c_fixed = np.full(p, float(cfg.cost_kl_coef))
        fixed = fixed_coef_natural_multipliers(q, r, S, excess, cfg.kl_coef, lam_c_fixed)
    infeasible = (
        not fixed[1]
        if fixed is not None
        else bool(np.any(need) and _min_linear_kl(S, excess) > cfg.target_kl)
    )
    if infeasible and np.any(need):
        # The limits cannot all be met within the KL target. Recovery without trading one
        # constraint for another: lower the costs that must fall (Σ of their gradients) subject
        # to the other constraints' linearised limits, in the same trust region.
        v_rec = -W[:, need].sum(dim=1)
        g_rec = -B[:, need].sum(dim=1)
        q_rec = float(g_rec @ v_rec)
        others = ~need
        if np.any(others) and q_rec > 0:
            sub = solve_cpo_subproblem(
                q_rec,
                (B[:, others].T @ v_rec).double().cpu().numpy(),
                S[np.ix_(others, others)],
                excess[others],
                cfg.target_kl,
                degenerate_tol=tol,
            )
            x = sub.step(v_rec, W[:, others]).detach()
        else:
            x = (v_rec * math.sqrt(2.0 * cfg.target_kl / max(q_rec, 1e-300))).detach()
        kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
        set_flat_params(new, flat_params(new) + x)
        u = np.where(need, np.inf, 0.0)
        lam = float(math.sqrt(max(q_rec, 1e-300) / (2.0 * cfg.target_kl)))
        lam_c = np.full(p, cfg.cost_kl_ratio * lam)
        violated = tuple(int(i) for i in np.flatnonzero(need))
        if fixed is not None:
            lam, lam_c = float(cfg.kl_coef), np.full(p, float(cfg.cost_kl_coef))
        return _Proposal(new, None, _NaturalSolution("recovery", u, kl, violated), lam, lam_c)
    if fixed is not None:
        u = fixed[0]
        lam = float(cfg.kl_coef)
        lam_c = np.full(p, float(cfg.cost_kl_coef))
        big_l = lam + float(lam_c @ u)
        x = ((v - W @ torch.as_tensor(u, dtype=v.dtype)) / big_l).detach()
        kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
        set_flat_params(new, flat_params(new) + x)
        status = "ok" if np.any(u > 0) else "unconstrained"
        return _Proposal(new, None, _NaturalSolution(status, u, kl, ()), lam, lam_c)
    sol = solve_cpo_subproblem(q, r, S, excess, cfg.target_kl, degenerate_tol=tol)
    x = sol.step(v, W).detach()
    kl = float(0.5 * x @ fvp(x)) if bool(x.abs().sum() > 0) else 0.0
    set_flat_params(new, flat_params(new) + x)
    lam_star = sol.kl_multiplier if math.isfinite(sol.kl_multiplier) else 1e6
    # reported as multipliers u ≥ 0 (a degenerate "vertex" solution has face coefficients)
    u = np.maximum(np.asarray(sol.multipliers, dtype=np.float64), 0.0)
    if sol.case == "recovery":
        status, violated = "recovery", tuple(int(i) for i in np.flatnonzero(excess > 0))
        lam = lam_star
    else:
        status = "ok" if sol.case in ("constrained", "vertex") else "unconstrained"
        violated = ()
        lam = lam_star / (1.0 + cfg.cost_kl_ratio * float(u.sum()))
    lam_c = np.full(p, cfg.cost_kl_ratio * lam)
    return _Proposal(new, None, _NaturalSolution(status, u, kl, violated), float(lam), lam_c)


def _min_linear_kl(S: np.ndarray, c: np.ndarray, bound: float = 1e8) -> float:
    """A lower bound on min ½xᵀHx s.t. Bᵀx + c ≤ 0 (S = BᵀH⁻¹B): its dual
    max_{0 ≤ μ ≤ bound} μᵀc − ½μᵀSμ, +∞-like when the linear limits contradict each other
    (collinear gradients pulling apart; the unbounded dual is capped instead of overflowing)."""
    from scipy.optimize import minimize

    S = 0.5 * (np.atleast_2d(S) + np.atleast_2d(S).T)
    c = np.atleast_1d(c)

    def neg(mu):
        smu = S @ mu
        return -(mu @ c - 0.5 * mu @ smu), -(c - smu)

    x0 = np.where(c > 0, 1.0, 0.0)
    res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=[(0.0, bound)] * len(c))
    return float(max(-res.fun, 0.0))


def _selection(cfg: DualConfig) -> str:
    """``candidate_selection`` with ``auto`` resolved."""
    if cfg.candidate_selection != "auto":
        return cfg.candidate_selection
    return "natural" if cfg.certification == "high-confidence" else "tilt"


def _propose_gen(
    policy, data, jc, limits, cfg: DualConfig, nu, h, *, allow_infeasible_start=False, moments=None
):
    """Dual (with λ tuned in the tuned modes) and projection on ``data``: the candidate, as a step
    generator (Fisher solves yielded; see ``safemeta.adaptation.batched``). ``moments``: the
    natural candidate's, if known."""
    p = data.num_costs
    if _selection(cfg) == "natural":
        if moments is None:
            moments = yield from natural_moments_gen(policy, data, cfg, nu, h)
        return natural_candidate(policy, data, jc, limits, cfg, nu, h, moments=moments)
    if cfg.coef_mode == "fixed":
        prob = _problem(data, jc, limits, cfg.kl_coef, cfg.cost_kl_coef, nu, h)
        sol = solve_dual(prob, allow_infeasible_start=allow_infeasible_start)
        lam, lam_c = cfg.kl_coef, np.full(p, cfg.cost_kl_coef)
    else:
        prob = _problem(data, jc, limits, 1.0, cfg.cost_kl_ratio, nu, h)
        lam, sol = tune_kl_coef(
            prob, cfg.target_kl, cfg.cost_kl_ratio, allow_infeasible_start=allow_infeasible_start
        )
        lam_c = np.full(p, cfg.cost_kl_ratio * lam)
        prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
    dtype = data.obs.dtype
    nu_t = torch.as_tensor(nu, dtype=dtype)
    with torch.no_grad():
        old_dist = policy(data.obs)
    new = yield from _project_gen(policy, data, prob, sol, cfg, nu_t, old_dist)
    if cfg.coef_mode != "fixed" and cfg.kl_rule == "policy":
        # The KL rule on the step itself: the policy class captures only part of the tilt, so
        # the tilt's target is raised by the measured ratio and λ re-tuned once (secant step in
        # the tilt target), then projected again.
        kl1 = _mean_kl(new, data.obs, nu_t, old_dist)
        if kl1 > 0 and abs(kl1 / cfg.target_kl - 1.0) > 0.25:
            tilt_target = float(np.clip(cfg.target_kl**2 / kl1, cfg.target_kl, cfg.max_tilt_kl))
            base = dataclasses.replace(
                prob, kl_coef=1.0, cost_kl_coef=np.full(p, cfg.cost_kl_ratio)
            )
            lam, sol = tune_kl_coef(
                base, tilt_target, cfg.cost_kl_ratio, allow_infeasible_start=allow_infeasible_start
            )
            lam_c = np.full(p, cfg.cost_kl_ratio * lam)
            prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
            new = yield from _project_gen(policy, data, prob, sol, cfg, nu_t, old_dist)
    return _Proposal(new, prob, sol, float(lam), np.asarray(lam_c, dtype=np.float64))


def dual_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
):
    """One adaptation step of problem (1) (method.md §2.3). Returns ``(new_policy, info)``.

    ``policy`` is π_k (left unchanged); ``new_policy`` is a new object (π_k's clone when the
    certification rejects every step). ``state`` is the :class:`DualState` of the previous
    step on this task (None at the first step); the new one is ``info.state``. With
    ``certification: high-confidence`` (the default) the step is chosen on part of the
    episodes and certified on the rest (:func:`high_confidence_step`); ``plug-in`` certifies
    on the fitting batch itself (:func:`certify`). The batched entry point
    (``adapt_tasks``, rule option ``batched``) runs :func:`dual_step_gen` for every task at
    once.
    """
    return run_serial(dual_step_gen(policy, data, constraints, config, state))


def dual_step_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
    clock=time.perf_counter,
):
    """:func:`dual_step` as a step generator (its Fisher solves yielded, see
    ``safemeta.adaptation.batched``); ``clock`` times the ``seconds`` diagnostics."""
    cfg = config or DualConfig()
    p = data.num_costs
    if constraints.thresholds.shape != (p,):
        raise UserError(
            f"the task has {p} cost signals but {constraints.thresholds.shape[0]} thresholds"
        )
    steps = state.steps if isinstance(state, DualState) else 0
    if cfg.certification == "high-confidence":
        previous = state.critic_batches if isinstance(state, DualState) else ()
        earlier = _previous_batch_for(policy, data, cfg, state)
        return (
            yield from high_confidence_gen(
                policy, data, constraints, cfg, steps, previous, clock, earlier=earlier
            )
        )
    t0 = clock()
    nu = visitation_weights(data, cfg.visitation)
    h = horizon_factor(data)
    jc = cost_estimate(data, cfg.cost_estimate, cfg.ucb_confidence)
    limits = constraints.limits
    prop = yield from _propose_gen(policy, data, jc, limits, cfg, nu, h)
    t1 = clock()

    # --- certification ----------------------------------------------------------------------
    dtype = data.obs.dtype
    nu_t = torch.as_tensor(nu, dtype=dtype)
    with torch.no_grad():
        old_dist = policy(data.obs)
    sol = prop.solution
    cert = certify(
        policy,
        prop.policy,
        data,
        nu_t=nu_t,
        advantages=None
        if prop.problem is None
        else torch.as_tensor(prop.problem.advantages, dtype=dtype),
        cost_advantages=None
        if prop.problem is None
        else torch.as_tensor(prop.problem.cost_advantages, dtype=dtype),
        cost_returns=jc,
        limits=limits,
        kl_coef=prop.kl_coef,
        cost_kl_coef=prop.cost_kl_coef,
        h_factor=h,
        recovery=list(sol.violated) if sol.status == "recovery" else None,
        require_improvement=cfg.require_improvement,
        max_backtracks=cfg.max_backtracks,
        backtrack_ratio=cfg.backtrack_ratio,
        old_dist=old_dist,
    )
    t2 = clock()
    info = DualStepInfo(
        status=sol.status,
        certification=cert.outcome,
        backtracks=cert.backtracks,
        multipliers=np.where(np.isfinite(sol.multipliers), sol.multipliers, -1.0),
        kl_coef=prop.kl_coef,
        cost_kl_coef=prop.cost_kl_coef,
        kl=cert.kl,
        weight_kl=float(sol.kl),
        predicted_costs=cert.predicted_costs,
        predicted_objective=cert.predicted_objective,
        cost_returns=jc,
        limits=limits,
        seconds={
            "dual_seconds": t1 - t0,
            "projection_seconds": 0.0,
            "certification_seconds": t2 - t1,
        },
        state=DualState(steps + 1),
    )
    return cert.policy, info


# --- the high-confidence certificate ------------------------------------------------------------


def episode_ids(data: AdaptationData) -> np.ndarray:
    """The episode index of every sample, ``(N,)`` int64.

    From ``data.episode_index`` (set by the shared estimator); for a hand-built batch without
    it, the samples must be E full-length episodes ordered by (time, episode).
    """
    if data.episode_index is not None:
        return data.episode_index.detach().cpu().numpy().astype(np.int64)
    n, e = data.num_samples, data.num_episodes
    t = data.time_steps.detach().cpu().numpy()
    if e > 0 and n % e == 0 and np.array_equal(t, np.repeat(np.arange(n // e), e)):
        return np.tile(np.arange(e), n // e)
    raise UserError(
        "the batch has no episode_index and its episodes are not all full length; build it "
        "with safemeta.rollouts.estimate (or use adaptation.certification: plug-in)"
    )


def subset_episodes(data: AdaptationData, episodes: np.ndarray, ids: np.ndarray | None = None):
    """The batch restricted to the given episodes (samples in their original order)."""
    ids = episode_ids(data) if ids is None else ids
    episodes = np.asarray(episodes, dtype=np.int64)
    keep = np.isin(ids, episodes)
    idx = torch.as_tensor(np.flatnonzero(keep), dtype=torch.int64)
    remap = np.full(int(ids.max()) + 1 if ids.size else 1, -1, dtype=np.int64)
    remap[episodes] = np.arange(episodes.size)
    ep_t = torch.as_tensor(episodes, dtype=torch.int64)
    return dataclasses.replace(
        data,
        obs=data.obs.index_select(0, idx),
        actions=data.actions.index_select(0, idx),
        log_probs=data.log_probs.index_select(0, idx),
        advantages=data.advantages.index_select(0, idx),
        cost_advantages=data.cost_advantages.index_select(0, idx),
        time_steps=data.time_steps.index_select(0, idx),
        episode_rewards=data.episode_rewards.index_select(0, ep_t),
        episode_costs=data.episode_costs.index_select(0, ep_t),
        episode_index=torch.as_tensor(remap[ids[keep]], dtype=torch.int64),
    )


def change_terms(candidate, data: AdaptationData, cost_kl_coef, h: float, old_dist) -> np.ndarray:
    """Per-episode estimates of the candidate's surrogate cost change, ``(E, p)`` float64:

        Δ̂_{e,i} = Σ_{t ∈ e} γ^t [ (ρ_θ,t − 1) Â_{c_i,t} + (λ_{c_i} / h) KL(π_θ ‖ π_k)(s_t) ],

    whose mean over episodes is h·E_ν[(ρ_θ − 1) Â_{c_i}] + λ_{c_i} E_ν KL. The (ρ − 1) form
    needs no centring: E_{a~π_k}[(ρ_θ − 1) f(s, a)] = E_{π_θ} f − E_{π_k} f for any f, so the
    first term is unbiased for h·E_ν E_{π_θ}[A_{c_i}] given unbiased advantages.
    """
    return _change_terms_from(*_ratio_kl(candidate, data, old_dist), data, cost_kl_coef, h)


def _ratio_kl(candidate, data: AdaptationData, old_dist) -> tuple[np.ndarray, np.ndarray]:
    """ρ_θ = π_θ/π_k at the batch's samples and KL(π_θ ‖ π_k) at its states, (N,) float64."""
    with torch.no_grad():
        params = candidate(data.obs)
        logp = candidate.dist_log_prob(params, data.actions)
        ratio = torch.exp(logp - data.log_probs).double().cpu().numpy()
        kl = candidate.dist_kl(params, old_dist).double().cpu().numpy()
    return ratio, kl


def _change_terms_from(ratio, kl, data: AdaptationData, cost_kl_coef, h: float) -> np.ndarray:
    """:func:`change_terms` from the candidate's ratios and KLs (:func:`_ratio_kl`)."""
    t = data.time_steps.detach().cpu().numpy().astype(np.float64)
    disc = np.power(data.gamma, t)
    cadv = data.cost_advantages.detach().double().cpu().numpy()
    lam_c = np.asarray(cost_kl_coef, dtype=np.float64)
    z = disc[:, None] * ((ratio - 1.0)[:, None] * cadv + (lam_c / h)[None, :] * kl[:, None])
    out = np.zeros((data.num_episodes, cadv.shape[1]))
    np.add.at(out, episode_ids(data), z)
    return out


def _objective_from(ratio, kl, data: AdaptationData, kl_coef: float, nu: np.ndarray):
    """Plug-in surrogate objective E_ν[(ρ_θ − 1) Â] − λ E_ν KL on ``data`` (no confidence), from
    the candidate's ratios and KLs (:func:`_ratio_kl`)."""
    adv = data.advantages.detach().double().cpu().numpy()
    return float(nu @ ((ratio - 1.0) * adv) - kl_coef * (nu @ kl)), float(nu @ kl)


def _t_quantile(alpha: float, df: int) -> float:
    """The (1 − α) quantile of Student's t with ``df`` ≥ 1 degrees of freedom (+∞ at α = 0)."""
    return t_quantile(1.0 - alpha, max(int(df), 1)) if alpha > 0 else np.inf


def _episode_spread(terms: np.ndarray, per_sample_std: np.ndarray, samples: float) -> np.ndarray:
    """A predicted per-episode standard deviation: the episodes' own (≥ 3 of them) or, with
    fewer, √(samples per episode) × the per-sample standard deviation (independence)."""
    if terms.shape[0] >= 3:
        return terms.std(axis=0, ddof=1)
    return np.sqrt(samples) * per_sample_std


def with_gae_lambda(data: AdaptationData, lam: float) -> AdaptationData:
    """The batch with its advantages Â, Â_{c_i} recomputed as GAE(γ, ``lam``) from its TD
    residuals (``data.td_errors``), episode by episode; unchanged without TD residuals or when
    ``lam`` is the batch's own λ."""
    if data.td_errors is None or float(lam) == float(data.lam):
        return data
    from scipy.signal import lfilter

    td = data.td_errors.detach().double().cpu().numpy()
    t = data.time_steps.detach().cpu().numpy().astype(np.int64)
    e = episode_ids(data)
    grid = np.zeros((int(t.max()) + 1, data.num_episodes, td.shape[1]))
    grid[t, e] = td
    factor = float(data.gamma) * float(lam)
    adv = lfilter([1.0], [1.0, -factor], grid[::-1], axis=0)[::-1][t, e]
    return dataclasses.replace(
        data,
        advantages=torch.as_tensor(adv[:, 0], dtype=data.advantages.dtype),
        cost_advantages=torch.as_tensor(adv[:, 1:], dtype=data.cost_advantages.dtype),
        lam=float(lam),
    )


def step_scales(cfg: DualConfig) -> list[float]:
    """β = min_step_scale · 2^j ≤ max_step_scale, increasing (the pre-registered order)."""
    out, b = [], float(cfg.min_step_scale)
    while b <= cfg.max_step_scale * (1 + 1e-12):
        out.append(b)
        b *= 2.0
    return out or [float(cfg.max_step_scale)]


TOO_FEW_EPISODES = (
    "the high-confidence certificate needs at least 3 episodes per task (1 to choose the step, "
    "2 to test it); with fewer every step is rejected (status 'too-few-episodes'): raise the "
    "episodes per task or set adaptation.certification: plug-in"
)


def _too_few_episodes(policy, data, constraints, k: int, alpha: float):
    """The step with fewer than 3 episodes: nothing can be certified, π_{k+1} = π_k."""
    import warnings

    warnings.warn(TOO_FEW_EPISODES, UserWarning, stacklevel=3)
    p = data.num_costs
    jc = data.episode_costs.detach().double().cpu().numpy().mean(axis=0)
    zeros = np.zeros(p)
    info = DualStepInfo(
        status="too-few-episodes",
        certification="rejected",
        backtracks=0,
        multipliers=zeros,
        kl_coef=float("nan"),
        cost_kl_coef=np.full(p, np.nan),
        kl=0.0,
        weight_kl=0.0,
        predicted_costs=jc.copy(),
        predicted_objective=0.0,
        cost_returns=jc,
        limits=constraints.limits,
        seconds={"dual_seconds": 0.0, "projection_seconds": 0.0, "certification_seconds": 0.0},
        state=DualState(k),
        certificate={"step": k, "alpha": alpha, "reason": TOO_FEW_EPISODES},
    )
    return policy.clone(), info


def _previous_batch_for(policy, data: AdaptationData, cfg: DualConfig, state):
    """The previous step's batch if ``fit_on_previous_batch`` may use it: the previous step
    returned exactly this policy (the state belongs to this adaptation), and both batches have
    sources of the same horizon and number of costs; else None."""
    if not (cfg.fit_on_previous_batch and isinstance(state, DualState)):
        return None
    if state.policy_params is None or not state.critic_batches or data.source is None:
        return None
    prev = state.critic_batches[0]
    if prev is None or prev.horizon != data.source.horizon:
        return None
    if prev.num_costs != data.source.num_costs:
        return None
    params = flat_params(policy).detach()
    if params.shape != state.policy_params.shape or not torch.equal(params, state.policy_params):
        return None
    return prev


def _join_batches(earlier, data: AdaptationData) -> AdaptationData:
    """``earlier``'s episodes followed by ``data``'s, estimated as ``data`` was (γ, GAE λ,
    critic kind); the TD residuals are refitted by the caller."""
    import copy

    from safemeta.rollouts.estimate import estimate

    spec = data.critic_spec
    critic = "linear" if spec is None else spec if isinstance(spec, str) else copy.deepcopy(spec)
    return estimate(data.source.after(earlier), data.gamma, data.lam, critic)


def high_confidence_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    cfg: DualConfig,
    steps: int = 0,
    critic_batches: tuple = (),
):
    """One ``dual`` step with the high-confidence certificate: :func:`high_confidence_gen`
    with the per-task Fisher solve."""
    return run_serial(high_confidence_gen(policy, data, constraints, cfg, steps, critic_batches))


def high_confidence_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    cfg: DualConfig,
    steps: int = 0,
    critic_batches: tuple = (),
    clock=time.perf_counter,
    earlier=None,
):
    """One ``dual`` step with the high-confidence certificate (``docs/concepts.md``), as a
    step generator (``safemeta.adaptation.batched``: the natural candidate's Fisher solve is
    yielded; ``clock`` times the ``seconds`` diagnostics).

    1. Spend α_k = spent_alpha(1 − confidence, k) at step k = steps + 1; per constraint a_J =
       α_k·share/p bounds J_{c_i}(π_k) and a_Δ = α_k(1 − share)/p the candidate's cost change.
    2. Split the E episodes: the first ⌊split·E⌋ choose the candidate, the rest (≥ 2) test it;
       both use GAE(``certificate_lambda``) advantages (:func:`with_gae_lambda`). With
       ``earlier`` (the previous step's batch, see ``fit_on_previous_batch``) the candidate is
       chosen on all of ``earlier``'s episodes and tested on all E of this batch.
    3. UCB_J = mean_upper(episode costs of all E episodes, a_J, ``bound``) and the allowed change
       A_i = max(0, ℓ_i − UCB_J,i).
    4. Candidate selection on the fitting episodes only (by default :func:`natural_candidate`;
       ``candidate_selection: tilt`` uses the sample dual and the projection) with limits
       Ĵ_fit + Â − m, where Â predicts A from the fitting episodes and the margin m (updated
       ``margin_iterations`` times, at most 3 first widths) is the predicted shortfall of the
       candidate's test bound: m += max(0, Δ̂_fit + inflation·t·ŝ/√n_test − Â). A constraint
       whose fitting episodes show a violation with confidence (lower bound above ℓ_i) makes
       it a recovery step, aiming at ℓ_i.
    5. Safety test on the held-out episodes, β = min_step_scale·2^j in increasing order up to
       max_step_scale, stopping at the first failure (:func:`fixed_sequence`); each test is
       :func:`safety_test` of φ + β(θ − φ).
    6. Of the certified β, take the largest whose plug-in objective (all episodes) is ≥ 0
       (``require_improvement``; in a recovery step the largest certified β); none:
       π_{k+1} = π_k (``rejected``). Every candidate of the certified prefix is covered by the
       same level, so choosing among them keeps the guarantee.
    """
    t0 = clock()
    p = data.num_costs
    k = int(steps) + 1
    alpha = spent_alpha(1.0 - cfg.confidence, k, cfg.confidence_spending, cfg.planned_steps)
    a_cost = alpha * cfg.cost_bound_share / p
    a_change = alpha * (1.0 - cfg.cost_bound_share) / p
    E = data.num_episodes
    own_source = data.source  # this step's episodes: the next step's earlier batch
    if earlier is not None and E >= 2:
        # fit on the earlier batch, test on every episode of this one (order: earlier episodes
        # first); the critic sees the earlier batch only. The earlier episodes are π_{k−1}'s
        # (π_k's after a rejected step), used as they are: they only choose the candidate.
        data = _join_batches(earlier, data)
        n_fit, critic_batches = earlier.num_episodes, ()
        E = data.num_episodes
    else:
        earlier = None
        n_fit = min(max(1, int(np.floor(cfg.certificate_split * E))), E - 2)
        if E < 3 or n_fit < 1:
            return _too_few_episodes(policy, data, constraints, k, alpha)
    n_test = E - n_fit
    # the critic of the step sees the fitting episodes (and the previous step's batch, which is
    # independent of this one) only: the candidate, and the baseline of every held-out
    # episode's test statistic, then do not depend on the held-out episodes
    held_out = held_out_td_errors(data, n_fit, critic_batches)
    if held_out is not None:
        data = dataclasses.replace(data, td_errors=held_out, lam=float("nan"))
    data = with_gae_lambda(data, cfg.certificate_lambda)
    ids = episode_ids(data)
    fit = subset_episodes(data, np.arange(n_fit), ids)
    test = subset_episodes(data, np.arange(n_fit, E), ids)
    limits = constraints.limits
    h = horizon_factor(data)

    # --- the bound on J_c(π_k), all episodes (they are iid draws of π_k's cost) -----------
    # (with an earlier batch: this batch's episodes only)
    ep_costs = data.episode_costs.detach().double().cpu().numpy()
    if earlier is not None:
        ep_costs = ep_costs[n_fit:]
    n_cost = ep_costs.shape[0]
    cost_range = cost_range_for(cfg.cost_range, p, cfg.bound)
    cost_bound = (
        mean_upper(ep_costs, a_cost, cfg.bound, cost_range) if a_cost > 0 else np.full(p, np.inf)
    )
    allowed = allowed_change(cost_bound, limits)
    jc_all = ep_costs.mean(axis=0)

    # --- candidate selection on the fitting episodes only -----------------------------------
    fit_costs = fit.episode_costs.detach().double().cpu().numpy()
    jc_fit = fit_costs.mean(axis=0)
    disc_fit = np.power(fit.gamma, fit.time_steps.detach().cpu().numpy().astype(np.float64))
    samples_per_ep = fit.num_samples / max(n_fit, 1)
    if n_fit >= 2:
        spread_c = fit_costs.std(axis=0, ddof=1)
    else:  # one fitting episode: a rough per-sample proxy (only a prediction)
        cadv_fit = fit.cost_advantages.detach().double().cpu().numpy()
        spread_c = np.sqrt(samples_per_ep) * (disc_fit[:, None] * cadv_fit).std(axis=0)
    q_cost = _t_quantile(a_cost, n_cost - 1)
    # the bound on J_c(π_k) does not depend on the candidate: predicted without inflation
    pred_cost_bound = jc_fit + q_cost * spread_c / np.sqrt(n_cost)
    pred_allowed = allowed_change(pred_cost_bound, limits)
    # a recovery step only where the fitting episodes show a violation with confidence (their
    # lower bound above ℓ): near the limit a noisy Ĵ_c > ℓ must not trigger a retreat
    lcb_fit = jc_fit - (
        _t_quantile(a_cost, n_fit - 1) * spread_c / np.sqrt(n_fit) if n_fit >= 2 else np.inf
    )
    viol_fit = lcb_fit > limits
    recovery = bool(np.any(viol_fit))  # the candidate is a recovery step
    nu_fit = visitation_weights(fit, cfg.visitation)
    # rows of the fitting and held-out episodes in ``data`` (fit ⊕ test scattered back gives
    # every per-sample array of the whole batch without another forward pass over it)
    fit_rows, test_rows = np.flatnonzero(ids < n_fit), np.flatnonzero(ids >= n_fit)
    with torch.no_grad():
        old_fit = policy(fit.obs)
        old_test = policy(test.obs)
    q_change = _t_quantile(a_change, n_test - 1)
    margin = np.zeros(p)
    width0 = None
    prop = None
    # the natural candidate's gradients and Fisher solves do not depend on the limits: once
    moments = None
    if _selection(cfg) == "natural":
        moments = yield from natural_moments_gen(policy, fit, cfg, nu_fit, h)
    for it in range(cfg.margin_iterations + 1):
        lim_fit = jc_fit + pred_allowed - margin
        # a constraint the fitting episodes see violated: aim at the limit itself (the dual
        # falls back to the recovery step when the step cannot reach it)
        lim_fit = np.where(viol_fit, np.minimum(limits, jc_fit) - margin, lim_fit)
        new = yield from _propose_gen(
            policy,
            fit,
            jc_fit,
            lim_fit,
            cfg,
            nu_fit,
            h,
            allow_infeasible_start=True,
            moments=moments,
        )
        if prop is not None and new.solution.status == "recovery" != prop.solution.status:
            break  # the tightened target is out of reach: keep the last candidate that met it
        prop = new
        if it == cfg.margin_iterations:
            break
        ratio, kl_s = _ratio_kl(prop.policy, fit, old_fit)
        terms = _change_terms_from(ratio, kl_s, fit, prop.cost_kl_coef, h)
        per_sample = disc_fit[:, None] * (
            (ratio - 1.0)[:, None] * fit.cost_advantages.double().numpy()
            + (prop.cost_kl_coef / h)[None, :] * kl_s[:, None]
        )
        spread = _episode_spread(terms, per_sample.std(axis=0), samples_per_ep)
        width = cfg.width_inflation * q_change * spread / np.sqrt(n_test)
        width0 = width if width0 is None else width0
        shortfall = terms.mean(axis=0) + width - pred_allowed
        if np.all(shortfall <= 0):
            break
        # the margin never exceeds 3 first widths (a target far out of reach breaks λ's tuning)
        margin = np.minimum(margin + np.maximum(shortfall, 0.0), 3.0 * width0)
    t1 = clock()

    # --- the safety test on the held-out episodes, fixed sequence of step sizes -------------
    cand = prop.policy
    phi = flat_params(policy).detach()
    theta = flat_params(cand).detach()
    scales = step_scales(cfg)

    tested: dict[float, tuple[np.ndarray, np.ndarray]] = {}  # β -> held-out (ratio, KL)

    def test_scale(beta: float):
        set_flat_params(cand, phi + beta * (theta - phi))
        tested[beta] = _ratio_kl(cand, test, old_test)
        terms = _change_terms_from(*tested[beta], test, prop.cost_kl_coef, h)
        return safety_test(terms, cost_bound, limits, a_change)

    def ratio_kl_on_all(beta: float):  # the candidate at β on every sample of ``data``
        set_flat_params(cand, phi + beta * (theta - phi))
        on_fit = _ratio_kl(cand, fit, old_fit)
        out = []
        for f, t in zip(on_fit, tested[beta]):
            a = np.empty(data.obs.shape[0], dtype=np.float64)
            a[fit_rows] = f
            a[test_rows] = t
            out.append(a)
        return tuple(out)

    passed, _ = fixed_sequence(scales, test_scale)
    nu_all = visitation_weights(data, cfg.visitation)
    chosen = None
    objective = kl = 0.0
    for beta, result in reversed(passed):
        ratio_kl_all = ratio_kl_on_all(beta)
        objective, kl = _objective_from(*ratio_kl_all, data, prop.kl_coef, nu_all)
        if recovery or objective >= 0.0 or not cfg.require_improvement:
            chosen = (beta, result)
            break
    t2 = clock()

    sol = prop.solution
    if chosen is None:
        set_flat_params(cand, phi)
        outcome, beta, change_bound, objective, kl = "rejected", 0.0, np.zeros(p), 0.0, 0.0
        predicted = jc_all.copy()
        backtracks = len(scales)
    else:
        beta, result = chosen
        set_flat_params(cand, phi + beta * (theta - phi))
        outcome = "accepted" if beta >= 1.0 else "backtracked"
        backtracks = sum(1 for b in scales if beta < b <= 1.0)
        change_bound = result.change_bound
        # the chosen step's ratios and KLs on all episodes, from its objective just above
        terms_all = _change_terms_from(*ratio_kl_all, data, prop.cost_kl_coef, h)
        predicted = jc_all + terms_all.mean(axis=0)
    info = DualStepInfo(
        status=sol.status,
        certification=outcome,
        backtracks=backtracks,
        multipliers=np.where(np.isfinite(sol.multipliers), sol.multipliers, -1.0),
        kl_coef=prop.kl_coef,
        cost_kl_coef=prop.cost_kl_coef,
        kl=float(kl),
        weight_kl=float(sol.kl),
        predicted_costs=np.asarray(predicted, dtype=np.float64),
        predicted_objective=float(objective),
        cost_returns=jc_all,
        limits=limits,
        seconds={
            "dual_seconds": t1 - t0,
            "projection_seconds": 0.0,
            "certification_seconds": t2 - t1,
        },
        state=DualState(
            k,
            (own_source,) if own_source is not None else (),
            flat_params(cand).detach().clone(),
        ),
        certificate={
            "step": k,
            "alpha": alpha,
            "cost_bound": cost_bound,
            "allowed": allowed,
            "change_bound": change_bound,
            "step_scale": float(beta),
            "tested_scales": [float(b) for b, _ in passed],
            "fit_episodes": n_fit,
            "critic_fitted_on": (
                "all episodes"
                if held_out is None
                else "the previous batch"
                if earlier is not None
                else "fitting episodes" + (" and the previous batch" if critic_batches else "")
            ),
            "fit_on_previous_batch": earlier is not None,
            "test_episodes": n_test,
            "margin": margin,
            "proposal_norm": float(torch.linalg.vector_norm(theta - phi)),
        },
    )
    return cand, info


def _natural_projection_gen(new, data, nu_t, target, cfg: DualConfig):
    """θ = φ + F⁻¹ g: the Newton step of min_θ E_ν KL(π_θ ‖ π_u*) at θ = φ.

    At φ the gradient of the objective is −g with g = ∇_θ E_ν[log π_θ(a|s) B/η], and its Hessian
    is the Fisher matrix F of E KL(π_φ ‖ π_θ), so the step is the natural gradient of the tilt's
    log-density ratio (solved by conjugate gradient with Fisher-vector products).
    """
    params = list(new.parameters())
    logp = new.log_prob(data.obs, data.actions)
    g = flat_grad((nu_t * target) @ logp, params)
    stride = max(1, data.obs.shape[0] // cfg.fisher_samples)
    if cfg.fisher_weighting == "visitation":
        w = nu_t[::stride].to(data.obs.dtype)
        weights = w / w.sum()
    else:
        weights = None  # the mean KL
    sol = yield FisherSolve(
        new, data.obs[::stride], weights, cfg.fisher_damping, g[None], cfg.projection_steps
    )
    x = sol.x[0]
    set_flat_params(new, flat_params(new) + x)


def _mean_kl(new, obs, nu_t, old_dist) -> float:
    with torch.no_grad():
        return float(nu_t @ new.dist_kl(new(obs), old_dist))


def _project_gen(policy, data, prob, sol, cfg: DualConfig, nu_t, old_dist):
    """π_θ ≈ π_{u*} in the policy class, θ starting at φ (step 3 of the module docstring), as a
    step generator (the natural projection's Fisher solve yielded)."""
    dtype = data.obs.dtype
    target = torch.as_tensor(sol.scores / sol.eta, dtype=dtype)
    new = policy.clone()
    if cfg.projection == "natural":
        yield from _natural_projection_gen(new, data, nu_t, target, cfg)
        return new
    opt = torch.optim.Adam(new.parameters(), lr=cfg.projection_lr)
    if cfg.projection == "likelihood":
        w = prob.sample_weights(sol.multipliers) if sol.status != "recovery" else None
        weights = torch.as_tensor(w if w is not None else _recovery_weights(prob, sol), dtype=dtype)
    for _ in range(cfg.projection_steps):
        opt.zero_grad(set_to_none=True)
        params = new(data.obs)
        if cfg.projection == "kl":
            logp = new.dist_log_prob(params, data.actions)
            ratio = torch.exp(logp - data.log_probs)
            kl = new.dist_kl(params, old_dist)
            loss = nu_t @ kl - (nu_t * ratio) @ target
        else:
            loss = -(weights @ new.dist_log_prob(params, data.actions))
        loss.backward()
        opt.step()
    return new


def _recovery_weights(prob: DualProblem, sol: DualSolution) -> np.ndarray:
    z = prob.log_base + sol.scores / sol.eta
    z = z - z.max()
    w = np.exp(z)
    return w / w.sum()


register_rule("dual", dual_step, DualConfig, batched=batched_rule(dual_step_gen))
