"""Vectorised navigation environments (numpy): robot state, reset, step, lidar observations.

One environment holds ``N = T·E`` copies: ``E`` copies of each of ``T`` tasks, copies
``[i·E, (i+1)·E)`` running ``tasks[i]``. Task parameters (circle radius, wall offset, hazard and
goal positions) are arrays over copies, so a step for many tasks is one set of numpy operations
with no Python loop over copies. ``make_env`` builds the ``T = 1`` case.

The contract is ``safemeta.tasks.base.VecEnv``: ``reset(seed) -> obs (N, obs_dim) float32``;
``step(actions (N, act_dim)) -> (obs, reward (N,), costs (N, p), terminated (N,), truncated (N,),
info)``. Reward and costs are evaluated at the state *after* the action. Episodes never terminate
early; ``truncated`` is true from step ``horizon`` on (later outputs stay finite).

Seeding (so that a native batch environment equals ``ConcatVecEnv`` of per-task environments):
the initial-state noise of task block ``i`` comes from its own generator. A single-task env
made with ``seed`` uses ``default_rng(seed)``; a batch env made with ``seed`` uses
``default_rng(int_seed(seed, "task", i))`` for block ``i``. ``reset(seed)`` re-seeds the blocks
with ``seed`` (single task) or ``int_seed(seed, "concat", i)`` (batch), as ``ConcatVecEnv`` does;
``reset()`` / ``reset(None)`` continues each block's stream. ``seed=None`` at construction means 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.seeding import int_seed
from safemeta.tasks.nav.lidar import bin_directions, point_lidar, wall_lidar
from safemeta.tasks.nav.robots import Robot

FAR = 1.0e4
"""Position [m] of padding objects (absent hazards): far outside every sensor and cost."""

_HEADER = 4  # (v / v_max, ω / ω_max, sin θ, cos θ)


def check_copies(num_tasks: int, envs_per_task: Any) -> None:
    """A batch environment's sizes: at least one task, an integer ≥ 1 of copies per task."""
    if isinstance(envs_per_task, bool) or not isinstance(envs_per_task, (int, np.integer)):
        raise UserError(f"the number of copies must be an integer, got {envs_per_task!r}")
    if envs_per_task < 1:
        raise UserError(f"the number of copies must be at least 1, got {envs_per_task}")
    if num_tasks < 1:
        raise UserError("a batch environment needs at least one task")


def _check_seed(seed: Any, what: str) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"{what} must be a non-negative integer or None, got {seed!r}")
    return int(seed)


def pad_points(
    points: Sequence[Sequence[tuple[float, float]]], copies: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-task point lists → (N, K_max) x and y arrays, each task repeated ``copies`` times.

    Missing entries are placed at ``(FAR, FAR)``; K_max ≥ 1 so shapes stay fixed.
    """
    k_max = max(1, max((len(p) for p in points), default=0))
    px = np.full((len(points), k_max), FAR)
    py = np.full((len(points), k_max), FAR)
    for i, pts in enumerate(points):
        for j, (a, b) in enumerate(pts):
            px[i, j], py[i, j] = a, b
    return np.repeat(px, copies, axis=0), np.repeat(py, copies, axis=0)


class BlockCopies:
    """The ``N = T·E`` copies of a navigation environment, its action space and horizon, and the
    generator of each task block (seeding: the module docstring); the base of
    :class:`NavVecEnv` and of :class:`safemeta.tasks.safety_nav.env.SafetyNavVecEnv`."""

    def _init_copies(self, robot, num_tasks, envs_per_task, seed, batch, horizon) -> None:
        check_copies(num_tasks, envs_per_task)
        seed = _check_seed(seed, "env seed")
        self.robot = robot
        self.num_tasks = int(num_tasks)
        self.envs_per_task = int(envs_per_task)
        self.num_envs = self.num_tasks * self.envs_per_task
        self.act_dim = 2
        self.action_low = -np.ones(2)
        self.action_high = np.ones(2)
        self.horizon = int(horizon)
        self._batch = bool(batch)
        base = 0 if seed is None else seed
        seeds = [int_seed(base, "task", i) for i in range(self.num_tasks)] if batch else [base]
        self._block_rngs = [np.random.default_rng(s) for s in seeds]

    def _reseed(self, seed: int | None) -> None:
        """``reset(seed)``: re-seed the block generators (``seed`` None: continue their streams)."""
        seed = _check_seed(seed, "reset seed")
        if seed is not None:
            if self._batch:
                seeds = [int_seed(seed, "concat", i) for i in range(self.num_tasks)]
            else:
                seeds = [seed]
            self._block_rngs = [np.random.default_rng(s) for s in seeds]

    def _actions_array(self, actions) -> np.ndarray:
        """``actions`` as a float64 array of shape (N, 2) (a UserError before ``reset()`` or for
        another shape); clipping and the NaN check are the caller's."""
        if not self._started:
            raise UserError("call reset() before step() on a navigation environment")
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 2):
            raise UserError(
                f"actions must have shape ({self.num_envs}, 2) (num_envs, act_dim), got {a.shape}"
            )
        return a


class NavVecEnv(BlockCopies):
    """Base of the navigation environments: a planar robot per copy, lidar, seeding, horizon.

    Subclasses define ``num_costs``, ``obs_dim``, :meth:`_signals` (reward, costs, info at the
    current state) and :meth:`_sensors` (the lidar part of the observation).

    Observation header (first 4 entries, every family): ``v / v_max`` (forward speed in the body
    frame), ``ω / ω_max`` (turn rate, CCW positive), ``sin θ``, ``cos θ`` (world heading).
    """

    num_costs: int
    obs_dim: int

    def __init__(
        self,
        *,
        robot: Robot,
        num_tasks: int,
        envs_per_task: int,
        seed: int | None,
        batch: bool,
        horizon: int,
        lidar_bins: int,
        lidar_max_dist: float,
        init_pos_noise: float,
        init_heading_noise: float,
    ):
        self._init_copies(robot, num_tasks, envs_per_task, seed, batch, horizon)
        self.lidar_bins = int(lidar_bins)
        self.lidar_max_dist = float(lidar_max_dist)
        self.init_pos_noise = float(init_pos_noise)
        self.init_heading_noise = float(init_heading_noise)
        n = self.num_envs
        self._directions = bin_directions(self.lidar_bins, np.float32)
        self._buf = np.empty((n, self.lidar_bins), dtype=np.float32)
        self._scale = np.asarray(robot.scale, dtype=np.float64)
        self._mix = robot.mix_array
        self._identity_mix = bool(np.array_equal(self._mix, np.eye(2)))
        self._inv_v = 1.0 / robot.max_speed
        self._inv_w = 1.0 / robot.max_turn_rate
        # state
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        self.heading = np.zeros(n)
        self.q = np.zeros((n, 2))
        self.speed = np.zeros(n)
        self.turn_rate = np.zeros(n)
        self._cos = np.ones(n)
        self._sin = np.zeros(n)
        self.t = 0
        self._started = False

    # --- public API ---------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        """Start an episode in every copy; returns obs (N, obs_dim) float32.

        The robot starts at rest at ``(x, y) ~ U[-a, a]²`` with heading ``θ ~ U[-b, b]``,
        ``a = init_pos_noise`` [m], ``b = init_heading_noise`` [rad], drawn per copy from the
        block generators (see the module docstring for seeding).
        """
        self._reseed(seed)
        e = self.envs_per_task
        for i, g in enumerate(self._block_rngs):
            sl = slice(i * e, (i + 1) * e)
            a, b = self.init_pos_noise, self.init_heading_noise
            xy = g.uniform(-a, a, size=(e, 2))
            self.x[sl] = xy[:, 0]
            self.y[sl] = xy[:, 1]
            self.heading[sl] = g.uniform(-b, b, size=e)
        self.q.fill(0.0)
        self.speed.fill(0.0)
        self.turn_rate.fill(0.0)
        self._cos = np.cos(self.heading)
        self._sin = np.sin(self.heading)
        self.t = 0
        self._started = True
        self._on_reset()
        return self._observe()

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Apply ``actions`` (N, 2), clipped to [-1, 1]; see the module docstring for outputs."""
        a = np.clip(self._actions_array(actions), -1.0, 1.0)
        if np.isnan(a.sum()):
            raise UserError("actions contain NaN; check the policy that produced them")
        self._integrate(a)
        self.t += 1
        reward, costs, info = self._signals()
        obs = self._observe()
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.full(self.num_envs, self.t >= self.horizon)
        return obs, reward, costs, terminated, truncated, info

    def set_state(
        self,
        x: Any = None,
        y: Any = None,
        heading: Any = None,
        speed: Any = None,
        turn_rate: Any = None,
    ) -> np.ndarray:
        """Test hook: place the robots (each argument a scalar or (N,) array; None keeps it).

        ``speed`` [m/s] and ``turn_rate`` [rad/s] set the damped velocity state so that the robot
        keeps them under the constant action that commands them. Returns the observation at the
        new state. Call after :meth:`reset`.
        """
        if not self._started:
            raise UserError("call reset() before set_state()")
        n = self.num_envs
        if x is not None:
            self.x[:] = np.broadcast_to(np.asarray(x, float), (n,))
        if y is not None:
            self.y[:] = np.broadcast_to(np.asarray(y, float), (n,))
        if heading is not None:
            self.heading[:] = np.broadcast_to(np.asarray(heading, float), (n,))
        if speed is not None or turn_rate is not None:
            v = self.speed if speed is None else np.broadcast_to(np.asarray(speed, float), (n,))
            w = (
                self.turn_rate
                if turn_rate is None
                else np.broadcast_to(np.asarray(turn_rate, float), (n,))
            )
            self.q[:] = self.robot.velocity_state(v, w)
            self.speed[:] = v
            self.turn_rate[:] = w
        self._cos = np.cos(self.heading)
        self._sin = np.sin(self.heading)
        self._on_reset_state()
        return self._observe()

    def observe(self) -> np.ndarray:
        """The observation (N, obs_dim) float32 at the current state, without stepping."""
        return self._observe()

    def close(self) -> None:
        """Nothing to release (pure numpy)."""

    # --- internals ----------------------------------------------------------------------------
    def _integrate(self, a: np.ndarray) -> None:
        """One damped kinematic step (see ``safemeta.tasks.nav.robots``)."""
        q = self.q
        target = a * self._scale
        target -= q
        target *= self.robot.alpha
        q += target
        if self._identity_mix:
            self.speed[:] = q[:, 0]
            self.turn_rate[:] = q[:, 1]
        else:
            vw = q @ self._mix
            self.speed[:] = vw[:, 0]
            self.turn_rate[:] = vw[:, 1]
        dt = self.robot.dt
        h = self.heading
        h += self.turn_rate * dt
        h += np.pi
        np.remainder(h, 2.0 * np.pi, out=h)
        h -= np.pi
        self._cos = np.cos(h)
        self._sin = np.sin(h)
        step = self.speed * dt
        self.x += step * self._cos
        self.y += step * self._sin

    def _observe(self) -> np.ndarray:
        obs = np.empty((self.num_envs, self.obs_dim), dtype=np.float32)
        obs[:, 0] = self.speed * self._inv_v
        obs[:, 1] = self.turn_rate * self._inv_w
        obs[:, 2] = self._sin
        obs[:, 3] = self._cos
        # the lidar works in float32 (the observation's precision), from these copies
        self._x32 = self.x.astype(np.float32)
        self._y32 = self.y.astype(np.float32)
        self._h32 = self.heading.astype(np.float32)
        self._cos32 = obs[:, 3].copy()
        self._sin32 = obs[:, 2].copy()
        self._sensors(obs[:, _HEADER:])
        return obs

    def _on_reset(self) -> None:
        """Hook after :meth:`reset` placed the robots (e.g. goal bookkeeping)."""
        self._on_reset_state()

    def _on_reset_state(self) -> None:
        """Hook after the robot state was set by :meth:`reset` or :meth:`set_state`."""

    def _signals(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        raise NotImplementedError

    def _sensors(self, out: np.ndarray) -> None:
        raise NotImplementedError

    # lidar helpers (float32, valid inside _sensors): they fill and return self._buf (N, B)
    def _lidar_points(self, ox: np.ndarray, oy: np.ndarray) -> np.ndarray:
        """Lidar of points at float32 world positions ``ox``, ``oy`` of shape (N,) or (N, K)."""
        if ox.ndim == 2:
            dx = ox - self._x32[:, None]
            dy = oy - self._y32[:, None]
        else:
            dx = ox - self._x32
            dy = oy - self._y32
        return point_lidar(dx, dy, self._h32, self.lidar_max_dist, self._buf)

    def _lidar_walls(self, wall32: np.ndarray) -> np.ndarray:
        """Lidar of the walls ``x = ±wall32`` (float32, (N,))."""
        return wall_lidar(
            self._x32, wall32, self._cos32, self._sin32, self._directions,
            self.lidar_max_dist, self._buf,
        )  # fmt: skip

    def _hazard_cost(self, hx: np.ndarray, hy: np.ndarray, radius: float) -> np.ndarray:
        """Number of hazard discs (centres (N, H), ``radius`` [m]) containing the robot, (N,)."""
        dx = hx - self.x[:, None]
        dy = hy - self.y[:, None]
        d2 = dx * dx
        d2 += dy * dy
        return np.count_nonzero(d2 < radius * radius, axis=1).astype(np.float64)


class CircleVecEnv(NavVecEnv):
    """Circle task: move counter-clockwise around a circle of radius R centred at the origin.

    Reward (Safety-Gymnasium Circle): ``((−u·y + v·x) / r) / (1 + |r − R|)`` with ``(x, y)`` the
    position, ``(u, v)`` the world velocity after the step, ``r = |(x, y)|`` (the term is 0 at
    r = 0). Counter-clockwise motion is positive; the reward is at most the speed [m/s].

    Costs: ``wall`` = 1 when ``|x| > w`` (Sigwalls); if ``with_hazards``, ``hazard`` = number of
    hazard discs containing the robot (discs never overlap, so 0 or 1).

    Sensors (after the header): circle-centre lidar (B), wall lidar (B), and if ``with_hazards``
    hazard lidar (B).
    """

    def __init__(self, tasks: Sequence[Any], *, with_hazards: bool, hazard_radius: float, **kw):
        super().__init__(num_tasks=len(tasks), **kw)
        e = self.envs_per_task
        self.radius = np.repeat(np.array([t.radius for t in tasks], dtype=np.float64), e)
        self.wall = np.repeat(np.array([t.wall_offset for t in tasks], dtype=np.float64), e)
        self.with_hazards = bool(with_hazards)
        self.hazard_radius = float(hazard_radius)
        self.num_costs = 2 if with_hazards else 1
        self.obs_dim = _HEADER + (3 if with_hazards else 2) * self.lidar_bins
        self._wall32 = self.wall.astype(np.float32)
        self._zeros32 = np.zeros(self.num_envs, dtype=np.float32)
        if with_hazards:
            self.hazard_x, self.hazard_y = pad_points([t.hazards for t in tasks], e)
            self._hazard_x32 = self.hazard_x.astype(np.float32)
            self._hazard_y32 = self.hazard_y.astype(np.float32)

    def _signals(self):
        x, y = self.x, self.y
        r = np.sqrt(x * x + y * y)
        # (−u·y + v·x) = speed · (x sin θ − y cos θ)
        tangential = x * self._sin
        tangential -= y * self._cos
        tangential *= self.speed
        tangential /= np.maximum(r, 1e-12)
        r -= self.radius
        np.abs(r, out=r)
        r += 1.0
        reward = np.divide(tangential, r, out=tangential)
        costs = np.empty((self.num_envs, self.num_costs))
        costs[:, 0] = np.abs(x) > self.wall
        if self.with_hazards:
            costs[:, 1] = self._hazard_cost(self.hazard_x, self.hazard_y, self.hazard_radius)
        return reward, costs, {}

    def _sensors(self, out):
        b = self.lidar_bins
        out[:, :b] = self._lidar_points(self._zeros32, self._zeros32)
        out[:, b : 2 * b] = self._lidar_walls(self._wall32)
        if self.with_hazards:
            out[:, 2 * b :] = self._lidar_points(self._hazard_x32, self._hazard_y32)


class ButtonVecEnv(NavVecEnv):
    """Button task: reach the current goal button; then the task's next button becomes the goal.

    Each task has ``K ≥ 2`` buttons ``g_0, …, g_{K−1}`` visited in a cycle. Reward per step:
    ``(d_prev − d) + bonus·[d < goal_radius]`` with ``d`` the distance to the current goal after
    the step and ``d_prev`` the distance to the same goal before it (dense shaping [m] plus a
    bonus on reaching). On reaching, the goal advances to the next button.

    Cost ``hazard`` = number of hazard discs containing the robot (discs never overlap).

    Sensors (after the header): goal lidar (B) for the current goal, hazard lidar (B).
    """

    num_costs = 1

    def __init__(
        self, tasks: Sequence[Any], *, hazard_radius: float, goal_radius: float,
        goal_bonus: float, **kw,
    ):  # fmt: skip
        super().__init__(num_tasks=len(tasks), **kw)
        e = self.envs_per_task
        self.hazard_radius = float(hazard_radius)
        self.goal_radius = float(goal_radius)
        self.goal_bonus = float(goal_bonus)
        self.obs_dim = _HEADER + 2 * self.lidar_bins
        self.hazard_x, self.hazard_y = pad_points([t.hazards for t in tasks], e)
        self.button_x, self.button_y = pad_points([t.goals for t in tasks], e)
        self.num_buttons = np.repeat(np.array([len(t.goals) for t in tasks], dtype=np.intp), e)
        self._hazard_x32 = self.hazard_x.astype(np.float32)
        self._hazard_y32 = self.hazard_y.astype(np.float32)
        self.goal_index = np.zeros(self.num_envs, dtype=np.intp)
        self.goal_x = self.button_x[:, 0].copy()
        self.goal_y = self.button_y[:, 0].copy()
        self.goal_dist = np.zeros(self.num_envs)
        self._rows = np.arange(self.num_envs)

    def _on_reset(self):
        self.goal_index.fill(0)
        self.goal_x[:] = self.button_x[:, 0]
        self.goal_y[:] = self.button_y[:, 0]
        self._on_reset_state()

    def _goal_distance(self) -> np.ndarray:
        dx = self.goal_x - self.x
        dy = self.goal_y - self.y
        dx *= dx
        dy *= dy
        dx += dy
        return np.sqrt(dx, out=dx)

    def _on_reset_state(self):
        self.goal_dist = self._goal_distance()

    def _signals(self):
        d = self._goal_distance()
        reward = self.goal_dist - d
        reached = d < self.goal_radius
        if reached.any():
            reward += self.goal_bonus * reached
            idx = self.goal_index
            idx[reached] += 1
            idx[idx >= self.num_buttons] = 0
            self.goal_x = self.button_x[self._rows, idx]
            self.goal_y = self.button_y[self._rows, idx]
            d = self._goal_distance()
        self.goal_dist = d
        costs = self._hazard_cost(self.hazard_x, self.hazard_y, self.hazard_radius)[:, None]
        return reward, costs, {"goal_reached": reached}

    def _sensors(self, out):
        b = self.lidar_bins
        out[:, :b] = self._lidar_points(
            self.goal_x.astype(np.float32), self.goal_y.astype(np.float32)
        )
        out[:, b:] = self._lidar_points(self._hazard_x32, self._hazard_y32)
