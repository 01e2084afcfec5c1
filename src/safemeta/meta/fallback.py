"""The fallback of the adaptation loop: what the certificate said on each policy, and the modes.

:func:`certificate_bounds` reads the high-confidence certificate's bounds from a rule step's
info; :func:`check_fallback` validates a fallback mode (:data:`FALLBACK_MODES`). The loop that
runs the fallback is :func:`safemeta.meta.evaluator.adaptation_steps`.
"""

from __future__ import annotations

import numpy as np

from safemeta.errors import UserError

FALLBACK_MODES = ("none", "run", "auto")


def certificate_bounds(info) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
    """What the high-confidence certificate of one rule step says, read from its info.

    Returns ``(own, next, changed)``: ``own`` the upper bound on J_c(π_k) from the test on the
    batch of π_k (``info.certificate["cost_bound"]``, (p,)), ``next`` the bound on the step's
    output π_{k+1} when the step was accepted (``candidate_bound``, i.e. own + the certified
    change), and ``changed`` whether π_{k+1} differs from π_k (False for a rejected step).
    ``own`` and ``next`` are None for a step without a high-confidence certificate (another
    rule, the plug-in certificate, an uncalibrated step).
    """
    certification = getattr(info, "certification", None)
    changed = certification not in ("rejected",)
    cert = getattr(info, "certificate", None)
    if not isinstance(cert, dict) or cert.get("cost_bound") is None:
        return None, None, changed
    own = np.asarray(cert["cost_bound"], np.float64).reshape(-1)
    nxt = None
    if certification in ("accepted", "backtracked"):
        cand = cert.get("candidate_bound")
        if cand is None and cert.get("change_bound") is not None:
            cand = own + np.asarray(cert["change_bound"], np.float64).reshape(-1)
        nxt = None if cand is None else np.asarray(cand, np.float64).reshape(-1)
    return own, nxt, changed


def check_fallback(
    mode: str,
    fallback,
    *,
    name: str = "the fallback mode",
    setting: str = "test.fallback",
    kept: str = "the run kept no π_s and none was passed",
    how: str = "adapt(fallback=...), --fallback PATH",
) -> None:
    """UserError for an unknown fallback ``mode`` or mode ``run`` without a ``fallback``."""
    if mode not in FALLBACK_MODES:
        raise UserError(f"{name} must be one of {', '.join(FALLBACK_MODES)}, got {mode!r}")
    if mode == "run" and fallback is None:
        raise UserError(
            f"{setting} is 'run' but there is no fallback policy ({kept}): pass one ({how}) "
            "or use 'auto'"
        )


def _min_bound(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return np.minimum(a, b)


def _is_safe(bound, d) -> bool:
    return bound is not None and bool(np.all(np.asarray(bound) <= d))
