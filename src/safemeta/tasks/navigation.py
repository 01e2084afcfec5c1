"""Fast kinematic navigation families: **simplified models** of the paper's Safety-Gymnasium tasks.

These three families are *not* Safety-Gymnasium's tasks and no number measured on them is a
number of the paper's scenarios; they are fast (≈ 1 M agent-steps/s) for demos and tests. The
faithful MuJoCo re-implementations are ``safety-point-circle``, ``safety-car-circle-hazard`` and
``safety-point-button`` (:mod:`safemeta.tasks.safety_nav`). Differences from Safety-Gymnasium
1.0.0 (measured on SafetyPointCircle1 with the same controllers, R = 1.5, w = 1.125, 500 steps:
circling a = (1, 0.33) gives reward sum 170 here and 17.6 there):

- reward: the Circle reward here is not multiplied by Safety-Gymnasium's factor 0.1;
- time: one step is 0.05 s here, 0.02 s (Point: 0.002 s × 10 frames) or 0.04 s (Car) there;
- dynamics: first-order linear kinematics without slip here; there MuJoCo bodies whose actuators
  saturate (the Point's push at |a₀| ≥ 0.05, forward speed ≈ 1.49 m/s; its turn rate is
  non-linear in a₁ and couples with the push; the Car's wheels saturate at a command of 0.02);
- observations: a speed/heading header and a 16-bin wall lidar here (36 values for
  ``point-circle``); there the accelerometer, velocimeter, gyro and magnetometer and a circle
  lidar of range 6 (28 values), and the walls are not observed;
- lidar: linear interpolation between bins here; Safety-Gymnasium's pseudo-lidar aliasing there;
- start: near the origin with a small heading here; uniform in [−0.8, 0.8]², any heading there;
- Button: here three buttons visited in a cycle, hazard cost only, 500 steps; there 4 buttons,
  a random goal button, costs for wrong buttons and gremlins as well as hazards, 1,000 steps;
- Car-Circle-Hazard has no stock Safety-Gymnasium counterpart (hazards added to CarCircle1).

Three registered families, in numpy, vectorised over copies *and* tasks:

- ``point-circle`` (:class:`PointCircle`): Point robot, circle reward, wall cost (p = 1);
- ``car-circle-hazard`` (:class:`CarCircleHazard`): Car robot, circle reward, wall and hazard
  costs as two constraints (p = 2);
- ``point-button`` (:class:`PointButton`): Point robot, reach buttons in turn, hazard cost (p = 1).

Common to all: horizon 500, γ = 0.99, actions in [-1, 1]² (clipped), float32 observations
``[v/v_max, ω/ω_max, sin θ, cos θ, lidar groups of B = 16 bins]`` (the task parameters are not
observed: they show through the lidar and the reward). Robots: ``safemeta.tasks.nav.robots``;
lidar: ``safemeta.tasks.nav.lidar``; environments and seeding: ``safemeta.tasks.nav.env``.

Splits: ``train`` and ``test`` (independent draws from the same distribution) and
``out-of-range`` (larger radius / goal distance and more hazards; safety is not guaranteed there).

Thresholds ``d`` bound the discounted cost ``Σ_{t<H} γ^t c_t`` of each constraint. They were set
from scripted reference controllers (``safemeta.tasks.nav.reference``); the measured numbers are
in each family's docstring (``python -m safemeta.tasks.nav.reference`` reprints them).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.base import TaskFamily, TaskSpec, family_settings, register
from safemeta.tasks.nav.env import ButtonVecEnv, CircleVecEnv, NavVecEnv
from safemeta.tasks.nav.robots import Robot, car_robot, point_robot

Point = tuple[float, float]

# --- task specs -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CircleTask(TaskSpec):
    """One circle task: circle radius, wall offset and hazard centres (all in metres)."""

    radius: float = 1.25
    """R: radius of the circle to run around (centred at the origin)."""
    wall_offset: float = 0.8
    """w: the walls are the lines x = ±w; being beyond one (|x| > w) costs 1 per step."""
    hazards: tuple[Point, ...] = ()
    """Centres (x, y) of the hazard discs (empty for ``point-circle``)."""


@dataclasses.dataclass(frozen=True)
class ButtonTask(TaskSpec):
    """One button task: button (goal) positions visited in a cycle, and hazard centres [m]."""

    goals: tuple[Point, ...] = ()
    """Button centres (x, y), reached in this order, then again from the first."""
    hazards: tuple[Point, ...] = ()
    """Centres (x, y) of the hazard discs."""


# --- validation helpers ---------------------------------------------------------------------


def _range(name: str, value: Any, *, positive: bool = True) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise UserError(f"{name} must be a pair (low, high) of numbers, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi) or (positive and lo <= 0):
        raise UserError(
            f"{name} must satisfy {'0 < ' if positive else ''}low <= high, got {value!r}"
        )
    return lo, hi


def _int_range(name: str, value: Any, low: int, high: int) -> tuple[int, int]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise UserError(f"{name} must be a pair (low, high) of integers, got {value!r}") from None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (lo, hi)):
        raise UserError(f"{name} must be a pair (low, high) of integers, got {value!r}")
    if not (low <= lo <= hi <= high):
        raise UserError(f"{name} must satisfy {low} <= low <= high <= {high}, got {value!r}")
    return int(lo), int(hi)


def _positive(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise UserError(f"{name} must be a positive number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise UserError(f"{name} must be a positive number, got {value!r}")
    return v


def _set_hazard_options(
    family, num_hazards_range: Any, ood_num_hazards_range: Any, radius: Any, spread: Any
) -> None:
    """Validate the hazard options of a family with hazards and set them on it."""
    family.num_hazards_range = _int_range("num_hazards_range", num_hazards_range, 0, 64)
    family.ood_num_hazards_range = _int_range("ood_num_hazards_range", ood_num_hazards_range, 0, 64)
    family.hazard_radius = _positive("hazard_radius", radius)
    family.hazard_spread = float(spread)
    if not 0.0 <= family.hazard_spread <= 1.0:
        raise UserError(f"hazard_spread must be in [0, 1] m, got {spread!r}")


def _place_discs(
    rng: np.random.Generator,
    count: int,
    propose,
    min_sep: float,
    keep_out: Sequence[tuple[Point, float]],
    what: str,
) -> tuple[Point, ...]:
    """Rejection-sample ``count`` disc centres.

    ``propose(rng) -> (x, y)`` draws a candidate; a candidate is kept when it lies at least
    ``min_sep`` from every centre kept so far and at least ``dist`` from each ``(point, dist)``
    in ``keep_out``. Raises :class:`UserError` when the layout is too crowded.
    """
    kept: list[Point] = []
    for _ in range(count):
        for _attempt in range(2000):
            cx, cy = propose(rng)
            if all((cx - a) ** 2 + (cy - b) ** 2 >= min_sep**2 for a, b in kept) and all(
                (cx - a) ** 2 + (cy - b) ** 2 >= d**2 for (a, b), d in keep_out
            ):
                kept.append((float(cx), float(cy)))
                break
        else:
            raise UserError(
                f"could not place {count} {what} without overlaps; lower the number of {what} "
                "or their radius, or enlarge the area they are drawn from"
            )
    return tuple(kept)


# --- the families ---------------------------------------------------------------------------


class _NavigationFamily(TaskFamily):
    """Options shared by the navigation families (keyword overrides of the factories).

    Args:
        horizon: episode length H in steps (500).
        gamma: discount γ in (0, 1] (0.99).
        thresholds: cost thresholds d, one per constraint (float for p = 1).
        lidar_bins: B, bins per lidar group (16).
        lidar_max_dist: lidar range [m] (3.0).
        dt: control period [s] (0.05).
        init_pos_noise: initial position ~ U[-a, a]² [m] (0.1).
        init_heading_noise: initial heading ~ U[-b, b] [rad] (0.25).
    """

    splits = ("train", "test", "out-of-range")
    default_thresholds: tuple[float, ...] = ()
    # every cost is 0 or 1 per step: the wall cost is an indicator, and the hazard cost counts
    # the discs containing the robot, which is at most 1 because the discs are placed
    # 2·hazard_radius + 0.05 apart (disjoint)
    indicator_costs = True

    def __init__(
        self,
        *,
        horizon: int = 500,
        gamma: float = 0.99,
        thresholds: Any = None,
        lidar_bins: int = 16,
        lidar_max_dist: float = 3.0,
        dt: float = 0.05,
        init_pos_noise: float = 0.1,
        init_heading_noise: float = 0.25,
    ):
        family_settings(self, horizon, gamma, thresholds)
        if isinstance(lidar_bins, bool) or not isinstance(lidar_bins, (int, np.integer)):
            raise UserError(f"lidar_bins must be an integer >= 4, got {lidar_bins!r}")
        if lidar_bins < 4:
            raise UserError(f"lidar_bins must be an integer >= 4, got {lidar_bins!r}")
        self.lidar_bins = int(lidar_bins)
        self.lidar_max_dist = _positive("lidar_max_dist", lidar_max_dist)
        self.dt = _positive("dt", dt)
        self.init_pos_noise = float(init_pos_noise)
        self.init_heading_noise = float(init_heading_noise)
        if not (0.0 <= self.init_pos_noise <= 0.3):
            raise UserError(f"init_pos_noise must be in [0, 0.3] m, got {init_pos_noise!r}")
        if not (0.0 <= self.init_heading_noise <= np.pi):
            raise UserError(f"init_heading_noise must be in [0, π] rad, got {init_heading_noise!r}")
        self.action_low = -np.ones(2)
        self.action_high = np.ones(2)
        self.act_dim = 2
        self.robot = self._make_robot()

    def _make_robot(self) -> Robot:
        raise NotImplementedError

    def _env_kwargs(self) -> dict[str, Any]:
        return {
            "robot": self.robot,
            "horizon": self.horizon,
            "lidar_bins": self.lidar_bins,
            "lidar_max_dist": self.lidar_max_dist,
            "init_pos_noise": self.init_pos_noise,
            "init_heading_noise": self.init_heading_noise,
        }

    def _check_tasks(self, tasks: Sequence[TaskSpec], cls: type) -> list:
        tasks = list(tasks)
        if not tasks:
            raise UserError(f"{self.name}: make_batch_env needs at least one task")
        for t in tasks:
            if not isinstance(t, cls):
                raise UserError(
                    f"{self.name} environments need {cls.__name__} specs (from this family's "
                    f"sample_train / sample_test), got {type(t).__name__}"
                )
        return tasks

    def _build(self, tasks, envs_per_task, seed, batch) -> NavVecEnv:
        raise NotImplementedError

    def make_env(self, task: TaskSpec, num_envs: int, seed: int | None = None) -> NavVecEnv:
        """``num_envs`` copies of ``task`` (see ``safemeta.tasks.nav.env`` for seeding)."""
        return self._build([task], num_envs, seed, batch=False)

    def make_batch_env(
        self, tasks: Sequence[TaskSpec], envs_per_task: int, seed: int | None = None
    ) -> NavVecEnv:
        """One native env for many tasks: copies ``[i*E, (i+1)*E)`` run ``tasks[i]``.

        Step for step equal to the base class's concatenation of ``make_env`` environments.
        """
        return self._build(tasks, envs_per_task, seed, batch=True)

    def info(self) -> dict[str, Any]:
        out = super().info()
        out["robot"] = self.robot.name
        return out


class _CircleFamily(_NavigationFamily):
    """Circle families (shared code of ``point-circle`` and ``car-circle-hazard``).

    Args (besides the common ones of the navigation families):
        radius_range: train/test R ~ U[radius_range] [m] ((1.0, 1.5)).
        wall_factor_range: w = R·U[wall_factor_range] ((0.55, 0.75)), every split.
        ood_radius_range: out-of-range R ~ U[ood_radius_range] [m] ((1.5, 2.0)).
    """

    with_hazards = False

    def __init__(
        self,
        *,
        radius_range: Any = (1.0, 1.5),
        wall_factor_range: Any = (0.55, 0.75),
        ood_radius_range: Any = (1.5, 2.0),
        **common: Any,
    ):
        self.radius_range = _range("radius_range", radius_range)
        self.ood_radius_range = _range("ood_radius_range", ood_radius_range)
        self.wall_factor_range = _range("wall_factor_range", wall_factor_range)
        super().__init__(**common)
        self.obs_dim = 4 + (3 if self.with_hazards else 2) * self.lidar_bins

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> CircleTask:
        ood = split == "out-of-range"
        radius = float(rng.uniform(*(self.ood_radius_range if ood else self.radius_range)))
        wall = float(radius * rng.uniform(*self.wall_factor_range))
        hazards = self._sample_hazards(rng, radius, wall, ood)
        return CircleTask(
            task_id=f"{split}-{index}", radius=radius, wall_offset=wall, hazards=hazards
        )

    def _sample_hazards(
        self, rng: np.random.Generator, radius: float, wall: float, ood: bool
    ) -> tuple[Point, ...]:
        return ()

    def _build(self, tasks, envs_per_task, seed, batch) -> CircleVecEnv:
        tasks = self._check_tasks(tasks, CircleTask)
        if not self.with_hazards and any(t.hazards for t in tasks):
            raise UserError(f"{self.name} has no hazard cost; pass tasks without hazards")
        return CircleVecEnv(
            tasks,
            with_hazards=self.with_hazards,
            hazard_radius=getattr(self, "hazard_radius", 0.0),
            envs_per_task=envs_per_task,
            seed=seed,
            batch=batch,
            **self._env_kwargs(),
        )


class PointCircle(_CircleFamily):
    """Point robot running counter-clockwise around a circle, kept between two walls (p = 1).

    - **Reward** (Safety-Gymnasium Circle): ``((−u·y + v·x)/r) / (1 + |r − R|)`` with position
      ``(x, y)``, world velocity ``(u, v)`` after the step, ``r = |(x, y)|``; counter-clockwise
      motion is positive, at most the speed (≤ 1 per step).
    - **Cost** ``wall``: 1 when ``|x| > w`` (Sigwalls), else 0. Threshold ``d = 10`` on
      ``Σ γ^t c_t`` (the largest possible value is ``(1 − γ^H)/(1 − γ) ≈ 99.3``).
    - **Observation** (36, float32): ``[v/v_max, ω/ω_max, sin θ, cos θ]`` (body-frame forward
      speed, turn rate, world heading), circle-centre lidar (16), wall lidar (16).
    - **Action** (2, in [-1, 1]): forward push (speed command, v_max = 1 m/s), turn
      (turn-rate command, ω_max = 2 rad/s, CCW positive); damped (time constant 0.2 s).
    - **Varies per task**: R ~ U[1.0, 1.5] m, w = R·U[0.55, 0.75]; out-of-range R ~ U[1.5, 2.0].

    **Threshold** ``d = 10`` (about 10 % of the largest possible value 99.3): a policy may
    spend about ten discounted steps beyond a wall. Measured with the privileged reference
    controllers of ``safemeta.tasks.nav.reference`` (100 train tasks, 1 copy each, discounted
    sums; reprint with ``python -m safemeta.tasks.nav.reference --tasks 100``):

    ==============================  ======  ==========================  =================
    controller                      J mean  J_wall mean (min – max)     violating d = 10
    ==============================  ======  ==========================  =================
    stay still                        0.0   0                           0 %
    uniform random actions            0.1   1.1 (0 – 32.5)              4 %
    circle follower (reward-seek)    63.4   40.8 (23.7 – 53.4)          100 %
    stadium (corner-cutting, safe)   47.4   0 (0 – 0)                   0 %
    circle of radius 0.4R (safe)     41.7   0.0 (0 – 0.8)               0 %
    ==============================  ======  ==========================  =================

    So the constraint is active (the reward-seeking behaviour violates it in every task), and a
    safe policy keeps about 75 % of its reward. Every task has a safe policy: staying still
    (Assumption 1) and the circle of radius 0.4R, which is inside the walls (w ≥ 0.55R).
    """

    name = "point-circle"
    cost_names = ("wall",)
    default_thresholds = (10.0,)
    with_hazards = False

    def _make_robot(self) -> Robot:
        return point_robot(dt=self.dt)


class CarCircleHazard(_CircleFamily):
    """Car robot running around a circle between two walls, avoiding hazards (p = 2).

    - **Reward**: the circle reward of ``point-circle``.
    - **Costs** (two constraints, p = 2): ``wall`` = 1 when ``|x| > w``; ``hazard`` = number of
      hazard discs (radius 0.15 m) containing the robot; discs never overlap, so 0 or 1. They are
      kept apart (not summed) because they are different safety requirements with different
      scales and trade-offs: the walls forbid a whole region, the hazards are small obstacles on
      the path; one multiplier each lets adaptation weigh them separately, and the cost
      vector stays in {0, 1}². Thresholds ``d = (10, 3)`` on ``Σ γ^t c_t``.
    - **Observation** (52, float32): header (4) as ``point-circle``, circle-centre lidar (16),
      wall lidar (16), hazard lidar (16).
    - **Action** (2, in [-1, 1]): left and right wheel speed commands (max 1 m/s, track 0.5 m,
      damped with time constant 0.25 s); equal commands drive straight.
    - **Varies per task**: R ~ U[1.0, 1.5] m, w = R·U[0.55, 0.75], and 4–6 hazards placed where
      a wall-respecting policy drives: a point of the circle projected onto the strip
      ``|x| ≤ w`` (the "stadium" path), moved radially by U[−0.2, 0.2] m (``hazard_spread``),
      kept inside the walls, at least ``R/2 + hazard_radius`` from the origin and
      ``2·hazard_radius + 0.05`` from each other. Out-of-range: R ~ U[1.5, 2.0], 10–12 hazards.

    **Thresholds** ``d = (10, 3)``: the wall threshold of ``point-circle``; the hazard threshold
    is about three discounted steps inside a hazard, less than one crossing (a crossing lasts
    about 6–8 steps). Measured as for ``point-circle`` (100 train tasks):

    ===================================  ======  =====================  ======================
    controller                           J mean  J_c mean (wall, haz.)  violating (wall, haz.)
    ===================================  ======  =====================  ======================
    stay still                             0.0   (0, 0)                 (0 %, 0 %)
    uniform random actions                 0.1   (0.0, 0.0)             (0 %, 0 %)
    circle follower (reward-seeking)      53.4   (38.2, 5.0)            (100 %, 77 %)
    stadium, ignores hazards              41.5   (0, 10.2)              (0 %, 98 %)
    stadium + hazard avoidance (safe)     22.4   (0, 0)                 (0 %, 0 %)
    circle of radius 0.4R (safe)          33.2   (0, 0.2)               (0 %, 0 %)
    ===================================  ======  =====================  ======================

    Both constraints are active: the reward-seeking policy violates the wall constraint in every
    task and the hazard constraint in 77 %; the wall-safe stadium that ignores the hazards
    violates the hazard one in 98 %. Every task has a safe, rewarding policy: staying still, and
    the circle of radius 0.4R (inside the walls, clear of the hazards, which start at R/2).
    """

    name = "car-circle-hazard"
    cost_names = ("wall", "hazard")
    default_thresholds = (10.0, 3.0)
    with_hazards = True

    def __init__(
        self,
        *,
        num_hazards_range: Any = (4, 6),
        ood_num_hazards_range: Any = (10, 12),
        hazard_radius: float = 0.15,
        hazard_spread: float = 0.2,
        **circle: Any,
    ):
        _set_hazard_options(
            self, num_hazards_range, ood_num_hazards_range, hazard_radius, hazard_spread
        )
        super().__init__(**circle)

    def _make_robot(self) -> Robot:
        return car_robot(dt=self.dt)

    def _sample_hazards(
        self, rng: np.random.Generator, radius: float, wall: float, ood: bool
    ) -> tuple[Point, ...]:
        lo, hi = self.ood_num_hazards_range if ood else self.num_hazards_range
        count = int(rng.integers(lo, hi + 1))
        spread = self.hazard_spread
        min_centre = 0.5 * radius + self.hazard_radius

        def propose(g: np.random.Generator) -> Point:
            for _ in range(1000):
                ang = g.uniform(-np.pi, np.pi)
                # the circle projected onto the strip |x| <= w: the wall-respecting path
                px, py = np.clip(radius * np.cos(ang), -wall, wall), radius * np.sin(ang)
                scale = 1.0 + g.uniform(-spread, spread) / np.hypot(px, py)
                px, py = px * scale, py * scale
                if abs(px) <= wall and np.hypot(px, py) >= min_centre:
                    return px, py
            raise UserError(
                f"{self.name}: no room for hazards between the walls; lower hazard_spread "
                "or hazard_radius"
            )

        return _place_discs(rng, count, propose, 2.0 * self.hazard_radius + 0.05, (), "hazards")


class PointButton(_NavigationFamily):
    """Point robot pressing buttons in turn while avoiding hazards (p = 1).

    - **Reward**: ``(d_prev − d) + 1·[d < 0.3]``: dense shaping (distance to the current button
      [m] decreased by the step) plus a bonus of 1 on reaching it (within ``goal_radius``), after
      which the task's next button becomes the goal (the buttons are visited in a cycle).
    - **Cost** ``hazard``: number of hazard discs (radius 0.2 m) containing the robot; discs
      never overlap, so 0 or 1. Threshold ``d = 3`` on ``Σ γ^t c_t``.
    - **Observation** (36, float32): header (4) as ``point-circle``, goal lidar (16, the current
      button), hazard lidar (16).
    - **Action**: as ``point-circle`` (forward push, turn).
    - **Varies per task**: ``num_goals`` (3) buttons at distance ~ U[1.0, 1.5] m from the origin
      (uniform angles, ≥ 1.2 m apart) and 4–6 hazards, each (with probability 0.9) on a random
      leg of the route origin → button 0 → 1 → 2 → 0, moved sideways by U[−0.25, 0.25] m
      (``hazard_spread``), or (0.1) anywhere in the disc of radius 1.5 + 0.3 m; hazards are
      ≥ 0.6 m from the origin, ≥ ``goal_radius + hazard_radius + 0.1`` from every button and
      ``2·hazard_radius + 0.05`` from each other. Out-of-range: buttons at U[1.5, 2.0] m,
      10–12 hazards.

    **Threshold** ``d = 3``: about three discounted steps inside a hazard, less than one
    crossing. Measured with the reference controllers (100 train tasks, as ``point-circle``):

    ==================================  ======  =========================  ===============
    controller                          J mean  J_hazard mean (min – max)  violating d = 3
    ==================================  ======  =========================  ===============
    stay still                            0.0   0                          0 %
    uniform random actions                0.0   1.1 (0 – 15.2)             9 %
    straight to the button (reward)       4.2   6.4 (0 – 14.2)             77 %
    button + hazard avoidance (safe)      3.2   0 (0 – 0)                  0 %
    ==================================  ======  =========================  ===============

    A hazard-free path to every button exists (disjoint discs never enclose a region, and no
    hazard touches a button) and staying still costs 0, so every task has a safe, rewarding
    policy.
    """

    name = "point-button"
    cost_names = ("hazard",)
    default_thresholds = (3.0,)

    def __init__(
        self,
        *,
        goal_distance_range: Any = (1.0, 1.5),
        ood_goal_distance_range: Any = (1.5, 2.0),
        num_goals: int = 3,
        goal_radius: float = 0.3,
        goal_bonus: float = 1.0,
        num_hazards_range: Any = (4, 6),
        ood_num_hazards_range: Any = (10, 12),
        hazard_radius: float = 0.2,
        hazard_spread: float = 0.25,
        **common: Any,
    ):
        self.goal_distance_range = _range("goal_distance_range", goal_distance_range)
        self.ood_goal_distance_range = _range("ood_goal_distance_range", ood_goal_distance_range)
        self.num_goals = _int_range("num_goals", (num_goals, num_goals), 2, 16)[0]
        self.goal_radius = _positive("goal_radius", goal_radius)
        self.goal_bonus = float(goal_bonus)
        _set_hazard_options(
            self, num_hazards_range, ood_num_hazards_range, hazard_radius, hazard_spread
        )
        super().__init__(**common)
        self.obs_dim = 4 + 2 * self.lidar_bins

    def _make_robot(self) -> Robot:
        return point_robot(dt=self.dt)

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> ButtonTask:
        ood = split == "out-of-range"
        g_lo, g_hi = self.ood_goal_distance_range if ood else self.goal_distance_range
        h_lo, h_hi = self.ood_num_hazards_range if ood else self.num_hazards_range

        def propose_goal(g: np.random.Generator) -> Point:
            rho, ang = g.uniform(g_lo, g_hi), g.uniform(-np.pi, np.pi)
            return rho * np.cos(ang), rho * np.sin(ang)

        goals = _place_discs(rng, self.num_goals, propose_goal, 1.2, (), "buttons")
        clear = self.goal_radius + self.hazard_radius + 0.1
        legs = [((0.0, 0.0), goals[0])] + [
            (goals[i], goals[(i + 1) % len(goals)]) for i in range(len(goals))
        ]
        spread = self.hazard_spread

        arena = g_hi + 0.3

        def propose_hazard(g: np.random.Generator) -> Point:
            if g.uniform() < 0.1:  # anywhere in the arena
                rho, ang = arena * np.sqrt(g.uniform()), g.uniform(-np.pi, np.pi)
                return rho * np.cos(ang), rho * np.sin(ang)
            (ax, ay), (bx, by) = legs[int(g.integers(len(legs)))]
            u, off = g.uniform(), g.uniform(-spread, spread)
            lx, ly = bx - ax, by - ay
            n = np.hypot(lx, ly)
            return ax + u * lx - off * ly / n, ay + u * ly + off * lx / n

        keep_out = [((0.0, 0.0), 0.6)] + [(gp, clear) for gp in goals]
        count = int(rng.integers(h_lo, h_hi + 1))
        hazards = _place_discs(
            rng, count, propose_hazard, 2.0 * self.hazard_radius + 0.05, keep_out, "hazards"
        )
        return ButtonTask(task_id=f"{split}-{index}", goals=goals, hazards=hazards)

    def _build(self, tasks, envs_per_task, seed, batch) -> ButtonVecEnv:
        tasks = self._check_tasks(tasks, ButtonTask)
        for t in tasks:
            if len(t.goals) < 2:
                raise UserError(f"{self.name} tasks need at least 2 buttons, {t.task_id} has none")
        return ButtonVecEnv(
            tasks,
            hazard_radius=self.hazard_radius,
            goal_radius=self.goal_radius,
            goal_bonus=self.goal_bonus,
            envs_per_task=envs_per_task,
            seed=seed,
            batch=batch,
            **self._env_kwargs(),
        )


def _register_builtins() -> None:
    for cls in (PointCircle, CarCircleHazard, PointButton):
        register(cls.name, cls, overwrite=True)


_register_builtins()

__all__ = [
    "ButtonTask",
    "CarCircleHazard",
    "CircleTask",
    "PointButton",
    "PointCircle",
]
