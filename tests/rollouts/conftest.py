"""A tiny task family with known behaviour, for the sampler and estimator tests."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest

from safemeta.tasks import TaskFamily, TaskSpec


@dataclasses.dataclass(frozen=True)
class ToyTask(TaskSpec):
    """A goal in the plane; optional scripted termination and a scripted non-finite signal.

    ``terminate_after >= 0``: copy e terminates after ``terminate_after + e`` steps.
    ``nan_step >= 1``: at that env.step call, copy ``nan_copy`` returns NaN in ``nan_signal``
    (``"reward"``, ``"observation"``, ``"cost"``: the second cost).
    """

    goal_x: float = 0.0
    goal_y: float = 0.0
    terminate_after: int = -1
    nan_step: int = -1
    nan_signal: str = "reward"
    nan_copy: int = 0


DEAD_VALUE = 123.0  # what finished copies return (must be ignored by the sampler)


class ToyVecEnv:
    """A point s ∈ R² moved by 0.1·clip(a, −1, 1), reward −‖s − goal‖, costs [|s_x| > 0.3, ‖a‖²].

    Observation [s_x, s_y, goal_x, goal_y]. Vectorised over copies, each with its own task.
    """

    obs_dim, act_dim, num_costs = 4, 2, 2

    def __init__(self, tasks: list[ToyTask], envs_per_task: int, horizon: int):
        self.tasks = tasks
        self.num_envs = len(tasks)
        self.horizon = horizon
        self.goal = np.array([[t.goal_x, t.goal_y] for t in tasks], dtype=np.float64)
        copy = np.arange(self.num_envs) % envs_per_task  # index of each copy within its task
        self.term_at = np.array(
            [t.terminate_after + c if t.terminate_after >= 0 else -1 for t, c in zip(tasks, copy)]
        )
        self.nan = [(n, t.nan_step, t.nan_signal) for n, t in enumerate(tasks) if t.nan_step > 0]
        self.nan = [(n, s, sig) for n, s, sig in self.nan if copy[n] == tasks[n].nan_copy]
        self.closed = False
        self.actions_seen: list[np.ndarray] = []

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal], axis=1)

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.pos = rng.uniform(-0.5, 0.5, size=(self.num_envs, 2))
        self.t = 0
        self.done = np.zeros(self.num_envs, dtype=bool)
        return self._obs()

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float64)
        self.actions_seen.append(actions.copy())
        a = np.clip(actions, -1.0, 1.0)
        self.pos = self.pos + 0.1 * a
        self.t += 1
        obs = self._obs()
        reward = -np.linalg.norm(self.pos - self.goal, axis=1)
        costs = np.stack([(np.abs(self.pos[:, 0]) > 0.3).astype(float), (a**2).sum(1)], axis=1)
        for n, s, sig in self.nan:
            if self.t == s:
                if sig == "reward":
                    reward[n] = np.nan
                elif sig == "cost":
                    costs[n, 1] = np.nan
                else:
                    obs[n, 1] = np.nan
        obs[self.done] = DEAD_VALUE
        reward[self.done] = DEAD_VALUE
        costs[self.done] = DEAD_VALUE
        terminated = self.term_at == self.t
        truncated = np.full(self.num_envs, self.t >= self.horizon)
        self.done = self.done | terminated | truncated
        return obs, reward, costs, terminated, truncated, {}

    def close(self):
        self.closed = True


class ToyFamily(TaskFamily):
    """Toy goal-reaching family (tests only)."""

    name = "toy"
    obs_dim, act_dim = 4, 2
    action_low, action_high = np.full(2, -1.0), np.full(2, 1.0)
    thresholds = np.array([1.0, 5.0])
    cost_names = ("wall", "energy")
    gamma = 0.9

    def __init__(self, horizon: int = 20, native_batch: bool = True):
        self.horizon = horizon
        self.native_batch = native_batch
        self.builds = 0
        self.envs: list[ToyVecEnv] = []

    def _sample(self, split, rng, index):
        g = rng.uniform(-1, 1, size=2)
        return ToyTask(task_id=f"{split}-{index}", goal_x=float(g[0]), goal_y=float(g[1]))

    def make_env(self, task, num_envs, seed=None):
        env = ToyVecEnv([task] * num_envs, num_envs, self.horizon)
        self.envs.append(env)
        return env

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        self.builds += 1
        if not self.native_batch:
            return super().make_batch_env(tasks, envs_per_task, seed)
        env = ToyVecEnv(
            [t for t in tasks for _ in range(envs_per_task)], envs_per_task, self.horizon
        )
        self.envs.append(env)
        return env


@pytest.fixture
def make_family():
    """The toy family class: ``make_family(horizon=..., native_batch=...)``."""
    return ToyFamily


@pytest.fixture
def toy():
    """The toy module's names (tests reach them through this fixture, not by importing conftest)."""
    return types.SimpleNamespace(
        ToyFamily=ToyFamily, ToyTask=ToyTask, ToyVecEnv=ToyVecEnv, DEAD_VALUE=DEAD_VALUE
    )


@pytest.fixture
def toy_tasks():
    return ToyFamily().sample_train(3, seed=0)
