"""Batched linear algebra of many policies at once: stacked parameters, Fisher operators that
take several vectors per call, and conjugate gradient over many systems in lockstep.

The adaptation rules' batched entry points (``safemeta.adaptation.batched``) adapt every task of
a meta-iteration at once. Their expensive part is the conjugate gradient of the natural step
(``F⁻¹g`` with F the Fisher matrix, about 10 Fisher-vector products per right-hand side); here it
runs for K tasks × M right-hand sides together (:func:`batched_conjugate_gradient`), with one
:class:`FisherOperator` per task that takes all of the task's vectors in one call.

Fisher-vector products. For F = ∇²_θ Σ_n w_n KL(π_θk(.|s_n) ‖ π_θ(.|s_n)) at θ = θ_k, the
per-task reference (``safemeta.adaptation.cpo.weighted_fvp``) differentiates the KL twice by
autograd for every product. :func:`fisher_operator` computes the same matrix-vector product
without autograd:

- for :class:`~safemeta.policies.GaussianMLPPolicy` as the Gauss–Newton product
  F v = Jᵀ M J v, J the Jacobian of the network's outputs (μ, log σ) in θ and M the Hessian of the
  KL in (μ, log σ) at equality: diag(σ⁻²) for the mean and 2 for the log-std. This *is* the
  Hessian at θ = θ_k (the KL's gradient in (μ, log σ) vanishes there, so the second-derivative
  term of the outputs drops out); J v is one forward-mode pass and Jᵀu one reverse pass through
  the layers, both with the activations of θ_k computed once per operator (the autograd version
  recomputes them and builds a graph for every product). Equal to the autograd product to
  float rounding (tested).
- for any other policy class by ``torch.func``: the Hessian-vector product
  ``jvp(grad(kl), θ, v)`` of the same weighted KL, ``vmap``-ed over the vectors.

:func:`closed_form_operator` gives the hand-written operators only (None for a class without
one): the Gaussian one above and, for :class:`~safemeta.policies.TabularSoftmaxPolicy`, F v =
Σ_n w_n x_n ⊗ (diag p_n − p_n p_nᵀ)(Vᵀx_n) (the softmax's Fisher in the logits xᵀΘ). A Fisher
solve that asks for the closed form (``safemeta.adaptation.batched.FisherSolve.operator``) uses
it in the per-task driver too, with :func:`batched_conjugate_gradient` over the task's
right-hand sides, instead of autograd double backprop with one conjugate gradient per
right-hand side (≈ 2.5× cheaper for a 2×64 Gaussian policy on 500–750 states; on tables the
``torch.func`` operator is slower than autograd, the hand-written one is not).

Why the tasks' kernels are not stacked into ``bmm``/``vmap`` calls: on the CPU build this library
pins, one GEMM per task is as fast as one batched GEMM (the work is floating-point bound), and
``vmap(functional_call)`` or broadcasting over a task axis measured 1.3–2.5× slower than the
per-task kernels (``benchmarks/batched_kernels.py``). What batching buys is the shared control
flow: one CG iteration advances every system, and each operator sees all its vectors at once.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

#: ``apply(V, active) -> A V``: a batch of matrix-vector products, ``V`` of shape (K, M, P) and
#: ``active`` a (K, M) bool mask (rows that are not active may be returned as anything finite).
BatchedAvp = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def architecture(policy) -> tuple:
    """What must agree between policies for one batched step: the class and the parameter
    names, shapes and dtypes (the values may differ)."""
    return (type(policy),) + tuple(
        (n, tuple(p.shape), p.dtype) for n, p in policy.named_parameters()
    )


def same_architecture(policies: Sequence) -> bool:
    """True when every policy has the class and parameter layout of the first (and all are
    ``nn.Module`` s)."""
    if not policies or not all(isinstance(p, torch.nn.Module) for p in policies):
        return False
    first = architecture(policies[0])
    return all(architecture(p) == first for p in policies[1:])


# --- conjugate gradient over many systems ----------------------------------------------------


def batched_conjugate_gradient(
    apply: BatchedAvp, b: torch.Tensor, iters: int = 10, residual_tol: float = 1e-10
) -> torch.Tensor:
    """Solve A_k x = b_{k,m} for K systems × M right-hand sides in lockstep, ``b`` (K, M, P).

    Per system exactly the iteration of :func:`safemeta.policies.trust_region.conjugate_gradient`
    (x = 0, at most ``iters`` steps, a system stops when ‖r‖² ≤ ``residual_tol`` or when
    pᵀAp ≤ 0); stopped systems are frozen and no longer passed as active. ``apply(V, active)``
    returns A_k V_{k,m} for every active (k, m). Equal to solving each system separately up to
    the summation order of the dot products (float rounding).
    """
    b = b.detach()
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = (r * r).sum(-1)
    active = torch.ones(rr.shape, dtype=torch.bool)
    for _ in range(int(iters)):
        active = active & (rr > residual_tol)
        if not bool(active.any()):
            break
        Ap = apply(p, active).detach()
        pAp = (p * Ap).sum(-1)
        active = active & (pAp > 0)
        if not bool(active.any()):
            break
        safe = torch.where(active, pAp, torch.ones_like(pAp))
        alpha = torch.where(active, rr / safe, torch.zeros_like(rr))[..., None]
        x = torch.where(active[..., None], x + alpha * p, x)
        r_new = torch.where(active[..., None], r - alpha * Ap, r)
        rr_new = (r_new * r_new).sum(-1)
        beta = torch.where(active, rr_new / torch.where(active, rr, torch.ones_like(rr)), rr * 0)
        p = torch.where(active[..., None], r_new + beta[..., None] * p, p)
        r = r_new
        rr = torch.where(active, rr_new, rr)
    return x


# --- Fisher operators --------------------------------------------------------------------------


class FisherOperator:
    """V ↦ (F + damping·I) V for one policy, ``V`` of shape (M, P) (or (P,)); see the module
    docstring. Built by :func:`fisher_operator` at the policy's current parameters θ_k (later
    changes of the policy do not affect it)."""

    def __call__(self, V: torch.Tensor) -> torch.Tensor:
        one = V.dim() == 1
        out = self.matmat(V[None] if one else V)
        return out[0] if one else out

    def matmat(self, V: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError


def _act_derivative(name: str, z: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """d act(z)/dz from the pre-activation z and the output h = act(z) (as autograd has it)."""
    if name == "tanh":
        return 1.0 - h * h
    if name == "relu":
        return (z > 0).to(z.dtype)
    if name == "elu":
        return torch.where(z > 0, torch.ones_like(z), h + 1.0)
    if name == "gelu":
        cdf = 0.5 * (1.0 + torch.erf(z / math.sqrt(2.0)))
        return cdf + z * torch.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    raise ValueError(f"no derivative for activation {name!r}")


class _GaussianMLPFisher(FisherOperator):
    """Gauss–Newton Fisher operator of a :class:`GaussianMLPPolicy` (see the module docstring)."""

    def __init__(self, policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
        self.damping = float(damping)
        named = list(policy.named_parameters())
        self.sizes = [p.numel() for _, p in named]
        self.shapes = [p.shape for _, p in named]
        self.index = {n: i for i, (n, _) in enumerate(named)}
        with torch.no_grad():
            self.layers = [
                (m.weight.detach().clone(), m.bias.detach().clone()) for m in policy._hidden_layers
            ]
            self.layer_names = [
                (f"body.{i}.weight", f"body.{i}.bias")
                for i, m in enumerate(policy.body)
                if isinstance(m, torch.nn.Linear)
            ]
            self.mean_w = policy.mean_head.weight.detach().clone()
            self.state_dependent = policy.log_std_head is not None
            hs, derivs = [obs], []
            h = obs
            for w_, b_ in self.layers:
                z = F.linear(h, w_, b_)
                h = policy._activation_fn(z)
                derivs.append(_act_derivative(policy.activation, z, h))
                hs.append(h)
            self.hs, self.derivs = hs, derivs
            w = weights.to(obs.dtype)
            if self.state_dependent:
                from safemeta.policies.gaussian import LOG_STD_MAX, LOG_STD_MIN

                self.std_w = policy.log_std_head.weight.detach().clone()
                raw = F.linear(h, self.std_w, policy.log_std_head.bias)
                log_std = raw.clamp(LOG_STD_MIN, LOG_STD_MAX)
                inside = ((raw >= LOG_STD_MIN) & (raw <= LOG_STD_MAX)).to(obs.dtype)
                self.c_ls = 2.0 * w[:, None] * inside  # (N, A), with the clamp's derivative
                self.std_mask = inside
            else:
                log_std = policy.log_std.detach()[None, :].expand(obs.shape[0], -1)
                self.c_ls = 2.0 * w.sum()
            self.c_mu = w[:, None] * torch.exp(-2.0 * log_std)  # (N, A)
        self._tiled: dict[tuple[int, int], torch.Tensor] = {}  # per-unit factors tiled M times

    def matmat(self, V: torch.Tensor) -> torch.Tensor:
        """All M vectors at once: each layer's products are one GEMM over the M tangents
        (the tangents of one layer side by side: (N, M·width))."""
        M = V.shape[0]
        N = self.hs[0].shape[0]
        idx = self.index
        parts = [
            t.reshape((M,) + tuple(s)) for t, s in zip(torch.split(V, self.sizes, 1), self.shapes)
        ]

        def stacked_linear(h_in, wname, bname):
            w = parts[idx[wname]]  # (M, out, in)
            b = parts[idx[bname]]  # (M, out)
            return F.linear(h_in, w.reshape(-1, w.shape[-1]), b.reshape(-1))  # (N, M·out)

        def times_weight(dh, w):  # dh (N, M·in) -> (N, M·out), the same weight for every m
            return F.linear(dh.reshape(N * M, -1), w).reshape(N, -1)

        def per_unit(d, x):  # d (N, H) times each of the M blocks of x (N, M·H)
            if M == 1:
                return d * x
            key = (id(d), M)
            tiled = self._tiled.get(key)
            if tiled is None:
                tiled = self._tiled[key] = d.repeat(1, M)
            return tiled * x

        dh = None
        for (w_, _), (wn, bn), h_in, d in zip(self.layers, self.layer_names, self.hs, self.derivs):
            dz = stacked_linear(h_in, wn, bn)
            if dh is not None:
                dz = dz + times_weight(dh, w_)
            dh = per_unit(d, dz)
        h_last = self.hs[-1]
        dmu = stacked_linear(h_last, "mean_head.weight", "mean_head.bias")
        if dh is not None:
            dmu = dmu + times_weight(dh, self.mean_w)
        u_mu = per_unit(self.c_mu, dmu)  # (N, M·A)
        out = [None] * len(parts)
        out[idx["mean_head.weight"]] = u_mu.T @ h_last  # (M·A, H)
        out[idx["mean_head.bias"]] = u_mu.sum(0)
        gh = times_weight(u_mu, self.mean_w.T) if self.layers else None
        if self.state_dependent:
            dls = stacked_linear(h_last, "log_std_head.weight", "log_std_head.bias")
            if dh is not None:
                dls = dls + times_weight(dh, self.std_w)
            u_ls = per_unit(self.c_ls, dls)
            out[idx["log_std_head.weight"]] = u_ls.T @ h_last
            out[idx["log_std_head.bias"]] = u_ls.sum(0)
            if gh is not None:
                gh = gh + times_weight(u_ls, self.std_w.T)
        else:
            out[idx["log_std"]] = self.c_ls * parts[idx["log_std"]]
        for j in range(len(self.layers) - 1, -1, -1):
            gz = per_unit(self.derivs[j], gh)
            wn, bn = self.layer_names[j]
            out[idx[wn]] = gz.T @ self.hs[j]  # (M·H, in)
            out[idx[bn]] = gz.sum(0)
            if j > 0:
                gh = times_weight(gz, self.layers[j][0].T)
        res = torch.cat([t.reshape(M, -1) for t in out], dim=1)
        return res + self.damping * V if self.damping else res


class _FuncFisher(FisherOperator):
    """Hessian-vector products of the weighted KL by ``torch.func`` (any policy class)."""

    def __init__(self, policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
        from torch.func import functional_call, grad

        self.damping = float(damping)
        named = list(policy.named_parameters())
        self.names = [n for n, _ in named]
        self.sizes = [p.numel() for _, p in named]
        self.shapes = [p.shape for _, p in named]
        self.params = {n: p.detach().clone() for n, p in named}
        with torch.no_grad():
            old = policy(obs)

        def kl(params):
            new = functional_call(policy, params, (obs,))
            return weights @ policy.dist_kl(old, new).to(weights.dtype)

        self._grad = grad(kl)

    def matmat(self, V: torch.Tensor) -> torch.Tensor:
        from torch.func import jvp, vmap

        def hvp(v):
            tangent = {
                n: t.view(s) for n, t, s in zip(self.names, torch.split(v, self.sizes), self.shapes)
            }
            out = jvp(self._grad, (self.params,), (tangent,))[1]
            return torch.cat([out[n].reshape(-1) for n in self.names])

        out = vmap(hvp)(V)
        return out + self.damping * V if self.damping else out


class _TabularSoftmaxFisher(FisherOperator):
    """Fisher operator of a :class:`~safemeta.policies.TabularSoftmaxPolicy`, π(.|s) =
    softmax(xᵀΘ) with Θ the (S, A) table: the KL's Hessian in the logits z = xᵀΘ at θ = θ_k is
    diag(p) − ppᵀ, so F V = Σ_n w_n x_n ⊗ (p_n ⊙ (u_n − p_nᵀu_n)), u_n = Vᵀx_n: one GEMM each
    way (the KL's gradient in z vanishes at equality, so this is the Hessian itself)."""

    def __init__(self, policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
        self.damping = float(damping)
        self.shape = tuple(policy.logits.shape)
        with torch.no_grad():
            self.x = obs.to(policy.logits.dtype)  # (N, S), as the policy's forward
            self.p = torch.exp(policy(obs)[0].detach())  # (N, A)
            self.wp = weights.to(self.p.dtype)[:, None] * self.p

    def matmat(self, V: torch.Tensor) -> torch.Tensor:
        M = V.shape[0]
        u = torch.matmul(self.x, V.reshape((M,) + self.shape))  # (M, N, A)
        g = self.wp * (u - (self.p * u).sum(-1, keepdim=True))
        res = torch.matmul(self.x.T, g).reshape(M, -1)  # (M, S·A)
        return res + self.damping * V if self.damping else res


def _gaussian_closed_form(policy) -> bool:
    from safemeta.policies.gaussian import GaussianMLPPolicy

    return type(policy) is GaussianMLPPolicy and policy.activation in (
        "tanh",
        "relu",
        "elu",
        "gelu",
    )


def fisher_operator(policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
    """The damped Fisher operator V ↦ (F + damping·I) V of ``policy`` at its current parameters,
    F = ∇²_θ Σ_n w_n KL(π_θk(.|s_n) ‖ π_θ(.|s_n)) (``weights`` (N,) as given, usually summing to
    1): the operator of ``safemeta.adaptation.cpo.weighted_fvp``, taking (M, P) or (P,)."""
    if _gaussian_closed_form(policy):
        return _GaussianMLPFisher(policy, obs, weights, damping)
    return _FuncFisher(policy, obs, weights, damping)


def closed_form_operator(policy, obs: torch.Tensor, weights: torch.Tensor, damping: float):
    """The hand-written operator of :func:`fisher_operator`'s matrix for the policy's class
    (:class:`~safemeta.policies.GaussianMLPPolicy` with a covered activation,
    :class:`~safemeta.policies.TabularSoftmaxPolicy`), or None when the class has none."""
    from safemeta.policies.categorical import TabularSoftmaxPolicy

    if _gaussian_closed_form(policy):
        return _GaussianMLPFisher(policy, obs, weights, damping)
    if type(policy) is TabularSoftmaxPolicy:
        return _TabularSoftmaxFisher(policy, obs, weights, damping)
    return None


class BatchedFisher:
    """K per-task :class:`FisherOperator` s as one :data:`BatchedAvp` for
    :func:`batched_conjugate_gradient`: ``(V (K, M, P), active (K, M)) -> (K, M, P)``, each task
    applied to its active vectors only (inactive rows are returned as zeros)."""

    def __init__(self, operators: Sequence[FisherOperator]):
        self.operators = list(operators)

    def __call__(self, V: torch.Tensor, active: torch.Tensor | None = None) -> torch.Tensor:
        out = torch.zeros_like(V)
        for k, op in enumerate(self.operators):
            rows = (
                torch.arange(V.shape[1])
                if active is None
                else torch.nonzero(active[k], as_tuple=False).reshape(-1)
            )
            if rows.numel() == 0:
                continue
            if rows.numel() == V.shape[1]:
                out[k] = op.matmat(V[k])
            else:
                out[k, rows] = op.matmat(V[k, rows])
        return out


__all__ = [
    "BatchedAvp",
    "BatchedFisher",
    "FisherOperator",
    "architecture",
    "batched_conjugate_gradient",
    "closed_form_operator",
    "fisher_operator",
    "same_architecture",
]
