"""First Order Constrained Optimization in Policy Space (rule ``focops``): Zhang, Vuong, Ross,
NeurIPS 2020.

One step from the batch of π_k on task τ, with multipliers ν ∈ [0, ν_max]^p carried across steps
on the same task in ``state`` and the temperature λ > 0:

1. **Multiplier update** (the paper's eq. 13, projected gradient on the dual):
   ν ← clip(ν − α (ℓ − Ĵ_c(π_k)), 0, ν_max), ℓ = d + δ − m.
2. **Non-parametric target** (the paper's Theorem 1, the optimum of the KL-regularised
   problem in the space of all policies):

       π*(a|s) = π_k(a|s) · exp(B(s,a)/λ) / Z(s),   B = Â − Σ_i ν_i Â_{c_i}

   (on the batch, one action per state: self-normalised weights w_n ∝ exp(B_n/λ),
   :func:`focops_target_log_weights`).
3. **Projection** onto the Gaussian class by minimising E_s KL(π_θ ‖ π*)(s) over minibatches,
   estimated as in the paper (eq. 14) with the per-state KL mask:

       loss(θ) = mean_n [ KL(π_θ ‖ π_k)(s_n) − (1/λ) ρ_θ,n B_n ] · 1[KL(π_θ ‖ π_k)(s_n) ≤ δ]

   (analytic Gaussian KL per state, ρ_θ = π_θ/π_k), Adam on θ, stopping the epochs once the mean
   KL exceeds δ.

Pure: the new state is returned in ``info.state``; minibatches come from a ``torch.Generator``
seeded from ``seed``, the task index and the step count. Departures: the advantages come from the
shared estimator (optionally standardised, reward and cost separately, as FOCOPS' code does); the
multiplier is updated once per adaptation step.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    cost_estimate,
    cost_estimate_option,
    register_rule,
    ucb_confidence_option,
)
from safemeta.adaptation.pg import (
    StepInfo,
    adam_epochs,
    centred_advantages,
    check_costs,
    sample_weights,
    shuffle_generator,
    standardise,
    visitation_diagnostics,
)
from safemeta.config import option


@dataclasses.dataclass
class FOCOPSConfig:
    """Hyperparameters of the ``focops`` step (Zhang, Vuong, Ross 2020)."""

    temperature: float = option(1.5, "λ: temperature of the target π*.", low=0.0, low_open=True)
    kl_bound: float = option(
        0.02,
        "δ: per-state KL mask and early-stopping bound on the mean KL.",
        low=0.0,
        low_open=True,
    )
    multiplier_init: float = option(0.0, "ν at the first step on a task.", low=0.0)
    multiplier_lr: float = option(0.01, "α: step size of the multiplier update.", low=0.0)
    multiplier_max: float = option(2.0, "ν_max: the multiplier is clipped to [0, ν_max].", low=0.0)
    lr: float = option(3e-4, "Adam learning rate of the projection.", low=0.0, low_open=True)
    epochs: int = option(10, "Passes over the batch per adaptation step.", low=1)
    minibatches: int = option(4, "Minibatches per pass.", low=1)
    normalize_advantages: bool = option(
        True, "Standardise Â and Â_c (each) over the batch before forming B."
    )
    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    seed: int = option(0, "Seed of the minibatch shuffling.", low=0)


@dataclasses.dataclass(frozen=True)
class FOCOPSState:
    """ν (p,) and the number of steps done on this task."""

    multipliers: np.ndarray
    steps: int


def focops_multiplier_update(nu, cost_returns, limits, lr: float, max_value: float) -> np.ndarray:
    """ν ← clip(ν − α(ℓ − Ĵ_c), 0, ν_max) (p,)."""
    nu = np.asarray(nu, np.float64)
    gap = np.asarray(limits, np.float64) - np.asarray(cost_returns, np.float64)
    return np.clip(nu - lr * gap, 0.0, max_value)


def focops_scores(adv: torch.Tensor, cadv: torch.Tensor, nu) -> torch.Tensor:
    """B = Â − Σ_i ν_i Â_{c_i}, ``(N,)``."""
    return adv - cadv @ torch.as_tensor(np.asarray(nu, np.float64), dtype=adv.dtype)


def focops_target_log_weights(scores: torch.Tensor, temperature: float, base_log_weights=None):
    """log w_n of the target π* ∝ π_k exp(B/λ) on the batch, self-normalised (log-sum-exp).

    With base weights u_n (e.g. uniform, the default), w_n = u_n e^{B_n/λ} / Σ_m u_m e^{B_m/λ}:
    the importance weights of π* against π_k for samples a_n ~ π_k(.|s_n). ``(N,)``.
    """
    z = scores / temperature
    if base_log_weights is not None:
        z = z + base_log_weights
    return z - torch.logsumexp(z, 0)


def focops_loss(new, obs, actions, old_log_probs, old_dist, scores, temperature, kl_bound):
    """The masked projection loss of the module docstring on one minibatch (scalar)."""
    params = new(obs)
    kl = new.dist_kl(params, old_dist)
    ratio = torch.exp(new.dist_log_prob(params, actions) - old_log_probs)
    mask = (kl <= kl_bound).to(kl.dtype).detach()
    return ((kl - ratio * scores / temperature) * mask).mean()


@dataclasses.dataclass(frozen=True)
class FOCOPSInfo(StepInfo):
    """Diagnostics of one ``focops`` step.

    ``multipliers`` ν (p,) used (after the update); ``epochs`` run; ``masked_fraction`` of states
    whose KL exceeded δ at the end; ``kl`` = E_ν KL(π_{k+1} ‖ π_k); ``predicted_costs`` (p,) the
    surrogate costs of π_{k+1}; ``certification`` always ``accepted``; ``state`` the new
    :class:`FOCOPSState`.
    """

    certification: str
    multipliers: np.ndarray
    epochs: int
    masked_fraction: float
    kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    state: FOCOPSState
    seconds: dict


def focops_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: FOCOPSConfig | None = None,
    state: FOCOPSState | None = None,
):
    """One FOCOPS step (see the module docstring). Returns ``(new_policy, info)``."""
    cfg = config or FOCOPSConfig()
    check_costs(data, constraints)
    t0 = time.perf_counter()
    p = data.num_costs
    if state is None:
        state = FOCOPSState(np.full(p, cfg.multiplier_init), 0)
    jc = cost_estimate(data, cfg.cost_estimate, cfg.ucb_confidence)
    limits = constraints.limits
    nu = focops_multiplier_update(
        state.multipliers, jc, limits, cfg.multiplier_lr, cfg.multiplier_max
    )
    state = FOCOPSState(nu, state.steps + 1)

    uniform = sample_weights(data, "uniform")
    adv, cadv = centred_advantages(data, uniform)
    if cfg.normalize_advantages:
        adv = standardise(adv)
        cadv = cadv / (cadv.std(0, keepdim=True) + 1e-8) if cadv.shape[0] > 1 else cadv
    scores = focops_scores(adv, cadv, nu).detach()

    with torch.no_grad():
        old_dist = policy(data.obs)
    old_logp = data.log_probs.to(data.obs.dtype)
    new = policy.clone()
    kl_all = None  # the per-state KL(π_θ ‖ π_k) after the last epoch

    def loss(idx):
        return focops_loss(
            new,
            data.obs[idx],
            data.actions[idx],
            old_logp[idx],
            tuple(x[idx] for x in old_dist),
            scores[idx],
            cfg.temperature,
            cfg.kl_bound,
        )

    def stop() -> bool:
        nonlocal kl_all
        with torch.no_grad():
            kl_all = new.dist_kl(new(data.obs), old_dist)
        return float(kl_all.mean()) > cfg.kl_bound

    gen = shuffle_generator(cfg.seed, "focops", data, state.steps)
    epochs = adam_epochs(new, data.num_samples, cfg, generator=gen, loss=loss, stop=stop)
    t1 = time.perf_counter()
    d = visitation_diagnostics(new, data, jc, old_dist)
    info = FOCOPSInfo(
        certification="accepted",
        multipliers=nu.copy(),
        epochs=epochs,
        masked_fraction=float((kl_all > cfg.kl_bound).double().mean()),
        **d.predicted(),
        cost_returns=jc,
        limits=limits,
        state=state,
        seconds={"update_seconds": t1 - t0, "diagnostics_seconds": time.perf_counter() - t1},
    )
    return new, info


register_rule("focops", focops_step, FOCOPSConfig)
