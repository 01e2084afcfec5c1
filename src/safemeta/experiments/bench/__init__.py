"""Benchmarks (``safemeta bench``): one module per suite.

| module | suite |
|---|---|
| ``core`` | ``envs``, ``adaptation``, ``demo`` and ``core`` (:func:`run_bench`) |
| ``envs`` / ``envs_mujoco`` | env throughput, the MuJoCo wrapper overhead, faithful families |
| ``scaling`` | sampler back-ends against workers and tasks, meta-iteration time and memory |
| ``algorithms`` | meta-iteration and adaptation-step times of every learner and rule |

The names of the former module ``safemeta.experiments.bench`` (now ``bench.core``) are
importable from here.
"""

from safemeta.experiments.bench.core import (
    OUTSIDE_SAMPLING_TARGETS,
    _machine,
    bench_adaptation,
    bench_demo,
    bench_envs,
    run_bench,
)

__all__ = [
    "OUTSIDE_SAMPLING_TARGETS",
    "_machine",
    "bench_adaptation",
    "bench_demo",
    "bench_envs",
    "run_bench",
]
