"""The task API: task families, task specs and vectorised environments with cost vectors.

A **task family** is a distribution P(Γ) over constrained MDPs. It hands out **task specs**
(frozen dataclasses, drawn with explicit seeds) from separate splits, and makes a **vectorised
environment** for one task (``make_env``) or for many tasks at once (``make_batch_env``).

Environment contract (``VecEnv``), for ``N = num_envs`` copies, ``p = len(thresholds)`` costs:

- ``reset(seed) -> obs`` with ``obs`` of shape ``(N, obs_dim)``, float64 or float32;
- ``step(actions)`` with ``actions`` of shape ``(N, act_dim)`` ->
  ``(obs (N, obs_dim), reward (N,), costs (N, p), terminated (N,), truncated (N,), info)``.
- ``truncated`` becomes true at step ``horizon``. After a copy returns ``terminated`` or
  ``truncated``, its later outputs are ignored by the sampler until the next ``reset`` (no
  auto-reset inside an episode batch); they must stay finite.
- Actions outside ``[action_low, action_high]`` are clipped by the environment.

The discounted returns J (reward) and J_{c_i} (each cost) are sums over ``t < horizon`` of
``gamma**t`` times the signal, not normalised (method.md §1).
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from safemeta.errors import UserError

SPLITS = ("train", "test", "out-of-range")


@runtime_checkable
class VecEnv(Protocol):
    """A vectorised environment with a cost vector per step (see the module docstring)."""

    num_envs: int
    obs_dim: int
    act_dim: int
    num_costs: int

    def reset(self, seed: int | None = None) -> np.ndarray: ...

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...

    def close(self) -> None: ...


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Base class of task specs. Each family defines a frozen dataclass with its parameters.

    ``task_id`` is a stable, human-readable identifier (split and index), used in logs.
    """

    task_id: str = ""


class TaskFamily(abc.ABC):
    """A distribution over CMDPs with train / test / out-of-range samplers.

    Subclasses set ``name``, ``obs_dim``, ``act_dim``, ``thresholds`` (d, shape (p,)),
    ``cost_names`` (p names), ``horizon`` (episode length) and ``gamma`` (γ), and implement
    ``_sample(split, rng, index)`` and ``make_env``.
    """

    name: str = ""
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    thresholds: np.ndarray
    cost_names: tuple[str, ...]
    horizon: int
    gamma: float
    splits: tuple[str, ...] = ("train", "test")

    # --- sampling -------------------------------------------------------------------------
    @abc.abstractmethod
    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TaskSpec:
        """Draw one task of ``split``; ``index`` is its position (for ``task_id``)."""

    def sample(self, split: str, n: int, seed: int) -> list[TaskSpec]:
        """``n`` tasks of ``split``; the same (split, n, seed) always gives the same list.

        Each split uses its own random stream, so train and test tasks are independent draws
        (the test split holds held-out draws from the training distribution).
        """
        from safemeta.seeding import rng as make_rng

        if split not in self.splits:
            raise UserError(
                f"task family '{self.name}' has no split '{split}'; "
                f"choose one of {list(self.splits)}"
            )
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise UserError(f"number of tasks must be a non-negative integer, got {n!r}")
        return [self._sample(split, make_rng(seed, self.name, split, i), i) for i in range(n)]

    def sample_train(self, n: int, seed: int) -> list[TaskSpec]:
        """``n`` training tasks drawn with ``seed``."""
        return self.sample("train", n, seed)

    def sample_test(self, n: int, seed: int) -> list[TaskSpec]:
        """``n`` held-out test tasks drawn with ``seed`` (same distribution, separate stream)."""
        return self.sample("test", n, seed)

    # --- environments ---------------------------------------------------------------------
    @abc.abstractmethod
    def make_env(self, task: TaskSpec, num_envs: int, seed: int | None = None) -> VecEnv:
        """A vectorised environment with ``num_envs`` copies of ``task``."""

    def make_batch_env(
        self, tasks: Sequence[TaskSpec], envs_per_task: int, seed: int | None = None
    ) -> VecEnv:
        """One vectorised environment for many tasks: copies ``[i*E, (i+1)*E)`` run ``tasks[i]``.

        The default concatenates ``make_env`` environments; families whose dynamics vectorise
        over task parameters override it with a single native environment.
        """
        from safemeta.seeding import int_seed

        envs = [
            self.make_env(t, envs_per_task, None if seed is None else int_seed(seed, "task", i))
            for i, t in enumerate(tasks)
        ]
        return ConcatVecEnv(envs)

    @property
    def num_costs(self) -> int:
        return int(len(self.thresholds))

    def describe(self) -> str:
        """One line for ``safemeta list``."""
        doc = (type(self).__doc__ or "").strip().splitlines()
        first = doc[0] if doc else ""
        return first

    def info(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "obs_dim": int(self.obs_dim),
            "act_dim": int(self.act_dim),
            "costs": list(self.cost_names),
            "thresholds": [float(x) for x in self.thresholds],
            "horizon": int(self.horizon),
            "gamma": float(self.gamma),
            "splits": list(self.splits),
        }


class ConcatVecEnv:
    """Several ``VecEnv`` side by side, seen as one (copies are concatenated in order)."""

    def __init__(self, envs: Sequence[VecEnv]):
        if not envs:
            raise ValueError("ConcatVecEnv needs at least one environment")
        self.envs = list(envs)
        first = self.envs[0]
        self.obs_dim, self.act_dim, self.num_costs = first.obs_dim, first.act_dim, first.num_costs
        self.sizes = [e.num_envs for e in self.envs]
        self.num_envs = int(sum(self.sizes))
        self._splits = np.cumsum(self.sizes)[:-1]

    def reset(self, seed: int | None = None) -> np.ndarray:
        from safemeta.seeding import int_seed

        return np.concatenate(
            [
                e.reset(None if seed is None else int_seed(seed, "concat", i))
                for i, e in enumerate(self.envs)
            ]
        )

    def step(self, actions: np.ndarray):
        parts = np.split(np.asarray(actions), self._splits)
        outs = [e.step(a) for e, a in zip(self.envs, parts)]
        obs, rew, cost, term, trunc = (np.concatenate([o[k] for o in outs]) for k in range(5))
        return obs, rew, cost, term, trunc, {"parts": [o[5] for o in outs]}

    def close(self) -> None:
        for e in self.envs:
            e.close()


# --- registry -------------------------------------------------------------------------------
_REGISTRY: dict[str, Callable[..., TaskFamily]] = {}


def register(name: str, factory: Callable[..., TaskFamily], *, overwrite: bool = False) -> None:
    """Register a task family under ``name``; ``factory(**overrides)`` returns the family.

    Example::

        from safemeta.tasks import register, make
        register("my-family", lambda **kw: MyFamily(**kw))
        family = make("my-family", horizon=100)
    """
    if not isinstance(name, str) or not name:
        raise UserError("a task family name must be a non-empty string")
    if name in _REGISTRY and not overwrite:
        raise UserError(
            f"task family '{name}' is already registered; pick another name or pass overwrite=True"
        )
    if not callable(factory):
        raise UserError(f"the factory for task family '{name}' must be callable")
    _REGISTRY[name] = factory


def _load_builtins() -> None:
    # Importing these modules registers their families. Heavy dependencies (MuJoCo) are imported
    # lazily inside the factories, so listing families never needs them.
    import importlib

    for mod in (
        "safemeta.tasks.navigation",
        "safemeta.tasks.locomotion",
        "safemeta.tasks.safety_gymnasium",  # needs safety-gymnasium only to make environments
    ):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def registered() -> list[str]:
    """Names of all registered task families."""
    _load_builtins()
    return sorted(_REGISTRY)


def make(name: str, **overrides: Any) -> TaskFamily:
    """The task family registered as ``name``, with keyword ``overrides`` (e.g. ``horizon=200``)."""
    _load_builtins()
    if name not in _REGISTRY:
        import difflib

        close = difflib.get_close_matches(name, list(_REGISTRY), n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        raise UserError(
            f"unknown task family '{name}'{hint}; `safemeta list` shows the registered ones: "
            + ", ".join(sorted(_REGISTRY))
        )
    try:
        return _REGISTRY[name](**overrides)
    except TypeError as exc:
        raise UserError(f"task family '{name}' rejected the overrides {overrides}: {exc}") from exc
