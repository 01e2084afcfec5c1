"""Errors that name the problem and the fix.

:class:`UserError` is raised for bad input (configs, arguments, task definitions). The command line
turns it into a one-line message and exit code 2, never a traceback.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from the user; the message says what is wrong and how to fix it."""


class ConfigError(UserError):
    """A configuration key is unknown, has the wrong type or is out of range."""


class MissingExtraError(UserError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""


class EnvironmentSignalError(RuntimeError):
    """An environment returned NaN or inf in a signal (observation, reward or cost)."""


class InfeasibleError(RuntimeError):
    """No safe policy could be found (e.g. the paper's Assumption 1 fails)."""


def require(module: str, extra: str, purpose: str = ""):
    """Import ``module``, or raise :class:`MissingExtraError` naming the extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised by the missing-extra test
        what = f" for {purpose}" if purpose else ""
        hint = (
            "pip install torch==2.13.0 (the CPU build) && pip install 'safemeta[torch]'"
            if extra == "torch"
            else f"pip install 'safemeta[{extra}]'"
        )
        raise MissingExtraError(
            f"the optional dependency '{module}' is needed{what} but is not installed; "
            f"install it with: {hint}"
        ) from exc
