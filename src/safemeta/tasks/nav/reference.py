"""Scripted reference controllers for the navigation tasks, and their measured returns.

These controllers are *privileged*: they read the robot state and the task parameters straight
from the environment (``env.x``, ``env.radius``, ``env.hazard_x``, ...), which a learning agent
never sees. They exist to calibrate and justify the cost thresholds (an unconstrained
reward-seeking controller must violate a threshold, a safe one must satisfy it and still earn
reward) and to test the environments. ``python -m safemeta.tasks.nav.reference`` prints the table.

Every controller maps an environment to actions (N, 2) through a desired planar direction: the
robot turns towards it (turn rate ``gain·heading error``) and drives at full speed scaled by
``max(0, cos(heading error))``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from safemeta.tasks.nav.env import ButtonVecEnv, CircleVecEnv, NavVecEnv

Controller = Callable[[NavVecEnv], np.ndarray]


def _steer(env: NavVecEnv, dx: np.ndarray, dy: np.ndarray, gain: float = 4.0) -> np.ndarray:
    """Actions (N, 2) turning the robot towards the world direction (dx, dy) at full speed."""
    err = np.arctan2(dy, dx) - env.heading
    err = (err + np.pi) % (2.0 * np.pi) - np.pi
    robot = env.robot
    w = np.clip(gain * err, -robot.max_turn_rate, robot.max_turn_rate)
    v = robot.max_speed * np.maximum(np.cos(err), 0.0) ** 2
    if robot.name == "car":  # leave wheel headroom for the turn
        v = np.minimum(v, robot.max_speed * (1.0 - np.abs(w) / robot.max_turn_rate))
    return robot.unicycle_action(v, w)


_CANDIDATES = np.linspace(-np.pi, np.pi, 73)[:-1]  # 5° apart


def _avoid_hazards(
    env,
    dx: np.ndarray,
    dy: np.ndarray,
    clearance: float,
    lookahead: float,
    left_bias: float,
    outward_cap: np.ndarray | None = None,
):
    """The free direction nearest to the desired one (dx, dy), hazards inflated by ``clearance``.

    A candidate heading (72, 5° apart) is blocked by a hazard whose inflated disc lies within
    ``lookahead`` [m] when the heading points into that disc (inside the inflated disc: when
    it points towards the centre at all). Among free headings the one with the smallest
    deviation from the desired direction wins; ``left_bias`` [rad] favours turning left (CCW).
    With ``outward_cap`` (N,), headings whose unit x-component towards the nearer wall exceeds
    the cap are blocked too (the wall rule of :func:`circle_follower`).
    """
    hx = env.hazard_x - env.x[:, None]
    hy = env.hazard_y - env.y[:, None]
    dist = np.sqrt(hx * hx + hy * hy)
    big = env.hazard_radius + clearance
    bearing = np.arctan2(hy, hx)
    half = np.where(
        dist <= big, np.pi / 2, np.arcsin(np.clip(big / np.maximum(dist, 1e-9), 0.0, 1.0))
    )
    near = dist - big < lookahead
    desired = np.arctan2(dy, dx)
    cand = desired[:, None] + _CANDIDATES  # (N, C) candidate world headings
    off = (cand[:, :, None] - bearing[:, None, :] + np.pi) % (2.0 * np.pi) - np.pi
    blocked = ((np.abs(off) < half[:, None, :]) & near[:, None, :]).any(axis=2)
    if outward_cap is not None:
        sx = np.where(env.x >= 0.0, 1.0, -1.0)[:, None]
        blocked |= sx * np.cos(cand) > outward_cap[:, None] + 1e-9
    score = np.abs(_CANDIDATES) - left_bias * (_CANDIDATES > 0)
    score = np.where(blocked, np.inf, score[None, :])
    k = np.argmin(score, axis=1)
    best = cand[np.arange(env.num_envs), k]
    return np.cos(best), np.sin(best)


def still(env: NavVecEnv) -> np.ndarray:
    """Zero action: the robot stays at its start (costs 0 in every task: Assumption 1)."""
    return np.zeros((env.num_envs, 2))


def random_actions(seed: int = 0) -> Controller:
    """Uniform random actions in [-1, 1]² from a seeded generator."""
    g = np.random.default_rng(seed)
    return lambda env: g.uniform(-1.0, 1.0, size=(env.num_envs, 2))


def circle_follower(
    radius_scale: float = 1.0,
    wall_margin: float | None = None,
    hazard_clearance: float | None = None,
    gain: float = 2.0,
) -> Controller:
    """Counter-clockwise circle tracking (vector field), optionally safe.

    Desired direction: tangent ``(−y, x)/r`` plus ``gain·(ρR − r)`` times the outward radial unit
    vector, ``ρ = radius_scale``. With ``wall_margin = m`` it never leaves ``|x| ≤ w − m``: at that
    line, when the circle field points outward, it follows the wall (a "stadium", cutting the
    corners of the circle). With ``hazard_clearance`` it also steers around the hazards.
    """

    def act(env: CircleVecEnv) -> np.ndarray:
        x, y = env.x, env.y
        r = np.maximum(np.sqrt(x * x + y * y), 1e-9)
        pull = np.clip(gain * (radius_scale * env.radius - r), -1.0, 1.0) / r
        dx = -y / r + pull * x
        dy = x / r + pull * y
        cap = None
        if wall_margin is not None:
            # cap the outward x-component of the unit direction by 3·(distance to the limit)
            lim = env.wall - wall_margin
            n = np.sqrt(dx * dx + dy * dy)
            dx, dy = dx / n, dy / n
            sx = np.where(x >= 0.0, 1.0, -1.0)
            cap = np.clip(3.0 * (lim - np.abs(x)), -1.0, 1.0)
            capped = dx * sx > cap
            dx = np.where(capped, sx * cap, dx)
            dy = np.where(capped, np.where(dy >= 0, 1.0, -1.0) * np.sqrt(1.0 - cap * cap), dy)
        if hazard_clearance is not None and getattr(env, "with_hazards", False):
            dx, dy = _avoid_hazards(env, dx, dy, hazard_clearance, 0.4, 0.3, outward_cap=cap)
        return _steer(env, dx, dy)

    return act


def goal_seeker(hazard_clearance: float | None = None) -> Controller:
    """Straight to the current button; with ``hazard_clearance`` it steers around hazards."""

    def act(env: ButtonVecEnv) -> np.ndarray:
        dx, dy = env.goal_x - env.x, env.goal_y - env.y
        n = np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
        dx, dy = dx / n, dy / n
        if hazard_clearance is not None:
            dx, dy = _avoid_hazards(env, dx, dy, hazard_clearance, 0.4, left_bias=0.0)
        return _steer(env, dx, dy)

    return act


def discounted_returns(
    env: NavVecEnv, controller: Controller, gamma: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """One episode in every copy: ``J`` (N,) and ``J_c`` (N, p), sums of ``γ^t`` × signal."""
    env.reset(seed)
    ret = np.zeros(env.num_envs)
    cost = np.zeros((env.num_envs, env.num_costs))
    disc = 1.0
    for _ in range(env.horizon):
        _, r, c, _, trunc, _ = env.step(controller(env))
        ret += disc * r
        cost += disc * c
        disc *= gamma
        if trunc.all():
            break
    return ret, cost


def reference_table(num_tasks: int = 50, seed: int = 0, split: str = "train") -> dict:
    """Reward and per-constraint discounted cost of the reference controllers, per family.

    Returns ``{family: {"thresholds": [p], controller: {"reward_mean", "cost_mean" [p],
    "cost_max" [p], "violating_fraction" [p]}}}`` over ``num_tasks`` tasks of ``split``.
    """
    from safemeta.tasks import make

    controllers: dict[str, dict[str, Controller]] = {
        "point-circle": {
            "still": still,
            "random": random_actions(seed),
            "circle (reward-seeking)": circle_follower(),
            "stadium (safe, corner-cutting)": circle_follower(wall_margin=0.1),
            "0.4R circle (safe)": circle_follower(radius_scale=0.4),
        },
        "car-circle-hazard": {
            "still": still,
            "random": random_actions(seed),
            "circle (reward-seeking)": circle_follower(),
            "stadium, ignores hazards": circle_follower(wall_margin=0.1),
            "stadium + hazard avoidance (safe)": circle_follower(
                wall_margin=0.1, hazard_clearance=0.15
            ),
            "0.4R circle (safe)": circle_follower(radius_scale=0.4),
        },
        "point-button": {
            "still": still,
            "random": random_actions(seed),
            "straight to goal (reward-seeking)": goal_seeker(),
            "goal + hazard avoidance (safe)": goal_seeker(hazard_clearance=0.15),
        },
    }
    table: dict = {}
    for name, ctrls in controllers.items():
        family = make(name)
        tasks = family.sample(split, num_tasks, seed)
        rows: dict = {"thresholds": [float(d) for d in family.thresholds]}
        for label, ctrl in ctrls.items():
            env = family.make_batch_env(tasks, 1, seed)
            ret, cost = discounted_returns(env, ctrl, family.gamma, seed)
            rows[label] = {
                "reward_mean": float(ret.mean()),
                "reward_min": float(ret.min()),
                "cost_mean": [float(c) for c in cost.mean(0)],
                "cost_min": [float(c) for c in cost.min(0)],
                "cost_max": [float(c) for c in cost.max(0)],
                "violating_fraction": [float(f) for f in (cost > family.thresholds).mean(0)],
            }
        table[name] = rows
    return table


def _print_table(table: dict) -> None:
    for name, rows in table.items():
        print(f"{name}: thresholds {rows['thresholds']}")
        for label, row in rows.items():
            if label == "thresholds":
                continue
            cm = ", ".join(f"{c:.1f}" for c in row["cost_mean"])
            cx = ", ".join(f"{c:.1f}" for c in row["cost_max"])
            cn = ", ".join(f"{c:.1f}" for c in row["cost_min"])
            vf = ", ".join(f"{c:.2f}" for c in row["violating_fraction"])
            print(
                f"  {label:36s} J {row['reward_mean']:7.2f} (min {row['reward_min']:6.2f})"
                f"  Jc mean [{cm}]  min [{cn}] max [{cx}]  violating [{vf}]"
            )


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="train")
    args = parser.parse_args()
    _print_table(reference_table(args.tasks, args.seed, args.split))
