"""Moved to :mod:`safemeta.experiments.bench.algorithms`.

This old path is the same module object (see :mod:`safemeta._compat`).
"""

from safemeta._compat import moved

moved(__name__, "safemeta.experiments.bench.algorithms")
