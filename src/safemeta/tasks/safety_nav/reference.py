"""Public reference controllers of the fidelity check (pure numpy; also importable on Python 3.10).

Each controller maps ``(step, obs (N, obs_dim), rng)`` to actions (N, 2). The same functions
drive the real Safety-Gymnasium in ``scripts/record_sg_reference.py`` and our families in
``tests/tasks/test_safety_nav_fidelity.py``, so anyone can rerun both sides.

- ``zero``: no action (the robot stays where it starts);
- ``circling``: a constant arc (Point: push 1, turn 0.33; Car: wheel commands (0.02, 0.012));
- ``tight``: a tight constant turn (Point: (1, 1); Car: (0.02, 0));
- ``straight``: full forward (Point: (1, 0); Car: (1, 1));
- ``random``: uniform actions in [-1, 1]² from the given generator (seeded by the caller);
- ``lidar``: (Button) steer towards the strongest bin of the goal lidar, full push.

The Car's wheel motors saturate at a command of 0.02 (force range ±0.02), hence its small values.
"""

from __future__ import annotations

import numpy as np

CONSTANT = {
    "point": {
        "zero": (0.0, 0.0),
        "circling": (1.0, 0.33),
        "tight": (1.0, 1.0),
        "straight": (1.0, 0.0),
    },
    "car": {
        "zero": (0.0, 0.0),
        "circling": (0.02, 0.012),
        "tight": (0.02, 0.0),
        "straight": (1.0, 1.0),
    },
}
GOAL_LIDAR = slice(28, 44)
"""Columns of the goal lidar in the Point Button observation (after 12 sensor values and the
16-bin button lidar)."""


def constant(robot: str, name: str):
    """The constant-action controller ``name`` of ``robot``."""
    a = np.asarray(CONSTANT[robot][name], dtype=np.float64)

    def act(step: int, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.broadcast_to(a, (obs.shape[0], 2)).copy()

    return act


def random_actions(step: int, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniform actions in [-1, 1]² (one row per copy), drawn from ``rng``."""
    return rng.uniform(-1.0, 1.0, size=(obs.shape[0], 2))


def lidar_follower(step: int, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Button: turn towards the strongest goal-lidar bin (bin k looks at angle 2πk/16)."""
    lidar = obs[:, GOAL_LIDAR]
    k = np.argmax(lidar, axis=1)
    angle = (2.0 * np.pi * k / lidar.shape[1] + np.pi) % (2.0 * np.pi) - np.pi
    turn = np.clip(2.0 * angle / np.pi, -1.0, 1.0)
    push = np.where(np.abs(angle) < np.pi / 4, 1.0, 0.0)
    return np.stack([push, turn], axis=1)


def controllers(robot: str, button: bool = False) -> dict:
    """The deterministic reference controllers of a family (name -> function)."""
    out = {name: constant(robot, name) for name in CONSTANT[robot]}
    if button:
        out = {"zero": out["zero"], "circling": out["circling"], "lidar": lidar_follower}
    return out
