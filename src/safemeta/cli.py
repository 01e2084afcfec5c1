"""The ``safemeta`` command line.

Every command is a thin shell around the Python API; the parser and the commands are in
:mod:`safemeta.experiments.commands` (:func:`build_parser` is
:func:`safemeta.experiments.commands.parser.build_parser`). User errors (bad flags, bad
configs, unknown task families, missing optional extras) print one line
``safemeta: error: ...`` on stderr and exit with code 2, never a traceback. Exit codes:
0 success, 2 user error, 3 an environment returned NaN or inf (task, step and signal named),
4 no safe policy was found (the paper's Assumption 1 appears to fail), 5 a sampling worker
died twice on the same tasks, 130 interrupted (Ctrl-C, after saving a checkpoint).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from safemeta.errors import UserError
from safemeta.experiments.commands.common import (
    EXIT_CHECK_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USER_ERROR,
)
from safemeta.experiments.commands.common import Parser as _Parser
from safemeta.experiments.commands.common import nonneg_int as _nonneg_int
from safemeta.experiments.commands.common import positive_int as _positive_int
from safemeta.experiments.commands.listing import _list_names, cmd_list
from safemeta.experiments.commands.parser import add_experiment_commands as _add_experiment_commands
from safemeta.experiments.commands.parser import build_parser
from safemeta.experiments.commands.verify_tabular import cmd_verify_tabular

__all__ = [
    "EXIT_CHECK_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_USER_ERROR",
    "_Parser",
    "_add_experiment_commands",
    "_list_names",
    "_nonneg_int",
    "_positive_int",
    "build_parser",
    "cmd_list",
    "cmd_verify_tabular",
    "main",
]


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Print a warning as one line ``safemeta: warning: <message>`` (no file, no code line)."""
    text = " ".join(str(message).split())
    try:
        print(f"safemeta: warning: {text}", file=sys.stderr if file is None else file)
    except (OSError, ValueError):  # stderr closed: a warning must never fail a command
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; warnings are printed as one line each (see :func:`_show_warning`)."""
    import warnings

    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        return _main(argv)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USER_ERROR
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"safemeta: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("safemeta: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. `safemeta list | head`
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
