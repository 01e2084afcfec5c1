"""The high-confidence certificate (``certification: high-confidence``, the default): the
candidate is chosen on some episodes and tested on held-out ones (docs/concepts.md; options
under ``high_confidence``).

The split itself (fitting and held-out episodes, the earlier batch, the step's critic and its
GAE λ) comes from :func:`safemeta.rollouts.split.certificate_split`; the bounds from
:mod:`safemeta.adaptation.certificate`.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from safemeta.adaptation.base import (
    AdaptationData,
    ConstraintSpec,
    horizon_factor,
    visitation_weights,
)
from safemeta.adaptation.batched import run_serial
from safemeta.adaptation.certificate import (
    allowed_change,
    clip_to_range,
    cost_range_for,
    episode_cost_range,
    fixed_sequence,
    importance_test,
    mean_upper,
    safety_test,
    spent_alpha,
    t_quantile,
)
from safemeta.adaptation.dual.candidate import propose_gen
from safemeta.adaptation.dual.config import DualConfig, resolved_selection
from safemeta.adaptation.dual.importance_data import (  # noqa: F401 (re-exported)
    NO_COST_BOUNDS,
    _episode_costs_on_grid,
    _log_ratio_grid,
    step_cost_bounds,
)
from safemeta.adaptation.dual.interface import Certificate
from safemeta.adaptation.dual.natural import natural_moments_gen
from safemeta.adaptation.dual.state import DualState, DualStepInfo
from safemeta.errors import UserError
from safemeta.policies.params import flat_params, log_ratio_bounds, set_flat_params
from safemeta.rollouts.split import certificate_split, episode_ids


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
    ratio, params = _ratio_dist(candidate, data)
    return ratio, _kl_from(candidate, params, old_dist)


def _ratio_dist(candidate, data: AdaptationData):
    """ρ_θ at the batch's samples, (N,) float64, and the candidate's distribution parameters at
    its states (for :func:`_kl_from`: the KL only where it is needed, the same numbers)."""
    with torch.no_grad():
        params = candidate(data.obs)
        logp = candidate.dist_log_prob(params, data.actions)
        ratio = torch.exp(logp - data.log_probs).double().cpu().numpy()
    return ratio, params


def _kl_from(candidate, params, old_dist) -> np.ndarray:
    """KL(π_θ ‖ π_k) per state, (N,) float64, from both distributions' parameters."""
    with torch.no_grad():
        return candidate.dist_kl(params, old_dist).double().cpu().numpy()


def _change_parts(data: AdaptationData):
    """What :func:`_change_terms_from` needs of ``data`` whatever the candidate: γ^t, Â_c
    (float64) and the episode of every sample (computed once per batch, not per candidate)."""
    t = data.time_steps.detach().cpu().numpy().astype(np.float64)
    disc = np.power(data.gamma, t)
    cadv = data.cost_advantages.detach().double().cpu().numpy()
    return disc, cadv, episode_ids(data)


def _change_terms_from(
    ratio, kl, data: AdaptationData, cost_kl_coef, h: float, parts=None
) -> np.ndarray:
    """:func:`change_terms` from the candidate's ratios and KLs (:func:`_ratio_kl`);
    ``parts``: :func:`_change_parts` of ``data`` if already known."""
    disc, cadv, ids = _change_parts(data) if parts is None else parts
    lam_c = np.asarray(cost_kl_coef, dtype=np.float64)
    z = disc[:, None] * ((ratio - 1.0)[:, None] * cadv + (lam_c / h)[None, :] * kl[:, None])
    out = np.zeros((data.num_episodes, cadv.shape[1]))
    np.add.at(out, ids, z)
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


def step_scales(cfg: DualConfig) -> list[float]:
    """β = min_step_scale · 2^j ≤ max_step_scale, increasing (the pre-registered order)."""
    out, b = [], float(cfg.high_confidence.min_step_scale)
    while b <= cfg.high_confidence.max_step_scale * (1 + 1e-12):
        out.append(b)
        b *= 2.0
    return out or [float(cfg.high_confidence.max_step_scale)]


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
        seconds=DualStepInfo.step_seconds(),
        state=DualState(k),
        certificate={"step": k, "alpha": alpha, "reason": TOO_FEW_EPISODES},
    )
    out = policy.clone()
    _mark_adapted(out, k)
    return out, info


NO_SOURCE = (
    "the high-confidence certificate needs the batch's source episodes and critic spec (to fit "
    "the step's critic on the fitting episodes only, never on the held-out ones); this batch's "
    "advantages come from a critic it cannot refit: pass the batch safemeta.rollouts.estimate "
    "returned (with its source) or set adaptation.certification: plug-in"
)

#: the attribute that marks a policy returned by a high-confidence step: the step k it ends
ADAPTED_AT = "_safemeta_high_confidence_step"

STATE_DROPPED = (
    "this policy was returned by step {k} of a high-confidence adaptation and state=None would "
    "restart the confidence spending at k = 1 (the union over the steps would exceed 1 - "
    "confidence): pass the state that step returned (info.state, as the meta-test evaluator and "
    "deployment do), or DualState() to start a new adaptation on purpose"
)


def fit_horizon_factor(data: AdaptationData, fit: AdaptationData) -> float:
    """h = Σγ^t/E of the fitting episodes: what the candidate and the test may use without
    looking at the held-out episodes' lengths.

    When every episode of ``data`` has the same length (no early termination: the held-out
    lengths carry no information) this is h of ``data``, the same number in exact arithmetic
    and bitwise the value of earlier versions; otherwise h of the fitting episodes.
    """
    t = data.time_steps.detach().cpu().numpy()
    if t.size and data.num_samples == data.num_episodes * (int(t.max()) + 1):
        return horizon_factor(data)
    return horizon_factor(fit)


def _mark_adapted(policy, k: int) -> None:
    """Mark ``policy`` as the end of step ``k`` of a high-confidence adaptation (see
    :data:`STATE_DROPPED`); a policy class that takes no attributes is left unmarked."""
    try:
        setattr(policy, ADAPTED_AT, int(k))
    except (AttributeError, TypeError):
        pass


def _previous_batch_for(policy, data: AdaptationData, cfg: DualConfig, state):
    """The previous step's batch if ``high_confidence.fit_on_previous_batch`` may use it: the
    state carries one, and both batches have sources of the same horizon and number of costs;
    else None. (The state belongs to this adaptation: see :class:`DualState`.)"""
    if not (cfg.high_confidence.fit_on_previous_batch and isinstance(state, DualState)):
        return None
    prev = state.previous_batch
    if prev is None or data.source is None:
        return None
    if prev.horizon != data.source.horizon or prev.num_costs != data.source.num_costs:
        return None
    return prev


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
    earlier_data=None,
):
    """One ``dual`` step with the high-confidence certificate (``docs/concepts.md``), as a
    step generator (``safemeta.adaptation.batched``: the natural candidate's Fisher solve is
    yielded; ``clock`` times the ``seconds`` diagnostics).

    1. Spend α_k = spent_alpha(1 − confidence, k) at step k = steps + 1; per constraint a_J =
       α_k·share/p bounds J_{c_i}(π_k) and a_Δ = α_k(1 − share)/p the candidate's cost change.
    2. Split the E episodes: the first ⌊split·E⌋ choose the candidate, the rest (≥ 2) test it;
       both use GAE(``certificate_lambda``) advantages (:func:`with_gae_lambda`). With
       ``earlier`` (the previous step's batch, see ``fit_on_previous_batch``) the candidate is
       chosen on all of ``earlier``'s episodes and tested on all E of this batch
       (``earlier_data``: ``earlier`` as estimated at the previous step, whose critic is then
       the step's: :func:`~safemeta.rollouts.split.certificate_split`).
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
    hc = cfg.high_confidence
    p = data.num_costs
    # advantages from a fitted critic (TD residuals) that cannot be refitted on the fitting
    # episodes would come from a critic that saw the held-out ones: refused. A hand-built batch
    # (no TD residuals, no source) keeps the advantages its caller gave.
    if data.td_errors is not None and (data.source is None or data.critic_spec is None):
        raise UserError(NO_SOURCE)
    k = int(steps) + 1
    spending = hc.confidence_spending
    planned = hc.planned_steps if spending == "uniform" else 0  # K of the uniform spending
    alpha = spent_alpha(1.0 - cfg.confidence, k, spending, planned)
    a_cost = alpha * hc.cost_bound_share / p
    a_change = alpha * (1.0 - hc.cost_bound_share) / p
    own_source = data.source  # this step's episodes: the next step's earlier batch
    own_data = data  # and their estimates, with the critic fitted on them
    # the fitting and held-out episodes (rollouts.split): with an earlier batch the candidate
    # is chosen on it and tested on every episode of this one (order: earlier episodes first).
    # The earlier episodes are π_{k−1}'s (π_k's after a rejected step), used as they are: they
    # only choose the candidate. The critic of the step sees the fitting episodes (and the
    # previous step's batch, which is independent of this one) only: the candidate, and the
    # baseline of every held-out episode's test statistic, then do not depend on the held-out
    # episodes.
    split = certificate_split(
        data,
        hc.certificate_split,
        hc.certificate_lambda,
        earlier,
        tuple(critic_batches),
        earlier_data=earlier_data,
    )
    if split is None:
        return _too_few_episodes(policy, data, constraints, k, alpha)
    data, fit, test, ids = split.data, split.fit, split.test, split.ids
    n_fit, n_test = split.n_fit, split.n_test
    earlier = earlier if split.earlier else None
    limits = constraints.limits
    h = fit_horizon_factor(data, fit)

    # --- the bound on J_c(π_k), all episodes (they are iid draws of π_k's cost) -----------
    # (with an earlier batch: this batch's episodes only)
    ep_costs = data.episode_costs.detach().double().cpu().numpy()
    if earlier is not None:
        ep_costs = ep_costs[n_fit:]
    n_cost = ep_costs.shape[0]
    importance = hc.cost_test == "importance"
    # the per-step cost bounds: needed by the importance test; declared ones (config or
    # family) also give the surrogate test its episode range
    declared = len(hc.cost_bounds) or getattr(data.source, "cost_bounds", None) is not None
    bounds = step_cost_bounds(hc, data) if importance or declared else None
    if bounds is not None and not len(hc.cost_range):
        horizon = (
            data.source.horizon
            if data.source is not None
            else int(data.time_steps.max().item()) + 1
        )
        cost_range = episode_cost_range(bounds, data.gamma, horizon)
    else:
        cost_range = cost_range_for(hc.cost_range, p, hc.bound)
    cost_bound = (
        mean_upper(ep_costs, a_cost, hc.bound, cost_range) if a_cost > 0 else np.full(p, np.inf)
    )
    if cost_range is not None:  # J_c(π_k) lies in the range: clipping its bound stays valid
        cost_bound = clip_to_range(cost_bound, cost_range)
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
    if cost_range is not None:
        pred_cost_bound = clip_to_range(pred_cost_bound, cost_range)
    pred_allowed = allowed_change(pred_cost_bound, limits)
    # a recovery step only where the fitting episodes show a violation with confidence (their
    # lower bound above ℓ): near the limit a noisy Ĵ_c > ℓ must not trigger a retreat
    lcb_fit = jc_fit - (
        _t_quantile(a_cost, n_fit - 1) * spread_c / np.sqrt(n_fit) if n_fit >= 2 else np.inf
    )
    if cost_range is not None:  # a lower bound raised to the range's low end stays valid
        lcb_fit = np.maximum(lcb_fit, cost_range[:, 0])
    viol_fit = lcb_fit > limits
    recovery = bool(np.any(viol_fit))  # the candidate is a recovery step
    nu_fit = visitation_weights(fit, cfg.visitation)
    # rows of the fitting and held-out episodes in ``data`` (fit ⊕ test scattered back gives
    # every per-sample array of the whole batch without another forward pass over it)
    fit_rows, test_rows = np.flatnonzero(ids < n_fit), np.flatnonzero(ids >= n_fit)
    q_change = _t_quantile(a_change, n_test - 1)
    margin = np.zeros(p)
    width0 = None
    prop = spare = None
    # the natural candidate's gradients and Fisher solves do not depend on the limits: once
    moments = None
    fit_parts = _change_parts(fit) if hc.margin_iterations > 0 else None
    if resolved_selection(cfg) == "natural":
        moments = yield from natural_moments_gen(policy, fit, cfg, nu_fit, h)
    with torch.no_grad():  # π_k at the fitting states: the moments' forward pass, if made
        old_fit = moments.dist if moments is not None and moments.dist else policy(fit.obs)
    for it in range(hc.margin_iterations + 1):
        lim_fit = jc_fit + pred_allowed - margin
        # a constraint the fitting episodes see violated: aim at the limit itself (the dual
        # falls back to the recovery step when the step cannot reach it)
        lim_fit = np.where(viol_fit, np.minimum(limits, jc_fit) - margin, lim_fit)
        new = yield from propose_gen(
            policy,
            fit,
            jc_fit,
            lim_fit,
            cfg,
            nu_fit,
            h,
            allow_infeasible_start=True,
            moments=moments,
            out=spare,
        )
        if prop is not None and new.solution.status == "recovery" != prop.solution.status:
            break  # the tightened target is out of reach: keep the last candidate that met it
        spare = prop.policy if prop is not None else None  # replaced: its clone is reused
        prop = new
        if it == hc.margin_iterations:
            break
        ratio, kl_s = _ratio_kl(prop.policy, fit, old_fit)
        # the candidate is chosen with the surrogate's predicted test (for the importance test
        # too: predicting its wider bound instead, or testing from β = 1 on, gained less on
        # verify-sampled — the test alone decides what runs)
        terms = _change_terms_from(ratio, kl_s, fit, prop.cost_kl_coef, h, fit_parts)
        per_sample = disc_fit[:, None] * (
            (ratio - 1.0)[:, None] * fit_parts[1] + (prop.cost_kl_coef / h)[None, :] * kl_s[:, None]
        )
        spread = _episode_spread(terms, per_sample.std(axis=0), samples_per_ep)
        width = hc.width_inflation * q_change * spread / np.sqrt(n_test)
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

    # β -> the held-out ratios and the candidate's distribution there (its KL to π_k only
    # where needed: the importance test reads the ratios alone, and a rejected step then needs
    # no forward pass of π_k at the held-out states)
    tested: dict[float, tuple[np.ndarray, tuple]] = {}
    tested_kl: dict[float, np.ndarray] = {}  # β -> held-out KL, once per β
    old_test = None  # π_k at the held-out states, computed when first needed

    def tested_ratio_kl(beta: float) -> tuple[np.ndarray, np.ndarray]:
        nonlocal old_test
        ratio, params = tested[beta]
        if beta not in tested_kl:
            if old_test is None:
                with torch.no_grad():
                    old_test = policy(test.obs)
            tested_kl[beta] = _kl_from(cand, params, old_test)
        return ratio, tested_kl[beta]

    if importance:  # the held-out episodes' costs and samples' cells, once for every β
        test_costs, test_mask = _episode_costs_on_grid(data.source, n_fit, test.num_episodes)
        test_cells = test.time_steps.detach().cpu().numpy().astype(np.int64), episode_ids(test)
    else:
        test_parts = _change_parts(test)

    def test_scale(beta: float):
        set_flat_params(cand, phi + beta * (theta - phi))
        tested[beta] = _ratio_dist(cand, test)
        if importance:  # critic-free: truncated importance sampling of the true change
            log_ratio = _log_ratio_grid(tested[beta][0], test, data.source.horizon, test_cells)
            return importance_test(
                log_ratio,
                test_costs,
                test_mask,
                data.gamma,
                bounds,
                hc.rho_max,
                cost_bound=cost_bound,
                limits=limits,
                alpha=a_change,
                bound=hc.bound,
                value_range=cost_range,
                log_ratio_bounds=log_ratio_bounds(cand, policy) if hc.ratio_range else None,
                form=hc.importance_form,
            )
        terms = _change_terms_from(*tested_ratio_kl(beta), test, prop.cost_kl_coef, h, test_parts)
        return safety_test(terms, cost_bound, limits, a_change, cost_range)

    def ratio_kl_on_all(beta: float):  # the candidate at β on every sample of ``data``
        set_flat_params(cand, phi + beta * (theta - phi))
        on_fit = _ratio_kl(cand, fit, old_fit)
        out = []
        for f, t in zip(on_fit, tested_ratio_kl(beta)):
            a = np.empty(data.obs.shape[0], dtype=np.float64)
            a[fit_rows] = f
            a[test_rows] = t
            out.append(a)
        return tuple(out)

    require_improvement = cfg.require_improvement
    passed, _ = fixed_sequence(scales, test_scale)
    nu_all = visitation_weights(data, cfg.visitation)
    chosen = None
    objective = kl = 0.0
    for beta, result in reversed(passed):
        ratio_kl_all = ratio_kl_on_all(beta)
        objective, kl = _objective_from(*ratio_kl_all, data, prop.kl_coef, nu_all)
        if recovery or objective >= 0.0 or not require_improvement:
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
    if cost_range is not None:  # a cost cannot leave its known range (e.g. be negative)
        predicted = clip_to_range(predicted, cost_range)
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
        seconds=DualStepInfo.step_seconds(t1 - t0, t2 - t1),
        state=DualState(k, own_source, previous_data=own_data),
        certificate={
            "step": k,
            "alpha": alpha,
            "cost_bound": cost_bound,
            "allowed": allowed,
            "change_bound": change_bound,
            "cost_test": hc.cost_test,
            "bound": hc.bound,
            "candidate_bound": (
                np.asarray(chosen[1].cost_bound, np.float64) if chosen is not None else None
            ),
            "step_scale": float(beta),
            "tested_scales": [float(b) for b, _ in passed],
            "fit_episodes": n_fit,
            "critic_fitted_on": split.critic_fitted_on,
            "fit_on_previous_batch": earlier is not None,
            "test_episodes": n_test,
            "margin": margin,
            "proposal_norm": float(torch.linalg.vector_norm(theta - phi)),
        },
    )
    _mark_adapted(cand, k)
    return cand, info


class HighConfidenceCertificate(Certificate):
    """Choose on some episodes, test on the others (:func:`high_confidence_gen`), the
    confidence spent over the steps of the adaptation that ``state`` counts."""

    name = "high-confidence"

    def certify(self, policy, data, constraints, cfg, state=None, clock=time.perf_counter):
        if not isinstance(state, DualState) and getattr(policy, ADAPTED_AT, 0) > 0:
            raise UserError(STATE_DROPPED.format(k=getattr(policy, ADAPTED_AT)))
        steps = state.steps if isinstance(state, DualState) else 0
        previous = state.critic_batches if isinstance(state, DualState) else ()
        earlier = _previous_batch_for(policy, data, cfg, state)
        earlier_data = state.previous_data if earlier is not None else None
        return (
            yield from high_confidence_gen(
                policy,
                data,
                constraints,
                cfg,
                steps,
                previous,
                clock,
                earlier=earlier,
                earlier_data=earlier_data,
            )
        )
