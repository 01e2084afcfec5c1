"""Each learner's safety knob in the reproduction grid (:data:`KNOBS`; names of
:mod:`safemeta.experiments.reproduce.plan`, which re-exports them).
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Knob:
    """One algorithm's safety knob: a config key (dotted) and the frontier's settings.

    ``key`` ``threshold_tightening`` is not a config key: the algorithm is *told* the stricter
    thresholds (1 − m)·d (``task_overrides.thresholds``) and is measured against the real d.
    ``fallback`` is used while ``key`` does not exist in the rule's config (``transform`` maps a
    setting to the fallback's value). ``default`` is the setting of the main grid (all seeds).
    """

    key: str
    values: tuple[float, ...]
    default: float
    label: str
    fallback: str | None = None
    fallback_label: str | None = None
    transform: str | None = None  # "one_minus": value ↦ 1 − value


#: Each algorithm's own safety knob (issue 14: "threshold tightening / margin for the baselines,
#: the confidence for safe-meta-dual"). Change a key here and every cell that uses it reruns.
KNOBS: dict[str, Knob] = {
    "safe-meta-dual": Knob(
        key="adaptation.confidence",
        values=(0.8, 0.9, 0.95),
        default=0.95,
        label="confidence",
        # Until adaptation.confidence exists (issue 10): the calibrated margin's miss rate α,
        # i.e. confidence 1 − α of the split-conformal margin (coef_mode `calibrated`).
        fallback="meta.calibration_miss_rate",
        fallback_label="calibrated margin at 1 − α",
        transform="one_minus",
    ),
    "maml": Knob(key="adaptation.penalty", values=(0.0, 1.0, 5.0), default=0.0, label="penalty κ"),
    "meta-cpo": Knob(
        key="threshold_tightening", values=(0.0, 0.1, 0.3), default=0.0, label="tightening m"
    ),
    "meta-crpo": Knob(
        key="threshold_tightening", values=(0.0, 0.1, 0.3), default=0.0, label="tightening m"
    ),
    # Ni & Kamgarpour's learner (issue 21): the δ of its test-phase intervals (smaller: wider
    # intervals, so the mixture weight rises later and more safely).
    "safe-pce": Knob(
        key="adaptation.test_delta", values=(0.01, 0.05, 0.2), default=0.05, label="test_delta"
    ),
}

#: The learners a grid may run (``reproduce --algos``): those with a safety knob in :data:`KNOBS`.
