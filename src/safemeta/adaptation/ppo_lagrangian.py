"""PPO-Lagrangian (rule ``ppo-lagrangian``): Ray, Achiam, Amodei 2019 (Safety Gym's baseline).

One step from the batch of π_k = π_θk on task τ, with multipliers λ ∈ R^p_{≥0} carried across
steps on the same task in ``state``:

1. **Multiplier update** (Adam on the Lagrangian's multiplier, as in OmniSafe / Safety Gym):
   λ ← clip(Adam(λ; gradient −(Ĵ_{c_i}(π_k) − ℓ_i)), 0, λ_max), i.e. gradient *ascent* on the
   violation Ĵ_c − ℓ, ℓ = d + δ − m (the Adam moments live in the state, too).
2. **Policy update**: ``epochs`` passes of clipped PPO (Schulman et al. 2017) over shuffled
   minibatches on the mixed advantage

       Ã = (Â − Σ_i λ_i Â_{c_i}) / (1 + Σ_i λ_i),
       loss(θ) = −mean_n min(ρ_θ,n Ã_n, clip(ρ_θ,n, 1 − ε, 1 + ε) Ã_n),

   with Adam on θ, stopping early once the mean KL(π_k ‖ π_θ) exceeds 1.5·``target_kl``.

The rule is a pure function: the new state is returned in ``info.state`` (``state=None`` starts
from ``multiplier_init``), and minibatches are drawn from a ``torch.Generator`` seeded from
``seed``, the task index and the step count. Departures: the advantages come from the shared
estimator (reward standardised, cost centred — OmniSafe's choice); the multiplier is updated once
per adaptation step (one batch), before the policy epochs.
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

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


@dataclasses.dataclass
class PPOLagrangianConfig:
    """Hyperparameters of the ``ppo-lagrangian`` step."""

    lr: float = option(3e-4, "Adam learning rate of the policy.", low=0.0, low_open=True)
    epochs: int = option(10, "Passes over the batch per adaptation step.", low=1)
    minibatches: int = option(4, "Minibatches per pass.", low=1)
    clip: float = option(0.2, "ε: clip range of the ratio.", low=0.0, low_open=True)
    target_kl: float = option(
        0.02, "Stop the epochs once mean KL(π_k ‖ π_θ) > 1.5·target_kl (0: never).", low=0.0
    )
    normalize_advantages: bool = option(
        True, "Standardise Â and centre Â_c over the batch before mixing them."
    )
    multiplier_init: float = option(0.0, "λ at the first step on a task.", low=0.0)
    multiplier_lr: float = option(
        0.05, "Adam learning rate of the multiplier λ.", low=0.0, low_open=True
    )
    multiplier_max: float = option(
        100.0, "λ_max: the multiplier is clipped to [0, λ_max].", low=0.0
    )
    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    seed: int = option(0, "Seed of the minibatch shuffling.", low=0)


@dataclasses.dataclass(frozen=True)
class MultiplierState:
    """λ (p,) and the Adam moments of its update; ``steps`` = updates done on this task."""

    multipliers: np.ndarray
    adam_m: np.ndarray
    adam_v: np.ndarray
    steps: int

    @staticmethod
    def initial(p: int, value: float) -> MultiplierState:
        z = np.zeros(p)
        return MultiplierState(np.full(p, float(value)), z, z.copy(), 0)


def multiplier_update(
    state: MultiplierState, cost_returns, limits, lr: float, max_value: float
) -> MultiplierState:
    """One Adam step on λ with gradient −(Ĵ_c − ℓ) (ascent on the violation), clipped to [0, max].

    Adam: m ← β₁m + (1−β₁)G, v ← β₂v + (1−β₂)G², λ ← λ − lr·m̂/(√v̂ + ε) with bias corrections
    m̂ = m/(1−β₁^t), v̂ = v/(1−β₂^t) (β = (0.9, 0.999), ε = 1e-8). Pure: returns a new state.
    """
    b1, b2 = ADAM_BETAS
    grad = -(np.asarray(cost_returns, np.float64) - np.asarray(limits, np.float64))
    t = state.steps + 1
    m = b1 * state.adam_m + (1 - b1) * grad
    v = b2 * state.adam_v + (1 - b2) * grad**2
    m_hat = m / (1 - b1**t)
    v_hat = v / (1 - b2**t)
    lam = np.clip(state.multipliers - lr * m_hat / (np.sqrt(v_hat) + ADAM_EPS), 0.0, max_value)
    return MultiplierState(lam, m, v, t)


@dataclasses.dataclass(frozen=True)
class PPOLagrangianInfo(StepInfo):
    """Diagnostics of one ``ppo-lagrangian`` step.

    ``multipliers`` λ (p,) used for this step (after the update); ``epochs`` run; ``kl`` =
    E_ν KL(π_{k+1} ‖ π_k); ``predicted_costs`` (p,) the surrogate costs Ĵ_c + h E_ν[ρ Â_c] of
    π_{k+1} (first order; PPO does not constrain them); ``predicted_objective``; ``cost_returns``
    Ĵ_c(π_k); ``limits``; ``certification`` always ``accepted`` (no line search); ``state`` the
    new :class:`MultiplierState` (pass it to the next step on the same task).
    """

    certification: str
    multipliers: np.ndarray
    epochs: int
    kl: float
    predicted_costs: np.ndarray
    predicted_objective: float
    cost_returns: np.ndarray
    limits: np.ndarray
    state: MultiplierState
    seconds: dict


def clipped_ppo_epochs(
    new,
    data: AdaptationData,
    score: torch.Tensor,
    cfg: PPOLagrangianConfig,
    *,
    generator: torch.Generator,
    old_dist,
) -> int:
    """Clipped PPO on ``new`` in place (θ starts at θ_k), with the epochs, minibatches, learning
    rate, clip range and early stop of ``cfg``; returns the number of epochs run."""
    old_logp = data.log_probs.to(data.obs.dtype)
    clip = cfg.clip

    def loss(idx):
        logp = new.dist_log_prob(new(data.obs[idx]), data.actions[idx])
        ratio = torch.exp(logp - old_logp[idx])
        a = score[idx]
        return -torch.min(ratio * a, ratio.clamp(1 - clip, 1 + clip) * a).mean()

    def stop() -> bool:
        if cfg.target_kl <= 0:
            return False
        with torch.no_grad():
            kl = float(new.dist_kl(old_dist, new(data.obs)).mean())
        return kl > 1.5 * cfg.target_kl

    return adam_epochs(new, data.num_samples, cfg, generator=generator, loss=loss, stop=stop)


def ppo_lagrangian_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: PPOLagrangianConfig | None = None,
    state: MultiplierState | None = None,
):
    """One PPO-Lagrangian step (see the module docstring). Returns ``(new_policy, info)``."""
    cfg = config or PPOLagrangianConfig()
    check_costs(data, constraints)
    t0 = time.perf_counter()
    p = data.num_costs
    if state is None:
        state = MultiplierState.initial(p, cfg.multiplier_init)
    jc = cost_estimate(data, cfg.cost_estimate, cfg.ucb_confidence)
    limits = constraints.limits
    state = multiplier_update(state, jc, limits, cfg.multiplier_lr, cfg.multiplier_max)
    lam = torch.as_tensor(state.multipliers, dtype=data.obs.dtype)

    uniform = sample_weights(data, "uniform")
    adv, cadv = centred_advantages(data, uniform)
    if cfg.normalize_advantages:
        adv = standardise(adv)
    score = ((adv - cadv @ lam) / (1.0 + lam.sum())).detach()

    with torch.no_grad():
        old = policy(data.obs)
    new = policy.clone()
    gen = shuffle_generator(cfg.seed, "ppo-lagrangian", data, state.steps)
    epochs = clipped_ppo_epochs(new, data, score, cfg, generator=gen, old_dist=old)
    t1 = time.perf_counter()
    d = visitation_diagnostics(new, data, jc, old)
    info = PPOLagrangianInfo(
        certification="accepted",
        multipliers=state.multipliers.copy(),
        epochs=epochs,
        **d.predicted(),
        cost_returns=jc,
        limits=limits,
        state=state,
        seconds={"update_seconds": t1 - t0, "diagnostics_seconds": time.perf_counter() - t1},
    )
    return new, info


register_rule("ppo-lagrangian", ppo_lagrangian_step, PPOLagrangianConfig)
