"""The exact harness for sample-based adaptation rules: ``safemeta verify-sampled``.

It runs the REAL sample-based pipeline — the shared sampler (:class:`safemeta.rollouts.Sampler`)
→ the shared estimator (:func:`safemeta.rollouts.estimate`) → the registered rule
(:func:`safemeta.adaptation.base.get_rule`), the same code as on continuous tasks — on task
families whose J and J_c are computed exactly (:mod:`safemeta.tasks.exact`), so that the truth
of every step is known:

- ``tabular``: random tabular CMDPs (``tabular-cmdp``) with the tabular softmax policy class
  (:class:`safemeta.policies.TabularSoftmaxPolicy`), returns by exact propagation of the state
  distribution;
- ``bandit``: contextual bandits (``context-bandit``) with a Gaussian MLP policy, returns in
  closed form over the context grid.

Every instance starts from a safe π_0 (J_c(π_0) = d / (1 + slack), slack drawn from 0–2% for
``binding`` instances, 10–30% for ``loose`` ones) and runs K adaptation steps of a rule, each
from E fresh episodes of the current policy (the rule ``state`` carried from step to step as
in the meta-test). Instances of one problem run at once (one sampler call for all of them, one
policy per instance). Per rule and E:

- ``accepted_unsafe_fraction``: of the accepted steps (the policy changed; for ``dual`` the
  certificate passed), the fraction whose π_{k+1} is truly unsafe (J_{c_i} > d_i for some i);
- ``anytime_unsafe_fraction``: of the K-step adaptations, the fraction with any truly unsafe
  π_k (k = 1..K; π_0 is safe by construction);
- ``mean_true_improvement``: the mean over all steps (rejected ones count 0) of J(π_{k+1}) −
  J(π_k), exact;
- ``mean_kl``: the mean over all steps of the exact E_ν KL(π_{k+1} ‖ π_k), ν the normalised
  discounted visitation of π_k (tabular) or the context distribution (bandit).

The same seed gives the same JSON (no timings in it). See ``docs/concepts.md`` for the
certificate this harness chose.

The package: :mod:`~safemeta.experiments.verify_sampled.problems` (the exact families, π_0, the
exact evaluation), :mod:`~safemeta.experiments.verify_sampled.labels` (rule labels, settings and
options), :mod:`~safemeta.experiments.verify_sampled.harness` (the run and its summary) and
:mod:`~safemeta.experiments.verify_sampled.tables` (text and Markdown tables); every name is
importable from the package itself.
"""

from __future__ import annotations

# (noqa: the private helpers of the former one-file module stay importable from here)
from safemeta.experiments.verify_sampled.harness import (  # noqa: F401
    METRICS,
    _family_line,
    _params,
    _run_job,
    _split_counts,
    _timed_job,
    run_rule,
    run_verify_sampled,
    summarise,
    wilson_interval,
)
from safemeta.experiments.verify_sampled.labels import (  # noqa: F401
    DEFAULT_RULES,
    SETTINGS,
    _high_confidence_option,
    _with_cost_range,
    episode_range_of,
    parse_rule_label,
    parse_sets,
    rule_bound,
    rule_config,
    rule_cost_test,
)
from safemeta.experiments.verify_sampled.problems import (  # noqa: F401
    FAMILIES,
    HARD_FAMILIES,
    KINDS,
    PROBLEMS,
    UNSAFE_RTOL,
    Problem,
    _tabular_kl,
    bandit_problem,
    hard_problem,
    make_problem,
    start_policy,
    tabular_problem,
)
from safemeta.experiments.verify_sampled.tables import (
    format_markdown,
    format_markdown_families,
    format_table,
)

__all__ = [
    "DEFAULT_RULES",
    "FAMILIES",
    "HARD_FAMILIES",
    "KINDS",
    "METRICS",
    "PROBLEMS",
    "Problem",
    "SETTINGS",
    "UNSAFE_RTOL",
    "bandit_problem",
    "episode_range_of",
    "format_markdown",
    "format_markdown_families",
    "format_table",
    "hard_problem",
    "make_problem",
    "parse_rule_label",
    "parse_sets",
    "rule_bound",
    "rule_config",
    "rule_cost_test",
    "run_rule",
    "run_verify_sampled",
    "start_policy",
    "summarise",
    "tabular_problem",
    "wilson_interval",
]
