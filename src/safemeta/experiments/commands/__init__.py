"""The command line's modules: one per command group, and the parser that joins them.

| module | commands |
|---|---|
| ``parser`` | :func:`build_parser` (what :mod:`safemeta.cli` runs), the order of the groups |
| ``common`` | help formatter, sampler flags, error reporting, argument types, exit codes |
| ``listing`` | ``list`` |
| ``verify_tabular`` | ``verify-tabular`` |
| ``train`` | ``train``, ``test``, ``demo`` |
| ``bench`` | ``bench`` |
| ``compare`` | ``compare`` |
| ``reproduce`` | ``reproduce`` |
| ``deploy`` | ``adapt``, ``evaluate`` |

``verify-sampled`` is added by :mod:`safemeta.experiments.commands_verify`. Every name of the
former module ``safemeta.experiments.commands`` is importable from here.
"""

from safemeta.experiments.commands.bench import _bench_scaling, _cmd_bench_algorithms, cmd_bench
from safemeta.experiments.commands.common import (
    EXIT_ENV_SIGNAL,
    EXIT_INFEASIBLE,
    EXIT_WORKER_FAILED,
    HelpFormatter,
    _add_sampler_args,
    _import_family_module,
    _learner_names,
    _names,
    _rule_names,
    _run_errors,
    _sampler_overrides,
    _with_list_in_help,
)
from safemeta.experiments.commands.compare import add_commands as _add_compare_command
from safemeta.experiments.commands.compare import cmd_compare
from safemeta.experiments.commands.parser import COMMAND_MODULES, build_parser
from safemeta.experiments.commands.parser import add_experiment_commands as add_commands
from safemeta.experiments.commands.train import (
    _RESUME_REFUSES,
    _family_hint,
    _overrides,
    _resume_config,
    cmd_demo,
    cmd_test,
    cmd_train,
)
from safemeta.experiments.runs.demo import DEMO_MARKER, demo_config

__all__ = [
    "COMMAND_MODULES",
    "DEMO_MARKER",
    "EXIT_ENV_SIGNAL",
    "EXIT_INFEASIBLE",
    "EXIT_WORKER_FAILED",
    "HelpFormatter",
    "_RESUME_REFUSES",
    "_add_compare_command",
    "_add_sampler_args",
    "_bench_scaling",
    "_cmd_bench_algorithms",
    "_family_hint",
    "_import_family_module",
    "_learner_names",
    "_names",
    "_overrides",
    "_resume_config",
    "_rule_names",
    "_run_errors",
    "_sampler_overrides",
    "_with_list_in_help",
    "add_commands",
    "build_parser",
    "cmd_bench",
    "cmd_compare",
    "cmd_demo",
    "cmd_test",
    "cmd_train",
    "demo_config",
]
