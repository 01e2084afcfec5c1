"""Old import paths of modules that moved: the old name *is* the new module.

A module that moved keeps a two-line file at its old path that calls :func:`moved`; after it,
``import safemeta.experiments.runs.config`` (any old path) gives the very module object of the
new path, so attribute reads, ``monkeypatch.setattr`` and pickled references all keep working.
"""

from __future__ import annotations

import importlib
import sys


def moved(old: str, new: str) -> None:
    """Make the module named ``old`` the module ``new`` (``sys.modules[old]`` is ``new``)."""
    sys.modules[old] = importlib.import_module(new)
