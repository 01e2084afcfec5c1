"""Your own Gymnasium environment with costs as a one-task family (``safemeta.tasks.byo``).

Its costs are read from ``info["cost"]`` (or other ``info`` keys), from a 6-tuple ``step``
(Safety-Gymnasium's API), or from a ``cost_fn``; by default the source is detected from one
probe step.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError

__all__ = ["env_family"]


def _one_task(rng, split, index):
    return None


def _probe_cost_source(env, p: int) -> dict[str, Any]:
    """Step a fresh copy once to find where its costs are: a 6-tuple, or ``info`` keys."""
    space = getattr(env, "action_space", None)
    low = np.asarray(getattr(space, "low", -1.0), dtype=np.float64)
    high = np.asarray(getattr(space, "high", 1.0), dtype=np.float64)
    action = np.where(np.isfinite(low) & np.isfinite(high), 0.5 * (low + high), 0.0)
    try:
        env.reset(seed=0)
        out = env.step(action.astype(getattr(space, "dtype", np.float64)))
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            close()
    if isinstance(out, tuple) and len(out) == 6:
        return {"cost_from_step": True}
    info = out[-1] if isinstance(out, tuple) and out else None
    if isinstance(info, Mapping):
        if "cost" in info:
            return {"cost_info_keys": ("cost",)}
        keys = sorted(k for k in info if isinstance(k, str) and k.startswith("cost"))
        if len(keys) == p:
            return {"cost_info_keys": tuple(keys)}
    raise UserError(
        "your environment reports no cost: return it in info['cost'] (a number, or a vector of "
        f"{p}), or from a 6-tuple step (obs, reward, cost, terminated, truncated, info), or pass "
        "cost=f(obs, action, next_obs, info) or cost=['info_key', ...]"
    )


def env_family(
    env: Any,
    *,
    thresholds: Sequence[float],
    horizon: int,
    gamma: float,
    cost: Any = None,
    cost_names: Sequence[str] | None = None,
    name: str = "your-env",
):
    """A one-task family (``safemeta.tasks.byo``) for a Gymnasium env or env factory with costs.

    ``env`` is an environment (each copy that safemeta runs is a ``copy.deepcopy`` of it; the
    object you pass is never stepped) or a function / class that makes a new one when called
    with no arguments. ``cost``: ``None`` (detect from one probe step), ``"info"``
    (``info["cost"]``), ``"step"`` (a 6-tuple ``step``), a list of ``info`` keys, or a function
    ``cost(obs, action, next_obs, info)``.
    """
    from safemeta.tasks.byo import family_from_gymnasium

    if callable(getattr(env, "step", None)) and callable(getattr(env, "reset", None)):
        if isinstance(env, type):
            make: Callable[[], Any] = env
        else:
            original = env

            def make():
                try:
                    return copy.deepcopy(original)
                except Exception as exc:  # noqa: BLE001 - any failure: ask for a factory
                    raise UserError(
                        f"cannot copy your environment ({type(exc).__name__}: {exc}); pass a "
                        "function that makes a new one instead, e.g. lambda: MyEnv()"
                    ) from exc
    elif callable(env):
        make = env
    else:
        raise UserError(
            f"adapt() takes a task of the run's family, a task index, or a Gymnasium env / env "
            f"factory with costs; got {type(env).__name__}"
        )
    p = len(thresholds)
    if cost is None:
        source = _probe_cost_source(make(), p)
    elif cost == "info":
        source = {"cost_info_keys": ("cost",)}
    elif cost == "step":
        source = {"cost_from_step": True}
    elif callable(cost):
        source = {"cost_fn": cost}
    elif isinstance(cost, (list, tuple)) and all(isinstance(k, str) for k in cost):
        source = {"cost_info_keys": tuple(cost)}
    else:
        raise UserError(
            f"cost={cost!r}: use None (detect), 'info', 'step', a list of info keys, or a function"
        )
    names = tuple(cost_names) if cost_names is not None else None
    if names is not None and len(names) != p:
        names = None
    return family_from_gymnasium(
        name,
        _one_task,
        lambda params: make(),
        thresholds=list(thresholds),
        cost_names=names,
        horizon=int(horizon),
        gamma=float(gamma),
        description="your environment, adapted to by safemeta.deploy",
        **source,
    )
