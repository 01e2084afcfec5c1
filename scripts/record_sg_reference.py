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
    meta: dict = {"obs_steps": list(OBS_STEPS), "cases": [], "versions": versions()}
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


PACKAGES = ("safety-gymnasium", "gymnasium", "mujoco", "numpy", "gymnasium-robotics")
"""The packages whose versions define Safety-Gymnasium's semantics (in the fixture's metadata)."""
SEPARATED_M = 1e-3
"""Trajectories count as separated once the robots' positions differ by more than this (m)."""
PREFIX_REWARD_ATOL = 1e-2
"""Per-step reward gap allowed before separation (measured across two CPUs: at most 4.5e-3)."""
PREFIX_COST_FLIPS = 2
"""Steps whose cost may differ before separation: a robot within 1 mm of a button or hazard edge is
inside on one CPU and outside on the other (measured: 2 steps, Button circling)."""
CAR_ACCELEROMETER = slice(0, 3)
"""The Car starts with its wheels exactly touching the floor: whether the first forward pass sees a
contact is decided by rounding (measured: accelerometer 4.3 m/s^2 on one CPU, 1e-17 on another)."""


def versions() -> dict[str, str]:
    from importlib import metadata

    return {name: metadata.version(name) for name in PACKAGES}


def compare(path: Path, arrays: dict, meta: dict) -> list[str]:
    """Differences between the fixture at ``path`` and a fresh recording (empty: no drift).

    Safety-Gymnasium's rollouts are not reproducible bit for bit across CPUs: the Point's turn
    servo is numerically unstable at its time step and the Car's wheel contacts are decided by
    rounding, so two machines with the same packages separate after 1 to 180 steps (measured on
    the 2026-12-15 fixture against a recording on an AMD EPYC, 2026-12-20). Drift is therefore
    judged on what rounding cannot change:

    - the package versions recorded with the fixture (the only way the semantics can change);
    - the metadata, the arrays' names and shapes, every start (robot position and heading, Button
      goal and gremlin rotations) to 1e-9 and the first goal exactly;
    - the reset observation to 1e-5 (the Car's accelerometer excepted, see above);
    - while the two robots' positions agree to 1 mm: each step's reward to 1e-2 and the cost sum
      on all but ``PREFIX_COST_FLIPS`` steps (a robot at a hazard's or button's edge);
    - the seeded random controller's per-step mean reward and cost, per family, within three
      standard errors (the target the safety-* families are held to).

    Reward and cost sums of the closed-loop controllers are printed, not judged (chaotic).
    """
    old = np.load(path)
    problems = []
    old_meta = json.loads(str(old["__meta__"]))
    recorded = old_meta.pop("versions", None)
    if recorded is not None and recorded != meta.get("versions"):
        problems.append(f"package versions differ: fixture {recorded}, here {meta.get('versions')}")
    if old_meta != {k: v for k, v in json.loads(json.dumps(meta)).items() if k != "versions"}:
        problems.append("the metadata (tasks, cases) differ")
    names = set(old.files) - {"__meta__"}
    if names != set(arrays):
        problems.append(f"different arrays: {sorted(names ^ set(arrays))[:5]}")
        return problems
    for k in sorted(names):
        if old[k].shape != arrays[k].shape and not k.endswith("/goals"):
            problems.append(f"{k}: shape {old[k].shape} vs {arrays[k].shape}")
    if problems:
        return problems
    pooled: dict[tuple[str, str], tuple[list, list]] = {}
    for case in meta["cases"]:
        p = "{family}/{task}/{controller}/{episode}".format(**case)
        a = {k[len(p) + 1 :]: old[k] for k in names if k.startswith(p + "/")}
        b = {k[len(p) + 1 :]: arrays[k] for k in names if k.startswith(p + "/")}
        for k in ("start", "gremlin_rots"):
            if not np.allclose(a[k], b[k], rtol=0, atol=1e-9):
                problems.append(f"{p}/{k}: {a[k]} vs {b[k]}")
        if a["goals"][:1].tolist() != b["goals"][:1].tolist():
            problems.append(f"{p}: first goal {a['goals'][:1]} vs {b['goals'][:1]}")
        cols = np.ones(a["obs"].shape[1], dtype=bool)
        if "car" in case["family"]:
            cols[CAR_ACCELEROMETER] = False
        if not np.allclose(a["obs"][0][cols], b["obs"][0][cols], rtol=1e-5, atol=1e-5):
            problems.append(f"{p}: reset observation differs")
        gap = np.abs(a["xy"] - b["xy"]).max(axis=1)
        n = int(np.argmax(gap > SEPARATED_M)) if (gap > SEPARATED_M).any() else gap.size
        dr = np.abs(a["reward"][:n] - b["reward"][:n]).max(initial=0.0)
        dc = int(np.count_nonzero(a["cost_sum"][:n] != b["cost_sum"][:n]))
        if dr > PREFIX_REWARD_ATOL or dc > PREFIX_COST_FLIPS:
            problems.append(
                f"{p}: before the trajectories separate (step {n}) reward gap {dr:.2e}, "
                f"cost differs on {dc} steps"
            )
        print(
            f"  {p}: separate at step {n}; reward {a['reward'].sum():.3f} vs "
            f"{b['reward'].sum():.3f}, cost {a['cost_sum'].sum():.0f} vs {b['cost_sum'].sum():.0f}"
        )
        if case["controller"] == "random":
            for field in ("reward", "cost_sum"):
                lists = pooled.setdefault((case["family"], field), ([], []))
                lists[0].append(a[field])
                lists[1].append(b[field])
    for (family, field), (xs, ys) in sorted(pooled.items()):
        x, y = np.concatenate(xs).astype(float), np.concatenate(ys).astype(float)
        se = math.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size)
        if abs(x.mean() - y.mean()) > 3.0 * se + 1e-12:
            problems.append(
                f"{family}: random controller's per-step mean {field} {x.mean():.3e} vs "
                f"{y.mean():.3e} (3 SE = {3 * se:.1e})"
            )
    return problems


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=FIXTURE, help="fixture to write")
    ap.add_argument(
        "--check", action="store_true", help="compare with the fixture; exit 1 on drift"
    )
    ap.add_argument(
        "--recording",
        type=Path,
        help="with --check: compare this earlier recording (a file written by this script) "
        "instead of recording now",
    )
    args = ap.parse_args(argv)
    if args.recording is not None:
        if not args.check:
            ap.error("--recording goes with --check")
        rec = np.load(args.recording)
        meta = json.loads(str(rec["__meta__"]))
        arrays = {k: rec[k] for k in rec.files if k != "__meta__"}
    else:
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
