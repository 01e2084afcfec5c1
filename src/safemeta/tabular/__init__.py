"""The exact tabular core of safe meta-RL by dual-method policy adaptation (numpy + scipy only).

Everything in method.md §1–3 that can be computed exactly on finite CMDPs:

- :class:`TabularCMDP` and :func:`evaluate` (J, J_c, Q, V, A, ν by linear solves);
- :func:`safe_adapt`: one step of problem (1) by its closed form (Proposition 1) and convex dual
  (eqs. 4–5), with the pure pieces :func:`closed_form_logits`, :func:`dual_value`,
  :func:`dual_gradient`, :func:`surrogate_costs`;
- coefficients: :func:`certified_coefs` (method.md §2's bound) and :func:`tuned_coefs` (KL ≈ 0.03);
- :func:`solve_constrained_optimum`: the constrained optimum by the occupancy-measure LP;
- task families (:class:`RandomCMDPFamily`, :class:`GridWorldFamily`);
- exact meta-training (:func:`meta_train`, Algorithm 2) and :func:`meta_test`;
- :func:`meta_gradient_check`: eq. (6) against finite differences;
- :mod:`safemeta.tabular.verify`: the certified / tuned / calibrated comparison.

See ``docs/tabular.md``.
"""

from safemeta.tabular.adapt import (
    AdaptationProblem,
    AdaptInfo,
    TunedStep,
    adaptation_problem,
    certified_coefs,
    closed_form_logits,
    dual_gradient,
    dual_hessian,
    dual_value,
    safe_adapt,
    solve_adaptation,
    surrogate_costs,
    surrogate_objective,
    tune_step,
    tuned_coefs,
    visitation_floor,
)
from safemeta.tabular.cmdp import (
    Evaluation,
    TabularCMDP,
    evaluate,
    evaluate_logits,
    expected_kl,
    is_safe,
    kl_per_state,
    log_softmax,
    softmax_policy,
)
from safemeta.tabular.lp import ConstrainedOptimum, min_cost, solve_constrained_optimum
from safemeta.tabular.meta import (
    MetaGradient,
    MetaGradientCheck,
    MetaTestResult,
    MetaTrainConfig,
    MetaTrainResult,
    StepRule,
    Trajectory,
    adaptation_trajectory,
    hessian_free_meta_gradient,
    margin_scale,
    measure_meta_gradient_bias,
    meta_gradient_check,
    meta_test,
    meta_train,
    policy_gradient,
)
from safemeta.tabular.tasks import (
    GridTask,
    GridWorldFamily,
    RandomCMDPFamily,
    RandomInstance,
    grid_world,
)
from safemeta.tabular.verify import format_table, run_verification

__all__ = [
    "AdaptInfo",
    "AdaptationProblem",
    "ConstrainedOptimum",
    "Evaluation",
    "GridTask",
    "GridWorldFamily",
    "MetaGradient",
    "MetaGradientCheck",
    "MetaTestResult",
    "MetaTrainConfig",
    "MetaTrainResult",
    "RandomCMDPFamily",
    "RandomInstance",
    "StepRule",
    "TabularCMDP",
    "Trajectory",
    "TunedStep",
    "adaptation_problem",
    "adaptation_trajectory",
    "certified_coefs",
    "closed_form_logits",
    "dual_gradient",
    "dual_hessian",
    "dual_value",
    "evaluate",
    "evaluate_logits",
    "expected_kl",
    "format_table",
    "grid_world",
    "hessian_free_meta_gradient",
    "is_safe",
    "kl_per_state",
    "log_softmax",
    "margin_scale",
    "measure_meta_gradient_bias",
    "meta_gradient_check",
    "meta_test",
    "meta_train",
    "min_cost",
    "policy_gradient",
    "run_verification",
    "safe_adapt",
    "softmax_policy",
    "solve_adaptation",
    "solve_constrained_optimum",
    "surrogate_costs",
    "surrogate_objective",
    "tune_step",
    "tuned_coefs",
    "visitation_floor",
]
