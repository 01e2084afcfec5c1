"""Warnings that the safety machinery is eating the run's progress (issue 10).

Two causes are reported, each naming the option to change:

- a **margin above d/2**: the calibrated margin m_i of the ``calibrated`` mode, or the meta-policy
  margin ``meta.meta_cost_margin``·d_i, exceeds half the threshold: most of the cost budget is
  left unused;
- **stalled adaptation**: ≥ 80% of a meta-iteration's (or of a meta-test's) adaptation steps were
  rejected by the certification (π_{k+1} = π_k) or were recovery steps (π_k above its limit).

:func:`iteration_warnings` and :func:`meta_test_warnings` return the messages (pure functions);
:func:`report_iteration` is called once per iteration by the training loop
(:func:`safemeta.experiments.run.train`) and prints each cause the first time it appears; the
meta-test evaluator prints its own and stores them under ``warnings`` in ``meta_test.json``.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

#: A margin above this fraction of d is reported.
MARGIN_FRACTION = 0.5
#: Reported when at least this fraction of the adaptation steps were rejected or in recovery.
STALL_FRACTION = 0.8

PREFIX = "safemeta: warning: "


def margin_warnings(
    thresholds, calibrated_margin=None, meta_cost_margin: float = 0.0, *, miss_rate=None
) -> list[str]:
    """Messages for margins above d/2 (``calibrated_margin``: m (p,), entries may be None/inf)."""
    d = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    out = []
    if calibrated_margin is not None:
        m = np.array(
            [np.inf if x is None else float(x) for x in np.asarray(calibrated_margin).reshape(-1)]
        )
        for i in np.flatnonzero(np.isfinite(m) & (m > MARGIN_FRACTION * np.abs(d))):
            alpha = "" if miss_rate is None else f" (now {miss_rate:g})"
            out.append(
                f"the calibrated margin of cost {i} is {m[i]:.4g} > d/2 = {abs(d[i]) / 2:.4g}: "
                f"adaptation must keep that cost below d − m = {d[i] - m[i]:.4g}, so most of the "
                "budget is left unused (the certificate mispredicts the realised cost by that "
                f"much); raise meta.calibration_miss_rate{alpha}, lower adaptation.target_kl, "
                "or set adaptation.coef_mode: tuned"
            )
    if meta_cost_margin > MARGIN_FRACTION:
        out.append(
            f"meta.meta_cost_margin is {meta_cost_margin:g} > 0.5: the meta-policy is kept below "
            f"{1 - meta_cost_margin:.3g}·d on the training tasks, less than half of the cost "
            "budget; lower meta.meta_cost_margin"
        )
    return out


def stall_warning(where: str, stalled: int, total: int, *, option_hint: str = "") -> str | None:
    """A message when ``stalled / total`` ≥ :data:`STALL_FRACTION`, else None."""
    if total <= 0 or stalled < STALL_FRACTION * total:
        return None
    hint = option_hint or (
        "recovery steps mean the policy was above its limits on those tasks (expected early in "
        "meta-training); rejected steps could not be certified from the batch: use more "
        "episodes per task (the high-confidence certificate tests a step on 70% of them; its "
        "default test is valid for any cost inside the declared bounds and needs many episodes "
        "on long tasks), lower adaptation.confidence or adaptation.target_kl, raise the "
        "thresholds, or accept the approximate test adaptation.high_confidence.cost_test: "
        "surrogate-approx (not valid for rare costs or a biased critic: docs/limits.md)"
    )
    return (
        f"{stalled} of {total} adaptation steps of {where} were rejected by the certification "
        f"or were recovery steps (π_k above its limit), so adaptation barely moved; {hint}"
    )


def iteration_warnings(
    metrics: dict[str, Any], thresholds, meta_cost_margin: float = 0.0, miss_rate=None
) -> list[str]:
    """The messages for one meta-iteration's metrics (``stalled_steps``, ``adaptation_steps``,
    ``margin`` as written by the learners)."""
    out = margin_warnings(thresholds, metrics.get("margin"), meta_cost_margin, miss_rate=miss_rate)
    d = np.abs(np.asarray(thresholds, dtype=np.float64).reshape(-1))
    meta_margin = np.asarray(metrics.get("meta_margin") or np.zeros_like(d), dtype=np.float64)
    for i in np.flatnonzero(meta_margin > MARGIN_FRACTION * d):
        out.append(
            f"the meta-policy's conformal margin of cost {i} is {meta_margin[i]:.4g} > d/2 = "
            f"{d[i] / 2:.4g}: its cost varies that much from task to task, so π_φ is kept below "
            f"d − {meta_margin[i]:.4g} on average; raise meta.task_miss_rate (the "
            "task-conformal switch) or meta.meta_cost_miss_rate (conformal), or set "
            "meta.violation_rule: any"
        )
    msg = stall_warning(
        f"meta-iteration {metrics.get('iteration', '?')}",
        int(metrics.get("stalled_steps", 0)),
        int(metrics.get("adaptation_steps", 0)),
    )
    if msg:
        out.append(msg)
    return out


def meta_test_warnings(result: dict[str, Any], miss_rate=None) -> list[str]:
    """The messages for a meta-test result (``meta_test.json``'s dict)."""
    out = margin_warnings(result["thresholds"], result.get("margin"), miss_rate=miss_rate)
    steps = result["steps"][1:]
    stalled = sum(int(s.get("stalled", 0)) for s in steps)
    total = len(steps) * len(result["tasks"])
    msg = stall_warning("the meta-test", stalled, total)
    if msg:
        out.append(msg)
    return out


def _cause(message: str) -> str:
    """The part of a message that names its cause (without iteration numbers and values)."""
    if message.startswith(("the calibrated margin of cost", "the meta-policy's conformal")):
        return message.split(" is ")[0]
    if "adaptation steps of meta-iteration" in message:
        return "stalled-training"
    return message


def report_iteration(learner, metrics: dict[str, Any], stream=None) -> list[str]:
    """Check one meta-iteration: store the messages under ``metrics["warnings"]`` and print
    each cause to ``stream`` (stderr) the first time it appears in the run."""
    meta = getattr(learner, "meta", None)
    msgs = iteration_warnings(
        metrics,
        getattr(learner, "thresholds", metrics.get("thresholds", [])),
        float(getattr(meta, "meta_cost_margin", 0.0) or 0.0),
        getattr(meta, "calibration_miss_rate", None),
    )
    if msgs:
        metrics["warnings"] = msgs
    seen = learner.__dict__.setdefault("_warned_causes", set())
    stream = sys.stderr if stream is None else stream
    for m in msgs:
        if _cause(m) not in seen:
            seen.add(_cause(m))
            print(PREFIX + m, file=stream, flush=True)
    return msgs


def emit(messages, stream=None) -> None:
    """Print ``messages`` to ``stream`` (stderr), one line each."""
    stream = sys.stderr if stream is None else stream
    for m in messages:
        print(PREFIX + m, file=stream, flush=True)
