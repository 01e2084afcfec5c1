"""Rule ``dual``'s entry points: one step of problem (1) from a batch of π_k on one task."""

from __future__ import annotations

import time

from safemeta.adaptation.base import AdaptationData, ConstraintSpec
from safemeta.adaptation.batched import run_serial
from safemeta.adaptation.dual.config import DualConfig
from safemeta.adaptation.dual.high_confidence import HighConfidenceCertificate
from safemeta.adaptation.dual.interface import Certificate
from safemeta.adaptation.dual.plug_in import PlugInCertificate
from safemeta.errors import UserError

#: The certificates by their ``certification`` name.
CERTIFICATES: dict[str, Certificate] = {
    c.name: c for c in (HighConfidenceCertificate(), PlugInCertificate())
}


def dual_step(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
):
    """One adaptation step of problem (1) (method.md §2.3). Returns ``(new_policy, info)``.

    ``policy`` is π_k (left unchanged); ``new_policy`` is a new object (π_k's clone when the
    certification rejects every step). ``state`` is the :class:`DualState` of the previous
    step on this task (None at the first step); the new one is ``info.state``. With
    ``certification: high-confidence`` (the default) the step is chosen on part of the
    episodes and certified on the rest (:func:`high_confidence_step`); ``plug-in`` certifies
    on the fitting batch itself (:func:`certify`). The batched entry point
    (``adapt_tasks``, rule option ``batched``) runs :func:`dual_step_gen` for every task at
    once.
    """
    return run_serial(dual_step_gen(policy, data, constraints, config, state))


def dual_step_gen(
    policy,
    data: AdaptationData,
    constraints: ConstraintSpec,
    config: DualConfig | None = None,
    state=None,
    clock=time.perf_counter,
):
    """:func:`dual_step` as a step generator (its Fisher solves yielded, see
    ``safemeta.adaptation.batched``); ``clock`` times the ``seconds`` diagnostics."""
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
