"""Plain policy-gradient step (rule ``pg``), and the surrogate helpers every baseline rule shares.

One step from the batch of π_k = π_θk on task τ (the MAML inner step, Finn et al. 2017):

    θ_{k+1} = θ_k + α ĝ,
    ĝ = ∇_θ Σ_n w_n ρ_θ(a_n|s_n) Ã_n |_{θ=θ_k} = Σ_n w_n ∇_θ log π_θk(a_n|s_n) Ã_n,

with ρ_θ = π_θ / π_k (the importance ratio, 1 at θ_k), w_n the sample weights (uniform by default,
or the discounted visitation γ^{t_n}, normalised), and the score Ã = Â − κ Σ_i Â_{c_i} (κ = the
``penalty`` of "MAML with penalty"; 0 = reward only), optionally standardised over the batch.
The ratio form of the surrogate has the same gradient as Σ w log π · Ã at θ_k but the correct
expected Hessian (Rothfuss et al. 2019, ProMP's "LVC" surrogate), which is what MAML's
second-order meta-gradient differentiates.

Shared helpers (used by ``cpo``, ``crpo``, ``ppo-lagrangian``, ``focops`` and the meta-learners):
sample weights as a tensor, centred advantages, a functional view of a policy on a flat parameter
vector θ, and the step diagnostics (predicted surrogate costs, KL) every rule reports.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.func import functional_call

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate,
    horizon_factor,
    register_rule,
    visitation_weights,
)
from safemeta.config import option
from safemeta.errors import UserError
from safemeta.policies.params import flat_grad, flat_params, set_flat_params
from safemeta.seeding import int_seed

# --- shared helpers ------------------------------------------------------------------------------


def check_costs(data: AdaptationData, constraints: ConstraintSpec) -> None:
    """Raise a UserError unless the batch has one cost signal per threshold."""
    p = data.num_costs
    if constraints.thresholds.shape != (p,):
        raise UserError(
            f"the task has {p} cost signals but {constraints.thresholds.shape[0]} thresholds; "
            "pass one threshold per cost signal"
        )


def sample_weights(data: AdaptationData, mode: str = "discounted") -> torch.Tensor:
    """w_n ≥ 0 summing to 1 (γ^{t_n}-discounted visitation or uniform), ``(N,)``, data dtype."""
    return torch.as_tensor(visitation_weights(data, mode), dtype=data.obs.dtype)


def centred_advantages(data: AdaptationData, w: torch.Tensor):
    """(Â − E_w Â, Â_c − E_w Â_c): shapes ``(N,)`` and ``(N, p)``, so E_w of each is 0.

    Centring makes the surrogate of π_k itself exact (E_{π_k} A^{π_k} = 0), as in ``dual``.
    """
    adv = data.advantages.to(w.dtype)
    cadv = data.cost_advantages.to(w.dtype)
    return adv - w @ adv, cadv - w @ cadv


def standardise(x: torch.Tensor) -> torch.Tensor:
    """(x − mean) / (std + 1e-8) over the batch (x unchanged when it has one entry)."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + 1e-8)


def log_ratio(policy, data: AdaptationData) -> torch.Tensor:
    """log ρ_θ,n = log π_θ(a_n|s_n) − log π_k(a_n|s_n), ``(N,)``, differentiable in θ."""
    return policy.log_prob(data.obs, data.actions) - data.log_probs.to(data.obs.dtype)


def functional_policy(policy) -> Callable[[torch.Tensor, torch.Tensor], tuple]:
    """``dist(theta, obs) -> (mean, log_std)``: ``policy`` evaluated at the flat vector ``theta``.

    ``theta`` follows the order of ``policy.parameters()`` (as :func:`flat_params`); the result is
    differentiable in ``theta`` to any order (``torch.func.functional_call``), which is what the
    meta-learners need to differentiate through an adaptation step.
    """
    names = [n for n, _ in policy.named_parameters()]
    shapes = [p.shape for _, p in policy.named_parameters()]
    sizes = [int(np.prod(s)) if len(s) else 1 for s in shapes]

    def dist(theta: torch.Tensor, obs: torch.Tensor):
        params, offset = {}, 0
        for name, shape, size in zip(names, shapes, sizes):
            params[name] = theta[offset : offset + size].view(shape)
            offset += size
        return functional_call(policy, params, (obs,))

    # the policy class's distribution functions travel with the functional form
    dist.log_prob = policy.dist_log_prob
    dist.kl = policy.dist_kl

    return dist


def policy_with(policy, theta: torch.Tensor):
    """A clone of ``policy`` with parameters ``theta`` (detached)."""
    new = policy.clone()
    set_flat_params(new, theta.detach())
    return new


@dataclasses.dataclass(frozen=True)
class Diagnostics:
    """First-order predictions of a step from π_k to π_θ on π_k's batch (no gradient).

    ``objective`` = E_ν[ρ_θ Â]; ``costs`` (p,) = Ĵ_{c_i} + h·E_ν[ρ_θ Â_{c_i}] (the CPO-style
    surrogate cost, the "predicted cost" every rule reports); ``kl`` = E_ν KL(π_θ ‖ π_k) (the
    direction ``dual`` reports); ``kl_old_new`` = E_ν KL(π_k ‖ π_θ) (the trust-region direction).
    """

    objective: float
    costs: np.ndarray
    kl: float
    kl_old_new: float

    def predicted(self) -> dict:
        """The fields every rule's step info takes from its diagnostics of π_{k+1}: ``kl``,
        ``predicted_costs`` and ``predicted_objective``."""
        return {"kl": self.kl, "predicted_costs": self.costs, "predicted_objective": self.objective}


def diagnostics(
    new, data: AdaptationData, nu: torch.Tensor, adv, cadv, cost_returns, h, old_dist
) -> Diagnostics:
    """:class:`Diagnostics` of ``new`` against π_k (whose (mean, log_std) on ``data.obs`` is
    ``old_dist``), with centred advantages ``adv`` (N,), ``cadv`` (N, p) and weights ``nu``."""
    with torch.no_grad():
        params = new(data.obs)
        ratio = torch.exp(new.dist_log_prob(params, data.actions) - data.log_probs)
        wr = nu * ratio.to(nu.dtype)
        kl = float(nu @ new.dist_kl(params, old_dist).to(nu.dtype))
        kl_on = float(nu @ new.dist_kl(old_dist, params).to(nu.dtype))
        costs = np.asarray(cost_returns, np.float64) + h * (wr @ cadv).double().cpu().numpy()
        return Diagnostics(float(wr @ adv), costs, kl, kl_on)


def visitation_diagnostics(new, data: AdaptationData, cost_returns, old_dist) -> Diagnostics:
    """:func:`diagnostics` of ``new`` on the discounted visitation weights and their centred
    advantages: what ``pg``, ``ppo-lagrangian`` and ``focops`` report, whatever weights their
    update used."""
    nu = sample_weights(data)
    adv, cadv = centred_advantages(data, nu)
    return diagnostics(new, data, nu, adv, cadv, cost_returns, horizon_factor(data), old_dist)


def shuffle_generator(seed: int, rule: str, data: AdaptationData, steps: int) -> torch.Generator:
    """The minibatch shuffling generator of one step of ``rule`` on the task of ``data``, from
    the rule's ``seed`` and the number of steps done on the task (pure: no global RNG)."""
    return torch.Generator().manual_seed(int_seed(seed, rule, data.task_index, steps) % (2**63))


def adam_epochs(
    new,
    num_samples: int,
    cfg,
    *,
    generator: torch.Generator,
    loss: Callable[[torch.Tensor], torch.Tensor],
    stop: Callable[[], bool],
) -> int:
    """Adam on ``new``'s parameters, in place, with the ``lr``, ``epochs`` and ``minibatches`` of
    the rule config ``cfg``: each epoch one pass over the ``num_samples`` samples in shuffled
    minibatches (``loss(indices)`` the minibatch loss); after each pass, ``stop()`` ends the
    epochs when it returns True. Returns the number of passes run."""
    opt = torch.optim.Adam(new.parameters(), lr=cfg.lr)
    n = num_samples
    size = max(1, n // cfg.minibatches)
    run = 0
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, generator=generator)
        for start in range(0, n, size):
            value = loss(perm[start : start + size])
            opt.zero_grad(set_to_none=True)
            value.backward()
            opt.step()
        run += 1
        if stop():
            break
    return run


def info_dict(info) -> dict:
    """A frozen info dataclass as a JSON-ready dict (arrays as lists, the rule state dropped)."""
    out = {}
    for f in dataclasses.fields(info):
        if f.name == "state":
            continue
        v = getattr(info, f.name)
        out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


class StepInfo:
    """Base of the baseline rules' step infos (frozen dataclasses): :meth:`as_dict`."""

    def as_dict(self) -> dict:
        """The info as a JSON-ready dict (:func:`info_dict`)."""
        return info_dict(self)


# --- the pg rule ---------------------------------------------------------------------------------


@dataclasses.dataclass
class PGConfig:
    """Hyperparameters of the ``pg`` step (the MAML inner step θ = φ + α ∇Ĵ)."""

    lr: float = option(0.1, "α: step size of the gradient step.", low=0.0, low_open=True)
    penalty: float = option(
        0.0,
        'κ: the score is Â − κ Σ_i Â_{c_i} ("MAML with penalty"; 0 = reward only).',
        low=0.0,
    )
    normalize_advantages: bool = option(
        True, "Standardise the score Ã over the batch (as MAML's inner step does)."
    )
    visitation: str = option(
        "uniform",
        "Sample weights of the gradient: `uniform` (the mean over samples, as MAML) or "
        "`discounted` (γ^t, the ν of the theory).",
        choices=("uniform", "discounted"),
    )


@dataclasses.dataclass(frozen=True)
class PGStepInfo(StepInfo):
    """Diagnostics of one ``pg`` step.

    ``grad_norm`` = ‖ĝ‖₂; ``kl`` = E_ν KL(π_{k+1} ‖ π_k); ``predicted_costs`` (p,) the surrogate
    costs Ĵ_c + h E_ν[ρ Â_c] of π_{k+1}; ``predicted_objective`` = E_ν[ρ Â]; ``certification`` is
    always ``accepted`` (no line search); ``cost_returns`` Ĵ_c(π_k); ``limits`` d + δ − m.
    """

    certification: str
    grad_norm: float
    kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    seconds: dict


def pg_scores(data: AdaptationData, cfg: PGConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(w, Ã): the sample weights ``(N,)`` and the score Ã = Â − κ Σ_i Â_{c_i} ``(N,)``."""
    w = sample_weights(data, cfg.visitation)
    adv, cadv = centred_advantages(data, w)
    score = adv - cfg.penalty * cadv.sum(1) if cfg.penalty else adv
    if cfg.normalize_advantages:
        score = standardise(score)
    return w, score.detach()


def pg_surrogate(log_probs: torch.Tensor, data: AdaptationData, w, score) -> torch.Tensor:
    """L(θ) = Σ_n w_n exp(log π_θ(a_n|s_n) − log π_k(a_n|s_n)) Ã_n (scalar; ratio form)."""
    ratio = torch.exp(log_probs - data.log_probs.to(log_probs.dtype))
    return (w * ratio) @ score


def pg_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: PGConfig | None = None,
    state=None,
):
    """θ_{k+1} = θ_k + α ∇L(θ_k) (see the module docstring). Returns ``(new_policy, info)``.

    ``policy`` (π_k) is left unchanged; ``state`` is unused (the step is memoryless).
    """
    del state
    cfg = config or PGConfig()
    check_costs(data, constraints)
    t0 = time.perf_counter()
    w, score = pg_scores(data, cfg)
    params = list(policy.parameters())
    grad = flat_grad(pg_surrogate(policy.log_prob(data.obs, data.actions), data, w, score), params)
    new = policy_with(policy, flat_params(policy) + cfg.lr * grad)
    t1 = time.perf_counter()
    jc = cost_estimate(data)
    with torch.no_grad():
        old = policy(data.obs)
    diag = visitation_diagnostics(new, data, jc, old)
    info = PGStepInfo(
        certification="accepted",
        grad_norm=float(grad.norm()),
        **diag.predicted(),
        cost_returns=jc,
        limits=constraints.limits,
        seconds={"gradient_seconds": t1 - t0, "diagnostics_seconds": time.perf_counter() - t1},
    )
    return new, info


register_rule("pg", pg_step, PGConfig)
