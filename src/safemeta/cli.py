"""The ``safemeta`` command line.

Every command is a thin shell around the Python API. User errors (bad flags, bad configs, unknown
task families, missing optional extras) print one line ``safemeta: error: ...`` on stderr and exit
with code 2, never a traceback. Exit codes: 0 success, 2 user error, 3 an environment returned
NaN or inf (task, step and signal named), 4 no safe policy was found (the paper's Assumption 1
appears to fail), 5 a sampling worker died twice on the same tasks, 130 interrupted (Ctrl-C,
after saving a checkpoint).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from safemeta import __version__
from safemeta.errors import UserError

EXIT_OK, EXIT_CHECK_FAILED, EXIT_USER_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _nonneg_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


# --- commands ---------------------------------------------------------------------------------
def _list_names(what: str) -> list[str]:
    if what == "algos":
        from safemeta.meta.base import learners

        return learners()
    if what == "rules":
        from safemeta.adaptation.base import rules

        return rules()
    from safemeta import tasks

    return tasks.registered()


def cmd_list(args: argparse.Namespace) -> int:
    from safemeta import tasks

    if args.what in ("algos", "rules"):
        names = _list_names(args.what)
        if args.json:
            import json

            print(json.dumps(names))
        else:
            print("\n".join(names))
        return EXIT_OK
    names = tasks.registered()
    if args.json:
        import json

        print(json.dumps({n: tasks.make(n).info() for n in names}, indent=2))
        return EXIT_OK
    width = max((len(n) for n in names), default=4)
    for name in names:
        try:
            fam = tasks.make(name)
            info = fam.info()
            desc = (
                f"costs={','.join(info['costs'])}  d={info['thresholds']}  "
                f"H={info['horizon']}  {fam.describe()}"
            )
        except UserError as exc:  # e.g. a family whose optional extra is missing
            desc = f"(unavailable: {exc})"
        print(f"{name:<{width}}  {desc}")
    return EXIT_OK


def cmd_verify_tabular(args: argparse.Namespace) -> int:
    from safemeta._io import atomic_write_json
    from safemeta.tabular.verify import format_table, run_verification

    try:
        result = run_verification(instances=args.instances, steps=args.steps, seed=args.seed)
    except UserError as exc:
        import re

        need = re.search(r"too few calibration instances \((\d+)\).*need at least (\d+)", str(exc))
        if need is None:
            raise
        raise UserError(
            f"--instances {need.group(1)} is too few: the calibration of the coefficients needs "
            f"at least {need.group(2)} instances; pass --instances {need.group(2)} or more"
        ) from exc
    print(format_table(result))
    if args.json:
        atomic_write_json(args.json, result)
        print(f"wrote {args.json}")
    return EXIT_OK


_COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="safemeta",
        description="Safe meta-reinforcement learning with anytime-safe dual-method adaptation.",
    )
    parser.add_argument("--version", action="version", version=f"safemeta {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser(
        "list",
        help="list the registered task families (or: list algos, list rules)",
        description="Without an argument (or with `families`): the registered task families "
        "with their costs, thresholds and horizon. `list algos`: the meta-learners (train "
        "--algo); `list rules`: the adaptation rules (compare --rules).",
    )
    p.add_argument(
        "what",
        nargs="?",
        default="families",
        choices=["families", "algos", "rules"],
        help="what to list (default: families)",
    )
    p.add_argument("--json", action="store_true", help="print the details as JSON")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser(
        "verify-tabular",
        help="check one-step safety and monotonicity exactly on random tabular CMDPs",
        description=(
            "Runs K adaptation steps of problem (1) from a safe start on N random tight tabular "
            "CMDPs with exact evaluation, for the coefficient modes certified, tuned and "
            "calibrated, and prints the fraction of safe and monotone steps, the mean KL per "
            "step and the gap to the LP optimum."
        ),
    )
    p.add_argument("--instances", type=_positive_int, default=200, help="number of test CMDPs N")
    p.add_argument("--steps", type=_positive_int, default=10, help="adaptation steps K")
    p.add_argument("--seed", type=_nonneg_int, default=0, help="random seed S")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON to FILE")
    p.set_defaults(func=cmd_verify_tabular)

    _add_experiment_commands(sub)
    return parser


def _add_experiment_commands(sub) -> None:
    """Commands of the experiments layer (train, test, demo, bench, compare), when present."""
    from safemeta.experiments import commands

    commands.add_commands(sub, positive_int=_positive_int, nonneg_int=_nonneg_int)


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
