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
    cost_bounds: np.ndarray | None = None
    """Declared per-step bounds [low_i, high_i] of each cost signal, shape (p, 2), so that the
    range of every episode's discounted cost is known (:func:`cost_bounds_of`); ``None``: not
    declared (``indicator_costs`` then decides)."""
    indicator_costs: bool = False
    """Every cost signal is an indicator (0 or 1 per step): the bounds default to [0, 1]."""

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

    def task_distance(self, a: TaskSpec, b: TaskSpec) -> float:
        """A distance between two tasks of the family (the ``safe-pce`` cover's check oracle).

        The default is :func:`default_task_distance`: the largest absolute difference of the
        tasks' real-valued parameters. Families whose parameters are not on one scale, or that
        know a value-relevant distance (Ni & Kamgarpour's max of reward, cost, initial-state and
        transition differences), override it.
        """
        return default_task_distance(a, b)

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


def declared_cost_bounds(family) -> np.ndarray | None:
    """``family``'s declared per-step cost bounds, (p, 2) float64, or None when it declares
    none (:func:`cost_bounds_of` without the fallback; malformed bounds are a UserError)."""
    if getattr(family, "cost_bounds", None) is None and not getattr(
        family, "indicator_costs", False
    ):
        return None
    return cost_bounds_of(family)


def cost_bounds_of(family, observed: np.ndarray | None = None) -> np.ndarray:
    """The per-step cost bounds of ``family``, shape (p, 2): its ``cost_bounds``, else [0, 1]
    per cost when it declares ``indicator_costs``, else — only when ``observed`` per-step costs
    (…, p) are given — their measured [min, max] with a warning (a measured range is not a
    bound: a certificate built on it is not valid); otherwise a UserError naming the fix."""
    p = len(family.thresholds)
    bounds = getattr(family, "cost_bounds", None)
    if bounds is None and getattr(family, "indicator_costs", False):
        bounds = np.tile([0.0, 1.0], (p, 1))
    if bounds is None:
        if observed is None:
            raise UserError(
                f"task family '{family.name}' declares no cost bounds: set its cost_bounds to "
                f"the per-step [low, high] of each of its {p} cost(s) (or indicator_costs = "
                "True for 0/1 costs), or use a certificate that does not need them"
            )
        import warnings

        obs = np.asarray(observed, np.float64).reshape(-1, p)
        warnings.warn(
            f"task family '{family.name}' declares no cost bounds: using the measured per-step "
            "range of its costs, which is not a bound (declare cost_bounds)",
            stacklevel=2,
        )
        return np.stack([obs.min(axis=0), obs.max(axis=0)], axis=1)
    try:
        b = np.asarray(bounds, np.float64)
    except (TypeError, ValueError):
        b = np.full((0, 2), np.nan)
    if b.shape == (2,) and p == 1:
        b = b[None]
    if b.shape != (p, 2) or not np.all(np.isfinite(b)) or np.any(b[:, 0] > b[:, 1]):
        raise UserError(
            f"task family '{family.name}': cost_bounds must be {p} finite pair(s) [low, high] "
            f"with low <= high (one per cost), got {bounds!r}"
        )
    return b


def family_settings(family, horizon: Any, gamma: Any, thresholds: Any) -> None:
    """Validate and set ``family.horizon``, ``family.gamma`` and ``family.thresholds`` (one
    non-negative d per cost in ``family.cost_names``; ``None``: ``family.default_thresholds``),
    with a :class:`~safemeta.errors.UserError` naming the bad value (shared by the families'
    constructors)."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise UserError(f"horizon must be a positive integer number of steps, got {horizon!r}")
    family.horizon = int(horizon)
    try:
        gamma = float(gamma)
    except (TypeError, ValueError):
        raise UserError(f"gamma must be a number in (0, 1], got {gamma!r}") from None
    if not 0.0 < gamma <= 1.0:
        raise UserError(f"gamma must be in (0, 1], got {gamma!r}")
    family.gamma = gamma
    p = len(family.cost_names)
    d = np.atleast_1d(
        np.asarray(family.default_thresholds if thresholds is None else thresholds, float)
    )
    if d.shape != (p,) or not np.all(np.isfinite(d)) or np.any(d < 0):
        raise UserError(
            f"{family.name} has {p} constraint(s) {list(family.cost_names)}: thresholds must be "
            f"{p} non-negative number(s), got {thresholds!r}"
        )
    family.thresholds = d


def task_parameters(task: Any) -> np.ndarray:
    """The real-valued parameters of a task spec, flattened in field order, ``(n,)`` float64.

    Float fields and float arrays of a dataclass spec; ``task_id``, strings, integers and
    booleans (seeds, counts, flags) are left out. A spec that is not a dataclass has none.
    """
    if not dataclasses.is_dataclass(task):
        return np.zeros(0)
    parts = []
    for f in dataclasses.fields(task):
        v = getattr(task, f.name)
        if isinstance(v, (bool, np.bool_, int, np.integer, str)) or v is None:
            continue
        if isinstance(v, (float, np.floating)):
            parts.append(np.array([float(v)]))
        elif isinstance(v, np.ndarray) and v.dtype.kind == "f":
            parts.append(v.astype(np.float64).reshape(-1))
    return np.concatenate(parts) if parts else np.zeros(0)


def default_task_distance(a: Any, b: Any) -> float:
    """max |θ_a − θ_b| over the tasks' real-valued parameters (:func:`task_parameters`); 0 when
    they have none (every task is then one cover element)."""
    pa, pb = task_parameters(a), task_parameters(b)
    if pa.shape != pb.shape:
        raise UserError(
            f"tasks {getattr(a, 'task_id', a)!r} and {getattr(b, 'task_id', b)!r} have different "
            "parameter layouts; give the family a task_distance(a, b) method"
        )
    return float(np.max(np.abs(pa - pb))) if pa.size else 0.0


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
            close = getattr(e, "close", None)
            if callable(close):
                close()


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
    if isinstance(factory, TaskFamily):
        raise UserError(
            f"register('{name}', ...) takes a factory (a function or class that returns the "
            f"family), not a family object; pass lambda **kw: family or the class itself"
        )
    if not callable(factory):
        raise UserError(f"the factory for task family '{name}' must be callable")
    if isinstance(factory, type) and not issubclass(factory, TaskFamily):
        missing = _missing_parts(factory)
        if missing:
            raise UserError(_missing_message(name, factory.__name__, missing))
    _REGISTRY[name] = factory
    _SOURCES[name] = _caller_module()


#: The module that called :func:`register` for each family (where to import it from again).
_SOURCES: dict[str, str | None] = {}


def _caller_module() -> str | None:
    """The first module up the stack outside the task registry code."""
    import sys

    frame = sys._getframe(1)
    while frame is not None:
        mod = frame.f_globals.get("__name__")
        if mod not in ("safemeta.tasks.base", "safemeta.tasks.byo"):
            return mod
        frame = frame.f_back
    return None


def family_source(name: str) -> dict[str, Any]:
    """How another process can rebuild the registered family ``name`` (a ``task_family:`` spec).

    ``{}`` for the built-in families (and unknown names); ``{"module": "mod"}`` when the module
    that called :func:`register` is importable (importing it registers the family again);
    else ``{"factory": "mod:function"}`` when the registered factory is a module-level function
    or class of an importable module (registered from a script); else ``{"unavailable": why}``
    (registered from ``__main__`` with a local factory: no other process can import it).
    """
    factory = _REGISTRY.get(name)
    caller = _SOURCES.get(name)
    if factory is None or (caller or "").startswith("safemeta."):
        return {}
    if caller and not caller.startswith("__"):
        return {"module": caller}
    mod = getattr(factory, "__module__", None) or ""
    qual = getattr(factory, "__qualname__", "") or ""
    if mod and not mod.startswith(("safemeta.", "__")) and "<" not in qual:
        return {"factory": f"{mod}:{qual}"}
    return {
        "unavailable": f"task family '{name}' was registered from {caller or 'unknown code'}, "
        "which another process cannot import"
    }


#: What a task family must have (alternatives after the first), for the messages of ``make``.
_REQUIRED = (
    ("obs_dim", "single_observation_space"),
    ("act_dim", "single_action_space"),
    ("thresholds",),
    ("horizon",),
    ("gamma",),
    ("make_env", "make_batch_env"),
    ("sample", "_sample"),
)


def _missing_parts(obj: Any) -> list[str]:
    missing = []
    for alts in _REQUIRED:
        if not any(hasattr(obj, a) for a in alts):
            missing.append(alts[0] + "".join(f" (or {a})" for a in alts[1:]))
    return missing


def _missing_message(name: str, what: str, missing: list[str]) -> str:
    return (
        f"task family '{name}' ({what}) is not a TaskFamily and is missing: "
        f"{', '.join(missing)}; subclass safemeta.tasks.TaskFamily (see the tutorial 'your own "
        "task family') or build it with safemeta.tasks.byo.family_from_gymnasium"
    )


def _space_dims(space: Any) -> tuple[int, np.ndarray | None, np.ndarray | None]:
    shape = getattr(space, "shape", None)
    if shape is None:
        raise UserError(f"the space {space!r} has no shape (a continuous Box space is needed)")
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    low = None if low is None else np.asarray(low, np.float64).reshape(-1)
    high = None if high is None else np.asarray(high, np.float64).reshape(-1)
    return int(np.prod(shape)), low, high


def _fill_from_spaces(family: Any) -> None:
    """Set ``obs_dim`` / ``act_dim`` / action bounds from Gymnasium-style single spaces."""
    if not hasattr(family, "obs_dim") and hasattr(family, "single_observation_space"):
        family.obs_dim = _space_dims(family.single_observation_space)[0]
    if not hasattr(family, "act_dim") and hasattr(family, "single_action_space"):
        n, low, high = _space_dims(family.single_action_space)
        family.act_dim = n
        if not hasattr(family, "action_low") and low is not None:
            family.action_low = low
        if not hasattr(family, "action_high") and high is not None:
            family.action_high = high


class _CloseableEnv:
    """An environment seen with a ``close`` method (a no-op where it has none)."""

    def __init__(self, env: Any):
        self._env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def reset(self, seed: int | None = None):
        return self._env.reset(seed=seed)

    def step(self, actions):
        return self._env.step(actions)

    def close(self) -> None:
        close = getattr(self._env, "close", None)
        if callable(close):
            close()


def _checked_env(env: Any, family_name: str) -> Any:
    missing = [m for m in ("reset", "step") if not callable(getattr(env, m, None))]
    for attr in ("num_envs",):
        if not hasattr(env, attr):
            missing.append(attr)
    if missing:
        raise UserError(
            f"the environment made by task family '{family_name}' ({type(env).__name__}) is "
            f"missing {', '.join(missing)}: it must follow the VecEnv contract of "
            "safemeta.tasks.base (reset(seed) -> obs, step(actions) -> 6 values)"
        )
    return env if callable(getattr(env, "close", None)) else _CloseableEnv(env)


class _DuckFamily(TaskFamily):
    """A family object that is not a :class:`TaskFamily` but has what one needs, completed with
    the base class's defaults (``make_batch_env``, ``sample_train``, ``num_costs``, ...)."""

    def __init__(self, obj: Any, name: str):
        self._obj = obj
        self.name = str(getattr(obj, "name", "") or name)
        self.obs_dim = int(obj.obs_dim)
        self.act_dim = int(obj.act_dim)
        self.thresholds = np.atleast_1d(np.asarray(obj.thresholds, dtype=np.float64))
        self.horizon = int(obj.horizon)
        self.gamma = float(obj.gamma)
        p = self.thresholds.size
        self.cost_names = tuple(
            getattr(obj, "cost_names", None)
            or (("cost",) if p == 1 else [f"cost{i}" for i in range(p)])
        )
        inf = np.full(self.act_dim, np.inf)
        self.action_low = np.asarray(getattr(obj, "action_low", -inf), dtype=np.float64)
        self.action_high = np.asarray(getattr(obj, "action_high", inf), dtype=np.float64)
        self.splits = tuple(getattr(obj, "splits", ("train", "test")))
        self.cost_bounds = getattr(obj, "cost_bounds", None)
        self.indicator_costs = bool(getattr(obj, "indicator_costs", False))

    def __getattr__(self, name: str) -> Any:
        if name == "_obj":
            raise AttributeError(name)
        return getattr(self._obj, name)

    def _sample(self, split, rng, index):
        return self._obj._sample(split, rng, index)

    def sample(self, split: str, n: int, seed: int) -> list[TaskSpec]:
        if hasattr(self._obj, "_sample"):
            return super().sample(split, n, seed)
        return list(self._obj.sample(split, n, seed))

    def make_env(self, task, num_envs, seed=None):
        if not hasattr(self._obj, "make_env"):
            return self.make_batch_env([task], num_envs, seed)
        return _checked_env(self._obj.make_env(task, num_envs, seed), self.name)

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        if hasattr(self._obj, "make_batch_env"):
            return _checked_env(self._obj.make_batch_env(tasks, envs_per_task, seed), self.name)
        return super().make_batch_env(tasks, envs_per_task, seed)

    def task_distance(self, a, b) -> float:
        own = getattr(self._obj, "task_distance", None)
        return float(own(a, b)) if callable(own) else default_task_distance(a, b)

    def describe(self) -> str:
        describe = getattr(self._obj, "describe", None)
        return describe() if callable(describe) else f"task family '{self.name}'"


def check_family(family: Any, name: str) -> TaskFamily:
    """``family`` checked as a task family (see :func:`make`); raises a message naming what is
    missing. A non-TaskFamily object with every part is completed by the base class's defaults;
    Gymnasium-style ``single_observation_space`` / ``single_action_space`` give the sizes."""
    _fill_from_spaces(family)
    missing = _missing_parts(family)
    if missing:
        raise UserError(_missing_message(name, type(family).__name__, missing))
    if isinstance(family, TaskFamily):
        return family
    return _DuckFamily(family, name)


def _load_builtins() -> None:
    # Importing these modules registers their families. Heavy dependencies (MuJoCo) are imported
    # lazily inside the factories, so listing families never needs them.
    import importlib

    for mod in (
        "safemeta.tasks.navigation",
        "safemeta.tasks.locomotion",
        "safemeta.tasks.exact",
        "safemeta.tasks.safety_gymnasium",  # needs safety-gymnasium only to make environments
        "safemeta.tasks.safety_nav.families",  # needs mujoco only to make environments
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
    """The task family registered as ``name``, with keyword ``overrides`` (e.g. ``horizon=200``).

    The factory's result is checked (:func:`check_family`): an object that is not a
    :class:`TaskFamily` must have every part one needs (the message lists what is missing) and
    is completed by the base class's defaults.
    """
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
        family = _REGISTRY[name](**overrides)
    except TypeError as exc:
        raise UserError(f"task family '{name}' rejected the overrides {overrides}: {exc}") from exc
    return check_family(family, name)
