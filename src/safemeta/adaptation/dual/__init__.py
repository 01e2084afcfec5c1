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

The package, one module per concept:

- :mod:`~safemeta.adaptation.dual.config`: :class:`DualConfig` and its nested
  :class:`FixedCoefConfig` (``fixed``), :class:`TiltConfig` (``tilt``), :class:`PlugInConfig`
  (``plug_in``), :class:`HighConfidenceConfig` (``high_confidence``);
- :mod:`~safemeta.adaptation.dual.state`: :class:`DualState`, :class:`DualStepInfo`,
  :class:`Proposal`;
- :mod:`~safemeta.adaptation.dual.natural`: the natural candidate;
  :mod:`~safemeta.adaptation.dual.tilt`: the tilt and its projection;
  :mod:`~safemeta.adaptation.dual.candidate`: the choice between them;
- :mod:`~safemeta.adaptation.dual.interface`: :class:`Certificate`, the strategy interface;
  :mod:`~safemeta.adaptation.dual.plug_in` and :mod:`~safemeta.adaptation.dual.high_confidence`:
  the two certificates;
- :mod:`~safemeta.adaptation.dual.step`: :func:`dual_step_gen`, which calls the certificate
  named by ``certification`` (:data:`CERTIFICATES`), and the registration of rule ``dual``
  from it (``register_step_rule``: :func:`dual_step` and the batched entry point).

The split of the high-confidence certificate (fitting and held-out episodes, the earlier batch,
the step's critic) is made in the rollouts layer, :func:`safemeta.rollouts.split.certificate_split`.
"""

from safemeta.adaptation.dual.candidate import _propose_gen, _selection, propose_gen
from safemeta.adaptation.dual.config import (
    MOVED_KEYS,
    DualConfig,
    FixedCoefConfig,
    HighConfidenceConfig,
    PlugInConfig,
    TiltConfig,
    resolved_selection,
)
from safemeta.adaptation.dual.high_confidence import (
    TOO_FEW_EPISODES,
    HighConfidenceCertificate,
    _change_terms_from,
    _episode_spread,
    _objective_from,
    _previous_batch_for,
    _ratio_kl,
    _t_quantile,
    _too_few_episodes,
    change_terms,
    high_confidence_gen,
    high_confidence_step,
    step_scales,
)
from safemeta.adaptation.dual.interface import Certificate
from safemeta.adaptation.dual.natural import (
    NaturalMoments,
    _min_linear_kl,
    _NaturalSolution,
    natural_candidate,
    natural_moments_gen,
)
from safemeta.adaptation.dual.plug_in import (
    Certification,
    PlugInCertificate,
    _surrogates,
    certify,
)
from safemeta.adaptation.dual.state import DualState, DualStepInfo, Proposal, _Proposal
from safemeta.adaptation.dual.step import CERTIFICATES, dual_step, dual_step_gen
from safemeta.adaptation.dual.tilt import (
    _mean_kl,
    _natural_projection_gen,
    _problem,
    _project_gen,
    _recovery_weights,
    tilt_candidate_gen,
    tune_kl_coef,
)
from safemeta.rollouts.split import episode_ids, subset_episodes, with_gae_lambda

__all__ = [
    "CERTIFICATES",
    "MOVED_KEYS",
    "TOO_FEW_EPISODES",
    "Certificate",
    "Certification",
    "DualConfig",
    "DualState",
    "DualStepInfo",
    "FixedCoefConfig",
    "HighConfidenceCertificate",
    "HighConfidenceConfig",
    "NaturalMoments",
    "PlugInCertificate",
    "PlugInConfig",
    "Proposal",
    "TiltConfig",
    "certify",
    "change_terms",
    "dual_step",
    "dual_step_gen",
    "episode_ids",
    "high_confidence_gen",
    "high_confidence_step",
    "natural_candidate",
    "natural_moments_gen",
    "propose_gen",
    "resolved_selection",
    "step_scales",
    "subset_episodes",
    "tilt_candidate_gen",
    "tune_kl_coef",
    "with_gae_lambda",
    # earlier private names, kept for callers of the single module
    "_NaturalSolution",
    "_Proposal",
    "_change_terms_from",
    "_episode_spread",
    "_mean_kl",
    "_min_linear_kl",
    "_natural_projection_gen",
    "_objective_from",
    "_previous_batch_for",
    "_problem",
    "_project_gen",
    "_propose_gen",
    "_ratio_kl",
    "_recovery_weights",
    "_selection",
    "_surrogates",
    "_t_quantile",
    "_too_few_episodes",
]
