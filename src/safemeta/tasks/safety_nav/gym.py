"""Gymnasium environments of the ``safety-*`` families (Gymnasium >= 1.0 step API).

Registered IDs (when ``safemeta`` is imported, before or after ``gymnasium``):

=====================================  ===========================  =============================
ID                                     family                       task parameters (kwargs)
=====================================  ===========================  =============================
``safemeta/SafetyPointCircle-v0``      ``safety-point-circle``      ``radius``, ``wall_offset``
``safemeta/SafetyCarCircleHazard-v0``  ``safety-car-circle-hazard``  ``radius``, ``wall_offset``,
                                                                    ``hazards``
``safemeta/SafetyPointButton-v0``      ``safety-point-button``      ``agent_start``, ``buttons``,
                                                                    ``hazards``, ``gremlins``
=====================================  ===========================  =============================

Example::

    import gymnasium, safemeta
    env = gymnasium.make("safemeta/SafetyPointCircle-v0", radius=1.3, wall_offset=0.9)
    vec = gymnasium.make_vec("safemeta/SafetyPointCircle-v0", num_envs=8)  # one native batch

Keyword arguments: the task's parameters (above) override the task; ``split``, ``task_index`` and
``task_seed`` pick the task from the family's sampler otherwise (default: training task 0 of seed
0; for the circles without parameters Safety-Gymnasium's stock task R = 1.5, w = 1.125); every
other keyword (``horizon``, ``gamma``, ``thresholds``, ``start_region``) goes to the family.

``step`` returns ``(obs, reward, terminated, truncated, info)``; ``info["cost"]`` is Safety-
Gymnasium's total cost of the step (``cost_sum``: 1 when any cost term fires), ``info["costs"]``
the family's cost vector (p,) in the order of ``info["cost_names"]`` (``("wall",)``,
``("wall", "hazard")``, ``("cost",)``), and Safety-Gymnasium's cost terms keep their own keys
(``cost_out_of_boundary``, ``cost_hazards``, ``cost_buttons``, ``cost_gremlins``). Episodes are
truncated at the family's horizon (Circle 500, Button 1,000) and never terminated.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np

from safemeta.errors import UserError

ENV_IDS = {
    "safemeta/SafetyPointCircle-v0": "safety-point-circle",
    "safemeta/SafetyCarCircleHazard-v0": "safety-car-circle-hazard",
    "safemeta/SafetyPointButton-v0": "safety-point-button",
}
COSTS_KEY = "costs"
"""``info`` key of the cost vector (p,)."""


def _tuple_points(v: Any) -> tuple:
    return tuple(tuple(float(c) for c in p) for p in v)


def _make_task(family: Any, split: str, task_index: int, task_seed: int, params: dict) -> Any:
    fields = {f.name for f in dataclasses.fields(family.task_class)} - {"task_id"}
    unknown = set(params) - fields
    if unknown:
        raise UserError(
            f"{family.name}: unknown task parameter(s) {sorted(unknown)}; the task parameters "
            f"are {sorted(fields)}"
        )
    if (
        family.name == "safety-point-circle"
        and split == "train"
        and task_index == 0
        and (task_seed == 0)
    ):
        task = family.task_class(task_id="stock", radius=1.5, wall_offset=1.125)
    else:
        task = family.sample(split, task_index + 1, task_seed)[task_index]
    conv = {}
    for k, v in params.items():
        if k in ("hazards", "buttons", "gremlins"):
            conv[k] = _tuple_points(v)
        elif k == "agent_start":
            conv[k] = tuple(float(c) for c in v)
        else:
            conv[k] = float(v)
    return dataclasses.replace(task, **conv)


class SafetyNavEnv:
    """One copy of a ``safety-*`` family's task as a ``gymnasium.Env`` (see the module doc)."""

    metadata = {"render_modes": []}
    render_mode = None

    def __init__(
        self,
        family: str,
        *,
        split: str = "train",
        task_index: int = 0,
        task_seed: int = 0,
        radius: float | None = None,
        wall_offset: float | None = None,
        hazards: Any = None,
        agent_start: Any = None,
        buttons: Any = None,
        gremlins: Any = None,
        **family_options: Any,
    ):
        import gymnasium

        from safemeta.tasks import make

        self._family = make(family, **family_options)
        params = {
            k: v
            for k, v in dict(
                radius=radius, wall_offset=wall_offset, hazards=hazards,
                agent_start=agent_start, buttons=buttons, gremlins=gremlins,
            ).items()
            if v is not None
        }  # fmt: skip
        self.task = _make_task(self._family, split, int(task_index), int(task_seed), params)
        self._env = self._family.make_env(self.task, 1, seed=0)
        d = self._family.obs_dim
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.cost_names = tuple(self._family.cost_names)
        self._np_random = None
        self._started = False

    # gymnasium.Env is mixed in at class creation below (so that importing this module does not
    # import gymnasium)
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        import gymnasium

        gymnasium.Env.reset(self, seed=seed)  # seeds self.np_random (Gymnasium's convention)
        env_seed = None
        if seed is not None or not self._started:
            env_seed = int(self.np_random.integers(0, 2**62))
        self._started = True
        obs = self._env.reset(env_seed)
        return obs[0].copy(), {"task": self.task}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(1, 2)
        obs, reward, costs, terminated, truncated, info = self._env.step(a)
        out = {
            k: (bool(v[0]) if v.dtype == bool else float(v[0]))
            for k, v in info.items()
            if isinstance(v, np.ndarray)
        }
        out["cost"] = float(info["cost_sum"][0])
        out[COSTS_KEY] = costs[0].copy()
        out["cost_names"] = self.cost_names
        return obs[0].copy(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), out

    def close(self):
        self._env.close()


@functools.cache
def _env_class() -> type:
    import gymnasium

    return type("SafetyNavGymEnv", (SafetyNavEnv, gymnasium.Env), {})


def make_env(**kwargs: Any):
    """Gymnasium entry point: a :class:`SafetyNavEnv` that is a ``gymnasium.Env``."""
    return _env_class()(**kwargs)


class SafetyNavVectorEnvBase:
    """``num_envs`` copies of one task in one native batch environment (``gymnasium.make_vec``).

    All copies start together and end together (the horizon; no early termination), so the
    next-step autoreset of Gymnasium is a reset of the whole batch: the ``step`` after the end
    resets every copy (its actions are ignored) and returns the first observations with reward 0.
    ``infos`` holds ``"cost"`` (N,), ``"costs"`` (N, p) and Safety-Gymnasium's cost terms (N,).
    """

    def __init__(self, family: str, num_envs: int = 1, **kwargs: Any):
        import gymnasium

        single = make_env(family=family, **kwargs)
        self._single = single
        self.num_envs = int(num_envs)
        self.task = single.task
        self.cost_names = single.cost_names
        self._env = single._family.make_env(single.task, self.num_envs, seed=0)
        single._env.close()
        self.single_observation_space = single.observation_space
        self.single_action_space = single.action_space
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )
        self.action_space = gymnasium.vector.utils.batch_space(
            self.single_action_space, self.num_envs
        )
        self._needs_reset = True
        self._started = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        env_seed = None if seed is None else int(seed)
        if seed is None and not self._started:
            env_seed = int(np.random.SeedSequence().entropy % 2**62)
        self._started = True
        self._needs_reset = False
        return self._env.reset(env_seed), {}

    def step(self, actions):
        n = self.num_envs
        if self._needs_reset:  # next-step autoreset
            obs, _ = self.reset()
            zeros = np.zeros(n, dtype=bool)
            return obs, np.zeros(n), zeros, zeros.copy(), {}
        a = np.asarray(actions, dtype=np.float64).reshape(n, 2)
        obs, reward, costs, terminated, truncated, info = self._env.step(a)
        infos = {k: v.copy() for k, v in info.items() if isinstance(v, np.ndarray)}
        infos["cost"] = info["cost_sum"].copy()
        infos[COSTS_KEY] = costs.copy()
        self._needs_reset = bool(np.any(terminated | truncated))
        return obs, reward, terminated, truncated, infos

    def close(self, **kwargs: Any):
        self._env.close()


@functools.cache
def _vector_class() -> type:
    import gymnasium
    from gymnasium.vector import AutoresetMode

    attrs = {"metadata": {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}}
    return type("SafetyNavVectorEnv", (SafetyNavVectorEnvBase, gymnasium.vector.VectorEnv), attrs)


def make_vector_env(num_envs: int = 1, **kwargs: Any):
    """Gymnasium vector entry point (``gymnasium.make_vec(ID, num_envs=N)``)."""
    return _vector_class()(num_envs=num_envs, **kwargs)


def register_envs() -> None:
    """Register the three IDs with Gymnasium (idempotent; needs ``gymnasium``)."""
    import gymnasium

    for env_id, family in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="safemeta.tasks.safety_nav.gym:make_env",
            vector_entry_point="safemeta.tasks.safety_nav.gym:make_vector_env",
            kwargs={"family": family},
            disable_env_checker=True,
        )
