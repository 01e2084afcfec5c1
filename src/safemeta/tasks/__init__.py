"""Task families: distributions over CMDPs with cost vectors (the ``tasks`` layer).

Public API (kept stable): :func:`make`, :func:`register`, :func:`registered`,
:class:`TaskFamily`, :class:`TaskSpec`, :class:`VecEnv`.
"""

from safemeta.tasks.base import (
    SPLITS,
    ConcatVecEnv,
    TaskFamily,
    TaskSpec,
    VecEnv,
    make,
    register,
    registered,
)

__all__ = [
    "SPLITS",
    "ConcatVecEnv",
    "TaskFamily",
    "TaskSpec",
    "VecEnv",
    "make",
    "register",
    "registered",
]
