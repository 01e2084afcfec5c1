"""Parsers and handlers of the experiment commands: train, test, demo, bench, compare."""

from __future__ import annotations

import argparse


def add_commands(sub, *, positive_int, nonneg_int) -> None:
    """Add the experiment sub-commands to the ``safemeta`` parser."""
    del sub, positive_int, nonneg_int  # filled in as the experiments layer grows


__all__ = ["add_commands", "argparse"]
