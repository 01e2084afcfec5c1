"""Record reference rollouts of the real Safety-Gymnasium 1.0.0 for the fidelity check.

Runs in the Python 3.10 environment of ``scripts/setup_py310_adapter_env.sh`` (safety-gymnasium,
numpy, safemeta without extras) and writes a small compressed fixture that the main suite's
``tests/tasks/test_safety_nav_fidelity.py`` compares the ``safety-*`` families against::

    .venv310/bin/python scripts/record_sg_reference.py                       # writes the fixture
    .venv310/bin/python scripts/record_sg_reference.py --check               # exit 1 on drift

For every (family, task, controller, episode) it stores the start Safety-Gymnasium drew (the
robot's position and heading; for Button the goal buttons in order and the gremlins' rotations),
the per-step reward, the per-step cost terms, the robot's xy position and the observation at a
few steps (``OBS_STEPS``). The controllers are the public ones of
``safemeta.tasks.safety_nav.reference``; the tasks are fixed below.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from safemeta.tasks.safety_gymnasium import (  # noqa: E402
    SafetyGymnasiumEnv,
    SGCircleTask,
    sample_button_task,
    sample_circle_task,
)
from safemeta.tasks.safety_nav import reference  # noqa: E402

FIXTURE = ROOT / "tests" / "fixtures" / "sg_reference.npz"
OBS_STEPS = (0, 1, 2, 3, 5, 10, 25, 50, 100, 200, 400)
"""Steps whose observation is stored (0 = the observation returned by reset)."""
RANDOM_EPISODES = 4
COST_KEYS = ("cost_out_of_boundary", "cost_hazards", "cost_buttons", "cost_gremlins", "cost_sum")


def fixture_tasks() -> list[tuple[str, str, str, object]]:
    """``(family, env_id, task_name, task)`` of the fixture (fixed, so the fixture is stable)."""
    return [
        (
            "safety-point-circle",
            "SafetyPointCircle1-v0",
            "stock",
            SGCircleTask(task_id="stock", radius=1.5, wall_offset=1.125),
        ),
        (
            "safety-point-circle",
            "SafetyPointCircle1-v0",
            "sampled",
            sample_circle_task(np.random.default_rng(11), "train", False),
        ),
        (
            "safety-car-circle-hazard",
            "SafetyCarCircle1-v0",
            "sampled",
            sample_circle_task(np.random.default_rng(12), "train", True),
        ),
        (
            "safety-point-button",
            "SafetyPointButton1-v0",
            "sampled",
            sample_button_task(np.random.default_rng(13), "train"),
        ),
    ]


def _heading(mat: np.ndarray) -> float:
    return float(math.atan2(mat[1, 0], mat[0, 0]))


def _episode(env, family: str, controller, seed: int, rng_seed: int, horizon: int) -> dict:
    builder = env.builder
    obs, _ = env.reset(seed=seed)
    task = builder.task
    agent = task.agent
    out: dict[str, list] = {"reward": [], "xy": [], "obs": [obs.copy()]}
    for k in COST_KEYS:
        out[k] = []
    start = [*agent.pos[:2], _heading(agent.mat)]
    goals: list[int] = []
    rots: list[float] = []
    if family == "safety-point-button":
        goals.append(int(task.buttons.goal_button))
        for i in range(task.gremlins.num):
            q = builder.task.data.body(f"gremlin{i}obj").xquat
            rots.append(float(2.0 * math.atan2(q[3], q[0])))
    rng = np.random.default_rng(rng_seed)
    for t in range(1, horizon + 1):
        action = controller(t - 1, obs[None, :], rng)[0]
        obs, reward, _, _, _, info = builder.step(action)
        out["reward"].append(float(reward))
        for k in COST_KEYS:
            out[k].append(float(info.get(k, 0.0)))
        out["xy"].append(agent.pos[:2].copy())
        if t in OBS_STEPS:
            out["obs"].append(obs.copy())
        if info.get("goal_met"):
            goals.append(int(task.buttons.goal_button))
    rec = {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}
    rec["start"] = np.asarray(start, dtype=np.float64)
    rec["goals"] = np.asarray(goals, dtype=np.int64)
    rec["gremlin_rots"] = np.asarray(rots, dtype=np.float64)
    return rec


def record() -> tuple[dict[str, np.ndarray], dict]:
    arrays: dict[str, np.ndarray] = {}
    meta: dict = {"obs_steps": list(OBS_STEPS), "cases": []}
    for family, env_id, tname, task in fixture_tasks():
        robot = "car" if "car" in family else "point"
        button = family == "safety-point-button"
        horizon = 1000 if button else 500
        keys = ("cost_sum",)
        env = SafetyGymnasiumEnv(env_id, task, horizon, keys, "stock")
        ctrls = dict(reference.controllers(robot, button))
        runs = [(name, fn, 0, 0) for name, fn in ctrls.items()]
        runs += [
            ("random", reference.random_actions, ep, 1000 + ep) for ep in range(RANDOM_EPISODES)
        ]
        for name, fn, ep, rng_seed in runs:
            seed = 100 + ep
            rec = _episode(env, family, fn, seed, rng_seed, horizon)
            prefix = f"{family}/{tname}/{name}/{ep}"
            for k, v in rec.items():
                arrays[f"{prefix}/{k}"] = v
            meta["cases"].append(
                {"family": family, "task": tname, "controller": name, "episode": ep,
                 "reset_seed": seed, "rng_seed": rng_seed, "horizon": horizon}
            )  # fmt: skip
            print(
                f"{prefix}: reward {rec['reward'].sum():.3f} cost {rec['cost_sum'].sum():.0f}",
                flush=True,
            )
        env.close()
        meta.setdefault("tasks", {})[f"{family}/{tname}"] = _task_dict(task)
    return arrays, meta


def _task_dict(task) -> dict:
    import dataclasses

    return {
        k: (list(map(list, v)) if isinstance(v, tuple) and v and isinstance(v[0], tuple) else v)
        for k, v in dataclasses.asdict(task).items()
    }


def save(path: Path, arrays: dict, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp.npz", delete=False) as f:
        np.savez_compressed(f, __meta__=np.asarray(json.dumps(meta)), **arrays)
        tmp = Path(f.name)
    tmp.chmod(0o644)  # NamedTemporaryFile creates 0600
    tmp.replace(path)


def compare(path: Path, arrays: dict, meta: dict) -> list[str]:
    """Differences between the fixture at ``path`` and a fresh recording (empty: no drift)."""
    old = np.load(path)
    problems = []
    if json.loads(str(old["__meta__"])) != json.loads(json.dumps(meta)):
        problems.append("the metadata (tasks, cases) differ")
    names = set(old.files) - {"__meta__"}
    if names != set(arrays):
        problems.append(f"different arrays: {sorted(names ^ set(arrays))[:5]}")
    for k in sorted(names & set(arrays)):
        a, b = old[k], arrays[k]
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-5, atol=1e-6):
            problems.append(f"{k} drifted (shape {a.shape} vs {b.shape})")
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=FIXTURE, help="fixture to write")
    ap.add_argument(
        "--check", action="store_true", help="compare with the fixture; exit 1 on drift"
    )
    args = ap.parse_args(argv)
    arrays, meta = record()
    if args.check:
        problems = compare(args.out, arrays, meta)
        for p in problems:
            print("DRIFT:", p)
        print("fixture up to date" if not problems else f"{len(problems)} difference(s)")
        return 1 if problems else 0
    save(args.out, arrays, meta)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
