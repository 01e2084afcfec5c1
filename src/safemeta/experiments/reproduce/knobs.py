"""Each learner's safety knobs in the reproduction grid (:data:`LEARNER_KNOBS`, :data:`KNOBS`;
names of :mod:`safemeta.experiments.reproduce.plan`, which re-exports them).

Issue 23 item 3 ("a fair frontier"): every learner at ≥ 3 settings of *each* of its safety knobs,
the meta-policy margin ``meta.meta_cost_margin`` for every learner that reads it (safe-meta-dual,
meta-cpo), threshold tightening for those that have no margin (meta-crpo; meta-cpo keeps it too,
as its adaptation's own knob), MAML with a penalty as the main grid's baseline. The frontier
varies one knob at a time, the others at their defaults: the cell with every knob at its default
is the main grid's, shared by every knob's sweep.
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
    ``name`` names the knob in cell ids (``<name>=<value>``; default: the label's first word).
    """

    key: str
    values: tuple[float, ...]
    default: float
    label: str
    fallback: str | None = None
    fallback_label: str | None = None
    transform: str | None = None  # "one_minus": value ↦ 1 − value
    name: str | None = None

    @property
    def short(self) -> str:
        """The knob's name in cell ids and figure labels."""
        return self.name or self.label.split()[0]


_TIGHTENING = Knob(
    key="threshold_tightening", values=(0.0, 0.1, 0.3), default=0.0, label="tightening m"
)
#: ``meta.meta_cost_margin`` (MetaConfig's default 0.3): the meta-policy is kept below (1 − m)·d
#: on the training tasks; read by safe-meta-dual and meta-cpo (src/safemeta/meta/).
_META_MARGIN = Knob(
    key="meta.meta_cost_margin",
    values=(0.0, 0.1, 0.3),
    default=0.3,
    label="meta-cost margin m",
    name="margin",
)

#: Every safety knob of each learner, the *primary* one first: the main grid's cell (every knob
#: at its default) is named after the primary knob's default (``train/<scenario>/<algo>/
#: <primary>=<default>/s<seed>``, the name it had when each learner had one knob, so finished
#: cells keep their ids and spec hashes). Change a key here and every cell that uses it reruns.
LEARNER_KNOBS: dict[str, tuple[Knob, ...]] = {
    "safe-meta-dual": (
        Knob(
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
        # the knob that matters on navigation (issue 23): confidence does not touch
        # meta-training, the margin does
        _META_MARGIN,
    ),
    # "MAML with penalty", the paper's baseline, in the main grid at κ = 1: the unit-weight
    # Lagrangian r − Σ c (no multiplier tuned on the test tasks); κ = 0 (reward only) and
    # κ = 5 are frontier points. The main table picks each learner's setting by one rule
    # (plan.MAIN_TABLE_RULE), so the default names the main-grid cell but does not decide the
    # comparison.
    "maml": (
        Knob(key="adaptation.penalty", values=(0.0, 1.0, 5.0), default=1.0, label="penalty κ"),
    ),
    "meta-cpo": (_TIGHTENING, _META_MARGIN),
    "meta-crpo": (_TIGHTENING,),
    # Ni & Kamgarpour's learner (issue 21): the δ of its test-phase intervals (smaller: wider
    # intervals, so the mixture weight rises later and more safely), and ξ, the margin its safe
    # policy π_s (what its test phase starts from) keeps on every cover task.
    "safe-pce": (
        Knob(
            key="adaptation.test_delta", values=(0.01, 0.05, 0.2), default=0.05, label="test_delta"
        ),
        Knob(
            key="adaptation.slater_margin",
            values=(0.0, 0.1, 0.3),
            default=0.1,
            label="Slater margin ξ",
            name="slater",
        ),
    ),
}

#: Each learner's *primary* knob (the first of :data:`LEARNER_KNOBS`; the one that names its
#: main-grid cell). Kept for the readers of the one-knob grid.
KNOBS: dict[str, Knob] = {algo: knobs[0] for algo, knobs in LEARNER_KNOBS.items()}


def knob_named(algo: str, short: str) -> Knob:
    """``algo``'s knob whose :attr:`Knob.short` is ``short`` (KeyError when none)."""
    for knob in LEARNER_KNOBS[algo]:
        if knob.short == short:
            return knob
    raise KeyError(f"{algo} has no knob {short!r}")


#: The learners a grid may run (``reproduce --algos``): those with a safety knob in :data:`KNOBS`.
