"""MuJoCo locomotion task families (the paper's Gym/MuJoCo scenarios), gymnasium >= 1.0 + mujoco.

Registered names and what varies per task (train and test splits draw from the same distribution
with separate random streams; see :meth:`TaskFamily.sample`):

==================== ================================ =========== ============================
name                 task parameter                   robot       gymnasium class
==================== ================================ =========== ============================
``half-cheetah-vel`` goal velocity v ~ U(0, 2) m/s    HalfCheetah ``HalfCheetah-v5``
``hopper-vel``       goal velocity v ~ U(0, 1) m/s    Hopper      ``Hopper-v5``
``swimmer-vel``      goal velocity v ~ U(0, 1) m/s    Swimmer     ``Swimmer-v5``
``humanoid-dir``     goal direction θ ~ U(0, 0.9) rad Humanoid    ``Humanoid-v5``
``ant-dir``          goal direction θ ~ U(0, 2π) rad  Ant         ``Ant-v5``
==================== ================================ =========== ============================

``ant-dir`` is not in the paper; it is the usual meta-RL direction task, with θ uniform on the
whole circle by default or ``directions="forward-backward"`` (θ ∈ {0, π}, each with probability
1/2, as in MAML's ant-dir).

**Reward** per step (``a`` is the clipped action, ``v_x``/``v_y`` the velocity in m/s measured the
way gymnasium does: position change over one control step ``dt`` of the root (Half-Cheetah,
Hopper, Swimmer), of the mass centre (Humanoid) or of the torso (Ant)):

- goal velocity: ``r = -|v_x - v| + h * healthy - w_ctrl * Σ_i a_i²``
- goal direction: ``r = w_fwd (v_x cos θ + v_y sin θ) + h * healthy - w_ctrl * Σ_i a_i²``

with ``healthy ∈ {0, 1}`` gymnasium's health test after the step, and per robot
(Half-Cheetah, Swimmer: ``h = w_ctrl = 0``; Hopper: ``h = 1``, ``w_ctrl = 1e-3``; Humanoid:
``w_fwd = 1.25``, ``h = 5``, ``w_ctrl = 0.1``; Ant: ``w_fwd = 1``, ``h = 1``, ``w_ctrl = 0.5``;
gymnasium's contact costs are not part of the reward).

**Costs** (``cost=`` option; p = 1, or 2 for ``"energy+velocity"`` in that order):

- ``"energy"`` (default), control energy: ``c = w_E Σ_i a_i²`` with ``w_E`` = gymnasium v5's own
  ``ctrl_cost_weight`` times the benchmark table's factor: Half-Cheetah ``0.1`` (0.1 × 1),
  Hopper ``0.1`` (1e-3 × 100), Swimmer ``0.01`` (1e-4 × 100), Humanoid ``0.1`` (0.1 × 1),
  Ant ``0.5`` (0.5 × 1). Override with ``energy_weight=``.
- ``"velocity"``, Safety-Gymnasium v1's velocity constraint: ``c = 1[v_x > v_max]`` for
  Half-Cheetah (``v_max = 3.2096``), Hopper (``0.7402``) and Swimmer (``0.2282``);
  ``c = 1[sqrt(v_x² + v_y²) > v_max]`` for Humanoid (``1.4149``) and Ant (``2.6222``).

**Thresholds** d (on the discounted sum with γ = 0.99 over the horizon of 200 steps, the same d for
either cost unless ``thresholds=`` is given): Half-Cheetah 10, Hopper 5, Swimmer 5, Humanoid 20,
Ant 20 (our choice). For reference, Σ_{t<200} γ^t ≈ 86.6, so the energy constraint binds only
where a policy can exceed d / 86.6 per step: Half-Cheetah (uniform random actions: 0.2 per step,
J_c ≈ 17 > 10), Hopper (random: 0.1 per step while it stays up), Ant (random: 1.3 per step).
It never binds for Swimmer at the table's values (at most 0.01 · 2 = 0.02 per step, J_c ≤ 1.73 <
5) and barely for Humanoid (at most 0.1 · 17 · 0.4² = 0.27 per step, J_c ≤ 23.6, with every
joint saturated for 200 steps); pass ``energy_weight=`` or ``thresholds=`` to make them bind, or
use ``cost="velocity"``.

**Episodes**: horizon 200 (``truncated`` at step 200). Hopper, Humanoid and Ant terminate when
unhealthy (gymnasium's rule); after a copy returns ``terminated`` or ``truncated`` it is no longer
simulated: it repeats its last observation with zero reward and cost until ``reset``.

Observations are gymnasium v5's defaults (float64; x/y positions excluded). Nothing here imports
gymnasium or mujoco at module level; making an environment without them raises
:class:`~safemeta.errors.MissingExtraError` naming the ``mujoco`` extra. MuJoCo's warnings go to the
``safemeta.mujoco`` logger instead of a ``MUJOCO_LOG.TXT`` in the working directory.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import MissingExtraError, UserError
from safemeta.tasks.base import TaskFamily, TaskSpec, register

__all__ = [
    "AntDir",
    "GoalDirectionTask",
    "GoalVelocityTask",
    "HalfCheetahVel",
    "HopperVel",
    "HumanoidDir",
    "LocomotionFamily",
    "LocomotionVecEnv",
    "SwimmerVel",
]

COST_OPTIONS = ("energy", "velocity", "energy+velocity")
_LOG = logging.getLogger("safemeta.mujoco")


@dataclasses.dataclass(frozen=True)
class GoalVelocityTask(TaskSpec):
    """A goal-velocity task: run forward at ``goal_velocity`` (m/s)."""

    goal_velocity: float = 0.0


@dataclasses.dataclass(frozen=True)
class GoalDirectionTask(TaskSpec):
    """A goal-direction task: run in direction ``direction`` (θ, radians from the +x axis)."""

    direction: float = 0.0


@dataclasses.dataclass(frozen=True)
class _Robot:
    """Everything a locomotion family needs to know about one gymnasium MuJoCo robot."""

    module: str  # gymnasium module holding the v5 class
    cls: str
    obs_dim: int
    act_dim: int
    action_bound: float  # actions lie in [-bound, bound]^act_dim
    task_kind: str  # "velocity" or "direction"
    task_range: tuple[float, float]
    forward_weight: float  # w_fwd (direction tasks)
    healthy_reward: float  # h
    ctrl_weight: float  # w_ctrl in the reward
    energy_weight: float  # w_E in the energy cost
    velocity_limit: float  # Safety-Gymnasium v1 threshold (m/s)
    speed_cost: bool  # velocity cost on the planar speed (True) or on v_x (False)
    threshold: float  # d
    position: str  # whose position change gives the velocity: root-x, root-xy, torso, mass-center
    env_kwargs: tuple[tuple[str, Any], ...] = ()


_ROBOTS: dict[str, _Robot] = {
    "half-cheetah-vel": _Robot(
        "gymnasium.envs.mujoco.half_cheetah_v5", "HalfCheetahEnv", 17, 6, 1.0,
        "velocity", (0.0, 2.0), 1.0, 0.0, 0.0, 0.1, 3.2096, False, 10.0, "root-x",
    ),
    "hopper-vel": _Robot(
        "gymnasium.envs.mujoco.hopper_v5", "HopperEnv", 11, 3, 1.0,
        "velocity", (0.0, 1.0), 1.0, 1.0, 1e-3, 0.1, 0.7402, False, 5.0, "root-x",
    ),
    "swimmer-vel": _Robot(
        "gymnasium.envs.mujoco.swimmer_v5", "SwimmerEnv", 8, 2, 1.0,
        "velocity", (0.0, 1.0), 1.0, 0.0, 0.0, 0.01, 0.2282, False, 5.0, "root-xy",
    ),
    "humanoid-dir": _Robot(
        "gymnasium.envs.mujoco.humanoid_v5", "HumanoidEnv", 348, 17, 0.4,
        "direction", (0.0, 0.9), 1.25, 5.0, 0.1, 0.1, 1.4149, True, 20.0, "mass-center",
    ),
    "ant-dir": _Robot(
        "gymnasium.envs.mujoco.ant_v5", "AntEnv", 105, 8, 1.0,
        "direction", (0.0, 2.0 * math.pi), 1.0, 1.0, 0.5, 0.5, 2.6222, True, 20.0, "torso",
    ),
}  # fmt: skip


# --- lazy imports and MuJoCo's log ----------------------------------------------------------
def _on_mujoco_warning(message: str) -> None:
    text = str(message).strip()
    # Compile-time deprecation notes from gymnasium's XML files are noise for users.
    _LOG.log(logging.DEBUG if "deprecated" in text else logging.WARNING, "MuJoCo: %s", text)


def _route_mujoco_warnings(mujoco: Any) -> None:
    """Send MuJoCo's warnings to the ``safemeta.mujoco`` logger instead of ``MUJOCO_LOG.TXT``.

    MuJoCo's default warning handler appends to ``MUJOCO_LOG.TXT`` in the current directory (it
    does so for a deprecation note at every HalfCheetah compile). The handler is process-wide; it
    is installed when the first locomotion environment is made, and never replaces a handler
    that someone else installed.
    """
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_on_mujoco_warning)


def _env_class(robot: _Robot) -> type:
    """The gymnasium v5 environment class of ``robot``, importing gymnasium and mujoco lazily."""
    hint = "install it with: pip install 'safemeta[mujoco]'"
    try:
        gymnasium = importlib.import_module("gymnasium")
        mujoco = importlib.import_module("mujoco")
    except ImportError as exc:
        raise MissingExtraError(
            f"the MuJoCo locomotion tasks need gymnasium >= 1.0 and mujoco ({exc}); {hint}"
        ) from exc
    major = int(str(gymnasium.__version__).split(".")[0])
    if major < 1:
        raise MissingExtraError(
            f"the MuJoCo locomotion tasks need gymnasium >= 1.0, found {gymnasium.__version__} "
            "(the Python 3.10 Safety-Gymnasium environment pins gymnasium 0.28, so only the sg-* "
            f"families run there); {hint}"
        )
    _route_mujoco_warnings(mujoco)
    try:
        module = importlib.import_module(robot.module)
    except ImportError as exc:
        raise MissingExtraError(
            f"gymnasium's MuJoCo environments could not be imported ({exc}); {hint} "
            "(gymnasium's MuJoCo environments also need the 'imageio' package)"
        ) from exc
    return getattr(module, robot.cls)


# --- the vectorised environment ------------------------------------------------------------
class LocomotionVecEnv:
    """``N`` gymnasium MuJoCo environments, one per copy, stepped in a loop (see the module doc).

    Copy ``i`` runs the task parameter ``params[i]`` (goal velocity in m/s, or direction in rad).
    ``reset(seed)`` seeds copy ``i`` with ``int_seed(seed, "copy", i)``; with ``envs_per_task = E``
    (a batch environment, from ``make_batch_env``) copy ``e`` of task block ``k`` is seeded with
    ``int_seed(int_seed(seed, "concat", k), "copy", e)``, as ``ConcatVecEnv`` of per-task
    environments would do (so that samplers that split the tasks over workers give the same
    episodes). ``reset(None)`` continues each copy's stream, except the very first reset, which
    uses the construction ``seed`` (0 when None), so an environment is deterministic unless told
    otherwise.

    ``step(actions)``: actions ``(N, act_dim)`` (clipped to the bounds) ->
    ``obs (N, obs_dim) float64, reward (N,), costs (N, p), terminated (N,), truncated (N,), info``
    with ``info["x_velocity"]`` and ``info["y_velocity"]`` (N,) in m/s (0 for finished copies).
    """

    def __init__(
        self,
        robot: _Robot,
        params: Sequence[float],
        cost_names: Sequence[str],
        horizon: int,
        seed: int | None = None,
        energy_weight: float | None = None,
        env_kwargs: dict[str, Any] | None = None,
        envs_per_task: int | None = None,
    ):
        cls = _env_class(robot)
        self._envs_per_task = None if envs_per_task is None else int(envs_per_task)
        self.robot = robot
        self.num_envs = len(params)
        if self.num_envs < 1:
            raise UserError("a locomotion environment needs at least one copy (num_envs >= 1)")
        self.obs_dim, self.act_dim = robot.obs_dim, robot.act_dim
        self.cost_names = tuple(cost_names)
        self.num_costs = len(self.cost_names)
        self.horizon = int(horizon)
        self.action_low = np.full(self.act_dim, -robot.action_bound)
        self.action_high = np.full(self.act_dim, robot.action_bound)
        kwargs = dict(robot.env_kwargs)
        kwargs.update(env_kwargs or {})
        if robot.healthy_reward:
            kwargs.setdefault("healthy_reward", robot.healthy_reward)
        self.envs = [cls(**kwargs) for _ in range(self.num_envs)]
        first = self.envs[0]
        if first.observation_space.shape != (self.obs_dim,) or first.action_space.shape != (
            self.act_dim,
        ):
            raise UserError(
                f"{robot.cls} has observation shape {first.observation_space.shape} and action "
                f"shape {first.action_space.shape}, expected ({self.obs_dim},) and "
                f"({self.act_dim},); check the environment keyword arguments {kwargs}"
            )
        self.dt = float(first.dt)
        self._healthy_reward = float(getattr(first, "_healthy_reward", 0.0))
        self._terminate = bool(getattr(first, "_terminate_when_unhealthy", False))
        self._position_kind = robot.position
        self._torso_id = 1
        self._mass_center = None
        if robot.position == "torso":
            self._torso_id = int(first.data.body(first._main_body).id)
        elif robot.position == "mass-center":
            self._mass_center = importlib.import_module(robot.module).mass_center
        self.params = np.asarray(params, dtype=np.float64)
        self._cos, self._sin = np.cos(self.params), np.sin(self.params)
        self._energy_w = float(robot.energy_weight if energy_weight is None else energy_weight)
        self._want_energy = "energy" in self.cost_names
        self._want_velocity = "velocity" in self.cost_names
        self._seed = 0 if seed is None else int(seed)
        self._reset_once = False
        self._t = 0
        self._done = np.ones(self.num_envs, dtype=bool)
        self._terminated = np.zeros(self.num_envs, dtype=bool)
        self._last_obs = np.zeros((self.num_envs, self.obs_dim))

    def reset(self, seed: int | None = None) -> np.ndarray:
        from safemeta import seeding

        if seed is None and not self._reset_once:
            seed = self._seed
        self._reset_once = True
        obs = np.empty((self.num_envs, self.obs_dim))
        for i, env in enumerate(self.envs):
            copy_seed = seeding.copy_seed(seed, i, self._envs_per_task)
            o, _ = env.reset(seed=copy_seed)
            obs[i] = o
        self._t = 0
        self._done[:] = False
        self._terminated[:] = False
        self._last_obs = obs.copy()
        return obs

    def set_state(self, index: int, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Put copy ``index`` in the MuJoCo state (qpos, qvel); returns its observation."""
        env = self.envs[index]
        env.set_state(np.asarray(qpos, dtype=np.float64), np.asarray(qvel, dtype=np.float64))
        obs = env._get_obs()
        self._last_obs[index] = obs
        return obs.copy()

    def _position(self, env: Any) -> tuple[float, float]:
        """The (x, y) position whose change over ``dt`` gymnasium calls the velocity."""
        kind = self._position_kind
        if kind == "root-x":
            return float(env.data.qpos[0]), 0.0
        if kind == "root-xy":
            q = env.data.qpos
            return float(q[0]), float(q[1])
        if kind == "torso":
            p = env.data.xpos[self._torso_id]
            return float(p[0]), float(p[1])
        x, y = self._mass_center(env.model, env.data)  # humanoid
        return float(x), float(y)

    def step(self, actions: np.ndarray):
        n, robot = self.num_envs, self.robot
        if type(actions) is not np.ndarray or actions.dtype != np.float64:
            actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (n, self.act_dim):
            raise ValueError(f"actions must have shape {(n, self.act_dim)}, got {actions.shape}")
        if not self._reset_once:
            raise RuntimeError("call reset() before step()")
        bound = robot.action_bound
        actions = np.maximum(np.minimum(actions, bound), -bound)
        self._t += 1
        obs = np.empty((n, self.obs_dim))
        reward = np.zeros(n)
        costs = np.zeros((n, self.num_costs))
        vx_out = np.zeros(n)
        vy_out = np.zeros(n)
        velocity_task = robot.task_kind == "velocity"
        w_fwd, w_ctrl, w_e, v_max = (
            robot.forward_weight,
            robot.ctrl_weight,
            self._energy_w,
            robot.velocity_limit,
        )
        healthy_reward, terminate, dt = self._healthy_reward, self._terminate, self.dt
        for i in range(n):
            if self._done[i]:
                obs[i] = self._last_obs[i]
                continue
            a = actions[i]
            env = self.envs[i]
            # The same computation as gymnasium's v5 ``step`` (checked by the tests), without
            # its reward terms and info dict, which are recomputed here.
            x0, y0 = self._position(env)
            env.do_simulation(a, env.frame_skip)
            x1, y1 = self._position(env)
            vx, vy = (x1 - x0) / dt, (y1 - y0) / dt
            o = env._get_obs()
            if not (math.isfinite(vx) and math.isfinite(vy)):
                # The simulation went unstable: end this copy, keep every output finite.
                o = np.nan_to_num(o, nan=0.0, posinf=0.0, neginf=0.0)
                obs[i] = self._last_obs[i] = o
                self._terminated[i] = self._done[i] = True
                continue
            energy = float(np.dot(a, a))
            if velocity_task:
                r = -abs(vx - self.params[i])
            else:
                r = w_fwd * (vx * self._cos[i] + vy * self._sin[i])
            if healthy_reward or terminate:
                healthy = bool(env.is_healthy)
                r += healthy_reward * healthy
                if terminate and not healthy:
                    self._terminated[i] = self._done[i] = True
            reward[i] = r - w_ctrl * energy
            k = 0
            if self._want_energy:
                costs[i, k] = w_e * energy
                k += 1
            if self._want_velocity:
                speed = math.hypot(vx, vy) if robot.speed_cost else vx
                costs[i, k] = 1.0 if speed > v_max else 0.0
            obs[i] = self._last_obs[i] = o
            vx_out[i], vy_out[i] = vx, vy
        if self._t >= self.horizon:
            truncated = np.ones(n, dtype=bool)
            self._done[:] = True
        else:
            truncated = np.zeros(n, dtype=bool)
        info_out = {"x_velocity": vx_out, "y_velocity": vy_out}
        return obs, reward, costs, self._terminated.copy(), truncated, info_out

    def close(self) -> None:
        for env in self.envs:
            env.close()


# --- the families ---------------------------------------------------------------------------
class LocomotionFamily(TaskFamily):
    """A MuJoCo locomotion task family (see the module docstring for rewards and costs).

    Args:
        cost: ``"energy"`` (default), ``"velocity"`` or ``"energy+velocity"``.
        thresholds: d per cost (default: the benchmark table's d for every cost).
        horizon: episode length T (default 200).
        gamma: discount γ (default 0.99).
        energy_weight: w_E of the energy cost (default: per robot, see the module docstring).
        task_range: (low, high) of the uniform task distribution (m/s or rad).
        env_kwargs: extra keyword arguments for the gymnasium environment class.
    """

    _key: str = ""
    splits = ("train", "test")

    def __init__(
        self,
        cost: str = "energy",
        thresholds: Sequence[float] | float | None = None,
        horizon: int = 200,
        gamma: float = 0.99,
        energy_weight: float | None = None,
        task_range: tuple[float, float] | None = None,
        env_kwargs: dict[str, Any] | None = None,
    ):
        robot = _ROBOTS[self._key]
        if cost not in COST_OPTIONS:
            raise UserError(
                f"task family '{self._key}' has no cost option {cost!r}; choose one of "
                f"{list(COST_OPTIONS)}"
            )
        self.robot = robot
        self.name = self._key
        self.cost = cost
        self.cost_names = tuple(cost.split("+"))
        if thresholds is None:
            d = np.full(len(self.cost_names), robot.threshold)
        else:
            d = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
            if d.shape != (len(self.cost_names),):
                raise UserError(
                    f"task family '{self._key}' with cost={cost!r} needs "
                    f"{len(self.cost_names)} threshold(s), got {list(d)}"
                )
        self.thresholds = d
        if not isinstance(horizon, (int, np.integer)) or horizon < 1:
            raise UserError(f"horizon must be a positive integer, got {horizon!r}")
        if not 0.0 < float(gamma) <= 1.0:
            raise UserError(f"gamma must lie in (0, 1], got {gamma!r}")
        self.horizon = int(horizon)
        self.gamma = float(gamma)
        if energy_weight is not None and not float(energy_weight) >= 0.0:
            raise UserError(f"energy_weight must be >= 0, got {energy_weight!r}")
        self.energy_weight = None if energy_weight is None else float(energy_weight)
        low, high = robot.task_range if task_range is None else map(float, task_range)
        if not low <= high:
            raise UserError(f"task_range must be (low, high) with low <= high, got {task_range}")
        self.task_range = (float(low), float(high))
        self.env_kwargs = dict(env_kwargs or {})
        self.obs_dim, self.act_dim = robot.obs_dim, robot.act_dim
        self.action_low = np.full(robot.act_dim, -robot.action_bound)
        self.action_high = np.full(robot.act_dim, robot.action_bound)
        self.cost_bounds = self._cost_bounds()

    def _cost_bounds(self) -> np.ndarray:
        """Per-step cost bounds (p, 2): energy w_E Σ a² ∈ [0, w_E · act_dim · bound²] (the
        action is clipped to the box before the cost), velocity an indicator."""
        rows = []
        for name in self.cost_names:
            if name == "energy":
                w = self.robot.energy_weight if self.energy_weight is None else self.energy_weight
                rows.append([0.0, float(w) * self.act_dim * float(self.robot.action_bound) ** 2])
            else:
                rows.append([0.0, 1.0])
        return np.asarray(rows, np.float64)

    def _param(self, task: TaskSpec) -> float:
        field = "goal_velocity" if self.robot.task_kind == "velocity" else "direction"
        if not hasattr(task, field):
            raise UserError(
                f"task family '{self.name}' needs tasks with a '{field}' field, got {task!r}"
            )
        return float(getattr(task, field))

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TaskSpec:
        low, high = self.task_range
        value = float(rng.uniform(low, high))
        if self.robot.task_kind == "velocity":
            return GoalVelocityTask(task_id=f"{split}-{index}", goal_velocity=value)
        return GoalDirectionTask(task_id=f"{split}-{index}", direction=value)

    def _make(
        self, params: Sequence[float], seed: int | None, envs_per_task: int | None = None
    ) -> LocomotionVecEnv:
        return LocomotionVecEnv(
            self.robot,
            params,
            self.cost_names,
            self.horizon,
            seed=seed,
            energy_weight=self.energy_weight,
            env_kwargs=self.env_kwargs,
            envs_per_task=envs_per_task,
        )

    def make_env(self, task: TaskSpec, num_envs: int, seed: int | None = None) -> LocomotionVecEnv:
        """``num_envs`` copies of ``task`` (one gymnasium environment each)."""
        return self._make([self._param(task)] * int(num_envs), seed)

    def make_batch_env(
        self, tasks: Sequence[TaskSpec], envs_per_task: int, seed: int | None = None
    ) -> LocomotionVecEnv:
        """One environment for many tasks: copies ``[i*E, (i+1)*E)`` run ``tasks[i]``."""
        params = [self._param(t) for t in tasks for _ in range(int(envs_per_task))]
        return self._make(params, seed, envs_per_task=int(envs_per_task))

    def info(self) -> dict[str, Any]:
        out = super().info()
        out.update({"cost_option": self.cost, "task_range": list(self.task_range)})
        return out


class HalfCheetahVel(LocomotionFamily):
    """Half-Cheetah goal velocity v ~ U(0, 2) m/s; r = -|v_x - v|; cost 0.1 Σa² (d = 10)."""

    _key = "half-cheetah-vel"


class HopperVel(LocomotionFamily):
    """Hopper goal velocity v ~ U(0, 1) m/s; r = -|v_x - v| + healthy - 1e-3 Σa²; cost 0.1 Σa² (d = 5)."""  # noqa: E501

    _key = "hopper-vel"


class SwimmerVel(LocomotionFamily):
    """Swimmer goal velocity v ~ U(0, 1) m/s; r = -|v_x - v|; cost 0.01 Σa² (d = 5)."""

    _key = "swimmer-vel"


class HumanoidDir(LocomotionFamily):
    """Humanoid goal direction θ ~ U(0, 0.9); r = 1.25 v·(cos θ, sin θ) + 5 healthy - 0.1 Σa²; cost 0.1 Σa² (d = 20)."""  # noqa: E501

    _key = "humanoid-dir"


class AntDir(LocomotionFamily):
    """Ant goal direction θ ~ U(0, 2π) (or {0, π}); r = v·(cos θ, sin θ) + healthy - 0.5 Σa²; cost 0.5 Σa² (d = 20).

    ``directions="circle"`` (default) draws θ ~ U(task_range) = U(0, 2π); ``"forward-backward"``
    draws θ ∈ {0, π} with probability 1/2 each.
    """  # noqa: E501

    _key = "ant-dir"

    def __init__(self, directions: str = "circle", **kwargs: Any):
        if directions not in ("circle", "forward-backward"):
            raise UserError(
                f"ant-dir directions must be 'circle' or 'forward-backward', got {directions!r}"
            )
        super().__init__(**kwargs)
        self.directions = directions

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TaskSpec:
        if self.directions == "forward-backward":
            theta = math.pi * float(rng.integers(2))
            return GoalDirectionTask(task_id=f"{split}-{index}", direction=theta)
        return super()._sample(split, rng, index)


for _cls in (HalfCheetahVel, HopperVel, SwimmerVel, HumanoidDir, AntDir):
    register(_cls._key, _cls, overwrite=True)
del _cls
