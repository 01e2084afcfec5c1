"""Explicit randomness: every generator derives from a seed via ``numpy.random.SeedSequence``.

There is no global RNG anywhere in safemeta. A component that needs randomness takes a seed or a
``numpy.random.Generator``; independent streams are spawned from one ``SeedSequence``.
"""

from __future__ import annotations

import numpy as np


def seed_sequence(seed: int | np.random.SeedSequence, *keys: int | str) -> np.random.SeedSequence:
    """A ``SeedSequence`` for ``seed`` extended by ``keys`` (strings are hashed stably)."""
    if isinstance(seed, np.random.SeedSequence):
        base = seed
    else:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        base = np.random.SeedSequence(int(seed))
    if not keys:
        return base
    words = []
    for k in keys:
        if isinstance(k, str):
            words.extend(int(b) for b in k.encode("utf-8"))
        else:
            words.append(int(k))
    entropy = base.entropy if isinstance(base.entropy, int) else int(base.entropy[0])
    return np.random.SeedSequence(entropy, spawn_key=tuple(base.spawn_key) + tuple(words))


def rng(seed: int | np.random.SeedSequence, *keys: int | str) -> np.random.Generator:
    """A ``numpy.random.Generator`` for ``seed`` and ``keys``."""
    return np.random.default_rng(seed_sequence(seed, *keys))


def int_seed(seed: int | np.random.SeedSequence, *keys: int | str) -> int:
    """A 63-bit integer seed derived from ``seed`` and ``keys`` (for torch or env resets)."""
    state = seed_sequence(seed, *keys).generate_state(1, dtype=np.uint64)
    return int(state[0]) & ((1 << 63) - 1)


def copy_seed(seed: int | None, index: int, envs_per_task: int | None = None) -> int | None:
    """The ``reset`` seed of copy ``index`` of a vectorised env made of one env per copy.

    ``int_seed(seed, "copy", index)``; in a batch env of ``envs_per_task = E`` copies per task
    (copy ``index`` = ``k·E + e``) ``int_seed(int_seed(seed, "concat", k), "copy", e)``, what
    ``ConcatVecEnv`` of the per-task envs gives it; None for ``seed`` None.
    """
    if seed is None:
        return None
    if envs_per_task is None:
        return int_seed(seed, "copy", index)
    block, e = divmod(index, envs_per_task)
    return int_seed(int_seed(seed, "concat", block), "copy", e)
