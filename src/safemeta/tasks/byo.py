"""Bring your own task family: turn Gymnasium environments and a task sampler into a family.

A family needs two functions of yours:

- a **task sampler** ``sampler(rng, split, index) -> params``: draws the parameters of task number
  ``index`` of ``split`` (``"train"``, ``"test"``, ...) with the ``numpy.random.Generator``
  ``rng`` (use no other randomness); ``params`` is anything, typically a dict or a frozen
  dataclass. safemeta wraps it in a :class:`ByoTask` (``task.params``);
- an **environment factory** ``env_factory(params) -> env``: a Gymnasium-style environment for that
  task (``reset(seed=...) -> (obs, info)``, ``step(action)``, a ``Box`` ``observation_space`` and
  a ``Box`` ``action_space``; gymnasium itself is not imported here).

and one of three **cost sources** (p = the number of costs, ``len(thresholds)``):

(a) ``cost_fn=f`` with ``f(obs, action, next_obs, info) -> (p,)`` for an environment whose ``step``
    returns gymnasium's 5-tuple ``(obs, reward, terminated, truncated, info)``; ``action`` is the
    clipped action, ``next_obs`` the observation ``step`` returned. Put what a per-task cost needs
    into the observation or ``info``;
(b) ``cost_info_keys=("cost",)`` (or ``("cost_hazards", "cost_walls")``, ...) for an environment
    whose ``info`` carries the costs: cost i is ``info[key_i]`` (a number; a single key may hold the
    whole vector of p); a missing key is an error, not a zero;
(c) ``cost_from_step=True`` for an environment whose ``step`` returns the 6-tuple
    ``(obs, reward, cost, terminated, truncated, info)`` (Safety-Gymnasium's API), ``cost`` a
    number or a vector of p.

Build the family from Python with :func:`family_from_gymnasium` (or register it by name with
:func:`register_gymnasium_family`), or from a config file with :func:`load_family_from_spec` /
:func:`load_family_from_file`, which import your functions from ``"package.module:function"``
paths. The tutorial ``docs/tutorials/own-task-family.md`` walks through an example.

The vectorised environment (:class:`GymVecEnv`) holds one environment per copy and follows the
``VecEnv`` contract of :mod:`safemeta.tasks.base`: observations are flattened to float64 vectors
``(N, obs_dim)``; actions ``(N, act_dim)`` are clipped to the action space; ``truncated`` becomes
true at step ``horizon`` (or earlier where your environment truncates); a finished copy is no
longer stepped and repeats its last observation with zero reward and cost until ``reset``.
Costs of the wrong shape raise :class:`UserError`; NaN or infinite costs and rewards raise
:class:`~safemeta.errors.EnvironmentSignalError` (exit code 3 on the command line, as for the
built-in families); both name the task, copy and step.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.base import SPLITS, TaskFamily, TaskSpec, register
from safemeta.tasks.byo_env import (
    GymVecEnv,
    _CostSource,
)

__all__ = [
    "ByoTask",
    "GymFamily",
    "GymVecEnv",
    "family_from_gymnasium",
    "load_family_from_file",
    "import_family_modules",
    "load_family_from_spec",
    "register_gymnasium_family",
    "resolve_import_path",
]

Sampler = Callable[[np.random.Generator, str, int], Any]
EnvFactory = Callable[[Any], Any]
CostFn = Callable[[np.ndarray, np.ndarray, np.ndarray, dict], Any]


@dataclasses.dataclass(frozen=True)
class ByoTask(TaskSpec):
    """A task of a bring-your-own family: ``params`` is what the sampler returned."""

    params: Any = dataclasses.field(default=None, hash=False)


# --- the family -----------------------------------------------------------------------------
def _box_bounds(space: Any, what: str) -> tuple[np.ndarray, np.ndarray]:
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or getattr(space, "shape", None) is None:
        raise UserError(
            f"the environment's {what} must be a continuous Box space (with low, high and shape); "
            f"got {space!r}"
        )
    return np.asarray(low, dtype=np.float64).reshape(-1), np.asarray(
        high, dtype=np.float64
    ).reshape(-1)


class GymFamily(TaskFamily):
    """A task family made of your Gymnasium environments and task sampler (see the module doc)."""

    def __init__(
        self,
        name: str,
        sampler: Sampler,
        env_factory: EnvFactory,
        *,
        thresholds: Sequence[float] | float,
        cost_fn: CostFn | None = None,
        cost_info_keys: Sequence[str] | str | None = None,
        cost_from_step: bool = False,
        cost_names: Sequence[str] | None = None,
        horizon: int = 200,
        gamma: float = 0.99,
        splits: Sequence[str] = ("train", "test"),
        description: str = "",
        cost_bounds: Any = None,
        indicator_costs: bool = False,
    ):
        if not isinstance(name, str) or not name:
            raise UserError("a task family needs a non-empty name")
        for what, f in (("sampler", sampler), ("env_factory", env_factory)):
            if not callable(f):
                raise UserError(f"{what} of task family '{name}' must be callable, got {f!r}")
        self.name = name
        self._sampler = sampler
        self._env_factory = env_factory
        self._cost = _CostSource(cost_fn, cost_info_keys, cost_from_step)
        d = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
        if d.ndim != 1 or d.size == 0 or not np.isfinite(d).all():
            raise UserError(f"thresholds must be a non-empty list of numbers, got {thresholds!r}")
        self.thresholds = d
        names = self._cost.default_names(d.size) if cost_names is None else tuple(cost_names)
        if len(names) != d.size:
            raise UserError(f"{len(names)} cost name(s) {list(names)} for {d.size} threshold(s)")
        self.cost_names = tuple(names)
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise UserError(f"horizon must be a positive integer, got {horizon!r}")
        if not 0.0 < float(gamma) <= 1.0:
            raise UserError(f"gamma must lie in (0, 1], got {gamma!r}")
        self.horizon, self.gamma = int(horizon), float(gamma)
        splits = tuple(splits)
        unknown = [s for s in splits if s not in SPLITS]
        if not splits or unknown:
            raise UserError(f"splits must be taken from {list(SPLITS)}, got {list(splits)}")
        self.splits = splits
        self.description = description
        # declared per-step cost bounds (the certificate's importance test needs them)
        self.indicator_costs = bool(indicator_costs)
        self.cost_bounds = None if cost_bounds is None else np.asarray(cost_bounds, np.float64)
        if self.cost_bounds is not None or self.indicator_costs:
            from safemeta.tasks.base import cost_bounds_of

            cost_bounds_of(self)  # a malformed declaration fails here, with its fix
        self._probe()

    def _probe(self) -> None:
        """Make one environment (task 0 of the first split, seed 0) to read the spaces."""
        from safemeta.seeding import rng as make_rng

        task = self._sample(self.splits[0], make_rng(0, self.name, "probe"), 0)
        env = self._new_env(task)
        try:
            obs_shape = getattr(getattr(env, "observation_space", None), "shape", None)
            if obs_shape is None:
                raise UserError(
                    f"the environment of task family '{self.name}' has no observation_space "
                    "with a shape"
                )
            self.obs_dim = int(np.prod(obs_shape))
            self.action_low, self.action_high = _box_bounds(
                getattr(env, "action_space", None), "action_space"
            )
            self.act_dim = int(self.action_low.size)
        finally:
            close = getattr(env, "close", None)
            if callable(close):
                close()

    def describe(self) -> str:
        return self.description or f"bring-your-own family '{self.name}' ({self._cost.kind} costs)"

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TaskSpec:
        params = self._sampler(rng, split, index)
        return ByoTask(task_id=f"{split}-{index}", params=params)

    def _new_env(self, task: TaskSpec) -> Any:
        params = task.params if isinstance(task, ByoTask) else task
        env = self._env_factory(params)
        missing = [m for m in ("reset", "step") if not callable(getattr(env, m, None))]
        if missing:
            raise UserError(
                f"env_factory of task family '{self.name}' returned {type(env).__name__}, which "
                f"has no {' and no '.join(missing)} method: it must return a Gymnasium-style env"
            )
        return env

    def _vec(
        self, tasks: Sequence[TaskSpec], seed: int | None, envs_per_task: int | None = None
    ) -> GymVecEnv:
        envs = [self._new_env(t) for t in tasks]
        return GymVecEnv(
            envs,
            tasks,
            obs_dim=self.obs_dim,
            act_dim=self.act_dim,
            action_low=self.action_low,
            action_high=self.action_high,
            num_costs=self.num_costs,
            cost=self._cost,
            horizon=self.horizon,
            seed=seed,
            envs_per_task=envs_per_task,
        )

    def make_env(self, task: TaskSpec, num_envs: int, seed: int | None = None) -> GymVecEnv:
        """``num_envs`` copies of ``task``: ``env_factory(task.params)`` called once per copy."""
        if int(num_envs) < 1:
            raise UserError(f"num_envs must be >= 1, got {num_envs}")
        return self._vec([task] * int(num_envs), seed)

    def make_batch_env(
        self, tasks: Sequence[TaskSpec], envs_per_task: int, seed: int | None = None
    ) -> GymVecEnv:
        """One environment for many tasks: copies ``[i*E, (i+1)*E)`` run ``tasks[i]``."""
        return self._vec(
            [t for t in tasks for _ in range(int(envs_per_task))],
            seed,
            envs_per_task=int(envs_per_task),
        )


def family_from_gymnasium(
    name: str, sampler: Sampler, env_factory: EnvFactory, **options: Any
) -> GymFamily:
    """A task family from your ``sampler(rng, split, index)`` and ``env_factory(params)``.

    ``options`` are the keyword options of :class:`GymFamily`: ``thresholds`` (required),
    ``cost_fn``, ``cost_info_keys``, ``cost_from_step``, ``cost_names``, ``horizon`` (200),
    ``gamma`` (0.99), ``splits`` (``("train", "test")``), ``description``, ``cost_bounds`` and
    ``indicator_costs``. Give exactly one cost source (``cost_fn``, ``cost_info_keys`` or
    ``cost_from_step``; see the module docstring) and ``thresholds`` d (one per cost, on the
    discounted cost return with ``gamma`` over ``horizon`` steps). One environment is made at once
    (task 0 of the first split) to read ``obs_dim``, ``act_dim`` and the action bounds. Declare the
    per-step range of every cost with ``cost_bounds`` ((p, 2) [low, high]) or
    ``indicator_costs=True`` (0/1 costs): the default certificate's test needs it (without it, it
    warns and uses the measured range, which is not a bound).
    """
    return GymFamily(name, sampler, env_factory, **options)


def register_gymnasium_family(
    name: str, sampler: Sampler, env_factory: EnvFactory, *, overwrite: bool = False, **kwargs: Any
) -> None:
    """Register ``family_from_gymnasium(name, sampler, env_factory, **kwargs)`` as ``name``.

    ``safemeta.tasks.make(name, horizon=100)`` then builds it, keyword overrides replacing
    ``kwargs``. The family is built (and probed) on ``make``, not here.
    """

    def factory(**overrides: Any) -> GymFamily:
        return family_from_gymnasium(name, sampler, env_factory, **{**kwargs, **overrides})

    register(name, factory, overwrite=overwrite)


# --- config files ---------------------------------------------------------------------------
def _is_missing(exc: ModuleNotFoundError, module_name: str) -> bool:
    """Whether importing ``module_name`` failed because it (or a package above it) does not
    exist, rather than because something it imports is missing."""
    return bool(exc.name) and (module_name == exc.name or module_name.startswith(exc.name + "."))


def resolve_import_path(path: Any, what: str = "import path") -> Any:
    """The object named by ``"package.module:attribute"`` (or ``"package.module.attribute"``)."""
    if not isinstance(path, str) or not path.strip():
        raise UserError(f"{what} must be a string like 'my_pkg.my_mod:make_family', got {path!r}")
    path = path.strip()
    if ":" in path:
        module_name, _, attr = path.partition(":")
    else:
        module_name, _, attr = path.rpartition(".")
    if not module_name or not attr:
        raise UserError(f"{what} {path!r} must look like 'my_pkg.my_mod:make_family'")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if _is_missing(exc, module_name):
            raise UserError(
                f"{what} {path!r}: import path not found, no module named '{exc.name}'; check the "
                "spelling and that the package is installed or on PYTHONPATH"
            ) from exc
        raise UserError(
            f"{what} {path!r}: module '{module_name}' was found but importing it failed: {exc}"
        ) from exc
    except Exception as exc:
        raise UserError(
            f"{what} {path!r}: importing module '{module_name}' failed: {exc!r}"
        ) from exc
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise UserError(
                f"{what} {path!r}: import path not found, module '{module_name}' has no "
                f"attribute '{attr}'"
            )
        obj = getattr(obj, part)
    return obj


#: The keys of a ``sampler`` + ``env_factory`` spec passed on to :func:`family_from_gymnasium`
#: as they are (``cost_fn`` is imported from its path first).
_SPEC_OPTIONS = (
    "cost_info_keys",
    "cost_from_step",
    "cost_names",
    "thresholds",
    "horizon",
    "gamma",
    "splits",
    "description",
)
_SPEC_KEYS = {
    "factory",
    "module",
    "kwargs",
    "name",
    "register",
    "overwrite",
    "sampler",
    "env_factory",
    "cost_fn",
    *_SPEC_OPTIONS,
}


def load_family_from_spec(spec: Mapping[str, Any]) -> TaskFamily:
    """A task family from a config mapping (e.g. the ``tasks:`` section of a YAML file).

    Three forms (a top-level ``{"tasks": ...}`` or ``{"task_family": ...}`` is unwrapped first):

    - ``"half-cheetah-vel"``: the registered family of that name;
    - ``{"module": "my_pkg.my_mod", "name": "my-family"}``: imports the module (which registers
      the family when imported) and returns ``make(name)``;
    - ``{"factory": "my_pkg.my_mod:make_family", "kwargs": {...}}``: calls
      ``make_family(**kwargs)``, which must return a :class:`TaskFamily`;
    - ``{"name": ..., "sampler": "pkg.mod:sample_task", "env_factory": "pkg.mod:make_env",
      "cost_fn": "pkg.mod:cost" | "cost_info_keys": [...] | "cost_from_step": true,
      "thresholds": [...], "horizon": 200, ...}``: :func:`family_from_gymnasium` with the
      functions imported from their paths.

    With ``register: true`` the family is also registered under its name (``overwrite: true``
    replaces an existing one), so ``safemeta.tasks.make(name)`` finds it.
    """
    from safemeta.tasks.base import make

    if isinstance(spec, Mapping) and len(spec) == 1 and set(spec) <= {"tasks", "task_family"}:
        spec = next(iter(spec.values()))
    if isinstance(spec, str):  # the name of a registered family
        return make(spec)
    if not isinstance(spec, Mapping):
        raise UserError(
            "a task family spec must be a registered name or a mapping with 'factory' or "
            f"'sampler' + 'env_factory', got {type(spec).__name__}"
        )
    unknown = sorted(set(spec) - _SPEC_KEYS)
    if unknown:
        raise UserError(
            f"unknown key(s) {unknown} in the task family spec; allowed: {sorted(_SPEC_KEYS)}"
        )
    if "module" in spec:
        if set(spec) - {"module", "name", "register", "overwrite"}:
            raise UserError("a 'module' spec takes only 'module' and 'name'")
        if "name" not in spec:
            raise UserError("a 'module' spec needs the 'name' of the family the module registers")
        import_family_modules(spec["module"])
        from safemeta.tasks.base import registered

        if spec["name"] not in registered():
            raise UserError(
                f"importing {spec['module']!r} did not register task family {spec['name']!r}; "
                "the module must call safemeta.tasks.register (or register_gymnasium_family) "
                "when it is imported"
            )
        return make(spec["name"])
    if "factory" in spec:
        if "sampler" in spec or "env_factory" in spec:
            raise UserError("give either 'factory' or 'sampler' + 'env_factory', not both")
        factory = resolve_import_path(spec["factory"], "factory")
        if not callable(factory):
            raise UserError(
                f"factory {spec['factory']!r} is not callable (it is a {type(factory).__name__}); "
                "name a function that returns a TaskFamily"
            )
        kwargs = spec.get("kwargs") or {}
        if not isinstance(kwargs, Mapping):
            raise UserError(f"'kwargs' must be a mapping, got {type(kwargs).__name__}")
        try:
            family = factory(**kwargs)
        except TypeError as exc:
            raise UserError(
                f"factory {spec['factory']!r} rejected kwargs {dict(kwargs)}: {exc}"
            ) from exc
        if not isinstance(family, TaskFamily):
            raise UserError(
                f"factory {spec['factory']!r} returned {type(family).__name__}, not a TaskFamily; "
                "return safemeta.tasks.byo.family_from_gymnasium(...) or a TaskFamily subclass"
            )
        if "name" in spec and spec["name"] != family.name:
            raise UserError(f"spec name {spec['name']!r} differs from the family's {family.name!r}")
    elif "env_factory" in spec or "sampler" in spec:
        for key in ("name", "sampler", "env_factory", "thresholds"):
            if key not in spec:
                raise UserError(f"the task family spec needs '{key}'")
        if "kwargs" in spec:
            raise UserError("'kwargs' goes with 'factory'; put the options at the top level")
        options = {k: spec[k] for k in _SPEC_OPTIONS if k in spec}
        if "cost_fn" in spec:
            options["cost_fn"] = resolve_import_path(spec["cost_fn"], "cost_fn")
        sampler = resolve_import_path(spec["sampler"], "sampler")
        env_factory = resolve_import_path(spec["env_factory"], "env_factory")
        family = family_from_gymnasium(spec["name"], sampler, env_factory, **options)
    else:
        raise UserError(
            "a task family spec needs 'factory' ('my_pkg.my_mod:make_family') or 'sampler' and "
            "'env_factory' import paths"
        )
    if spec.get("register", False):

        def loaded(**overrides: Any) -> TaskFamily:
            if overrides:
                raise UserError(
                    f"task family '{family.name}' was loaded from a config spec and takes no "
                    f"overrides ({overrides}); change the spec instead"
                )
            return family

        register(family.name, loaded, overwrite=bool(spec.get("overwrite", False)))
    return family


def import_family_modules(modules: str | Sequence[str]) -> list[str]:
    """Import each module of ``modules`` (a list, or one string, comma-separated), so that the
    task families they register on import exist (``--family-module`` on the command line).

    The current directory is searched too (as ``python -c`` would). Returns the module names.
    """
    import sys

    names = [modules] if isinstance(modules, str) else list(modules)
    names = [n.strip() for item in names for n in str(item).split(",") if n.strip()]
    if "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    for name in names:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if _is_missing(exc, name):
                raise UserError(
                    f"family module {name!r} not found (no module named '{exc.name}'); give an "
                    "importable module name (on PYTHONPATH or in the current directory)"
                ) from exc
            raise UserError(f"importing family module {name!r} failed: {exc}") from exc
        except Exception as exc:
            raise UserError(f"importing family module {name!r} failed: {exc!r}") from exc
    return names


def load_family_from_file(path: str | os.PathLike, section: str | None = None) -> TaskFamily:
    """:func:`load_family_from_spec` on a YAML (or JSON) file.

    The spec is the file's ``section`` if given, else its ``task_family:`` section, else its
    ``tasks:`` section if that is a mapping, else the whole file.
    """
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except FileNotFoundError as exc:
        raise UserError(f"task family file not found: {path}") from exc
    except yaml.YAMLError as exc:
        raise UserError(f"task family file {path} is not valid YAML: {exc}") from exc
    if section is not None:
        if not isinstance(data, Mapping) or section not in data:
            raise UserError(f"task family file {path} has no '{section}:' section")
        return load_family_from_spec(data[section])
    if isinstance(data, Mapping) and "task_family" in data:
        return load_family_from_spec(data["task_family"])
    if isinstance(data, Mapping) and isinstance(data.get("tasks"), Mapping):
        return load_family_from_spec(data["tasks"])
    return load_family_from_spec(data)
