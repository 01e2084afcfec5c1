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
4. **Certify** by importance sampling:
   Û_i(θ) = Ĵ_{c_i} + h·E_ν[ρ_θ Â_{c_i}] + λ_{c_i} E_ν KL(π_θ‖π_k) must be ≤ d_i + δ_i − m_i
   and the surrogate objective E_ν[ρ_θ Â] − λ E_ν KL must be ≥ 0;
   otherwise backtrack θ ← φ + β^j (θ − φ); if no j works, keep π_k. When π_k itself violates
   (Ĵ_c > d + δ − m), the step is the recovery tilt and certification asks that the violated
   surrogate costs decrease.

The advantages are centred under the base measure (E_ν Â = E_ν Â_c = 0), so that the surrogate of
π_k itself equals Ĵ_c exactly, as in the exact problem (E_{π_k} A^{π_k} = 0).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch
from scipy.optimize import brentq

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate,
    cost_estimate_option,
    horizon_factor,
    register_rule,
    ucb_confidence_option,
    visitation_option,
    visitation_weights,
)
from safemeta.adaptation.dual_math import DualProblem, DualSolution, solve_dual
from safemeta.config import option
from safemeta.errors import UserError
from safemeta.policies.params import flat_grad, flat_params, set_flat_params
from safemeta.policies.trust_region import conjugate_gradient, fisher_vector_product


@dataclasses.dataclass
class DualConfig:
    """Hyperparameters of the ``dual`` adaptation step (problem (1), method.md §2.3)."""

    coef_mode: str = option(
        "calibrated",
        "How λ, λ_c are set: `tuned` (λ = λ_c chosen per step so the KL ≈ target_kl, the "
        "paper's rule), `calibrated` (tuned, plus constraints tightened by the calibrated "
        "margin m), `fixed` (kl_coef and cost_kl_coef as given, e.g. certified bounds).",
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

    def as_dict(self) -> dict:
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = v.tolist()
        return out


def _problem(data, cost_returns, limits, kl_coef, cost_kl_coef, nu, h) -> DualProblem:
    adv = data.advantages.detach().double().cpu().numpy()
    cadv = data.cost_advantages.detach().double().cpu().numpy()
    adv = adv - nu @ adv
    cadv = cadv - nu @ cadv
    return DualProblem.build(adv, cadv, cost_returns, limits, kl_coef, cost_kl_coef, h, nu)


def tune_kl_coef(
    data_problem, target_kl: float, ratio: float, lo: float = 1e-6, hi: float = 1e6
) -> tuple[float, DualSolution]:
    """λ (with λ_c = ratio·λ) such that the solved tilt's KL equals ``target_kl``.

    The tilt's KL decreases as λ grows; Brent's method on log λ. Returns (λ, solution).
    """

    def solve(log_lam: float) -> DualSolution:
        lam = float(np.exp(log_lam))
        prob = dataclasses.replace(
            data_problem,
            kl_coef=lam,
            cost_kl_coef=np.full(data_problem.num_constraints, ratio * lam),
        )
        return solve_dual(prob, tol=1e-8)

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
    indices of the violated constraints given) the violated surrogate costs must decrease. The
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
            ok = bool(np.sum(costs[recovery]) < np.sum(jc[recovery]))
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


def dual_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
):
    """One adaptation step of problem (1) (method.md §2.3). Returns ``(new_policy, info)``.

    ``policy`` is π_k (left unchanged); ``new_policy`` is a new object (π_k's clone when the
    certification rejects every step). ``state`` is unused (the step is memoryless).
    """
    del state
    cfg = config or DualConfig()
    t0 = time.perf_counter()
    p = data.num_costs
    if constraints.thresholds.shape != (p,):
        raise UserError(
            f"the task has {p} cost signals but {constraints.thresholds.shape[0]} thresholds"
        )
    nu = visitation_weights(data, cfg.visitation)
    h = horizon_factor(data)
    jc = cost_estimate(data, cfg.cost_estimate, cfg.ucb_confidence)
    limits = constraints.limits

    if cfg.coef_mode == "fixed":
        prob = _problem(data, jc, limits, cfg.kl_coef, cfg.cost_kl_coef, nu, h)
        sol = solve_dual(prob)
        lam, lam_c = cfg.kl_coef, np.full(p, cfg.cost_kl_coef)
    else:
        prob = _problem(data, jc, limits, 1.0, cfg.cost_kl_ratio, nu, h)
        lam, sol = tune_kl_coef(prob, cfg.target_kl, cfg.cost_kl_ratio)
        lam_c = np.full(p, cfg.cost_kl_ratio * lam)
        prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
    t1 = time.perf_counter()

    # --- projection -------------------------------------------------------------------------
    dtype = data.obs.dtype
    nu_t = torch.as_tensor(nu, dtype=dtype)
    adv_t = torch.as_tensor(prob.advantages, dtype=dtype)
    cadv_t = torch.as_tensor(prob.cost_advantages, dtype=dtype)
    with torch.no_grad():
        old_dist = policy(data.obs)
    new = _project(policy, data, prob, sol, cfg, nu_t, old_dist)
    if cfg.coef_mode != "fixed" and cfg.kl_rule == "policy":
        # The KL rule on the step itself: the Gaussian class captures only part of the tilt, so
        # the tilt's target is raised by the measured ratio and λ re-tuned once (secant step in
        # the tilt target), then projected again.
        kl1 = _mean_kl(new, data.obs, nu_t, old_dist)
        if kl1 > 0 and abs(kl1 / cfg.target_kl - 1.0) > 0.25:
            tilt_target = float(np.clip(cfg.target_kl**2 / kl1, cfg.target_kl, cfg.max_tilt_kl))
            base = dataclasses.replace(
                prob, kl_coef=1.0, cost_kl_coef=np.full(p, cfg.cost_kl_ratio)
            )
            lam, sol = tune_kl_coef(base, tilt_target, cfg.cost_kl_ratio)
            lam_c = np.full(p, cfg.cost_kl_ratio * lam)
            prob = dataclasses.replace(prob, kl_coef=lam, cost_kl_coef=lam_c)
            new = _project(policy, data, prob, sol, cfg, nu_t, old_dist)
    t2 = time.perf_counter()

    # --- certification ----------------------------------------------------------------------
    cert = certify(
        policy,
        new,
        data,
        nu_t=nu_t,
        advantages=adv_t,
        cost_advantages=cadv_t,
        cost_returns=jc,
        limits=limits,
        kl_coef=lam,
        cost_kl_coef=lam_c,
        h_factor=h,
        recovery=list(sol.violated) if sol.status == "recovery" else None,
        require_improvement=cfg.require_improvement,
        max_backtracks=cfg.max_backtracks,
        backtrack_ratio=cfg.backtrack_ratio,
        old_dist=old_dist,
    )
    new = cert.policy
    t3 = time.perf_counter()
    info = DualStepInfo(
        status=sol.status,
        certification=cert.outcome,
        backtracks=cert.backtracks,
        multipliers=np.where(np.isfinite(sol.multipliers), sol.multipliers, -1.0),
        kl_coef=float(lam),
        cost_kl_coef=np.asarray(lam_c, dtype=np.float64),
        kl=cert.kl,
        weight_kl=float(sol.kl),
        predicted_costs=cert.predicted_costs,
        predicted_objective=cert.predicted_objective,
        cost_returns=jc,
        limits=limits,
        seconds={
            "dual_seconds": t1 - t0,
            "projection_seconds": t2 - t1,
            "certification_seconds": t3 - t2,
        },
    )
    return new, info


def _natural_projection(new, data, nu_t, target, cfg: DualConfig) -> None:
    """θ = φ + F⁻¹ g: the Newton step of min_θ E_ν KL(π_θ ‖ π_u*) at θ = φ.

    At φ the gradient of the objective is −g with g = ∇_θ E_ν[log π_θ(a|s) B/η], and its Hessian
    is the Fisher matrix F of E KL(π_φ ‖ π_θ), so the step is the natural gradient of the tilt's
    log-density ratio (solved by conjugate gradient with Fisher-vector products).
    """
    params = list(new.parameters())
    logp = new.log_prob(data.obs, data.actions)
    g = flat_grad((nu_t * target) @ logp, params)
    stride = max(1, data.obs.shape[0] // cfg.fisher_samples)
    fvp = fisher_vector_product(new, data.obs[::stride], damping=cfg.fisher_damping)
    x = conjugate_gradient(fvp, g, iters=cfg.projection_steps)
    set_flat_params(new, flat_params(new) + x)


def _mean_kl(new, obs, nu_t, old_dist) -> float:
    with torch.no_grad():
        return float(nu_t @ new.dist_kl(new(obs), old_dist))


def _project(policy, data, prob, sol, cfg: DualConfig, nu_t, old_dist):
    """π_θ ≈ π_{u*} in the policy class, θ starting at φ (step 3 of the module docstring)."""
    dtype = data.obs.dtype
    target = torch.as_tensor(sol.scores / sol.eta, dtype=dtype)
    new = policy.clone()
    if cfg.projection == "natural":
        _natural_projection(new, data, nu_t, target, cfg)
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


register_rule("dual", dual_step, DualConfig)
