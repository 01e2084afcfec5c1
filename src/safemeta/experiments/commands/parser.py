"""The ``safemeta`` parser: every command group adds its sub-commands, in a fixed order.

:func:`build_parser` is what :mod:`safemeta.cli` runs; the rest of the house calls a command's
function, never the parser.
"""

from __future__ import annotations

import argparse
import importlib

from safemeta import __version__
from safemeta.experiments.commands.common import Parser, nonneg_int, positive_int

#: The command groups, in the order their commands appear in ``safemeta --help``: each module
#: defines ``add_commands(sub, *, positive_int, nonneg_int)``.
COMMAND_GROUPS: tuple[str, ...] = (
    "safemeta.experiments.commands.listing",
    "safemeta.experiments.commands.verify_tabular",
)

#: The experiment commands (train, test, demo, bench, compare), after :data:`COMMAND_GROUPS`.
EXPERIMENT_GROUPS: tuple[str, ...] = (
    "safemeta.experiments.commands.train",
    "safemeta.experiments.commands.bench",
    "safemeta.experiments.commands.compare",
)

#: Modules that add further sub-commands after :data:`COMMAND_GROUPS` (the same interface).
COMMAND_MODULES: tuple[str, ...] = (
    "safemeta.experiments.commands.reproduce",
    "safemeta.experiments.commands_verify",
    "safemeta.experiments.commands.deploy",
)


def _add_groups(sub, groups, positive_int, nonneg_int) -> None:
    for name in groups:
        importlib.import_module(name).add_commands(
            sub, positive_int=positive_int, nonneg_int=nonneg_int
        )


def add_experiment_commands(sub, *, positive_int=positive_int, nonneg_int=nonneg_int) -> None:
    """Add the experiment commands (:data:`EXPERIMENT_GROUPS`, then :data:`COMMAND_MODULES`)."""
    _add_groups(sub, EXPERIMENT_GROUPS + COMMAND_MODULES, positive_int, nonneg_int)


def build_parser() -> argparse.ArgumentParser:
    """The ``safemeta`` argument parser with every command."""
    parser = Parser(
        prog="safemeta",
        description="Safe meta-reinforcement learning with anytime-safe dual-method adaptation.",
    )
    parser.add_argument("--version", action="version", version=f"safemeta {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    _add_groups(sub, COMMAND_GROUPS, positive_int, nonneg_int)
    add_experiment_commands(sub)
    return parser
