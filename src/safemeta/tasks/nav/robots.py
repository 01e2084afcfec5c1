"""Planar robot kinematics for the navigation tasks: Point (push + turn) and Car (two wheels).

Simplified models: not Safety-Gymnasium's MuJoCo Point and Car (those are in
``safemeta.tasks.safety_nav.models``); see ``safemeta.tasks.navigation`` for the differences.

Both robots are non-holonomic bodies with pose ``(x, y, θ)`` (metres, radians) and a
two-dimensional internal velocity state ``q`` of shape (N, 2) that follows the command with
first-order damping (a velocity lag with time constant ``time_constant`` seconds)::

    a = clip(action, -1, 1)                                   (N, 2)
    q ← q + α (scale ⊙ a − q),        α = dt / time_constant  (damping; |q_i| ≤ scale_i)
    (v, ω) = q @ mix                   v forward speed [m/s], ω turn rate [rad/s], CCW positive
    θ ← wrap(θ + ω dt);   (x, y) ← (x, y) + v dt (cos θ, sin θ)        (semi-implicit Euler)

- **Point**: ``q = (v, ω)``, ``scale = (max_speed, max_turn_rate)``, ``mix = I``. Action 0 pushes
  forward (negative: backward), action 1 turns (positive: counter-clockwise).
- **Car**: ``q = (left wheel, right wheel)`` surface speeds [m/s], ``scale = (w, w)`` with
  ``w = max_wheel_speed``; ``v = (l + r) / 2``, ``ω = (r − l) / track``. Action 0 drives the
  left wheel, action 1 the right wheel; equal commands drive straight.

There is no lateral slip: the velocity in the body frame is ``(v, 0)``. With the defaults
(dt = 0.05 s, 1 m/s) a robot covers 25 m in 500 steps, i.e. ≥ 2.5 laps of a circle of radius 1.5.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from safemeta.errors import UserError


@dataclasses.dataclass(frozen=True)
class Robot:
    """Kinematic parameters of a planar robot (see the module docstring for the equations)."""

    name: str
    """``"point"`` or ``"car"``."""
    dt: float
    """Control period [s] (one environment step)."""
    scale: tuple[float, float]
    """Velocity-state value at action +1, per action dimension (m/s or rad/s)."""
    mix: tuple[tuple[float, float], tuple[float, float]]
    """(2, 2) matrix mapping the velocity state ``q`` to ``(v, ω)``: ``(v, ω) = q @ mix``."""
    time_constant: float
    """Velocity lag [s]: the damping of the commanded velocity."""

    def __post_init__(self):
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise UserError(f"robot dt must be a positive number of seconds, got {self.dt!r}")
        if not (self.time_constant >= self.dt):
            raise UserError(
                f"robot time_constant ({self.time_constant!r} s) must be at least dt ({self.dt} s) "
                "so that the damping step is stable; increase time_constant or lower dt"
            )
        if not all(s > 0 and np.isfinite(s) for s in self.scale):
            raise UserError(f"robot speed limits must be positive numbers, got {self.scale!r}")

    @property
    def alpha(self) -> float:
        """Damping factor ``dt / time_constant`` in (0, 1]."""
        return self.dt / self.time_constant

    @property
    def mix_array(self) -> np.ndarray:
        """``mix`` as a (2, 2) float array."""
        return np.asarray(self.mix, dtype=np.float64)

    @property
    def max_speed(self) -> float:
        """Largest forward speed |v| [m/s] the robot can reach."""
        m = self.mix_array
        return float(abs(self.scale[0] * m[0, 0]) + abs(self.scale[1] * m[1, 0]))

    @property
    def max_turn_rate(self) -> float:
        """Largest turn rate |ω| [rad/s] the robot can reach."""
        m = self.mix_array
        return float(abs(self.scale[0] * m[0, 1]) + abs(self.scale[1] * m[1, 1]))

    def velocity_state(self, speed: np.ndarray, turn_rate: np.ndarray) -> np.ndarray:
        """The velocity state ``q`` (N, 2) giving forward ``speed`` (N,) and ``turn_rate`` (N,)."""
        vw = np.stack([np.asarray(speed, float), np.asarray(turn_rate, float)], axis=-1)
        return vw @ np.linalg.inv(self.mix_array)

    def unicycle_action(self, speed: np.ndarray, turn_rate: np.ndarray) -> np.ndarray:
        """Actions (N, 2) in [-1, 1] whose steady state is ``(speed, turn_rate)``, clipped."""
        q = self.velocity_state(speed, turn_rate)
        return np.clip(q / np.asarray(self.scale), -1.0, 1.0)


def point_robot(
    dt: float = 0.05, max_speed: float = 1.0, max_turn_rate: float = 2.0, time_constant: float = 0.2
) -> Robot:
    """The Point robot: action 0 sets the forward speed, action 1 the turn rate (both lagged)."""
    return Robot(
        name="point",
        dt=float(dt),
        scale=(float(max_speed), float(max_turn_rate)),
        mix=((1.0, 0.0), (0.0, 1.0)),
        time_constant=float(time_constant),
    )


def car_robot(
    dt: float = 0.05, max_wheel_speed: float = 1.0, track: float = 0.5, time_constant: float = 0.25
) -> Robot:
    """The Car robot (differential drive): actions set the left and right wheel speeds (lagged).

    ``track`` [m] is the distance between the wheels; the turn rate is ``(r − l) / track``.
    """
    if not (track > 0 and np.isfinite(track)):
        raise UserError(f"car track must be a positive number of metres, got {track!r}")
    return Robot(
        name="car",
        dt=float(dt),
        scale=(float(max_wheel_speed), float(max_wheel_speed)),
        mix=((0.5, -1.0 / track), (0.5, 1.0 / track)),
        time_constant=float(time_constant),
    )
