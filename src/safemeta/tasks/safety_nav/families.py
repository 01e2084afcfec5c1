"""The Safety-Gymnasium-faithful task families ``safety-point-circle``, ``safety-car-circle-hazard``
and ``safety-point-button`` (MuJoCo physics, Safety-Gymnasium's rewards, costs and sensors).

They share their task distributions (and task specs) with the ``sg-*`` adapter families of
:mod:`safemeta.tasks.safety_gymnasium`, so the same task can be run here and in the real
Safety-Gymnasium (which is how the fidelity fixture is recorded). See
:mod:`safemeta.tasks.safety_nav` for what is the same and what differs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.base import TaskFamily, TaskSpec, family_settings, register
from safemeta.tasks.safety_gymnasium import (
    HAZARD_KEEPOUT,
    HAZARD_RADIUS,
    START_REGIONS,
    SGButtonTask,
    SGCircleTask,
    sample_button_task,
    sample_circle_task,
)

BUTTON_HAZARD_SIZE = 0.2
"""Hazard radius [m] of Safety-Gymnasium's Button level 1 (``Hazards.size``)."""


class _SafetyNavFamily(TaskFamily):
    """Options shared by the three families (keyword overrides of ``safemeta.tasks.make``).

    Args:
        horizon: episode length H in steps (Safety-Gymnasium's ``num_steps``: 500 for Circle,
            1,000 for Button).
        gamma: discount γ in (0, 1] (0.99).
        thresholds: cost thresholds d on ``Σ_{t<H} γ^t c_t``, one per constraint.
        threads: threads of the MuJoCo rollout pool (None: 2 for 64 copies or more, else 0,
            the calling thread).
        engine: ``"mujoco"`` (``mujoco.rollout``) or, for ``safety-point-circle`` and
            ``safety-point-button``, ``"numpy"`` (their default): MuJoCo's equations of the
            Point stepped in numpy (:mod:`safemeta.tasks.safety_nav.point_engine`; for Button
            with the gremlins' welds in numpy and the steps where a contact is possible handed
            to ``mujoco.rollout``, :mod:`safemeta.tasks.safety_nav.button_engine`; both checked
            against MuJoCo). ``safety-car-circle-hazard`` has the MuJoCo engine only.
    """

    # every cost term is Safety-Gymnasium's constrain_indicator (0 or 1 per step; Button's
    # cost_sum is their maximum): the certificate's declared per-step bounds are [0, 1]
    indicator_costs = True

    splits = ("train", "test", "out-of-range")
    default_thresholds: tuple[float, ...] = ()
    default_horizon = 500
    robot = "point"
    task_class: type = TaskSpec
    engines: tuple[str, ...] = ("mujoco",)

    def __init__(
        self,
        *,
        horizon: int | None = None,
        gamma: float = 0.99,
        thresholds: Any = None,
        threads: int | None = None,
        engine: str | None = None,
    ):
        engine = self.engines[0] if engine is None else engine
        if engine not in self.engines:
            raise UserError(
                f"{self.name}: engine must be one of {list(self.engines)}, got {engine!r}"
            )
        self.engine = engine
        horizon = self.default_horizon if horizon is None else horizon
        family_settings(self, horizon, gamma, thresholds)
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 0
        ):
            raise UserError(f"threads must be a non-negative integer or None, got {threads!r}")
        self.threads = threads
        self.act_dim = 2
        self.action_low = -np.ones(2)
        self.action_high = np.ones(2)

    def _check_tasks(self, tasks: Sequence[TaskSpec]) -> list:
        tasks = list(tasks)
        if not tasks:
            raise UserError(f"{self.name}: make_batch_env needs at least one task")
        for t in tasks:
            if not isinstance(t, self.task_class):
                raise UserError(
                    f"{self.name} environments need {self.task_class.__name__} specs (from this "
                    f"family's sample_train / sample_test), got {type(t).__name__}"
                )
        return tasks

    def _build(self, tasks, envs_per_task, seed, batch):
        raise NotImplementedError

    def _env_kwargs(self) -> dict[str, Any]:
        """The family's options that every one of its environments takes."""
        return {"horizon": self.horizon, "threads": self.threads, "engine": self.engine}

    def make_env(self, task: TaskSpec, num_envs: int, seed: int | None = None):
        """``num_envs`` copies of ``task`` (see :mod:`safemeta.tasks.safety_nav.env`)."""
        return self._build([task], num_envs, seed, batch=False)

    def make_batch_env(self, tasks: Sequence[TaskSpec], envs_per_task: int, seed=None):
        """One env for many tasks: copies ``[i*E, (i+1)*E)`` run ``tasks[i]``; step for step equal
        to the base class's concatenation of ``make_env`` environments."""
        return self._build(tasks, envs_per_task, seed, batch=True)

    def info(self) -> dict[str, Any]:
        out = super().info()
        out["robot"] = self.robot
        return out


class _SafetyCircleFamily(_SafetyNavFamily):
    hazard_radius = HAZARD_RADIUS  # [m], drawn by the top-down picture
    with_hazards = False
    task_class = SGCircleTask

    def __init__(self, *, start_region: str = "stock", **common: Any):
        if start_region not in START_REGIONS:
            raise UserError(
                f"start_region must be one of {list(START_REGIONS)}, got {start_region!r}"
            )
        self.start_region = start_region
        super().__init__(**common)
        sensors = 12 if self.robot == "point" else 24
        self.obs_dim = sensors + 16 * (2 if self.with_hazards else 1)

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> SGCircleTask:
        import dataclasses

        task = sample_circle_task(rng, split, self.with_hazards)
        return dataclasses.replace(task, task_id=f"{split}-{index}")

    def _build(self, tasks, envs_per_task, seed, batch):
        from safemeta.tasks.safety_nav.env import SafetyCircleVecEnv

        tasks = self._check_tasks(tasks)
        if not self.with_hazards and any(t.hazards for t in tasks):
            raise UserError(f"{self.name} has no hazard cost; pass tasks without hazards")
        return SafetyCircleVecEnv(
            tasks,
            robot=self.robot,
            with_hazards=self.with_hazards,
            hazard_size=HAZARD_RADIUS,
            hazard_keepout=HAZARD_KEEPOUT,
            start_region=self.start_region,
            envs_per_task=envs_per_task,
            seed=seed,
            batch=batch,
            **self._env_kwargs(),
        )


class SafetyPointCircle(_SafetyCircleFamily):
    """Safety-Gymnasium's SafetyPointCircle1 (MuJoCo Point, Sigwalls), per-task R and w (p = 1).

    - **Reward** (Safety-Gymnasium): ``0.1 · ((−u·y + v·x)/r) / (1 + |r − R|)`` (body position,
      world velocity of the body origin after the step).
    - **Cost** ``wall``: 1 when ``|x| > w`` (``cost_out_of_boundary``). Threshold ``d = 10``.
    - **Observation** (28, float64): accelerometer, velocimeter, gyro, magnetometer (3 each, at
      the robot's site) and the circle lidar (16 bins, range 6, the origin). The walls are *not*
      observed (Safety-Gymnasium's ``Sigwalls.is_lidar_observed = False``).
    - **Action** (2, in [-1, 1]): forward motor and turning velocity servo of the MuJoCo Point
      (force limit 0.05: any |a₀| ≥ 0.05 pushes with the full force). One step = 10 × 0.002 s.
    - **Start**: at rest, uniform in ``[−min(0.8, w), min(0.8, w)] × [−0.8, 0.8]``, heading
      uniform (``start_region="widened"``: x within ±0.9 w). Horizon 500, γ = 0.99.
    - **Engine**: ``engine="numpy"`` (default: MuJoCo's equations of this floor-less Point in
      numpy, ≈ 10 times faster) or ``"mujoco"`` (``mujoco.rollout``).
    - **Varies per task**: R ~ U[1.0, 1.5] m, w = R·U[0.55, 0.75]; out-of-range R ~ U[1.5, 2.0].
    """

    name = "safety-point-circle"
    cost_names = ("wall",)
    default_thresholds = (10.0,)
    robot = "point"
    engines = ("numpy", "mujoco")


class SafetyCarCircleHazard(_SafetyCircleFamily):
    """Safety-Gymnasium's SafetyCarCircle1 (MuJoCo Car) plus 4–6 hazards per task (p = 2).

    - **Reward**: the Circle reward of ``safety-point-circle``.
    - **Costs** ``(wall, hazard)``: ``|x| > w``; within 0.15 m of a hazard centre (Safety-
      Gymnasium's hazard rule as an indicator). Thresholds ``d = (10, 3)``.
    - **Observation** (56, float64): accelerometer, velocimeter, gyro, magnetometer, the rear
      ball's angular velocity (3) and rotation matrix (9), circle lidar (16, range 6), hazard
      lidar (16, range 6).
    - **Action** (2, in [-1, 1]): left and right wheel motors (force limit 0.02). One step =
      10 × 0.004 s. Start, horizon and R, w as ``safety-point-circle``.
    - **Varies per task**: R, w and 4–6 hazard centres near the circle (radius 0.15 m; out-of-range
      R ~ U[1.5, 2.0] with 10–12 hazards), as ``sg-car-circle-hazard``. There is no stock
      Safety-Gymnasium Car-Circle-Hazard; the hazards are Safety-Gymnasium's ``Hazards`` added
      to CarCircle1 (as the adapter does).
    """

    name = "safety-car-circle-hazard"
    cost_names = ("wall", "hazard")
    default_thresholds = (10.0, 3.0)
    robot = "car"
    with_hazards = True


class SafetyPointButton(_SafetyNavFamily):
    """Safety-Gymnasium's SafetyPointButton1 (MuJoCo Point, buttons, hazards, gremlins; p = 1).

    - **Reward**: distance to the goal button gained in the step plus 1 on touching it; then a
      new goal button is drawn uniformly among the 4.
    - **Cost** ``cost`` (Safety-Gymnasium's ``cost_sum`` as an indicator): a wrong button touched
      (not during the 10 steps after a goal press), within 0.2 m of a hazard centre, or a
      gremlin touched. Threshold ``d = 10`` (as ``sg-point-button``).
    - **Observation** (76, float64): the Point's 4 sensors, then lidars (16 bins, range 3) of
      the buttons (zero for 10 steps after a press), the goal, the hazards and the gremlins.
    - **Start**: the task's start position, heading uniform; horizon 1,000 (Safety-Gymnasium's).
    - **Engine**: ``engine="numpy"`` (default: the Point's MuJoCo equations and the gremlins'
      welds in numpy, and ``mujoco.rollout`` on the smallest Button world that holds what a
      copy can touch for the copies where a contact is possible or a gremlin lifts off; ≈
      10 times faster) or ``"mujoco"`` (``mujoco.rollout``).
    - **Varies per task**: the layout drawn as Safety-Gymnasium draws its own (arena
      [−1.5, 1.5]², keepouts agent 0.4, buttons 0.2, hazards 0.18, gremlins 0.4): the start,
      4 buttons, 4–6 hazards (out-of-range 10–12) and 4 gremlin path centres; per episode the
      heading, the gremlins' rotations and the goal button.
    """

    hazard_radius = BUTTON_HAZARD_SIZE  # [m], drawn by the top-down picture

    name = "safety-point-button"
    cost_names = ("cost",)
    default_thresholds = (10.0,)
    default_horizon = 1000
    robot = "point"
    task_class = SGButtonTask
    engines = ("numpy", "mujoco")

    def __init__(self, **common: Any):
        super().__init__(**common)
        self.obs_dim = 12 + 4 * 16

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> SGButtonTask:
        import dataclasses

        return dataclasses.replace(sample_button_task(rng, split), task_id=f"{split}-{index}")

    def _build(self, tasks, envs_per_task, seed, batch):
        from safemeta.tasks.safety_nav.env import SafetyButtonVecEnv

        tasks = self._check_tasks(tasks)
        return SafetyButtonVecEnv(
            tasks,
            hazard_size=BUTTON_HAZARD_SIZE,
            envs_per_task=envs_per_task,
            seed=seed,
            batch=batch,
            **self._env_kwargs(),
        )


FAMILIES = (SafetyPointCircle, SafetyCarCircleHazard, SafetyPointButton)

for _cls in FAMILIES:
    register(_cls.name, _cls, overwrite=True)
del _cls

__all__ = ["FAMILIES", "SafetyCarCircleHazard", "SafetyPointButton", "SafetyPointCircle"]
