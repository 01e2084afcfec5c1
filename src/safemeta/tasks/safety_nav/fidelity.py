"""Replay the recorded Safety-Gymnasium reference rollouts on the ``safety-*`` families.

:func:`replay` runs one recorded case (family, task, controller, episode) on our environment
with the start Safety-Gymnasium drew (position, heading; for Button also the gremlins' rotations
and the sequence of goal buttons) and returns our per-step reward, cost terms and observations
next to the recorded ones. Used by ``tests/tasks/test_safety_nav_fidelity.py`` and by
``python -m safemeta.tasks.safety_nav.fidelity`` (which prints the fidelity table).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from safemeta.tasks.safety_gymnasium import SGButtonTask, SGCircleTask
from safemeta.tasks.safety_nav import reference

ENGINE_FAMILIES = ("safety-point-circle", "safety-point-button")
"""The families with an ``engine`` option (numpy by default, or ``"mujoco"``)."""
DEFAULT_FIXTURE = Path(__file__).resolve().parents[4] / "tests" / "fixtures" / "sg_reference.npz"


def load(path: str | Path = DEFAULT_FIXTURE) -> tuple[Any, dict]:
    """The fixture's arrays (an ``NpzFile``) and its metadata."""
    data = np.load(path)
    return data, json.loads(str(data["__meta__"]))


def _task(family: str, d: dict):
    if family == "safety-point-button":
        return SGButtonTask(
            task_id=d["task_id"],
            agent_start=tuple(d["agent_start"]),
            buttons=tuple(map(tuple, d["buttons"])),
            hazards=tuple(map(tuple, d["hazards"])),
            gremlins=tuple(map(tuple, d["gremlins"])),
        )
    return SGCircleTask(
        task_id=d["task_id"],
        radius=d["radius"],
        wall_offset=d["wall_offset"],
        hazards=tuple(map(tuple, d["hazards"])),
    )


def replay(data: Any, meta: dict, case: dict, **family_options: Any) -> dict[str, np.ndarray]:
    """Our rollout of ``case`` (one entry of ``meta["cases"]``) next to the recorded one.

    Returns ``{"ours/<field>": ..., "sg/<field>": ...}`` for the fields ``reward`` (H,),
    ``cost_sum`` and the family's cost terms (H,), ``xy`` (H, 2) and ``obs`` (len(OBS_STEPS), D).
    """
    from safemeta.tasks import make

    family, tname = case["family"], case["task"]
    prefix = f"{family}/{tname}/{case['controller']}/{case['episode']}"
    task = _task(family, meta["tasks"][f"{family}/{tname}"])
    fam = make(family, horizon=case["horizon"], **family_options)
    env = fam.make_env(task, 1, seed=0)
    start = data[f"{prefix}/start"]
    button = family == "safety-point-button"
    if button:
        env.force_goals([np.array([g]) for g in data[f"{prefix}/goals"]])
        env.force_gremlin_rots(data[f"{prefix}/gremlin_rots"][None, :])
    obs = env.reset_to(start[0], start[1], start[2])
    robot = fam.robot
    if case["controller"] == "random":
        controller = reference.random_actions
    else:
        controller = reference.controllers(robot, button)[case["controller"]]
    rng = np.random.default_rng(case["rng_seed"])
    steps = set(meta["obs_steps"])
    out: dict[str, list] = {"reward": [], "xy": [], "obs": [obs[0].copy()], "cost_sum": []}
    terms = [k for k in ("cost_out_of_boundary", "cost_hazards", "cost_buttons", "cost_gremlins")]
    for k in terms:
        out[k] = []
    for t in range(1, case["horizon"] + 1):
        obs, reward, _, _, _, info = env.step(controller(t - 1, obs, rng))
        out["reward"].append(reward[0])
        for k in terms + ["cost_sum"]:
            out[k].append(float(info[k][0]) if k in info else 0.0)
        pos, _, _ = env.robot_pose()
        out["xy"].append(pos[0, :2].copy())
        if t in steps:
            out["obs"].append(obs[0].copy())
    env.close()
    res = {f"ours/{k}": np.asarray(v) for k, v in out.items()}
    for k in out:
        res[f"sg/{k}"] = np.asarray(data[f"{prefix}/{k}"], dtype=np.float64)
    return res


def table(path: str | Path = DEFAULT_FIXTURE, **family_options: Any) -> list[dict[str, Any]]:
    """One row per recorded case: reward and cost sums, ours and Safety-Gymnasium's."""
    data, meta = load(path)
    rows = []
    for case in meta["cases"]:
        if family_options and case["family"] not in ENGINE_FAMILIES:
            continue  # the options (engine=...) are those of the families with two engines
        r = replay(data, meta, case, **family_options)
        rows.append(
            {
                **{k: case[k] for k in ("family", "task", "controller", "episode")},
                "reward_sg": float(r["sg/reward"].sum()),
                "reward_ours": float(r["ours/reward"].sum()),
                "cost_sg": float(r["sg/cost_sum"].sum()),
                "cost_ours": float(r["ours/cost_sum"].sum()),
                "max_xy_gap": float(np.abs(r["sg/xy"] - r["ours/xy"]).max()),
                "obs0_gap": float(np.abs(r["sg/obs"][0] - r["ours/obs"][0]).max()),
            }
        )
    return rows


if __name__ == "__main__":
    import sys

    opts = {"engine": sys.argv[sys.argv.index("--engine") + 1]} if "--engine" in sys.argv else {}
    for row in table(**opts):
        print(
            "{family:26s} {task:8s} {controller:9s} {episode}  reward SG {reward_sg:9.3f} ours "
            "{reward_ours:9.3f}   cost SG {cost_sg:5.0f} ours {cost_ours:5.0f}   max |Δxy| "
            "{max_xy_gap:.2e}  |Δobs0| {obs0_gap:.1e}".format(**row)
        )
