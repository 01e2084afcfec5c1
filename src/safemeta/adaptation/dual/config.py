"""The options of rule ``dual``: one dataclass per part of the step, each read on its own path.

:class:`DualConfig` holds what every path reads (the coefficients' mode, the KL target, the
certificate's name and confidence, the Fisher solve) and one nested config per variant:

- ``fixed`` (:class:`FixedCoefConfig`): λ, λ_c of ``coef_mode: fixed``;
- ``tilt`` (:class:`TiltConfig`): the non-parametric tilt π_u* and its projection onto the
  policy class (``candidate_selection: tilt``, the plug-in default);
- ``plug_in`` (:class:`PlugInConfig`): the in-sample check with backtracking
  (``certification: plug-in``);
- ``high_confidence`` (:class:`HighConfidenceConfig`): the held-out safety test
  (``certification: high-confidence``, the default).

The flat keys of earlier versions (``adaptation.certificate_split``, ``adaptation.projection``,
...) still work, in a config file, a ``--set`` override or ``DualConfig(...)``: each is moved
into its nested config with a one-line :class:`DeprecationWarning` naming the new key
(:data:`MOVED_KEYS`); reading ``cfg.certificate_split`` still returns the nested value.
"""

from __future__ import annotations

import dataclasses
import warnings

from safemeta.adaptation.base import (
    certification_option,
    confidence_option,
    cost_estimate_option,
    ucb_confidence_option,
    visitation_option,
    without_batched_key,
)
from safemeta.adaptation.certificate import BOUNDS, COST_TESTS, IMPORTANCE_FORMS, SPENDING
from safemeta.config import fraction_option, option


@dataclasses.dataclass
class FixedCoefConfig:
    """λ and λ_c as given (``coef_mode: fixed``, e.g. certified bounds); unread otherwise."""

    kl_coef: float = option(
        1.0, "λ: KL coefficient of the objective (mode `fixed`).", low=0.0, low_open=True
    )
    cost_kl_coef: float = option(
        1.0, "λ_c: KL coefficient of every constraint (mode `fixed`).", low=0.0, low_open=True
    )


@dataclasses.dataclass
class TiltConfig:
    """The tilt candidate (``candidate_selection: tilt``): the sample dual's non-parametric
    π_u* ∝ π_k exp(B_u*/η) and its projection onto the policy class."""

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
    projection_lr: float = option(
        0.01, "Adam learning rate of the projection (`kl`, `likelihood`).", low=0.0, low_open=True
    )
    fisher_weighting: str = option(
        "visitation",
        "Weights of the Fisher matrix's states (`natural` projection): `visitation` (the base "
        "measure ν of the projection objective E_ν KL, so the step is its Newton step: on a "
        "tabular softmax policy exactly the closed form f + B/η) or `uniform` (every sampled "
        "state alike; the pre-issue-10 behaviour).",
        choices=("visitation", "uniform"),
    )


@dataclasses.dataclass
class PlugInConfig:
    """The plug-in certificate (``certification: plug-in``): the candidate's surrogates scored
    on the batch that chose it, with backtracking; no confidence statement."""

    cost_estimate: str = cost_estimate_option()
    ucb_confidence: float = ucb_confidence_option()
    max_backtracks: int = option(10, "Backtracking steps of the certification.", low=0)
    backtrack_ratio: float = fraction_option(0.5, "β: shrink factor per backtrack.")


@dataclasses.dataclass
class HighConfidenceConfig:
    """The high-confidence certificate (``certification: high-confidence``): the candidate
    chosen on some episodes, tested on held-out ones (docs/concepts.md)."""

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
    certificate_split: float = fraction_option(
        0.3,
        "Fraction of the episodes (rounded down, at least 1) that choose the candidate; the "
        "rest (at least 2) are held out for the safety test.",
    )
    fit_on_previous_batch: bool = option(
        True,
        "From the second step of an adaptation on, choose the candidate on the previous "
        "step's batch (π_{k−1}'s episodes, independent of this batch; π_k's own after a "
        "rejected step) and test it on all of this batch's episodes, instead of splitting "
        "this batch (measured on verify-sampled and the meta-test: docs/concepts.md).",
    )
    cost_bound_share: float = fraction_option(
        0.2,
        "Share of each step's α spent on the upper bound of J_c(π_k); the rest bounds the "
        "cost change of the candidate.",
    )
    width_inflation: float = option(
        2.0,
        "Candidate selection aims below the limit by this many predicted confidence widths "
        "(Thomas et al. 2019 use 2).",
        low=0.0,
    )
    margin_iterations: int = option(
        2, "Re-solves of the candidate with the limit lowered by its predicted width.", low=0
    )
    min_step_scale: float = option(
        0.125,
        "Smallest multiple β of the proposed step tested by the certificate (the sequence "
        "β = min, 2·min, ... ≤ max is tested in increasing order, stopping at the first "
        "failure).",
        low=0.0,
        low_open=True,
    )
    max_step_scale: float = option(
        4.0,
        "Largest multiple β of the proposed step tested by the certificate (the step grows "
        "beyond the proposal while the certificate passes).",
        low=0.0,
        low_open=True,
    )
    certificate_lambda: float = option(
        0.5,
        "GAE λ of the advantages that the step chooses and tests its candidate with "
        "(recomputed from the batch's TD residuals; a lower λ has less variance and more "
        "critic bias). Batches without TD residuals use their own advantages.",
        low=0.0,
        high=1.0,
    )
    bound: str = option(
        "betting",
        "The confidence bound of the high-confidence test (on J_c(π_k), and on the mean of "
        "the `importance` test's variable): `student-t-approx` (the Student-t bound, "
        "approximate: exact only for normal values; unsound for rare costs, docs/limits.md), "
        "`bernstein` (empirical Bernstein) or `betting` (a betting confidence sequence), both "
        "valid for values in a known range (the declared cost bounds). With `cost_test: "
        "surrogate-approx` the cost-change bound stays Student-t (approximate) in every "
        "setting.",
        choices=BOUNDS,
    )
    cost_test: str = option(
        "importance",
        "The statistic the held-out episodes test a candidate with: `importance` (truncated "
        "per-decision importance sampling of the candidate's own cost, the truncated mass "
        "charged at the cost's upper bound: valid whatever the critic, under the declared "
        "per-step cost bounds, with `bound` bernstein or betting) or `surrogate-approx` (UCB of "
        "J_c(π_k) plus a Student-t bound on the first-order surrogate change: approximate, it "
        "trusts the critic and the surrogate; docs/limits.md).",
        choices=COST_TESTS,
    )
    rho_max: float = option(
        2.0,
        "ρ_max of the `importance` test: the cumulative importance weight is truncated there "
        "(the truncated mass is charged at the cost's upper bound; a larger ρ_max widens the "
        "range of the test variable).",
        low=1.0,
    )
    importance_form: str = option(
        "either",
        "How the `importance` test decides: `either` (the candidate's own importance-sampled "
        "cost certified below ℓ, or its change certified ≤ 0, each at half the level; chosen "
        "by measurement on verify-sampled) or `change` (the certified cost change within "
        "max(0, ℓ − UCB J_c(π_k)), the earlier test).",
        choices=IMPORTANCE_FORMS,
    )
    ratio_range: bool = option(
        True,
        "Narrow the range of the `importance` test's variable with the candidate's per-step "
        "ratio bounds over every state and action, where the policy class has them (tables: "
        "TabularSoftmaxPolicy.log_ratio_bounds; others keep the fixed range). Valid: the "
        "bounds are fixed before the held-out episodes are seen.",
    )
    cost_bounds: list[float] = option(
        default_factory=list,
        help="Per-step bounds of every cost, flattened [low_1, high_1, low_2, high_2, ...], for "
        "the `importance` test; empty: the task family's declared bounds (TaskFamily."
        "cost_bounds, or [0, 1] for indicator costs), carried by the sampled batches.",
    )
    cost_range: list[float] = option(
        default_factory=list,
        help="The range of one episode's discounted cost per constraint, flattened: "
        "[low_1, high_1, low_2, high_2, ...] (from the family's declared cost bounds: "
        "safemeta.adaptation.certificate.episode_cost_range); needed by `bound: bernstein` "
        "and `bound: betting`; empty: unknown.",
    )


#: Each moved flat key and the nested config that holds it now.
MOVED_KEYS: dict[str, str] = {
    **dict.fromkeys(("kl_coef", "cost_kl_coef"), "fixed"),
    **dict.fromkeys(
        ("kl_rule", "max_tilt_kl", "projection", "projection_lr", "fisher_weighting"), "tilt"
    ),
    **dict.fromkeys(
        ("cost_estimate", "ucb_confidence", "max_backtracks", "backtrack_ratio"), "plug_in"
    ),
    **dict.fromkeys(
        (
            "confidence_spending",
            "planned_steps",
            "certificate_split",
            "fit_on_previous_batch",
            "cost_bound_share",
            "width_inflation",
            "margin_iterations",
            "min_step_scale",
            "max_step_scale",
            "certificate_lambda",
            "bound",
            "cost_test",
            "rho_max",
            "importance_form",
            "ratio_range",
            "cost_bounds",
            "cost_range",
        ),
        "high_confidence",
    ),
}


@dataclasses.dataclass(init=False)
class DualConfig:
    """Hyperparameters of the ``dual`` adaptation step (problem (1), method.md §2.3)."""

    coef_mode: str = option(
        "tuned",
        "How λ, λ_c are set: `tuned` (λ = λ_c chosen per step so the KL ≈ target_kl, the "
        "paper's rule; the default since the high-confidence certificate: on point-circle the "
        "calibrated margin on top of it rejected most steps), `calibrated` (tuned, plus "
        "constraints tightened by the calibrated margin m, set by the learner "
        "`safe-meta-dual`; inside the rule the same as `tuned`), `fixed` (`fixed.kl_coef` and "
        "`fixed.cost_kl_coef` as given, e.g. certified bounds).",
        choices=("tuned", "calibrated", "fixed"),
    )
    cost_kl_ratio: float = option(
        1.0, "λ_c / λ in the tuned modes (the paper uses 1).", low=0.0, low_open=True
    )
    target_kl: float = option(
        0.03, "Target E_ν KL(π_{k+1} ‖ π_k) of one step in the tuned modes.", low=0.0, low_open=True
    )
    violation_allowance: float = option(
        0.0,
        "δ: allowed constraint violation during adaptation (0 = anytime safety); read by the "
        "learner `safe-meta-dual`, which builds the constraints d + δ − m the rule gets.",
        low=0.0,
    )
    projection_steps: int = option(
        10,
        "Conjugate-gradient iterations of the Fisher solves (natural candidate, natural "
        "projection) or full-batch Adam steps (`tilt.projection` `kl`, `likelihood`).",
        low=1,
    )
    fisher_samples: int = option(
        512, "States (evenly spaced) on which the Fisher matrix is estimated.", low=1
    )
    fisher_damping: float = option(0.01, "Damping of the Fisher matrix.", low=0.0)
    fisher_solve: str = option(
        "closed-form",
        "How the natural candidate's Fisher solve (F⁻¹g and F⁻¹B) is computed: `closed-form` "
        "(the policy class's hand-written Fisher operator, Gaussian MLP or table, with one "
        "conjugate gradient over all right-hand sides in lockstep, also task after task; "
        "classes without one as `reference`) or `reference` (task after task: autograd double "
        "backprop per Fisher-vector product and one conjugate gradient per right-hand side, "
        "the earlier per-task path). The same matrix, states and iterations: results differ "
        "by float rounding (amplified by the conjugate gradient).",
        choices=("closed-form", "reference"),
    )
    require_improvement: bool = option(
        True, "Certification also asks that the surrogate objective be ≥ 0 (monotonicity)."
    )
    visitation: str = visitation_option()
    certification: str = certification_option()
    confidence: float = confidence_option()
    candidate_selection: str = option(
        "auto",
        "How the candidate step is chosen: `tilt` (the sample dual of problem (1) on the "
        "batch, then the projection; options under `tilt`), `natural` (problem (1) over the "
        "policy class in its natural-gradient model: the multipliers are set by the projected "
        "policy's own importance-sampled constraint, which is linear in the advantages) or "
        "`auto` (`natural` with the high-confidence certificate, `tilt` with plug-in, by "
        "measurement: see docs/concepts.md).",
        choices=("auto", "tilt", "natural"),
    )
    fixed: FixedCoefConfig = option(
        default_factory=FixedCoefConfig, help="λ, λ_c of `coef_mode: fixed`."
    )
    tilt: TiltConfig = option(
        default_factory=TiltConfig, help="The tilt candidate and its projection."
    )
    plug_in: PlugInConfig = option(default_factory=PlugInConfig, help="The plug-in certificate.")
    high_confidence: HighConfidenceConfig = option(
        default_factory=HighConfidenceConfig, help="The high-confidence certificate."
    )

    def __init__(self, **kwargs):
        kwargs = upgrade_keys(kwargs, warn_stacklevel=3)
        for group, cls in _GROUPS.items():  # nested mappings given to the constructor
            if isinstance(kwargs.get(group), dict):
                kwargs[group] = cls(**kwargs[group])
        for f in dataclasses.fields(self):
            if f.name in kwargs:
                value = kwargs.pop(f.name)
            elif f.default is not dataclasses.MISSING:
                value = f.default
            else:
                value = f.default_factory()
            setattr(self, f.name, value)
        if kwargs:
            raise TypeError(f"DualConfig got unexpected keyword arguments {sorted(kwargs)}")

    @staticmethod
    def upgrade_keys(data, prefix: str = "") -> dict:
        """``data`` with every flat key of earlier versions moved into its nested config
        (a :class:`DeprecationWarning` per key); used by :func:`safemeta.config.from_dict`."""
        return upgrade_keys(data, prefix, warn_stacklevel=4)


def upgrade_keys(data, prefix: str = "", *, warn_stacklevel: int = 2) -> dict:
    """Move the flat keys of :data:`MOVED_KEYS` into their nested configs (mappings or config
    objects), one :class:`DeprecationWarning` each, and drop the rule option ``batched`` of
    earlier versions (:func:`~safemeta.adaptation.base.without_batched_key`); other keys are
    left as they are."""
    out = without_batched_key(data, prefix, warn_stacklevel=warn_stacklevel + 1)
    moved = [k for k in out if k in MOVED_KEYS]
    for key in moved:
        group = MOVED_KEYS[key]
        warnings.warn(
            f"config key '{prefix}{key}' is now '{prefix}{group}.{key}'; "
            "the flat key still works but will be removed",
            DeprecationWarning,
            stacklevel=warn_stacklevel,
        )
        value = out.pop(key)
        nested = out.get(group)
        if nested is None or isinstance(nested, dict):
            out[group] = {**(nested or {}), key: value}
        else:  # a config object (e.g. from dataclasses.replace)
            out[group] = dataclasses.replace(nested, **{key: value})
    return out


_GROUPS = {
    "fixed": FixedCoefConfig,
    "tilt": TiltConfig,
    "plug_in": PlugInConfig,
    "high_confidence": HighConfidenceConfig,
}


def _flat_property(group: str, key: str):
    def get(self):
        return getattr(getattr(self, group), key)

    get.__doc__ = f"Deprecated flat name of ``{group}.{key}``."
    return property(get)


for _key, _group in MOVED_KEYS.items():
    setattr(DualConfig, _key, _flat_property(_group, _key))
DualConfig.MOVED_KEYS = MOVED_KEYS  # not a field: the keys ``upgrade_keys`` accepts


def resolved_selection(cfg: DualConfig) -> str:
    """``candidate_selection`` with ``auto`` resolved (``natural`` with the high-confidence
    certificate, ``tilt`` with plug-in)."""
    if cfg.candidate_selection != "auto":
        return cfg.candidate_selection
    return "natural" if cfg.certification == "high-confidence" else "tilt"
