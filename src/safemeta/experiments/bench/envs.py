"""Environment throughput: agent-steps per second of a registered task family's vectorised env.

``safemeta bench`` reports these numbers (issue 3's target: ≥ 1 M agent-steps/s with 1,024
copies for ``point-circle``; issue 11's: ≥ 100k for ``safety-point-circle``; issue 22's: ≥ 100k for
``safety-car-circle-hazard`` and ``safety-point-button``; Safety-Gymnasium's
PointCircle1 runs ≈ 300 steps/s). :func:`measure_sg_throughput` measures the real
Safety-Gymnasium (``sg-*`` families, Python 3.10 environment) the same way, one env at a time::

    .venv310/bin/python -m safemeta.experiments.bench.envs --sg
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from safemeta.errors import UserError


def measure_env_throughput(
    family_name: str,
    num_envs: int = 1024,
    steps: int = 500,
    seed: int = 0,
    repeats: int = 3,
    num_tasks: int = 8,
    **overrides: Any,
) -> dict[str, Any]:
    """Median throughput of ``env.step`` under uniform random actions.

    One native batch environment runs ``num_tasks`` training tasks with ``num_envs / num_tasks``
    copies each (``num_tasks = 1``: ``make_env`` with ``num_envs`` copies). Each repeat resets
    the environment (not timed) and times ``steps`` calls of ``step``; when an episode ends the
    environment is reset, and that reset is timed too, as a sampler would pay it. Actions are
    drawn beforehand from ``numpy.random.default_rng(seed)`` (a bank of 64 action arrays used in
    turn), so drawing them is not timed.

    Args:
        family_name: a registered task family (``safemeta.tasks.registered()``).
        num_envs: total copies N (a multiple of ``num_tasks``).
        steps: timed ``step`` calls per repeat.
        seed: seed of the tasks, the environment and the actions.
        repeats: timed repeats; the median is reported.
        num_tasks: tasks in the batch environment.
        overrides: keyword overrides of the family (e.g. ``horizon``).

    Returns:
        ``{"family", "num_envs", "num_tasks", "steps", "repeats", "agent_steps_per_s"`` (median
        over repeats), ``"step_us"`` (the matching wall time of one ``step`` call for all N
        copies [µs]), ``"agent_steps_per_s_all"`` (every repeat), ``"obs_dim"``, ``"act_dim"``,
        ``"num_costs"}``.
    """
    from safemeta.tasks import make

    sizes = {"num_envs": num_envs, "steps": steps, "repeats": repeats, "num_tasks": num_tasks}
    for name, value in sizes.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise UserError(f"{name} must be a positive integer, got {value!r}")
    if num_envs % num_tasks:
        raise UserError(
            f"num_envs ({num_envs}) must be a multiple of num_tasks ({num_tasks}); "
            "change one of them"
        )
    family = make(family_name, **overrides)
    tasks = family.sample_train(num_tasks, seed)
    if num_tasks == 1:
        env = family.make_env(tasks[0], num_envs, seed)
    else:
        env = family.make_batch_env(tasks, num_envs // num_tasks, seed)
    gen = np.random.default_rng(seed)
    bank = gen.uniform(-1.0, 1.0, size=(64, env.num_envs, env.act_dim))
    rates: list[float] = []
    for rep in range(repeats):
        env.reset(seed + rep)
        start = time.perf_counter()
        for i in range(steps):
            out = env.step(bank[i % 64])
            if out[4].all() or out[3].all():
                env.reset()
        elapsed = time.perf_counter() - start
        rates.append(steps * env.num_envs / elapsed)
    engine = getattr(env, "engine", None)
    fallback = getattr(engine, "fallback_fraction", None)
    by_model = getattr(engine, "fallback_by_model", None)
    total = getattr(engine, "steps", 0)
    env.close()
    rate = float(statistics.median(rates))
    extra = {} if fallback is None else {"mujoco_fallback_fraction": float(fallback)}
    if by_model and total:  # the Button engine: the shares of copy-steps by MuJoCo world
        extra["mujoco_fallback_by_model"] = {k: v / total for k, v in by_model.items()}
    return {
        **extra,
        "family": family_name,
        "num_envs": int(env.num_envs),
        "num_tasks": int(num_tasks),
        "steps": int(steps),
        "repeats": int(repeats),
        "agent_steps_per_s": rate,
        "step_us": env.num_envs / rate * 1e6,
        "agent_steps_per_s_all": [float(r) for r in rates],
        "obs_dim": int(env.obs_dim),
        "act_dim": int(env.act_dim),
        "num_costs": int(env.num_costs),
    }


FAITHFUL_FAMILIES = ("safety-point-circle", "safety-car-circle-hazard", "safety-point-button")
"""The MuJoCo families of issue 11 (``safemeta.tasks.safety_nav``), benchmarked next to the
kinematic ones."""


FAITHFUL_ENGINES = {
    "safety-point-circle": ("numpy", "mujoco"),
    "safety-car-circle-hazard": ("mujoco",),
    "safety-point-button": ("numpy", "mujoco"),
}
"""The engines of each ``safety-*`` family, its default first."""


def bench_faithful(quick: bool = False) -> dict[str, Any]:
    """Throughput of the ``safety-*`` families with 1,024 copies (8 tasks) on each of their
    engines, measured side by side: the repeats of a family's engines alternate, so that the
    load of other processes falls on both alike; ``numpy_over_mujoco`` is the ratio of the
    medians. Or the reason they were skipped (no ``mujoco``). The targets are issue 11's
    (≥ 100k for safety-point-circle) and issue 22's (≥ 100k for the car and the button).

    The numpy engines run a whole episode per repeat (the Button engine hands the first steps of
    an episode, the gremlins' lift-off, to MuJoCo, and reports that share as
    ``mujoco_fallback_fraction``); the MuJoCo engines run a few steps per repeat (their rate does
    not change along an episode)."""
    out: dict[str, Any] = {}
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        return {"skipped": f"the mujoco extra is not installed ({exc})"}
    from safemeta.tasks import make

    repeats = 2 if quick else 3
    for name, engines in FAITHFUL_ENGINES.items():
        horizon = make(name).horizon
        steps = {
            "numpy": horizon // 5 if quick else horizon,
            "mujoco": (50 if quick else 200)
            if name == "safety-point-circle"
            else (5 if quick else 20),
        }
        runs: dict[str, list] = {e: [] for e in engines}
        for rep in range(repeats):
            for engine in engines:
                runs[engine].append(
                    measure_env_throughput(
                        name, num_envs=1024, steps=steps[engine], repeats=1, seed=rep, engine=engine
                    )
                )
        for engine in engines:
            rates = [r["agent_steps_per_s"] for r in runs[engine]]
            res = dict(runs[engine][0])
            res.update(
                engine=engine,
                repeats=repeats,
                agent_steps_per_s=float(statistics.median(rates)),
                agent_steps_per_s_all=rates,
            )
            res["step_us"] = res["num_envs"] / res["agent_steps_per_s"] * 1e6
            fb = [
                r["mujoco_fallback_fraction"]
                for r in runs[engine]
                if "mujoco_fallback_fraction" in r
            ]
            if fb:
                res["mujoco_fallback_fraction"] = float(np.mean(fb))
            key = name if engine == engines[0] else f"{name}_{engine}_engine"
            out[key] = res
        if "numpy" in engines:
            out[name]["numpy_over_mujoco"] = (
                out[name]["agent_steps_per_s"] / out[f"{name}_mujoco_engine"]["agent_steps_per_s"]
            )
    out["targets"] = {
        f"{name}_agent_steps_per_second>=1e5": bool(out[name]["agent_steps_per_s"] >= 1e5)
        for name in FAITHFUL_ENGINES
    }
    return out


def measure_sg_throughput(
    family_name: str = "sg-point-circle", steps: int = 2000, seed: int = 0, resets: bool = True
) -> dict[str, Any]:
    """Steps per second of one real Safety-Gymnasium env (``sg-*`` family) under uniform random
    actions, resets (≈ 1.4 s each) counted as a sampler pays them (every ``horizon`` steps)."""
    from safemeta.tasks import make

    family = make(family_name)
    task = family.sample_train(1, seed)[0]
    env = family._new_env(task)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    env.reset(seed=seed)
    reset_s = time.perf_counter() - t0
    start = time.perf_counter()
    for i in range(steps):
        env.step(rng.uniform(-1.0, 1.0, 2))
        if resets and (i + 1) % family.horizon == 0:
            env.reset(seed=seed + i)
    elapsed = time.perf_counter() - start
    env.close()
    return {
        "family": family_name,
        "steps": steps,
        "agent_steps_per_s": steps / elapsed,
        "reset_seconds": reset_s,
        "resets_counted": bool(resets),
    }


if __name__ == "__main__":
    import json
    import sys

    if "--sg" in sys.argv:
        for fam in ("sg-point-circle", "sg-car-circle-hazard", "sg-point-button"):
            print(json.dumps(measure_sg_throughput(fam)))
    else:
        for fam in ("point-circle", "car-circle-hazard", "point-button"):
            print(json.dumps(measure_env_throughput(fam)))
        print(json.dumps(bench_faithful()))
