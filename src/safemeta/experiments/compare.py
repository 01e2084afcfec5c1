"""``safemeta compare`` (moved): :mod:`safemeta.experiments.runs.compare` (algorithms) and
:mod:`safemeta.experiments.runs.compare_rules` (adaptation rules); every name of the former
module is importable from here."""

from safemeta.experiments.runs.compare import (
    _RUNTIME_KEYS,
    REFERENCE,
    SMALL_BUDGET,
    _comparable,
    _finished,
    _iteration_seconds,
    _lock,
    _mean_std,
    _read_json,
    _training_episodes,
    _write_report,
    compare_algorithms,
    compare_configs,
    ensure_run,
    format_table,
    plot_timing,
    run_dir_for,
    summarise,
)
from safemeta.experiments.runs.compare_rules import (
    RuleAdapter,
    compare_rules,
    format_rules_table,
    rule_meta_test,
)

__all__ = [
    "REFERENCE",
    "SMALL_BUDGET",
    "_RUNTIME_KEYS",
    "RuleAdapter",
    "_comparable",
    "_finished",
    "_iteration_seconds",
    "_lock",
    "_mean_std",
    "_read_json",
    "_training_episodes",
    "_write_report",
    "compare_algorithms",
    "compare_configs",
    "compare_rules",
    "ensure_run",
    "format_rules_table",
    "format_table",
    "plot_timing",
    "rule_meta_test",
    "run_dir_for",
    "summarise",
]
