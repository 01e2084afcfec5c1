"""The policy that :meth:`safemeta.deploy.MetaPolicy.adapt` hands over, with its diagnostics."""

from __future__ import annotations

from typing import Any

from safemeta.deploy.policy import Policy, register_metadata_class

__all__ = ["AdaptedPolicy"]


class AdaptedPolicy(Policy):
    """A :class:`~safemeta.deploy.Policy` made by :meth:`MetaPolicy.adapt`, with its diagnostics.

    ``diagnostics`` (also saved in the file, ``metadata["adaptation"]["steps"]``) has one entry
    per step k = 0..K: ``reward`` and ``costs`` (the mean discounted return and cost of π_k over
    its ``episodes`` episodes), ``thresholds``, ``within_thresholds`` (every measured cost ≤ d),
    and for k ≥ 1 the adaptation step that made π_k from π_{k−1}: ``certification``
    (``accepted`` / ``backtracked`` / ``rejected``), ``predicted_costs`` (the certified
    prediction of π_k's costs, to compare with the measured ``costs``), ``kl`` and the rule's
    other diagnostics under ``rule``, and ``certified`` (the step's certificate accepted π_k).

    ``certified`` (also ``metadata["certified"]``) says whether the policy handed over was
    accepted by a step's certificate; ``metadata["certificate"]`` has which step made it
    (``policy_step``), the certificate (``kind``), its upper bound on each cost (``bound``) and,
    when it is not certified, why (``reason``).
    """

    @property
    def diagnostics(self) -> list[dict[str, Any]]:
        return list(self.metadata.get("adaptation", {}).get("steps", []))

    def summary(self) -> str:
        """One line per adaptation step: reward, costs / thresholds, certification."""
        lines = [f"{'step':>4}  {'reward':>9}  {'cost / threshold':>24}  certification"]
        for s in self.diagnostics:
            ratio = ", ".join(f"{c:.3g}/{d:g}" for c, d in zip(s["costs"], s["thresholds"]))
            pred = s.get("predicted_costs")
            pred_s = f" (predicted {', '.join(f'{p:.3g}' for p in pred)})" if pred else ""
            lines.append(
                f"{s['step']:>4}  {s['reward']:>9.3f}  {ratio:>24}  "
                f"{s.get('certification', '-')}{pred_s}"
            )
        cert = self.metadata.get("certificate")
        if isinstance(cert, dict) and cert.get("certified"):
            bound = ", ".join(f"{b:.3g}" for b in cert.get("bound") or [])
            lines.append(
                f"policy: π_{cert.get('policy_step')}, certified by the {cert.get('kind')} "
                f"certificate (cost bound {bound})"
            )
        elif isinstance(cert, dict):
            handed = cert.get("policy") or "π_0"
            lines.append(f"policy: {handed}, NOT certified: {cert.get('reason')}")
        return "\n".join(lines)


# A plain policy file whose metadata has an "adaptation" entry reads back as an AdaptedPolicy.
register_metadata_class("adaptation", AdaptedPolicy)
