"""Rule ``dual``'s step generator: one step of problem (1) from a batch of π_k on one task."""

from __future__ import annotations

import time

from safemeta.adaptation.base import AdaptationData, ConstraintSpec, register_step_rule
from safemeta.adaptation.dual.config import DualConfig
from safemeta.adaptation.dual.high_confidence import HighConfidenceCertificate
from safemeta.adaptation.dual.interface import Certificate
from safemeta.adaptation.dual.plug_in import PlugInCertificate
from safemeta.errors import UserError

#: The certificates by their ``certification`` name.
CERTIFICATES: dict[str, Certificate] = {
    c.name: c for c in (HighConfidenceCertificate(), PlugInCertificate())
}


def dual_step_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
    clock=time.perf_counter,
):
    """One adaptation step of problem (1) (method.md §2.3) as a step generator (its Fisher
    solves yielded, see ``safemeta.adaptation.batched``); returns ``(new_policy, info)``.

    ``policy`` is π_k (left unchanged); ``new_policy`` is a new object (π_k's clone when the
    certification rejects every step). ``state`` is the :class:`DualState` of the previous
    step on this task (None at the first step); the new one is ``info.state``. With
    ``certification: high-confidence`` (the default) the step is chosen on part of the
    episodes and certified on the rest (:func:`high_confidence_step`); ``plug-in`` certifies
    on the fitting batch itself (:func:`certify`). ``clock`` times the ``seconds``
    diagnostics. :func:`dual_step` runs it on one task, ``adapt_tasks`` on every task at once
    (both built by ``register_step_rule`` below).
    """
    cfg = config or DualConfig()
    p = data.num_costs
    if constraints.thresholds.shape != (p,):
        raise UserError(
            f"the task has {p} cost signals but {constraints.thresholds.shape[0]} thresholds"
        )
    certificate = CERTIFICATES.get(cfg.certification)
    if certificate is None:
        raise UserError(
            f"adaptation.certification must be one of {sorted(CERTIFICATES)}, "
            f"got {cfg.certification!r}"
        )
    return (yield from certificate.certify(policy, data, constraints, cfg, state, clock))


dual_step = register_step_rule("dual", dual_step_gen, DualConfig)
"""Rule ``dual``, one task: ``dual_step(policy, data, constraints, config=None, state=None)
-> (new_policy, info)``, the step generator :func:`dual_step_gen` run to its end (its Fisher solves
solved task after task; ``adapt_tasks`` runs many tasks in lockstep)."""
