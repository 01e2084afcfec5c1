"""The vectorised environment of a bring-your-own family (:class:`GymVecEnv`) and where it reads
the costs (see :mod:`safemeta.tasks.byo`, whose names these are).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from safemeta.errors import EnvironmentSignalError, UserError
from safemeta.tasks.base import TaskSpec


# --- the vectorised environment ------------------------------------------------------------
class _CostSource:
    """Where costs come from: ``"fn"`` (a), ``"info"`` (b) or ``"step"`` (c)."""

    def __init__(self, cost_fn, cost_info_keys, cost_from_step):
        given = [cost_fn is not None, cost_info_keys is not None, bool(cost_from_step)]
        if sum(given) != 1:
            raise UserError(
                "give exactly one cost source: cost_fn=f(obs, action, next_obs, info) for a plain "
                "Gymnasium env, cost_info_keys=('cost',) for an env whose info carries costs, or "
                f"cost_from_step=True for an env whose step returns 6 values (got {sum(given)})"
            )
        if cost_fn is not None and not callable(cost_fn):
            raise UserError(f"cost_fn must be callable, got {cost_fn!r}")
        if isinstance(cost_info_keys, str):
            cost_info_keys = (cost_info_keys,)
        if cost_info_keys is not None:
            cost_info_keys = tuple(cost_info_keys)
            if not cost_info_keys or not all(isinstance(k, str) for k in cost_info_keys):
                raise UserError(
                    f"cost_info_keys must be a non-empty list of strings, got {cost_info_keys!r}"
                )
        self.fn = cost_fn
        self.keys = cost_info_keys
        self.kind = "fn" if cost_fn is not None else "info" if cost_info_keys else "step"

    def default_names(self, p: int) -> tuple[str, ...]:
        if self.kind == "info" and len(self.keys) == p:
            return self.keys
        return ("cost",) if p == 1 else tuple(f"cost{i}" for i in range(p))


class GymVecEnv:
    """``N`` Gymnasium-style environments seen as one ``VecEnv`` (see the module docstring).

    ``reset(seed)`` seeds copy ``i`` with ``int_seed(seed, "copy", i)``; with ``envs_per_task = E``
    (a batch environment) copy ``e`` of task block ``k`` gets
    ``int_seed(int_seed(seed, "concat", k), "copy", e)``, as ``ConcatVecEnv`` of per-task
    environments would (samplers that split tasks over workers rely on it). ``reset(None)``
    continues each environment's own stream, except the first reset, which uses the construction
    seed (0 when None). ``info`` of ``step`` holds ``"infos"``, the list of the copies' info
    dicts (``None`` for finished copies).
    """

    def __init__(
        self,
        envs: Sequence[Any],
        tasks: Sequence[TaskSpec],
        *,
        obs_dim: int,
        act_dim: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        num_costs: int,
        cost: _CostSource,
        horizon: int,
        seed: int | None = None,
        envs_per_task: int | None = None,
    ):
        self.envs = list(envs)
        self._envs_per_task = None if envs_per_task is None else int(envs_per_task)
        self.tasks = list(tasks)
        self.num_envs = len(self.envs)
        self.obs_dim, self.act_dim, self.num_costs = int(obs_dim), int(act_dim), int(num_costs)
        self.action_low = np.asarray(action_low, dtype=np.float64)
        self.action_high = np.asarray(action_high, dtype=np.float64)
        self._cost = cost
        self.horizon = int(horizon)
        self._seed = 0 if seed is None else int(seed)
        self._reset_once = False
        self._t = 0
        self._done = np.ones(self.num_envs, dtype=bool)
        self._terminated = np.zeros(self.num_envs, dtype=bool)
        self._truncated = np.zeros(self.num_envs, dtype=bool)
        self._last_obs = np.zeros((self.num_envs, self.obs_dim))

    def _where(self, i: int) -> str:
        return f"task '{self.tasks[i].task_id}', copy {i}, step {self._t}"

    def _obs(self, o: Any, i: int) -> np.ndarray:
        arr = np.asarray(o, dtype=np.float64).reshape(-1)
        if arr.shape != (self.obs_dim,):
            raise UserError(
                f"the environment returned an observation of {arr.size} numbers, expected "
                f"{self.obs_dim} (its observation_space), at {self._where(i)}"
            )
        return arr

    def reset(self, seed: int | None = None) -> np.ndarray:
        from safemeta import seeding

        if seed is None and not self._reset_once:
            seed = self._seed
        self._reset_once = True
        obs = np.empty((self.num_envs, self.obs_dim))
        self._t = 0
        for i, env in enumerate(self.envs):
            copy_seed = seeding.copy_seed(seed, i, self._envs_per_task)
            out = env.reset(seed=copy_seed)
            o = out[0] if isinstance(out, tuple) else out
            obs[i] = self._obs(o, i)
        self._done[:] = False
        self._terminated[:] = False
        self._truncated[:] = False
        self._last_obs = obs.copy()
        return obs

    def _costs(self, raw: Any, i: int, what: str) -> np.ndarray:
        try:
            c = np.asarray(raw, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise UserError(
                f"{what} is not a number or vector ({raw!r}) at {self._where(i)}"
            ) from exc
        if c.shape != (self.num_costs,):
            raise UserError(
                f"cost shape mismatch: {what} gave {c.size} value(s) {c.tolist()}, expected "
                f"{self.num_costs} (one per threshold) at {self._where(i)}"
            )
        if not np.isfinite(c).all():
            raise self._signal_error(
                f"{what} gave NaN or infinite costs {c.tolist()} at {self._where(i)}", i, "cost"
            )
        return c

    def _signal_error(self, message: str, i: int, signal: str) -> EnvironmentSignalError:
        """A non-finite signal: exit code 3 on the command line, as for the built-in families."""
        err = EnvironmentSignalError(message)
        err.task_id, err.task_index, err.step, err.signal = (
            self.tasks[i].task_id,
            i,
            self._t,
            signal,
        )
        return err

    def step(self, actions: np.ndarray):
        n = self.num_envs
        if not self._reset_once:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (n, self.act_dim):
            raise ValueError(f"actions must have shape {(n, self.act_dim)}, got {actions.shape}")
        actions = np.clip(actions, self.action_low, self.action_high)
        self._t += 1
        obs = np.empty((n, self.obs_dim))
        reward = np.zeros(n)
        costs = np.zeros((n, self.num_costs))
        infos: list[dict | None] = [None] * n
        kind = self._cost.kind
        for i in range(n):
            if self._done[i]:
                obs[i] = self._last_obs[i]
                continue
            out = self.envs[i].step(actions[i])
            if not isinstance(out, tuple) or len(out) not in (5, 6):
                raise UserError(
                    f"env.step must return a 5-tuple (obs, reward, terminated, truncated, info) "
                    f"or a 6-tuple with the cost after the reward; got {type(out).__name__} "
                    f"at {self._where(i)}"
                )
            if kind == "step":
                if len(out) != 6:
                    raise UserError(
                        "cost_from_step=True but env.step returned 5 values, not (obs, reward, "
                        f"cost, terminated, truncated, info), at {self._where(i)}"
                    )
                o, r, c, term, trunc, info = out
                c = self._costs(c, i, "env.step's cost")
            else:
                if len(out) != 5:
                    raise UserError(
                        "env.step returned 6 values (obs, reward, cost, terminated, truncated, "
                        f"info): use cost_from_step=True for such an env, at {self._where(i)}"
                    )
                o, r, term, trunc, info = out
                if kind == "fn":
                    c = self._costs(
                        self._cost.fn(self._last_obs[i].copy(), actions[i].copy(), o, info),
                        i,
                        "cost_fn",
                    )
                else:
                    c = self._info_costs(info, i)
            o = self._obs(o, i)
            r = float(r)
            if not math.isfinite(r):
                raise self._signal_error(
                    f"the environment returned the reward {r} at {self._where(i)}", i, "reward"
                )
            obs[i] = self._last_obs[i] = o
            reward[i] = r
            costs[i] = c
            infos[i] = info
            if term:
                self._terminated[i] = self._done[i] = True
            elif trunc:
                self._truncated[i] = self._done[i] = True
        truncated = self._truncated.copy()
        if self._t >= self.horizon:
            truncated[:] = True
            self._done[:] = True
        return obs, reward, costs, self._terminated.copy(), truncated, {"infos": infos}

    def _info_costs(self, info: Any, i: int) -> np.ndarray:
        keys = self._cost.keys
        if not isinstance(info, Mapping):
            raise UserError(f"cost_info_keys needs info to be a dict, got {type(info).__name__}")
        missing = [k for k in keys if k not in info]
        if missing:
            raise UserError(
                f"info has no cost key(s) {missing} (its keys: {sorted(info)}) at "
                f"{self._where(i)}; set cost_info_keys to the keys your env writes"
            )
        if len(keys) == 1:
            return self._costs(info[keys[0]], i, f"info[{keys[0]!r}]")
        return self._costs([info[k] for k in keys], i, f"info{list(keys)}")

    def close(self) -> None:
        for env in self.envs:
            close = getattr(env, "close", None)
            if callable(close):
                close()
