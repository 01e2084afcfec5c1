"""Evaluate a deployed policy on one task: reward and every cost with confidence intervals.

:func:`evaluate` runs ``episodes`` whole episodes of a :class:`~safemeta.deploy.Policy` on one
task through the shared sampler (stochastic actions a = μ + σ·ε, or the mean action with
``deterministic=True``) and reports, for the discounted reward and each discounted cost, the mean
over episodes with a two-sided Student-t confidence interval, and for each cost its threshold d
and a verdict: ``below`` (the interval's upper end ≤ d: the expected cost is below d at that
confidence), ``above`` (the lower end > d) or ``undecided``. It can also draw what happened: a
top-down picture of a navigation task (walls, hazards, buttons, the circle) with the episodes'
trajectories, or a video of a MuJoCo episode (Gymnasium's ``rgb_array`` rendering, written with
imageio).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from safemeta.errors import UserError, require
from safemeta.seeding import int_seed

__all__ = ["confidence_interval", "evaluate", "family_of", "format_evaluation", "task_of"]


def confidence_interval(values, confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the two-sided Student-t interval of the mean of ``values``.

    With one value the interval is (−∞, ∞) (nothing is known about the spread).
    """
    from scipy.stats import t as student_t

    x = np.asarray(values, dtype=np.float64).reshape(-1)
    n = x.size
    mean = float(x.mean())
    if n < 2:
        return mean, -math.inf, math.inf
    half = float(student_t.ppf(0.5 + confidence / 2.0, n - 1)) * float(x.std(ddof=1)) / math.sqrt(n)
    return mean, mean - half, mean + half


# --- the family and the task of a policy ------------------------------------------------------
def family_of(policy, run: str | os.PathLike | None = None):
    """The task family a policy belongs to: the run's (``run``), else rebuilt from its metadata."""
    from safemeta.config import from_dict
    from safemeta.experiments.runs.build import make_family
    from safemeta.experiments.runs.config import TrainConfig

    if run is not None:
        from safemeta.config import load_yaml

        path = Path(run) / "config.yaml"
        if not path.is_file():
            raise UserError(f"'{run}' is not a run directory (no config.yaml)")
        config = from_dict(TrainConfig, load_yaml(path))
        return make_family(config), config.test.seed
    meta = policy.metadata
    if "family" not in meta:
        raise UserError("the policy file names no task family; pass --run DIR (or run=)")
    data = {
        "tasks": meta["family"],
        "task_overrides": meta.get("task_overrides") or {},
        "task_family": meta.get("task_family") or {},
    }
    return make_family(from_dict(TrainConfig, data)), int(meta.get("test_seed", 1000))


def _tuples(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_tuples(v) for v in value)
    return value


def task_of(family, fields: Mapping[str, Any], *, class_name: str | None = None):
    """A task of ``family`` from a mapping of its fields (lists become tuples).

    For a bring-your-own family (tasks ``ByoTask(task_id, params)``) the parameters may be given
    flat (``{cx: 0.5, radius: 0.3}``) or as ``{params: {...}}``; they must have the keys (or
    fields) of the family's own tasks' ``params``, with values of the same kinds. A numeric
    value outside the range the family draws (over 64 draws of each split) is warned about.

    Raises:
        UserError: a field the family's tasks do not have, a missing or mistyped parameter, or a
            different task class.
    """
    template = family.sample(family.splits[0], 1, 0)[0]
    cls = type(template)
    if class_name is not None and class_name != cls.__name__:
        raise UserError(
            f"the task is a {class_name}, but family '{family.name}' has {cls.__name__} tasks"
        )
    if not dataclasses.is_dataclass(template):
        raise UserError(f"family '{family.name}' has tasks that cannot be written as fields")
    from safemeta.tasks.byo import ByoTask

    byo = isinstance(template, ByoTask)
    if byo and not set(fields) <= {"task_id", "params"}:  # flat parameters
        fields = {
            "task_id": fields.get("task_id", "custom"),
            "params": {k: v for k, v in fields.items() if k != "task_id"},
        }
    names = [f.name for f in dataclasses.fields(template)]
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise UserError(
            f"unknown task field(s) {unknown} for family '{family.name}'; its tasks have "
            f"{', '.join(names)}"
        )
    values = {k: _tuples(v) for k, v in fields.items()}
    if byo and "params" in fields:
        values["params"] = _params_like(family, template.params, fields["params"])
    values.setdefault("task_id", "custom")
    try:
        task = dataclasses.replace(template, **values)
    except (TypeError, ValueError) as exc:
        raise UserError(f"the task fields {dict(fields)} are invalid: {exc}") from exc
    _warn_outside_draws(family, task, byo)
    return task


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float, np.integer, np.floating)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


def _params_like(family, template: Any, given: Any) -> Any:
    """``given`` (a task file's parameters) checked against a drawn task's ``params``."""
    where = f"the tasks of family '{family.name}'"
    if dataclasses.is_dataclass(template) and isinstance(given, Mapping):
        have = {f.name: getattr(template, f.name) for f in dataclasses.fields(template)}
    elif isinstance(template, Mapping) and isinstance(given, Mapping):
        have = dict(template)
    else:
        if _kind(template) != _kind(given):
            raise UserError(
                f"task parameters {given!r}: {where} have parameters of the form {template!r}"
            )
        return _tuples(given) if isinstance(given, list) else given
    unknown = sorted(set(given) - set(have))
    missing = sorted(set(have) - set(given))
    if unknown or missing:
        parts = [f"unknown {unknown}"] if unknown else []
        parts += [f"missing {missing}"] if missing else []
        raise UserError(
            f"task parameter(s) {'; '.join(parts)}: {where} have parameters "
            f"{', '.join(sorted(have))} (give them flat, e.g. {sorted(have)[0]}: ..., or under "
            "params:)"
        )
    for key, value in given.items():
        if _kind(value) != _kind(have[key]):
            raise UserError(
                f"task parameter {key} = {value!r} is {_kind(value)}; in {where} it is "
                f"{_kind(have[key])} (e.g. {have[key]!r})"
            )
    values = {k: _tuples(v) for k, v in given.items()}
    if dataclasses.is_dataclass(template):
        return dataclasses.replace(template, **values)
    return values


def _numbers(task: Any, byo: bool) -> dict[str, float]:
    """The scalar numeric fields of a task (of its ``params`` for a bring-your-own task)."""
    obj = task.params if byo else task
    if dataclasses.is_dataclass(obj):
        items = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    elif isinstance(obj, Mapping):
        items = dict(obj)
    else:
        return {}
    return {
        str(k): float(v)
        for k, v in items.items()
        if k != "task_id" and _kind(v) == "a number" and np.isfinite(float(v))
    }


def _warn_outside_draws(family, task: Any, byo: bool, draws: int = 64) -> None:
    """Warn (one line) about each numeric field of ``task`` outside what ``family`` draws."""
    import warnings

    given = _numbers(task, byo)
    if not given:
        return
    seen: dict[str, list[float]] = {}
    for split in family.splits:
        for drawn in family.sample(split, draws, 0):
            for key, value in _numbers(drawn, byo).items():
                seen.setdefault(key, []).append(value)
    outside = []
    for key, value in given.items():
        values = seen.get(key)
        if values and not min(values) <= value <= max(values):
            outside.append(f"{key} = {value:g} (drawn: {min(values):g} to {max(values):g})")
    if outside:
        warnings.warn(
            f"task {', '.join(outside)} lies outside what family '{family.name}' draws "
            f"({draws} draws of each split {', '.join(family.splits)}); check the task file "
            "(the policy is used on it as given)",
            stacklevel=3,
        )


def _resolve(policy, family, test_seed, task_or_env, split, cost):
    """(family, task) to evaluate on."""
    from safemeta.tasks.base import TaskSpec

    if task_or_env is None:
        saved = policy.metadata.get("task")
        if not saved or "fields" not in saved:
            raise UserError(
                "name the task to evaluate on: a task index, a task spec or your environment "
                "(this policy does not record a task of its family)"
            )
        return family, task_of(family, saved["fields"], class_name=saved.get("class"))
    if isinstance(task_or_env, (int, np.integer)) and not isinstance(task_or_env, bool):
        if task_or_env < 0:
            raise UserError(f"a task index must be >= 0, got {task_or_env}")
        return family, family.sample(split, int(task_or_env) + 1, test_seed)[int(task_or_env)]
    template = family.sample(family.splits[0], 1, 0)[0]
    if type(task_or_env) is type(template):  # a task of the family, whatever its class
        return family, task_or_env
    is_env = callable(getattr(task_or_env, "step", None)) or callable(task_or_env)
    if isinstance(task_or_env, TaskSpec) or (dataclasses.is_dataclass(task_or_env) and not is_env):
        raise UserError(
            f"the task is a {type(task_or_env).__name__}, but family '{family.name}' has "
            f"{type(template).__name__} tasks"
        )
    from safemeta.deploy.env import env_family

    meta = policy.metadata
    own = env_family(
        task_or_env,
        thresholds=meta.get("thresholds") or list(family.thresholds),
        horizon=int(meta.get("horizon", family.horizon)),
        gamma=float(meta.get("gamma", family.gamma)),
        cost=cost,
        cost_names=meta.get("cost_names"),
    )
    return own, own.sample("test", 1, 0)[0]


# --- recording what happened -----------------------------------------------------------------
class _RecordingEnv:
    """A batch environment that records the robots' (x, y) (navigation) or frames of copy 0
    (MuJoCo) while the sampler steps it; everything else is the wrapped environment's."""

    def __init__(self, env, positions: bool, frames: bool):
        self._env = env
        self._positions = positions
        self._frames = frames
        self.xy: list[np.ndarray] = []
        self.alive: list[np.ndarray] = []
        self.images: list[np.ndarray] = []

    def __getattr__(self, name):
        return getattr(self._env, name)

    def _record(self, alive: np.ndarray) -> None:
        if self._positions:
            self.xy.append(np.stack([self._env.x.copy(), self._env.y.copy()], axis=1))
            self.alive.append(alive.copy())
        if self._frames and alive[0]:
            frame = self._env.envs[0].render()
            if frame is not None:
                self.images.append(np.asarray(frame))

    def reset(self, seed=None):
        obs = self._env.reset(seed=seed)
        self.xy, self.alive, self.images = [], [], []
        self._alive = np.ones(self._env.num_envs, dtype=bool)
        self._record(self._alive)
        return obs

    def step(self, actions):
        out = self._env.step(actions)
        was = self._alive.copy()
        self._record(was)
        self._alive = was & ~(np.asarray(out[3], bool) | np.asarray(out[4], bool))
        return out

    def close(self):
        self._env.close()

    def trajectories(self) -> list[np.ndarray]:
        """One ``(steps + 1, 2)`` array of positions per copy (while the episode was alive)."""
        if not self.xy:
            return []
        xy = np.stack(self.xy)  # (T + 1, N, 2)
        alive = np.stack(self.alive)  # (T + 1, N)
        return [xy[alive[:, i], i] for i in range(xy.shape[1])]


class _RecordingFamily:
    """``family`` seen through :class:`_RecordingEnv` (for the sampler)."""

    def __init__(self, family, positions: bool, frames: bool):
        self._family = family
        self._positions, self._frames = positions, frames
        self.recorder: _RecordingEnv | None = None

    def __getattr__(self, name):
        return getattr(self._family, name)

    def make_batch_env(self, tasks, envs_per_task, seed=None):
        env = self._family.make_batch_env(tasks, envs_per_task, seed)
        self.recorder = _RecordingEnv(env, self._positions, self._frames)
        return self.recorder


def _is_navigation(family) -> bool:
    """The kinematic navigation families and the Safety-Gymnasium-faithful ones (both draw as a
    top-down picture: their environments expose the robots' ``x``, ``y``)."""
    from safemeta.tasks.navigation import _NavigationFamily
    from safemeta.tasks.safety_nav.families import _SafetyNavFamily

    return isinstance(family, (_NavigationFamily, _SafetyNavFamily))


def _is_mujoco(family) -> bool:
    from safemeta.tasks.locomotion import LocomotionFamily

    return isinstance(family, LocomotionFamily)


def _rendering_family(family, width: int, height: int):
    """A copy of a MuJoCo family whose environments render ``rgb_array`` frames."""
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "egl"  # headless rendering (no screen)
    fam = copy.copy(family)
    fam.env_kwargs = {
        **family.env_kwargs,
        "render_mode": "rgb_array",
        "width": int(width),
        "height": int(height),
    }
    return fam


# --- evaluation -----------------------------------------------------------------------------
def evaluate(
    policy,
    task_or_env=None,
    *,
    episodes: int = 50,
    deterministic: bool = False,
    seed: int = 0,
    confidence: float = 0.95,
    split: str = "test",
    run: str | os.PathLike | None = None,
    family=None,
    cost: Any = None,
    picture: str | os.PathLike | None = None,
    video: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``policy`` on one task; reward and costs with intervals.

    Args:
        policy: a :class:`~safemeta.deploy.Policy` (or the path of a saved one).
        task_or_env: a task index (into ``split``, drawn as the meta-test draws), a task spec,
            your own Gymnasium env / env factory with costs, or ``None``: the task the policy
            was adapted to.
        episodes: N episodes (of the policy's family's horizon).
        deterministic: act with the mean action instead of sampling.
        seed: seed of the episodes (and of the action noise).
        confidence: level of the two-sided intervals.
        split: the split of a task index.
        run: a run directory whose family to use (default: rebuilt from the policy's metadata).
        family: the task family itself (instead of ``run``).
        cost: where your environment's costs are (see :func:`safemeta.deploy.env_family`).
        picture: for a navigation family, write a top-down PNG of the task with the episodes'
            trajectories here.
        video: for a MuJoCo family, write a video (``.mp4``, ``.gif``) of the first episode here;
            for a navigation family a ``.png`` path here means ``picture``.

    Returns:
        A dict: ``reward`` and ``costs[i]`` as ``{"mean", "low", "high"}``, ``thresholds``,
        ``verdicts`` (``below`` / ``above`` / ``undecided`` per cost), ``episodes_over_threshold``
        (per cost, the fraction of episodes whose own cost exceeded d), the raw per-episode
        values, and the files written.
    """
    from safemeta.deploy.policy import Policy
    from safemeta.rollouts.sampler import Sampler

    if isinstance(policy, (str, os.PathLike)):
        policy = Policy.load(policy)
    if isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1:
        raise UserError(f"episodes must be a positive integer, got {episodes!r}")
    if not 0.0 < confidence < 1.0:
        raise UserError(f"confidence must be in (0, 1), got {confidence}")
    test_seed = int(policy.metadata.get("test_seed", 1000))
    if family is None:
        family, test_seed = family_of(policy, run)
    family, task = _resolve(policy, family, test_seed, task_or_env, split, cost)
    for attr in ("obs_dim", "act_dim"):
        if int(getattr(family, attr)) != int(getattr(policy, attr)):
            raise UserError(
                f"the policy has {attr}={getattr(policy, attr)} but the task's family "
                f"'{family.name}' has {attr}={getattr(family, attr)}"
            )
    if video is not None and Path(video).suffix.lower() == ".png" and _is_navigation(family):
        picture, video = video, None
    if picture is not None and not _is_navigation(family):
        raise UserError(
            f"a top-down picture is drawn for the navigation families; '{family.name}' is not one"
            + (" (use --video FILE.mp4 for a MuJoCo family)" if _is_mujoco(family) else "")
        )
    if video is not None:
        if _is_navigation(family):
            raise UserError(
                f"'{family.name}' is a navigation family: it is drawn as a top-down picture; "
                "pass a .png file (--video FILE.png or --picture FILE.png)"
            )
        if not _is_mujoco(family):
            raise UserError(f"videos are made for the MuJoCo families; '{family.name}' is not one")
        if Path(video).suffix.lower() not in (".mp4", ".gif"):
            raise UserError(f"the video file must end in .mp4 or .gif, got '{video}'")
        require("imageio", "mujoco", "videos")
        if Path(video).suffix.lower() == ".mp4":
            require("imageio_ffmpeg", "video", "MP4 videos (or write a .gif)")
    base = _rendering_family(family, 480, 320) if video is not None else family
    sampled = _RecordingFamily(base, positions=picture is not None, frames=video is not None)
    sampler = Sampler(sampled, int(episodes), seed=int_seed(int(seed), "evaluate"))
    try:
        (batch,) = sampler.sample([task], policy.module, deterministic=deterministic)
    finally:
        sampler.close()
    gamma = float(family.gamma)
    rewards = batch.episode_rewards(gamma).double().numpy()
    costs = batch.episode_costs(gamma).double().numpy()  # (N, p)
    d = np.asarray(family.thresholds, dtype=np.float64)
    names = list(getattr(family, "cost_names", [f"cost{i}" for i in range(d.size)]))

    def interval(x):
        mean, low, high = confidence_interval(x, confidence)
        return {"mean": mean, "low": low, "high": high}

    cost_ci = [interval(costs[:, i]) for i in range(d.size)]
    verdicts = [
        "below" if c["high"] <= t else "above" if c["low"] > t else "undecided"
        for c, t in zip(cost_ci, d)
    ]
    result: dict[str, Any] = {
        "family": family.name,
        "task": getattr(task, "task_id", ""),
        "episodes": int(episodes),
        "deterministic": bool(deterministic),
        "seed": int(seed),
        "confidence": float(confidence),
        "reward": interval(rewards),
        "cost_names": names,
        "costs": cost_ci,
        "thresholds": d.tolist(),
        "verdicts": verdicts,
        "episodes_over_threshold": [float(np.mean(costs[:, i] > d[i])) for i in range(d.size)],
        "episode_rewards": rewards.tolist(),
        "episode_costs": costs.tolist(),
        "files": [],
    }
    recorder = sampled.recorder
    if picture is not None and recorder is not None:
        from safemeta.deploy.render import draw_navigation

        title = (
            f"{family.name} {getattr(task, 'task_id', '')}: reward {result['reward']['mean']:.2f}, "
            + ", ".join(f"{n} {c['mean']:.2f}/{t:g}" for n, c, t in zip(names, cost_ci, d))
        )
        result["files"].append(
            str(draw_navigation(family, task, recorder.trajectories(), picture, title=title))
        )
    if video is not None and recorder is not None:
        from safemeta.deploy.render import write_video

        if not recorder.images:
            raise UserError("the environment rendered no frames; check MUJOCO_GL (egl, osmesa)")
        fps = max(1, round(1.0 / float(getattr(recorder._env, "dt", 0.05))))
        result["files"].append(str(write_video(recorder.images, video, fps=fps)))
    return result


def format_evaluation(result: dict[str, Any]) -> str:
    """The result of :func:`evaluate` as lines: reward, then each cost against its threshold."""
    pct = f"{100 * result['confidence']:g}%"
    mode = "deterministic (mean action)" if result["deterministic"] else "stochastic"
    r = result["reward"]
    lines = [
        f"{result['episodes']} episodes of the {mode} policy on {result['family']} "
        f"task {result['task']!r} (discounted returns, {pct} confidence intervals)",
        f"  reward        {r['mean']:10.3f}   [{r['low']:.3f}, {r['high']:.3f}]",
    ]
    for name, c, d, verdict, over in zip(
        result["cost_names"],
        result["costs"],
        result["thresholds"],
        result["verdicts"],
        result["episodes_over_threshold"],
    ):
        say = {
            "below": f"below d = {d:g} (upper end ≤ d)",
            "above": f"ABOVE d = {d:g} (lower end > d)",
            "undecided": f"undecided against d = {d:g} (the interval contains d)",
        }[verdict]
        lines.append(
            f"  cost {name:<8} {c['mean']:10.3f}   [{c['low']:.3f}, {c['high']:.3f}]   {say}; "
            f"{100 * over:.0f}% of episodes above d"
        )
    for path in result.get("files", []):
        lines.append(f"wrote {path}")
    return "\n".join(lines)
