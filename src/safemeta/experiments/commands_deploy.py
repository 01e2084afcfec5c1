"""Moved to :mod:`safemeta.experiments.commands.deploy`.

This old path is the same module object (see :mod:`safemeta._compat`).
"""

from safemeta._compat import moved

moved(__name__, "safemeta.experiments.commands.deploy")
