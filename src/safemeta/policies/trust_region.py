"""Trust-region machinery: conjugate gradient, Fisher-vector products, line search, a TRPO step.

TRPO (Schulman et al., 2015, "Trust Region Policy Optimization", appendix C) approximately solves

    min_θ  L(θ)   s.t.  mean_s KL(π_θold(.|s) ‖ π_θ(.|s)) ≤ max_kl

by the natural-gradient step  θ = θ_old − β^j · sqrt(2·max_kl / xᵀFx) · x,  with F the Fisher matrix
(the Hessian of the mean KL at θ_old), x ≈ F⁻¹∇L by conjugate gradient on Fisher-vector products,
and the backtracking exponent j chosen by a line search that checks the KL and the actual decrease
of L. Used for the meta-policy update of Algorithm 2 (method.md §3) and by the CPO/CRPO baselines.

A *policy* here is an ``nn.Module`` whose ``forward(obs)`` returns its per-state distribution
parameters (``(mean, log_std)`` of a diagonal Gaussian for
:class:`safemeta.policies.GaussianMLPPolicy`) and which offers ``dist_kl(params_p, params_q)``;
all its parameters are optimised (they must all require gradients).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch
from torch import nn

from safemeta.policies.params import flat_grad, flat_params, set_flat_params

Avp = Callable[[torch.Tensor], torch.Tensor]


def conjugate_gradient(
    Avp: Avp, b: torch.Tensor, iters: int = 10, residual_tol: float = 1e-10
) -> torch.Tensor:
    """Approximate solution x of A x = b for a symmetric positive-definite A given as x ↦ A x.

    Args:
        Avp: matrix-vector product with A (e.g. :func:`fisher_vector_product`).
        b: right-hand side, 1-D.
        iters: maximum number of CG iterations (exact after ``len(b)`` in exact arithmetic).
        residual_tol: stop when the squared residual norm ‖b − A x‖² falls below this.

    Returns:
        x, a 1-D tensor like ``b`` (detached).
    """
    b = b.detach()
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = torch.dot(r, r)
    for _ in range(int(iters)):
        if rr <= residual_tol:
            break
        Ap = Avp(p).detach()
        pAp = torch.dot(p, Ap)
        if pAp <= 0:  # not positive definite along p (numerically): stop with what we have
            break
        alpha = rr / pAp
        x += alpha * p
        r -= alpha * Ap
        rr_new = torch.dot(r, r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def fisher_vector_product(policy: nn.Module, obs: torch.Tensor, damping: float = 0.1) -> Avp:
    """v ↦ (F + damping·I) v, with F = ∇²_θ mean_n KL(π_θold(.|s_n) ‖ π_θ(.|s_n)) at θ = θ_old.

    θ_old is the policy's current parameters (take the product *before* changing them). The first
    derivative of the mean KL is built once, with its graph kept; each call is then one backward
    pass through it (double backprop), about the cost of two policy gradients on ``obs``.

    Args:
        policy: module with ``forward(obs) -> (mean, log_std)``.
        obs: ``(N, obs_dim)`` states s_n (a subsample is often enough).
        damping: Tikhonov damping added to F (keeps CG well conditioned).
    """
    params = list(policy.parameters())
    with torch.no_grad():
        old = policy(obs)
    kl = policy.dist_kl(old, policy(obs)).mean()
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        hv = flat_grad(torch.dot(grad_kl, v.detach()), params, retain_graph=True)
        return hv + damping * v

    return fvp


@dataclasses.dataclass(frozen=True)
class LineSearchResult:
    """Outcome of :func:`backtracking_line_search`.

    ``x`` is the accepted point (``x0`` when nothing was accepted); ``step_fraction`` = ratio^j
    (0 when nothing was accepted); ``backtracks`` = j, the number of shrinks before acceptance
    (the number of trials − 1 when nothing was accepted); ``value`` = f(x); ``improvement`` =
    f(x0) − f(x); ``expected_improvement`` = the first-order prediction for the accepted fraction.
    """

    x: torch.Tensor
    accepted: bool
    step_fraction: float
    backtracks: int
    value: float
    value_before: float
    improvement: float
    expected_improvement: float


def backtracking_line_search(
    f: Callable[[torch.Tensor], float],
    x0: torch.Tensor,
    step: torch.Tensor,
    expected_improve: float,
    accept: Callable[[torch.Tensor, float, float], bool],
    max_backtracks: int = 10,
    ratio: float = 0.5,
    *,
    f0: float | None = None,
) -> LineSearchResult:
    """Try x = x0 + ratio^j · step for j = 0, 1, …, max_backtracks; return the first accepted one.

    Args:
        f: the objective to *minimise*, x ↦ float.
        x0: the starting point (1-D).
        step: the full step (1-D).
        expected_improve: the predicted decrease f(x0) − f(x0 + step) of the full step, to first
            order (−∇f·step); scaled by ratio^j for shorter steps.
        accept: ``accept(x, improvement, expected_improvement) -> bool`` decides a trial (e.g.
            improvement > 0 and a KL or constraint check evaluated at x).
        max_backtracks: the largest j tried.
        ratio: the shrink factor β ∈ (0, 1).
        f0: f(x0) if already known (saves one evaluation).
    """
    if not 0.0 < ratio < 1.0:
        raise ValueError(f"ratio must be in (0, 1), got {ratio}")
    value_before = float(f(x0)) if f0 is None else float(f0)
    for j in range(int(max_backtracks) + 1):
        frac = ratio**j
        x = x0 + frac * step
        value = float(f(x))
        improvement = value_before - value
        expected = float(expected_improve) * frac
        if math.isfinite(value) and accept(x, improvement, expected):
            return LineSearchResult(x, True, frac, j, value, value_before, improvement, expected)
    return LineSearchResult(
        x0, False, 0.0, int(max_backtracks), value_before, value_before, 0.0, 0.0
    )


@dataclasses.dataclass(frozen=True)
class TRPOInfo:
    """What :func:`trpo_step` did.

    ``accepted``: whether the parameters changed. ``step_fraction``: β^j of the full natural step;
    ``step_norm``: ‖θ_new − θ_old‖₂. ``kl``: mean KL(π_old ‖ π_new) on ``obs``. ``loss_before``,
    ``loss_after``, ``improvement`` = loss_before − loss_after, ``expected_improvement`` (first
    order, for the accepted fraction). ``backtracks``: shrinks before acceptance. ``grad_norm``:
    ‖∇L‖₂. ``reason``: ``"accepted"``, ``"line search failed"`` or why no step was tried.
    """

    accepted: bool
    step_fraction: float
    step_norm: float
    kl: float
    loss_before: float
    loss_after: float
    improvement: float
    expected_improvement: float
    backtracks: int
    grad_norm: float
    reason: str

    def as_dict(self) -> dict[str, float | int | bool | str]:
        return dataclasses.asdict(self)


def trpo_step(
    policy: nn.Module,
    obs: torch.Tensor,
    loss_fn: Callable[[nn.Module], torch.Tensor],
    max_kl: float,
    *,
    gradient: torch.Tensor | None = None,
    accept_fn: Callable[[nn.Module], bool] | None = None,
    damping: float = 0.1,
    cg_iters: int = 10,
    max_backtracks: int = 10,
    backtrack_ratio: float = 0.5,
    accept_ratio: float = 0.0,
    fvp_obs: torch.Tensor | None = None,
) -> TRPOInfo:
    """One TRPO natural-gradient step on ``policy``, in place; see the module docstring.

    Args:
        policy: module with ``forward(obs) -> (mean, log_std)``; its current parameters are θ_old.
        obs: ``(N, obs_dim)`` states on which the mean KL(π_old ‖ π_θ) is measured.
        loss_fn: ``loss_fn(policy) -> scalar tensor`` L(θ) to *minimise* (e.g. the negative
            importance-weighted surrogate −mean_n ρ_θ,n Â_n); evaluated without gradient in the
            line search.
        max_kl: the trust-region radius δ on the mean KL.
        gradient: ∇L at θ_old as a flat vector, if it is not the gradient of ``loss_fn`` (e.g.
            the Hessian-free meta-gradient of method.md §3 with a surrogate for the line search);
            by default the gradient of ``loss_fn(policy)``.
        accept_fn: extra condition at a trial point, ``accept_fn(policy) -> bool`` (e.g. a
            surrogate cost that must not increase).
        damping: Fisher damping. cg_iters: CG iterations. max_backtracks, backtrack_ratio: line
            search. accept_ratio: also require improvement ≥ accept_ratio · expected_improvement.
        fvp_obs: states for the Fisher matrix (default ``obs``); a subsample is cheaper.

    Returns:
        :class:`TRPOInfo`. A trial is accepted when its loss is finite and strictly lower, its
        KL ≤ max_kl, and ``accept_fn`` agrees; if none is, θ_old is restored.
    """
    if not max_kl > 0:
        raise ValueError(f"max_kl must be positive, got {max_kl}")
    params = list(policy.parameters())
    theta_old = flat_params(params)
    with torch.no_grad():
        old_dist = policy(obs)
    if gradient is None:
        loss = loss_fn(policy)
        g = flat_grad(loss, params)
        loss_before = float(loss.detach())
    else:
        g = gradient.detach().reshape(-1)
        with torch.no_grad():
            loss_before = float(loss_fn(policy))
    grad_norm = float(g.norm())

    def no_step(reason: str) -> TRPOInfo:
        return TRPOInfo(
            False, 0.0, 0.0, 0.0, loss_before, loss_before, 0.0, 0.0, 0, grad_norm, reason
        )

    if not math.isfinite(grad_norm):
        return no_step("non-finite gradient")
    if grad_norm == 0.0:
        return no_step("zero gradient")
    fvp = fisher_vector_product(policy, obs if fvp_obs is None else fvp_obs, damping)
    x = conjugate_gradient(fvp, g, iters=cg_iters)
    shs = float(torch.dot(x, fvp(x)))
    if not (math.isfinite(shs) and shs > 0):
        return no_step("Fisher quadratic form not positive")
    scale = math.sqrt(2.0 * max_kl / shs)
    full_step = -scale * x
    expected_full = float(-torch.dot(g, full_step))

    last_kl: dict[str, float] = {}

    def f(theta: torch.Tensor) -> float:
        set_flat_params(params, theta)
        with torch.no_grad():
            last_kl["kl"] = float(policy.dist_kl(old_dist, policy(obs)).mean())
            return float(loss_fn(policy))

    def accept(theta: torch.Tensor, improvement: float, expected: float) -> bool:
        kl = last_kl["kl"]
        if not (math.isfinite(kl) and kl <= max_kl and improvement > 0):
            return False
        if improvement < accept_ratio * expected:
            return False
        return accept_fn is None or bool(accept_fn(policy))

    res = backtracking_line_search(
        f,
        theta_old,
        full_step,
        expected_full,
        accept,
        max_backtracks,
        backtrack_ratio,
        f0=loss_before,
    )
    set_flat_params(params, res.x)
    if not res.accepted:
        info = no_step("line search failed")
        return dataclasses.replace(info, backtracks=res.backtracks)
    return TRPOInfo(
        accepted=True,
        step_fraction=res.step_fraction,
        step_norm=float((res.x - theta_old).norm()),
        kl=last_kl["kl"],
        loss_before=loss_before,
        loss_after=res.value,
        improvement=res.improvement,
        expected_improvement=res.expected_improvement,
        backtracks=res.backtracks,
        grad_norm=grad_norm,
        reason="accepted",
    )


def weighted_fvp(policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
    """v ↦ (H + damping·I) v with H = ∇²_θ Σ_n w_n KL(π_θk(.|s_n) ‖ π_θ(.|s_n)) at θ = θ_k.

    ``weights`` (N,) should sum to 1 (the Fisher matrix of the weighted mean KL). One double
    backward per call, as :func:`fisher_vector_product`.
    """
    params = list(policy.parameters())
    with torch.no_grad():
        old = policy(obs)
    kl = weights @ policy.dist_kl(old, policy(obs)).to(weights.dtype)
    grad_kl = flat_grad(kl, params, create_graph=True)

    def fvp(v: torch.Tensor) -> torch.Tensor:
        return flat_grad(grad_kl @ v.detach(), params, retain_graph=True) + damping * v

    return fvp
