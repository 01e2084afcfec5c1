"""What the command modules share: the help formatter, sampler flags, error reporting, argument
types and exit codes.

Exit codes of ``train``, ``demo`` and ``compare`` besides the common ones (0 ok, 2 user error,
130 interrupted after saving a checkpoint): 3 an environment returned NaN or inf (the task, step
and signal are named), 4 no safe policy was found (the paper's Assumption 1 appears to fail), 5 a
sampling worker died twice on the same tasks. Each prints one line on stderr, no traceback; the
iterations finished before the failure are kept (checkpointed), so ``--resume`` can continue.
"""

from __future__ import annotations

import argparse
import sys

from safemeta.errors import UserError

EXIT_OK, EXIT_CHECK_FAILED, EXIT_USER_ERROR, EXIT_INTERRUPTED = 0, 1, 2, 130
EXIT_ENV_SIGNAL, EXIT_INFEASIBLE, EXIT_WORKER_FAILED = 3, 4, 5


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error message and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _integer(text: str, what: str) -> int:
    """``int(text)``, or the argparse error "expected {what}, got 'text'"."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def _positive_int(text: str) -> int:
    """An argparse type: an integer > 0."""
    value = _integer(text, "a positive integer")
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _nonneg_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    value = _integer(text, "a non-negative integer")
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


# The argparse types under public names (their own names stay those the generated CLI reference
# reads, scripts/gen_docs.py).
positive_int = _positive_int
nonneg_int = _nonneg_int


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows each option's default (``(default: X)``) where it has a real one."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "%(default)" in text
            or "default" in text
            or default in (None, False, argparse.SUPPRESS)
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)"


def _with_list_in_help(p, title: str, names) -> None:
    """Append "title: a, b, c" to ``p --help``, computed when the help is shown (listing the
    algorithms or rules imports them, which needs torch: not worth doing for every command)."""
    fmt = p.format_help

    def format_help() -> str:
        try:
            listed = ", ".join(names())
        except Exception as exc:  # noqa: BLE001 - e.g. torch missing: say why
            listed = f"(unavailable: {exc})"
        return f"{fmt().rstrip()}\n\n{title}: {listed}\n"

    p.format_help = format_help


def _add_sampler_args(p, positive_int) -> None:
    """``--backend``, ``--workers``, ``--address``: where the rollouts run (config ``sampler:``)."""
    p.add_argument(
        "--backend",
        default=None,
        choices=["local", "process", "ray"],
        help="sampler back-end (default: the config's sampler.backend, local); the same seed "
        "gives the same results on every back-end",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        metavar="N",
        help="worker processes / Ray actors (default: the CPUs available)",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="auto|HOST:PORT",
        help="Ray cluster to join (default: start a private local one); needs --backend ray",
    )


def _sampler_overrides(args) -> dict:
    """The ``sampler:`` config keys given on the command line."""
    out = {
        key: getattr(args, key)
        for key in ("backend", "workers", "address")
        if getattr(args, key, None) is not None
    }
    if "address" in out and "backend" not in out:
        out["backend"] = "ray"
    return {"sampler": out} if out else {}


def _run_errors(func):
    """Report a failed run as one line with its exit code (see the module docstring); user
    errors too (exit 2), whose messages may quote values holding line breaks."""
    import functools

    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> int:
        from safemeta.errors import EnvironmentSignalError, InfeasibleError
        from safemeta.rollouts.backends import WorkerError

        def report(what: str, exc: BaseException, code: int) -> int:
            print(f"safemeta: {what}: {' '.join(str(exc).split())}", file=sys.stderr)
            return code

        try:
            return func(args)
        except EnvironmentSignalError as exc:
            return report("environment error", exc, EXIT_ENV_SIGNAL)
        except InfeasibleError as exc:
            return report("infeasible (Assumption 1 fails)", exc, EXIT_INFEASIBLE)
        except WorkerError as exc:
            return report("sampling worker failed", exc, EXIT_WORKER_FAILED)
        except UserError as exc:  # as the CLI does, but always on one line
            return report("error", exc, 2)

    return wrapper


def _learner_names() -> list[str]:
    from safemeta.meta.base import learners

    return learners()


def _rule_names() -> list[str]:
    from safemeta.adaptation.base import rules

    return rules()


def _family_module_arg(p, registers: str = "the run's task family") -> None:
    """``--family-module MODULE``: a module to import first, which registers ``registers``."""
    p.add_argument(
        "--family-module",
        default=None,
        metavar="MODULE",
        help=f"import MODULE first (it registers {registers}; for families registered from Python)",
    )


def _import_family_module(args) -> None:
    if getattr(args, "family_module", None):
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(args.family_module)


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]
