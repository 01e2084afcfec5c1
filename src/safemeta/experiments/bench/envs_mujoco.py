"""Benchmark: the overhead of safemeta's locomotion wrapper over stepping gymnasium's MuJoCo env.

Target (issue 5): the wrapper (``half-cheetah-vel``, one copy) costs at most 10% more time per
step than ``gymnasium.make("HalfCheetah-v5")`` stepped with the same actions (≈ 9,800 steps/s on
the reference 2-core machine). Run it with::

    python -c "from safemeta.experiments.bench.envs_mujoco import measure_wrapper_overhead as m; print(m())"
"""  # noqa: E501

from __future__ import annotations

import time
from typing import Any

import numpy as np

from safemeta.errors import require

__all__ = ["measure_wrapper_overhead"]


def _time_steps(step, actions: np.ndarray) -> float:
    start = time.perf_counter()
    for a in actions:
        step(a)
    return time.perf_counter() - start


def measure_wrapper_overhead(steps: int = 5000, repeats: int = 5, seed: int = 0) -> dict[str, Any]:
    """Steps/s of HalfCheetah-v5 raw and wrapped (single env), and the wrapper's overhead.

    Three loops step the same ``steps`` uniform random actions (no reset inside a timed loop):

    - ``raw``: ``gymnasium.make("HalfCheetah-v5")`` (gymnasium's usual wrappers included), the
      baseline of the target;
    - ``unwrapped``: gymnasium's ``HalfCheetahEnv`` class itself, without ``make``'s wrappers;
    - ``wrapped``: ``safemeta.tasks.make("half-cheetah-vel").make_env(task, 1)`` with actions of
      shape (1, 6), returning reward and the cost vector.

    The loops are interleaved ``repeats`` times and the fastest of each is kept (the least
    disturbed by other processes). ``overhead = t_wrapped / t_raw - 1`` (0.05 means 5% more time
    per step); ``overhead_vs_unwrapped`` compares with the bare class.

    Returns a JSON-ready dict with ``raw_steps_per_s``, ``unwrapped_steps_per_s``,
    ``wrapped_steps_per_s``, ``overhead``, ``overhead_vs_unwrapped``, ``target_overhead`` (0.10),
    ``meets_target`` and the settings.
    """
    gymnasium = require("gymnasium", "mujoco", "the MuJoCo wrapper benchmark")
    from safemeta.seeding import rng as make_rng
    from safemeta.tasks import make
    from safemeta.tasks.locomotion import GoalVelocityTask

    if steps < 1 or repeats < 1:
        raise ValueError("steps and repeats must be positive")
    actions = make_rng(seed, "bench-actions").uniform(-1.0, 1.0, size=(steps, 6))
    # The wrapped env first: it routes MuJoCo's warnings away from MUJOCO_LOG.TXT.
    family = make("half-cheetah-vel", horizon=steps + 10)
    wrapped = family.make_env(GoalVelocityTask(task_id="bench", goal_velocity=1.0), 1, seed=seed)
    raw = gymnasium.make("HalfCheetah-v5", max_episode_steps=steps + 10)
    bare = raw.unwrapped.__class__()
    batched = actions[:, None, :]
    best = {"raw": np.inf, "unwrapped": np.inf, "wrapped": np.inf}
    try:
        for _ in range(repeats):
            raw.reset(seed=seed)
            best["raw"] = min(best["raw"], _time_steps(raw.step, actions))
            bare.reset(seed=seed)
            best["unwrapped"] = min(best["unwrapped"], _time_steps(bare.step, actions))
            wrapped.reset(seed)
            best["wrapped"] = min(best["wrapped"], _time_steps(wrapped.step, batched))
    finally:
        raw.close()
        bare.close()
        wrapped.close()
    overhead = best["wrapped"] / best["raw"] - 1.0
    return {
        "env": "HalfCheetah-v5",
        "family": "half-cheetah-vel",
        "steps": int(steps),
        "repeats": int(repeats),
        "raw_steps_per_s": steps / best["raw"],
        "unwrapped_steps_per_s": steps / best["unwrapped"],
        "wrapped_steps_per_s": steps / best["wrapped"],
        "overhead": overhead,
        "overhead_vs_unwrapped": best["wrapped"] / best["unwrapped"] - 1.0,
        "target_overhead": 0.10,
        "meets_target": bool(overhead <= 0.10),
    }
