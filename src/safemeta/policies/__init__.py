"""Neural policies (the ``policies`` layer): Gaussian MLPs, analytic KL, trust-region utilities.

Needs the ``torch`` extra. Public API (kept stable):

- :class:`GaussianMLPPolicy`, :func:`gaussian_kl`, :func:`gaussian_log_prob`;
- :class:`TabularSoftmaxPolicy` (discrete actions), :func:`categorical_kl`,
  :func:`categorical_log_prob`;
- :func:`flat_params`, :func:`set_flat_params`, :func:`flat_grad`, :func:`num_params`;
- :func:`conjugate_gradient`, :func:`fisher_vector_product`, :func:`backtracking_line_search`,
  :func:`trpo_step` (with :class:`LineSearchResult`, :class:`TRPOInfo`).
"""

from safemeta.errors import require

require("torch", "torch", "neural policies")

from safemeta.policies.categorical import (  # noqa: E402
    TabularSoftmaxPolicy,
    categorical_kl,
    categorical_log_prob,
)
from safemeta.policies.gaussian import (  # noqa: E402
    GaussianMLPPolicy,
    gaussian_kl,
    gaussian_log_prob,
)
from safemeta.policies.params import flat_grad, flat_params, num_params, set_flat_params  # noqa: E402
from safemeta.policies.trust_region import (  # noqa: E402
    LineSearchResult,
    TRPOInfo,
    backtracking_line_search,
    conjugate_gradient,
    fisher_vector_product,
    trpo_step,
)

__all__ = [
    "GaussianMLPPolicy",
    "LineSearchResult",
    "TRPOInfo",
    "TabularSoftmaxPolicy",
    "backtracking_line_search",
    "categorical_kl",
    "categorical_log_prob",
    "conjugate_gradient",
    "fisher_vector_product",
    "flat_grad",
    "flat_params",
    "gaussian_kl",
    "gaussian_log_prob",
    "num_params",
    "set_flat_params",
    "trpo_step",
]
