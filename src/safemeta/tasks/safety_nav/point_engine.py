"""The MuJoCo Point of the Circle world, stepped in numpy: MuJoCo's equations for this model.

The Point of :func:`safemeta.tasks.safety_nav.models.point_model` without a floor (the Circle
world: nothing can touch it) has three degrees of freedom ``q = (x, y, θ)`` (slides along the
world axes, hinge about z) and no constraints, so one MuJoCo step is a few array operations, done
here for all copies at once, exactly as MuJoCo's Euler integrator does them:

- body: mass ``m`` (sphere of radius 0.1 and box of half-size 0.05 at 0.1 m ahead, density 1),
  centre of mass ``c = cx`` ahead of the origin, inertia ``I_c`` about the vertical through the
  centre of mass (all three read from the compiled model);
- mass matrix ``M(θ) = [[m, 0, −m cx sin θ], [0, m, m cx cos θ], [·, ·, I_c + m cx²]]``,
  bias force ``b = (−m cx ω² cos θ, −m cx ω² sin θ, 0)`` (centripetal; gravity has no effect);
- actuators: ``f₁ = clamp(a₀, ±0.05)`` along the heading through the gear 0.3; the turning
  servo ``f₂ = clamp(a₁ − 0.3 ω, ±0.05)`` through the gear 0.3 (MuJoCo clamps the control to
  [−1, 1] first);
- Euler step with implicit joint damping ``D = diag(0.01, 0.01, 0.005)`` (MuJoCo's default):
  ``q̈ = (M + h D)⁻¹ (τ − D q̇ − b)``, ``q̇ ← q̇ + h q̈``, ``q ← q + h q̇``;
- sensors at the site (the body origin) after the steps, with the control held: accelerometer
  ``Rᵀ (a, g)`` with the explicit ``a = (M⁻¹ (τ − D q̇ − b))_{x,y}``, velocimeter ``Rᵀ (ẋ, ẏ, 0)``,
  gyro ``(0, 0, ω)``, magnetometer ``Rᵀ (0, −0.5, 0)``.

``tests/tasks/test_safety_nav.py`` checks it against ``mujoco.rollout`` on the same model (to
rounding over the first steps; the turning servo is numerically unstable at this time step, see
the fidelity notes, so rounding differences grow later, as between MuJoCo versions). It is about
20 times faster than the rollout for 1,024 copies.
"""

from __future__ import annotations

import numpy as np

from safemeta.tasks.safety_nav import models

GRAVITY = 9.81
MAGNETIC = (0.0, -0.5, 0.0)
DAMPING = (0.01, 0.01, 0.005)
GEAR = 0.3
FORCE_LIMIT = 0.05


def _mass_properties() -> tuple[float, float, float]:
    """(mass, centre-of-mass offset cx, inertia about the vertical through the centre of mass)
    of the Point, computed like MuJoCo from its geoms (density 1)."""
    rho = 1.0
    m_s = rho * 4.0 / 3.0 * np.pi * 0.1**3
    m_b = rho * 0.1**3
    m = m_s + m_b
    cx = m_b * 0.1 / m
    i_s = 0.4 * m_s * 0.1**2
    i_b = m_b * (0.1**2 + 0.1**2) / 12.0
    i_c = i_s + m_s * cx**2 + i_b + m_b * (0.1 - cx) ** 2
    return m, cx, i_c


class PointEngine:
    """Drop-in for :class:`~safemeta.tasks.safety_nav.engine.RolloutEngine` for the Circle Point.

    States are full-physics rows ``[time, x, y, θ, ẋ, ẏ, ω]`` (MuJoCo's layout for this model);
    sensor data rows are ``[accelerometer (3), velocimeter (3), gyro (3), magnetometer (3)]``.
    """

    def __init__(self, num_envs: int, frame_skip: int = models.FRAME_SKIP):
        self.num_envs = int(num_envs)
        self.frame_skip = int(frame_skip)
        self.h = models.POINT_TIMESTEP
        self.mass, self.cx, self.inertia = _mass_properties()
        self.nstate = 7
        self.qpos_slice = slice(1, 4)
        self.qvel_slice = slice(4, 7)
        self.joint_qpos_adr = {"x": 0, "y": 1, "z": 2}
        self.joint_dof_adr = {"x": 0, "y": 1, "z": 2}
        names = ("accelerometer", "velocimeter", "gyro", "magnetometer")
        self.sensor_adr = {k: slice(3 * i, 3 * i + 3) for i, k in enumerate(names)}
        self.reference_state = np.zeros(self.nstate)
        self.state = np.zeros((self.num_envs, self.nstate))

    @staticmethod
    def _controls(ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The motor force ``clamp(clamp(a₀, ±1), ±0.05)`` and the servo's clamped command
        ``clamp(a₁, ±1)`` of every copy (constant over an environment step's physics steps)."""
        f1 = np.clip(np.clip(ctrl[:, 0], -1.0, 1.0), -FORCE_LIMIT, FORCE_LIMIT)
        return f1, np.clip(ctrl[:, 1], -1.0, 1.0)

    def _accel(self, th, w, vx, vy, ctrl, implicit: bool, controls=None):
        """Generalised accelerations (ẍ, ÿ, ω̇) of every copy (see the module doc);
        ``controls``: :meth:`_controls` of ``ctrl``, if already computed."""
        m, cx, h = self.mass, self.cx, self.h
        dx, dy, dz = DAMPING
        c, s = np.cos(th), np.sin(th)
        f1, a1 = self._controls(ctrl) if controls is None else controls
        f2 = np.clip(a1 - GEAR * w, -FORCE_LIMIT, FORCE_LIMIT)
        mcw2 = m * cx * w * w
        r0 = GEAR * f1 * c - dx * vx + mcw2 * c
        r1 = GEAR * f1 * s - dy * vy + mcw2 * s
        r2 = GEAR * f2 - dz * w
        # solve [[a, 0, -p s], [0, b, p c], [-p s, p c, e]] q̈ = r  (a, b, e with h·D if implicit)
        a = m + (h * dx if implicit else 0.0)
        b = m + (h * dy if implicit else 0.0)
        e = self.inertia + m * cx * cx + (h * dz if implicit else 0.0)
        p = m * cx
        ps, pc = p * s, p * c
        schur = e - ps * ps / a - pc * pc / b
        w_acc = (r2 + ps * r0 / a - pc * r1 / b) / schur
        x_acc = (r0 + ps * w_acc) / a
        y_acc = (r1 - pc * w_acc) / b
        return x_acc, y_acc, w_acc

    def _sensors(self, ctrl: np.ndarray) -> np.ndarray:
        st = self.state
        th, vx, vy, w = st[:, 3], st[:, 4], st[:, 5], st[:, 6]
        ax, ay, _ = self._accel(th, w, vx, vy, ctrl, implicit=False)
        c, s = np.cos(th), np.sin(th)
        out = np.zeros((self.num_envs, 12))
        out[:, 0] = ax * c + ay * s
        out[:, 1] = -ax * s + ay * c
        out[:, 2] = GRAVITY
        out[:, 3] = vx * c + vy * s
        out[:, 4] = -vx * s + vy * c
        out[:, 8] = w
        bx, by, _ = MAGNETIC
        out[:, 9] = bx * c + by * s
        out[:, 10] = -bx * s + by * c
        return out

    def sensors_now(self, *_: object) -> np.ndarray:
        """Sensor data at the current states with zero controls (reset)."""
        return self._sensors(np.zeros((self.num_envs, 2)))

    def step_physics(self, ctrl: np.ndarray, nsteps: int, after_each=None) -> None:
        """``nsteps`` Euler physics steps of every copy under ``ctrl`` (N, 2), in place;
        ``after_each(j, ẋ, ẏ, ω)`` is called after physics step ``j`` with the new velocities
        (N,) (the positions are written back at the end)."""
        st = self.state
        h = self.h
        x, y, th = st[:, 1].copy(), st[:, 2].copy(), st[:, 3].copy()
        vx, vy, w = st[:, 4].copy(), st[:, 5].copy(), st[:, 6].copy()
        time = st[:, 0]
        controls = self._controls(ctrl)
        for j in range(nsteps):
            ax, ay, aw = self._accel(th, w, vx, vy, ctrl, implicit=True, controls=controls)
            vx += h * ax
            vy += h * ay
            w += h * aw
            x += h * vx
            y += h * vy
            th += h * w
            time += h  # as MuJoCo: one step at a time
            if after_each is not None:
                after_each(j, vx, vy, w)
        st[:, 1], st[:, 2], st[:, 3] = x, y, th
        st[:, 4], st[:, 5], st[:, 6] = vx, vy, w

    def step(self, ctrl: np.ndarray, *_: object) -> np.ndarray:
        """``frame_skip`` Euler steps under ``ctrl`` (N, 2); the sensor data of the new states."""
        self.step_physics(ctrl, self.frame_skip)
        return self._sensors(ctrl)

    def close(self) -> None:
        """Nothing to release."""
