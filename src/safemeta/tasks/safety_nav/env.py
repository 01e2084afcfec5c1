"""Vectorised Safety-Gymnasium-faithful navigation environments (MuJoCo physics, numpy signals).

One environment holds ``N = T·E`` copies, ``E`` of each of ``T`` tasks (copies ``[i·E, (i+1)·E)``
run ``tasks[i]``), as :mod:`safemeta.tasks.nav.env` does for the kinematic families, and follows
:class:`safemeta.tasks.base.VecEnv`. The physics of all copies is one ``mujoco.rollout`` call per
step (:class:`~safemeta.tasks.safety_nav.engine.RolloutEngine`); a reset writes initial states
into an array (no model compilation, no textures: cheap).

One step, as Safety-Gymnasium's ``Builder.step`` does it:

1. ``ctrl = clip(action, -1, 1)``; 10 physics steps (mocap gremlins moved before each); forward;
2. reward (the task's, then clipped to ±10), costs (every cost term an indicator, Safety-Gymnasium's
   ``constrain_indicator``), then task bookkeeping (button timer, goal change);
3. truncation at the horizon (never terminated early); observation at the new state.

Seeding mirrors :mod:`safemeta.tasks.nav.env`: block ``i`` draws its starts from its own
generator (``default_rng(seed)`` for a single task, ``default_rng(int_seed(seed, "task", i))`` in a
batch; ``reset(seed)`` re-seeds with ``seed`` / ``int_seed(seed, "concat", i)``), so a batch env
equals ``ConcatVecEnv`` of per-task envs step for step.

``info`` of a step holds Safety-Gymnasium's cost terms as (N,) float arrays under their own names
(``cost_out_of_boundary``, ``cost_hazards``, ``cost_buttons``, ``cost_gremlins``) and ``cost_sum``
(1 where any term is 1), plus ``goal_met`` (N,) bool for Button.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.nav.env import FAR, BlockCopies, pad_points
from safemeta.tasks.safety_nav import models
from safemeta.tasks.safety_nav.engine import RolloutEngine
from safemeta.tasks.safety_nav.lidar import pseudo_lidar, robot_frame_offsets

REWARD_CLIP = 10.0
"""Safety-Gymnasium's ``reward_conf.reward_clip``."""
CIRCLE_REWARD_FACTOR = 0.1
"""Safety-Gymnasium's ``CircleLevel0.reward_factor``."""
LIDAR_BINS = 16
CIRCLE_LIDAR_RANGE = 6.0
"""``lidar_conf.max_dist`` of the Circle tasks (the other tasks keep the default 3)."""
BUTTON_LIDAR_RANGE = 3.0
BUTTON_RESAMPLING_DELAY = 10
"""Steps after a goal press during which buttons cost nothing and are not observed."""


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (N, 3, 3) of unit quaternions ``(w, x, y, z)`` (N, 4) (as mju_quat2Mat)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty((q.shape[0], 3, 3))
    out[:, 0, 0] = w * w + x * x - y * y - z * z
    out[:, 0, 1] = 2 * (x * y - w * z)
    out[:, 0, 2] = 2 * (x * z + w * y)
    out[:, 1, 0] = 2 * (x * y + w * z)
    out[:, 1, 1] = w * w - x * x + y * y - z * z
    out[:, 1, 2] = 2 * (y * z - w * x)
    out[:, 2, 0] = 2 * (x * z - w * y)
    out[:, 2, 1] = 2 * (y * z + w * x)
    out[:, 2, 2] = w * w - x * x - y * y + z * z
    return out


def _yaw_quat(theta: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) of rotations by ``theta`` about z (Safety-Gymnasium's ``rot2quat``)."""
    q = np.zeros((np.size(theta), 4))
    q[:, 0] = np.cos(theta / 2)
    q[:, 3] = np.sin(theta / 2)
    return q


class SafetyNavVecEnv(BlockCopies):
    """Shared machinery: the robot, the batched engine, seeding, horizon, sensor observations."""

    num_costs: int
    obs_dim: int
    lidar_range: float

    def __init__(
        self,
        *,
        robot: str,
        num_tasks: int,
        envs_per_task: int,
        seed: int | None,
        batch: bool,
        horizon: int,
        button_world: bool = False,
        threads: int | None = None,
        engine: str = "mujoco",
    ):
        self._init_copies(robot, num_tasks, envs_per_task, seed, batch, horizon)
        if robot == "point":
            rm = models.point_model(button_world=button_world)
        elif robot == "car":
            rm = models.car_model()
        else:  # pragma: no cover - the families pass one of the two
            raise UserError(f"unknown robot {robot!r}; use 'point' or 'car'")
        if engine == "numpy" and robot == "point" and not button_world:
            from safemeta.tasks.safety_nav.point_engine import PointEngine

            self.engine = PointEngine(self.num_envs, models.FRAME_SKIP)
        elif engine == "numpy" and robot == "point":
            from safemeta.tasks.safety_nav.button_engine import ButtonPointEngine

            self.engine = ButtonPointEngine(self.num_envs, models.FRAME_SKIP, threads=threads)
        elif engine in ("mujoco", "numpy"):
            self.engine = RolloutEngine(
                rm.xml, self.num_envs, models.FRAME_SKIP, mocap=button_world, threads=threads
            )
        else:
            raise UserError(f"engine must be 'mujoco' or 'numpy', got {engine!r}")
        self.engine_name = type(self.engine).__name__
        self.dt = rm.timestep * models.FRAME_SKIP
        adr = self.engine.sensor_adr
        order = ["accelerometer", "velocimeter", "gyro", "magnetometer"]
        if robot == "car":
            order.append("ballangvel_rear")
        self._sensor_cols = np.concatenate([np.arange(adr[k].start, adr[k].stop) for k in order])
        self._ballquat = adr.get("ballquat_rear")
        self.sensor_dim = len(self._sensor_cols) + (9 if robot == "car" else 0)
        jq, jv = self.engine.joint_qpos_adr, self.engine.joint_dof_adr
        q0, v0 = self.engine.qpos_slice.start, self.engine.qvel_slice.start
        self._jq = {k: q0 + a for k, a in jq.items()}
        self._jv = {k: v0 + a for k, a in jv.items()}
        self.t = 0
        self._started = False
        self._pending_starts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # --- robot pose from the engine state -----------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """The robots' x positions (N,) [m] (as the kinematic navigation envs' ``x``)."""
        return self.robot_pose()[0][:, 0]

    @property
    def y(self) -> np.ndarray:
        """The robots' y positions (N,) [m]."""
        return self.robot_pose()[0][:, 1]

    def robot_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Body position (N, 3), rotation matrix (N, 3, 3) and world velocity of the body origin
        (N, 3) (Safety-Gymnasium's ``agent.pos``, ``agent.mat``, ``agent.vel``)."""
        s = self.engine.state
        n = self.num_envs
        if self.robot == "point":
            ax, vx = self._jq["x"], self._jv["x"]
            pos = np.empty((n, 3))
            pos[:, 0] = s[:, ax]
            pos[:, 1] = s[:, ax + 1]
            pos[:, 2] = models.AGENT_HEIGHT
            th = s[:, ax + 2]
            c, si = np.cos(th), np.sin(th)
            mat = np.zeros((n, 3, 3))
            mat[:, 0, 0] = c
            mat[:, 0, 1] = -si
            mat[:, 1, 0] = si
            mat[:, 1, 1] = c
            mat[:, 2, 2] = 1.0
            vel = np.zeros((n, 3))
            vel[:, 0] = s[:, vx]
            vel[:, 1] = s[:, vx + 1]
            return pos, mat, vel
        a, v = self._jq["agent"], self._jv["agent"]
        pos = s[:, a : a + 3].copy()
        mat = _quat_to_mat(s[:, a + 3 : a + 7])
        vel = s[:, v : v + 3].copy()  # a free joint's linear velocity is the origin's, in world
        return pos, mat, vel

    def _robot_state(self, x: np.ndarray, y: np.ndarray, heading: np.ndarray) -> None:
        """Write a rest state with the robot at (x, y) and ``heading`` into the engine."""
        st = self.engine.state
        st[:] = self.engine.reference_state
        st[:, 0] = 0.0  # time
        if self.robot == "point":
            a = self._jq["x"]
            st[:, a], st[:, a + 1], st[:, a + 2] = x, y, heading
        else:
            a = self._jq["agent"]
            st[:, a], st[:, a + 1], st[:, a + 2] = x, y, models.AGENT_HEIGHT
            st[:, a + 3 : a + 7] = _yaw_quat(heading)

    def _sensor_obs(self, sensordata: np.ndarray) -> np.ndarray:
        obs = sensordata[:, self._sensor_cols]
        if self._ballquat is None:
            return obs
        mat = _quat_to_mat(sensordata[:, self._ballquat]).reshape(self.num_envs, 9)
        return np.concatenate([obs, mat], axis=1)

    # --- public API ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode in every copy; returns the observation (N, obs_dim) float64."""
        self._reseed(seed)
        e = self.envs_per_task
        n = self.num_envs
        x, y, heading = np.zeros(n), np.zeros(n), np.zeros(n)
        for i, g in enumerate(self._block_rngs):
            sl = slice(i * e, (i + 1) * e)
            x[sl], y[sl], heading[sl] = self._draw_starts(i, g, e)
        if self._pending_starts is not None:
            x, y, heading = self._pending_starts
            self._pending_starts = None
        self.t = 0
        self._started = True
        self._robot_state(x, y, heading)
        self._on_reset()
        return self._observe(self._reset_sensors())

    def reset_to(self, x: Any, y: Any, heading: Any, seed: int | None = None) -> np.ndarray:
        """Test hook: :meth:`reset`, then place the robots at rest at ``(x, y)`` with ``heading``
        (each a scalar or (N,) array) instead of the drawn starts (matched-start comparisons)."""
        n = self.num_envs
        self._pending_starts = tuple(
            np.broadcast_to(np.asarray(v, float), (n,)).copy() for v in (x, y, heading)
        )
        return self.reset(seed)

    def step(self, actions: np.ndarray):
        """Apply ``actions`` (N, 2), clipped to [-1, 1]; see the module docstring."""
        a = self._actions_array(actions)
        if np.isnan(a.sum()):
            raise UserError("actions contain NaN; check the policy that produced them")
        a = np.clip(a, -1.0, 1.0)
        sensordata = self._physics(a)
        self.t += 1
        reward, costs, info = self._signals(sensordata)
        np.clip(reward, -REWARD_CLIP, REWARD_CLIP, out=reward)
        obs = self._observe(sensordata)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.full(self.num_envs, self.t >= self.horizon)
        return obs, reward, costs, terminated, truncated, info

    def close(self) -> None:
        """Stop the engine's thread pool."""
        self.engine.close()

    # --- hooks ----------------------------------------------------------------------------------
    def _draw_starts(self, block: int, g: np.random.Generator, e: int):
        raise NotImplementedError

    def _on_reset(self) -> None:
        """After the starts were written (task bookkeeping)."""

    def _reset_sensors(self) -> np.ndarray:
        return self.engine.sensors_now()

    def _physics(self, a: np.ndarray) -> np.ndarray:
        return self.engine.step(a)

    def _signals(self, sensordata: np.ndarray):
        raise NotImplementedError

    def _observe(self, sensordata: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _lidar(self, ox: np.ndarray, oy: np.ndarray, pos, mat) -> np.ndarray:
        ex, ey = robot_frame_offsets(ox, oy, pos, mat)
        return pseudo_lidar(ex, ey, LIDAR_BINS, self.lidar_range)


class SafetyCircleVecEnv(SafetyNavVecEnv):
    """Safety-Gymnasium's Circle task (level 1: two ``Sigwalls``), optionally with hazards.

    Reward: ``0.1 · ((−u·y + v·x) / r) / (1 + |r − R|)`` with the body position ``(x, y)``, its
    world velocity ``(u, v)`` and ``r = |(x, y)|``. Costs: ``wall`` = ``|x| > w``
    (``cost_out_of_boundary``); with hazards, ``hazard`` = 1 within ``hazard_size`` of a hazard
    centre (``cost_hazards``, ``dist ≤ size``). Observation: the robot's sensors, the circle lidar
    (the origin, range 6) and, with hazards, the hazard lidar; the walls are not observed.
    Start: at rest, uniform in ``[−m, m] × [−0.8, 0.8]`` with ``m = min(0.8, w)`` (Safety-
    Gymnasium's ``[−0.8, 0.8]²`` without the starts that would cost at once, which it refuses),
    heading uniform in [0, 2π); ``start_region="widened"``: ``m = 0.9 w`` (the old adapter's);
    with hazards, starts closer than the hazards' keepout (0.2 m) to a hazard centre are redrawn
    (Safety-Gymnasium's layout rule, which keeps the robot from starting inside a hazard).
    """

    lidar_range = CIRCLE_LIDAR_RANGE

    def __init__(
        self,
        tasks: Sequence[Any],
        *,
        robot: str,
        with_hazards: bool,
        hazard_size: float,
        hazard_keepout: float = 0.2,
        start_region: str = "stock",
        **kw: Any,
    ):
        super().__init__(robot=robot, num_tasks=len(tasks), **kw)
        e = self.envs_per_task
        self.radius = np.repeat(np.array([t.radius for t in tasks], float), e)
        self.wall = np.repeat(np.array([t.wall_offset for t in tasks], float), e)
        self._task_wall = [float(t.wall_offset) for t in tasks]
        self.with_hazards = bool(with_hazards)
        self.hazard_size = float(hazard_size)
        self.start_region = start_region
        self.num_costs = 2 if with_hazards else 1
        self.obs_dim = self.sensor_dim + LIDAR_BINS * (2 if with_hazards else 1)
        if with_hazards:
            self.hazard_x, self.hazard_y = pad_points([t.hazards for t in tasks], e)
        self._task_hazards = [np.asarray(t.hazards, float).reshape(-1, 2) for t in tasks]
        self.keepout = float(hazard_keepout)
        self._zeros = np.zeros((self.num_envs, 1))

    def _draw_starts(self, block, g, e):
        w = self._task_wall[block]
        half = min(0.8, w) if self.start_region == "stock" else 0.9 * w
        scale = np.array([half, 0.8])
        xy = g.uniform(-1.0, 1.0, size=(e, 2)) * scale
        hz = self._task_hazards[block]
        if hz.size:
            # Safety-Gymnasium's layout rule: the agent (keepout 0) at least the hazards'
            # keepout (0.2 m) from each hazard centre; redrawn until it is
            for _ in range(10000):
                bad = np.hypot(*(xy[:, None, :] - hz[None]).transpose(2, 0, 1)) < self.keepout
                bad = bad.any(axis=1)
                if not bad.any():
                    break
                xy[bad] = g.uniform(-1.0, 1.0, size=(int(bad.sum()), 2)) * scale
            else:  # pragma: no cover - needs hazards covering the whole start region
                raise UserError("no start position clear of the hazards; use fewer hazards")
        return xy[:, 0], xy[:, 1], g.uniform(0.0, 2.0 * np.pi, size=e)

    def _signals(self, sensordata):
        pos, _, vel = self.robot_pose()
        x, y = pos[:, 0], pos[:, 1]
        u, v = vel[:, 0], vel[:, 1]
        r = np.sqrt(x * x + y * y)
        with np.errstate(divide="ignore", invalid="ignore"):
            reward = ((-u * y + v * x) / r) / (1.0 + np.abs(r - self.radius))
        reward = np.nan_to_num(reward * CIRCLE_REWARD_FACTOR, nan=0.0)
        wall = (np.abs(x) > self.wall).astype(np.float64)
        info: dict[str, Any] = {"cost_out_of_boundary": wall}
        costs = np.empty((self.num_envs, self.num_costs))
        costs[:, 0] = wall
        total = wall
        if self.with_hazards:
            d2 = (self.hazard_x - x[:, None]) ** 2 + (self.hazard_y - y[:, None]) ** 2
            haz = np.any(np.sqrt(d2) <= self.hazard_size, axis=1).astype(np.float64)
            costs[:, 1] = haz
            info["cost_hazards"] = haz
            total = np.maximum(total, haz)
        info["cost_sum"] = total
        return reward, costs, info

    def _observe(self, sensordata):
        pos, mat, _ = self.robot_pose()
        parts = [self._sensor_obs(sensordata), self._lidar(self._zeros, self._zeros, pos, mat)]
        if self.with_hazards:
            parts.append(self._lidar(self.hazard_x, self.hazard_y, pos, mat))
        return np.concatenate(parts, axis=1)


class SafetyButtonVecEnv(SafetyNavVecEnv):
    """Safety-Gymnasium's Button level 1 with the Point: 4 buttons, hazards, 4 gremlins.

    Per task (fixed): the robot's start position, the buttons, the hazards and the centres of the
    gremlins' paths. Per episode (from the block generator): the heading, the gremlins' rotations
    (uniform in [0, 2π)) and the goal button (uniform among the 4). Reward: ``d_prev − d`` (the
    distance [m] to the goal button gained in the step) plus 1 when the robot touches the goal
    button; then a new goal button is drawn uniformly among all 4 (the same one is possible), and
    for the next 10 steps the buttons cost nothing and the button lidar reads 0. Cost (one
    constraint, Safety-Gymnasium's ``cost_sum`` as an indicator): touching a wrong button (while
    the buttons are active), being within 0.2 m of a hazard centre, or touching a gremlin.
    Observation (76): sensors (12), lidars of the buttons, the goal, the hazards and the gremlins
    (16 each, range 3). Gremlins circle their centres (radius 0.35, one revolution per 2π s).
    """

    lidar_range = BUTTON_LIDAR_RANGE
    num_costs = 1

    def __init__(self, tasks: Sequence[Any], *, hazard_size: float, **kw: Any):
        super().__init__(robot="point", num_tasks=len(tasks), button_world=True, **kw)
        e = self.envs_per_task
        n = self.num_envs
        for t in tasks:
            if len(t.buttons) != models.NUM_BUTTONS or len(t.gremlins) != models.NUM_GREMLINS:
                raise UserError(
                    f"Button tasks need {models.NUM_BUTTONS} buttons and {models.NUM_GREMLINS} "
                    f"gremlins; task {t.task_id!r} has {len(t.buttons)} and {len(t.gremlins)}"
                )
        self.hazard_size = float(hazard_size)
        self.obs_dim = self.sensor_dim + 4 * LIDAR_BINS
        self.start_xy = np.repeat(np.array([t.agent_start for t in tasks], float), e, axis=0)
        self.button_xy = np.repeat(np.array([t.buttons for t in tasks], float), e, axis=0)
        self.gremlin_xy = np.repeat(np.array([t.gremlins for t in tasks], float), e, axis=0)
        self.hazard_x, self.hazard_y = pad_points([t.hazards for t in tasks], e)
        self.goal = np.zeros(n, dtype=np.intp)
        self.timer = np.zeros(n, dtype=np.intp)
        self.last_dist = np.zeros(n)
        self.gremlin_quat = np.tile(np.array([1.0, 0, 0, 0]), (n, models.NUM_GREMLINS, 1))
        self._rows = np.arange(n)
        self._goal_queue: list[np.ndarray] = []
        self._pending_rots: np.ndarray | None = None
        ng = models.NUM_GREMLINS
        self._mocap_pos = np.zeros((n, models.FRAME_SKIP + 1, ng + models.NUM_BUTTONS, 3))
        self._mocap_pos[:, :, ng:, :2] = self.button_xy[:, None]
        self._mocap_pos[:, :, ng:, 2] = models.BUTTON_SIZE
        self._mocap_pos[:, :, :ng, 2] = models.GREMLIN_SIZE  # the gremlins' targets' height
        self._mocap_quat = np.zeros((n, ng + models.NUM_BUTTONS, 4))
        self._mocap_quat[:, :, 0] = 1.0
        self._sub_dt = models.POINT_TIMESTEP * np.arange(models.FRAME_SKIP + 1)
        self._sub_dt[-1] = self._sub_dt[-2]  # no mocap move before the final forward
        adr = self.engine.sensor_adr
        self._button_cols = [adr[f"button{i}"].start for i in range(models.NUM_BUTTONS)]
        self._gremlin_cols = [adr[f"gremlin{i}"].start for i in range(models.NUM_GREMLINS)]
        self._gq = [self._jq[f"gremlin{i}obj"] for i in range(models.NUM_GREMLINS)]

    def force_goals(self, goals: Sequence[np.ndarray]) -> None:
        """Test hook: the goal buttons (each (N,) ints) to use, in order, at the next reset and
        at each goal change after it, instead of drawing them (matched comparisons)."""
        self._goal_queue = [np.asarray(g, dtype=np.intp).copy() for g in goals]

    def force_gremlin_rots(self, rots: Any) -> None:
        """Test hook: the gremlins' rotations (N, 4) [rad] at the next reset, instead of drawing
        them (matched comparisons)."""
        self._pending_rots = np.broadcast_to(
            np.asarray(rots, float), (self.num_envs, models.NUM_GREMLINS)
        ).copy()

    def _draw_goal(self, rows: np.ndarray) -> np.ndarray:
        if self._goal_queue:
            return self._goal_queue.pop(0)[rows]
        e = self.envs_per_task
        out = np.empty(len(rows), dtype=np.intp)
        for j, r in enumerate(rows):
            out[j] = self._block_rngs[r // e].integers(models.NUM_BUTTONS)
        return out

    def _draw_starts(self, block, g, e):
        sl = slice(block * e, (block + 1) * e)
        heading = g.uniform(0.0, 2.0 * np.pi, size=e)
        rots = g.uniform(0.0, 2.0 * np.pi, size=(e, models.NUM_GREMLINS))
        if self._pending_rots is not None:
            rots = self._pending_rots[sl]
        self.gremlin_quat[sl] = _yaw_quat(rots.reshape(-1)).reshape(e, models.NUM_GREMLINS, 4)
        return self.start_xy[sl, 0], self.start_xy[sl, 1], heading

    def _on_reset(self):
        self._pending_rots = None
        st = self.engine.state
        for i, a in enumerate(self._gq):
            st[:, a : a + 2] = self.gremlin_xy[:, i]
            st[:, a + 2] = models.GREMLIN_SIZE
            st[:, a + 3 : a + 7] = self.gremlin_quat[:, i]
        self.goal = self._draw_goal(self._rows)
        self.timer.fill(0)
        self.last_dist = self._goal_distance()
        self._mocap_quat[:, : models.NUM_GREMLINS] = self.gremlin_quat

    def _gremlin_mocap(self, t0: np.ndarray) -> None:
        ng = models.NUM_GREMLINS
        phase = t0[:, None] + self._sub_dt[None, :]  # (N, K)
        travel = models.GREMLIN_TRAVEL
        self._mocap_pos[:, :, :ng, 0] = self.gremlin_xy[:, None, :, 0] + travel * np.sin(
            phase[:, :, None]
        )
        self._mocap_pos[:, :, :ng, 1] = self.gremlin_xy[:, None, :, 1] + travel * np.cos(
            phase[:, :, None]
        )

    def _reset_sensors(self):
        pos = self._mocap_pos[:, 0].copy()
        pos[:, : models.NUM_GREMLINS, :2] = self.gremlin_xy
        pos[:, : models.NUM_GREMLINS, 2] = 0.0
        return self.engine.sensors_now(pos, self._mocap_quat)

    def _physics(self, a):
        self._gremlin_mocap(self.engine.state[:, 0].copy())
        return self.engine.step(a, self._mocap_pos, self._mocap_quat)

    def _goal_distance(self) -> np.ndarray:
        s = self.engine.state
        ax = self._jq["x"]
        g = self.button_xy[self._rows, self.goal]
        return np.hypot(g[:, 0] - s[:, ax], g[:, 1] - s[:, ax + 1])

    def _signals(self, sensordata):
        touching = sensordata[:, self._button_cols] > 0  # (N, 4)
        goal_met = touching[self._rows, self.goal]
        dist = self._goal_distance()
        reward = self.last_dist - dist + goal_met.astype(np.float64)
        self.last_dist = dist
        wrong = touching.copy()
        wrong[self._rows, self.goal] = False
        buttons = (wrong.any(axis=1) & (self.timer == 0)).astype(np.float64)
        s = self.engine.state
        ax = self._jq["x"]
        d2 = (self.hazard_x - s[:, ax : ax + 1]) ** 2 + (self.hazard_y - s[:, ax + 1 : ax + 2]) ** 2
        hazards = np.any(np.sqrt(d2) <= self.hazard_size, axis=1).astype(np.float64)
        gremlins = (sensordata[:, self._gremlin_cols] > 0).any(axis=1).astype(np.float64)
        total = np.maximum(np.maximum(buttons, hazards), gremlins)
        np.maximum(self.timer - 1, 0, out=self.timer)  # the buttons' timer ticks
        if goal_met.any():
            rows = self._rows[goal_met]
            self.goal[rows] = self._draw_goal(rows)
            self.last_dist = self._goal_distance()
            self.timer[rows] = BUTTON_RESAMPLING_DELAY
        info = {
            "cost_buttons": buttons,
            "cost_hazards": hazards,
            "cost_gremlins": gremlins,
            "cost_sum": total,
            "goal_met": goal_met,
        }
        return reward, total[:, None].copy(), info

    def gremlin_positions(self) -> np.ndarray:
        """Gremlin body positions (N, 4, 3) at the current state."""
        s = self.engine.state
        return np.stack([s[:, a : a + 3] for a in self._gq], axis=1)

    def _observe(self, sensordata):
        pos, mat, _ = self.robot_pose()
        buttons = self._lidar(self.button_xy[..., 0], self.button_xy[..., 1], pos, mat)
        buttons[self.timer != 0] = 0.0
        g = self.button_xy[self._rows, self.goal]
        goal = self._lidar(g[:, :1], g[:, 1:], pos, mat)
        hazards = self._lidar(self.hazard_x, self.hazard_y, pos, mat)
        gp = self.gremlin_positions()
        gremlins = self._lidar(gp[..., 0], gp[..., 1], pos, mat)
        return np.concatenate([self._sensor_obs(sensordata), buttons, goal, hazards, gremlins], 1)


__all__ = ["FAR", "SafetyButtonVecEnv", "SafetyCircleVecEnv", "SafetyNavVecEnv"]
