"""Whether a deployed policy is certified: the certificate of the step that made it, and the
warning / error :meth:`safemeta.deploy.MetaPolicy.adapt` gives when no step certified one."""

from __future__ import annotations

from typing import Any

import numpy as np

from safemeta.deploy.policy import _plain
from safemeta.errors import UserError

__all__ = [
    "UncertifiedPolicyError",
    "UncertifiedPolicyWarning",
    "step_certificate",
    "uncertified_message",
]


class UncertifiedPolicyWarning(UserWarning):
    """:meth:`MetaPolicy.adapt` hands over a policy that no step's certificate accepted."""


class UncertifiedPolicyError(UserError):
    """``adapt(..., require_certified=True)`` found no certified policy (``safemeta adapt``:
    exit 4 unless ``--allow-uncertified``). ``policy`` is the policy that would have been
    returned (an :class:`AdaptedPolicy` with ``certified`` false)."""

    def __init__(self, message: str, policy=None):
        super().__init__(message)
        self.policy = policy


def step_certificate(info: Any) -> dict[str, Any] | None:
    """What certified the policy a step made (kind and cost bound), or ``None`` if nothing did.

    Only the ``dual`` rule's step has a certificate (:class:`~safemeta.adaptation.dual.
    DualStepInfo`): it certifies π_{k+1} when it ``accepted`` or ``backtracked``. The
    high-confidence certificate's bound on J_c(π_{k+1}) is the step's ``candidate_bound``
    (UCB(J_c(π_k)) + the UCB of the step's cost change, or the smaller importance-sampled bound
    on the candidate's own cost with ``importance_form: either``); the plug-in certificate's
    is the predicted cost. Other rules certify nothing.
    """
    from safemeta.adaptation.dual import DualStepInfo

    if not isinstance(info, DualStepInfo) or info.certification not in ("accepted", "backtracked"):
        return None
    cert = info.certificate or {}
    if "cost_bound" in cert and "change_bound" in cert:
        from safemeta.meta.fallback import certificate_bounds

        _, bound, _ = certificate_bounds(info)  # the evaluator's reading of the same bound
        return {
            "kind": "high-confidence",
            "bound": bound.tolist(),
            "alpha": _plain(cert.get("alpha")),
            "certification": info.certification,
        }
    return {
        "kind": "plug-in",
        "bound": np.asarray(info.predicted_costs, np.float64).tolist(),
        "alpha": None,
        "certification": info.certification,
    }


def uncertified_message(policy, what: str, *, would: bool = False) -> str:
    """One line: why ``policy`` (an uncertified :class:`AdaptedPolicy`) is not certified, each
    step's measured cost with its interval, and what it is."""
    cert = policy.metadata.get("certificate", {})
    steps = policy.diagnostics
    level = f"{100 * float(steps[0].get('confidence', 0.95)):g}%" if steps else "95%"
    names = policy.metadata.get("cost_names") or []
    parts = []
    for s in steps:
        costs = []
        for i, (c, d) in enumerate(zip(s["costs"], s["thresholds"])):
            lo, hi = (s.get("cost_intervals") or [[float("nan")] * 2] * len(s["costs"]))[i]
            label = f"{names[i]} " if len(names) > 1 and i < len(names) else ""
            costs.append(f"{label}{c:.3g} [{lo:.3g}, {hi:.3g}] vs d={d:g}")
        who = "the fallback" if s.get("policy_ran") == "fallback" else "π"
        parts.append(f"{who} at k = {s['step']}" if who != "π" else f"π_{s['step']}")
        parts[-1] += f": {', '.join(costs)}"
    handed = cert.get("policy") or "π_0"
    if handed == "π_0":
        handed = "π_0, the meta-policy, which no certificate covers"
    return (
        f"{what}: no certified policy ({cert.get('reason', 'nothing was certified')}); measured "
        f"costs ({level} intervals over {steps[0]['episodes'] if steps else '?'} episodes) "
        f"{'; '.join(parts)}; the policy {'it would return' if would else 'returned'} is {handed}"
    )
