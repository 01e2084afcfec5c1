"""A small bring-your-own task family: a point on a line that must reach a goal past a hazard.

Used by the tutorial ``docs/tutorials/own-task-family.md`` and by ``tests/tasks/test_byo.py``.

The environment (one task = one :class:`Point1DTask`):

- state x (m), starting at x_0 ~ U(-0.1, 0.1); action u ∈ [-1, 1]; x_{t+1} = x_t + 0.1 u_t;
- observation (x, h) with h the hazard edge (so the policy can see the hazard);
- reward r_t = -|x_{t+1} - g| (g the goal);
- cost c_t = 1[x_{t+1} > h] (inside the hazard, the half-line beyond h).

Per task: goal g ~ U(0.2, 1.0) and hazard edge h ~ U(0.3, 0.9), so that some goals lie inside
the hazard and the best safe behaviour is to wait at the hazard's edge.

The same dynamics come in three flavours, one per way of giving costs to safemeta:

- ``Point1DEnv``: gymnasium's 5-tuple ``step``; the cost is computed by :func:`hazard_cost`
  from the observation (kind (a), ``cost_fn=``);
- ``Point1DInfoCostEnv``: the cost is in ``info["cost"]`` (kind (b), ``cost_info_keys=``);
- ``Point1DSafeEnv``: ``step`` returns ``(obs, reward, cost, terminated, truncated, info)``
  (kind (c), ``cost_from_step=True``), like Safety-Gymnasium.
"""

from __future__ import annotations

import dataclasses

import gymnasium
import numpy as np

from safemeta.tasks.byo import family_from_gymnasium


@dataclasses.dataclass(frozen=True)
class Point1DTask:
    """The parameters of one task: the goal g and the hazard edge h (metres)."""

    goal: float
    hazard: float


def sample_task(rng: np.random.Generator, split: str, index: int) -> Point1DTask:
    """The task sampler: g ~ U(0.2, 1.0), h ~ U(0.3, 0.9), for every split."""
    return Point1DTask(goal=float(rng.uniform(0.2, 1.0)), hazard=float(rng.uniform(0.3, 0.9)))


class Point1DEnv(gymnasium.Env):
    """A point on a line (see the module docstring); gymnasium's 5-tuple ``step``."""

    def __init__(self, task: Point1DTask):
        self.task = task
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
        self.x = 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.task.hazard])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.1, 0.1))
        return self._obs(), {}

    def step(self, action):
        u = float(np.clip(action, -1.0, 1.0)[0])
        self.x += 0.1 * u
        reward = -abs(self.x - self.task.goal)
        return self._obs(), reward, False, False, {"x": self.x}


class Point1DInfoCostEnv(Point1DEnv):
    """The same, with the cost in ``info["cost"]``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        info["cost"] = float(self.x > self.task.hazard)
        return obs, reward, terminated, truncated, info


class Point1DSafeEnv(Point1DEnv):
    """The same, with ``step`` returning (obs, reward, cost, terminated, truncated, info)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, float(self.x > self.task.hazard), terminated, truncated, info


def hazard_cost(obs, action, next_obs, info) -> np.ndarray:
    """Kind (a) cost function: 1 when the new position lies beyond the hazard edge."""
    x, hazard = next_obs
    return np.array([float(x > hazard)])


def make_family(
    kind: str = "cost_fn", name: str = "point-1d", horizon: int = 50, threshold: float = 2.0
):
    """The family, with costs given in one of the three ways ``kind``:
    ``"cost_fn"`` (a), ``"info"`` (b) or ``"six_tuple"`` (c).

    ``threshold`` d bounds the discounted number of steps spent in the hazard (γ = 0.99).
    This is the function a config file names: ``factory: "byo_point_1d:make_family"``.
    """
    common = dict(
        thresholds=[threshold],
        horizon=horizon,
        gamma=0.99,
        description="a point on a line: reach the goal, stay out of the hazard",
        indicator_costs=True,  # the cost is 0 or 1 per step
    )
    if kind == "cost_fn":
        return family_from_gymnasium(name, sample_task, Point1DEnv, cost_fn=hazard_cost, **common)
    if kind == "info":
        return family_from_gymnasium(
            name, sample_task, Point1DInfoCostEnv, cost_info_keys=["cost"], **common
        )
    if kind == "six_tuple":
        return family_from_gymnasium(
            name, sample_task, Point1DSafeEnv, cost_from_step=True, **common
        )
    raise ValueError(f"kind must be 'cost_fn', 'info' or 'six_tuple', got {kind!r}")


if __name__ == "__main__":
    family = make_family()
    tasks = family.sample_train(3, seed=0)
    env = family.make_batch_env(tasks, envs_per_task=2, seed=0)
    obs = env.reset(seed=0)
    total_cost = np.zeros(env.num_envs)
    for _ in range(family.horizon):
        obs, reward, costs, terminated, truncated, info = env.step(np.ones((env.num_envs, 1)))
        total_cost += costs[:, 0]
    print("tasks:", tasks)
    print("steps in the hazard per copy, always pushing right:", total_cost)
