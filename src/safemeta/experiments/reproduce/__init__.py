"""``safemeta reproduce``: the paper's experiments on its seven scenarios, fairly, as one grid.

The grid (:mod:`.plan`) is a list of cells — meta-training + meta-test runs of every algorithm
at several settings of its own safety knob, the δ ablation, the λ / KL sensitivity, the
adaptation rules from one meta-policy, the per-task references, and the exact tabular tables —
each with its own atomically written result (:mod:`.runner`), so an interrupted grid resumes where
it stopped and failed cells are listed, not hidden. :mod:`.estimate` prints the expected compute
before a run; :mod:`.report` writes ``index.html``, ``report.md``, figures and ``summary.json``.
"""

from __future__ import annotations

from safemeta.experiments.reproduce.plan import (
    ALGORITHMS,
    BUDGETS,
    KINDS,
    KNOBS,
    SCENARIOS,
    Budget,
    Cell,
    Knob,
    parse_only,
    parse_scenarios,
    plan_cells,
)
from safemeta.experiments.reproduce.runner import reproduce

__all__ = [
    "ALGORITHMS",
    "BUDGETS",
    "KINDS",
    "KNOBS",
    "SCENARIOS",
    "Budget",
    "Cell",
    "Knob",
    "parse_only",
    "parse_scenarios",
    "plan_cells",
    "reproduce",
]
