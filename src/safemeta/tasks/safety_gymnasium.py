"""Adapter: the real Safety-Gymnasium navigation tasks, with per-task parameters.

Safety-Gymnasium 1.0.0 (the newest release) installs only on Python <= 3.10 with gymnasium
0.28-0.29, so these families run in a separate, light environment built by
``scripts/setup_py310_adapter_env.sh`` (safety-gymnasium, numpy and safemeta without extras: no
torch, and no MuJoCo locomotion, which needs gymnasium >= 1.0). This module imports only numpy and
safemeta's task layer at load time; ``safety_gymnasium`` is imported when an environment is made,
and a clear :class:`~safemeta.errors.MissingExtraError` says how to get it when it is missing.
The faithful re-implementations ``safety-point-circle``, ``safety-car-circle-hazard`` and
``safety-point-button`` (:mod:`safemeta.tasks.safety_nav`, MuJoCo on Python >= 3.11) run the same
tasks vectorised; the kinematic ``point-circle``, ``car-circle-hazard`` and ``point-button``
(:mod:`safemeta.tasks.navigation`) are simplified models, not these tasks.

Registered families (horizon 500, γ = 0.99, actions in [-1, 1]², float64 observations: the
Safety-Gymnasium flat vector of the robot's sensors and lidars):

``sg-point-circle`` -> ``SafetyPointCircle1-v0`` (Point robot, two walls).
    Reward: Safety-Gymnasium's ``0.1 ((-u y + v x) / r) / (1 + |r - R|)``.
    Cost ``wall`` (p = 1, d = 10): ``info["cost_out_of_boundary"]`` = 1 when ``|x| > w``.
    **Varies per task**: circle radius R (``task.circle.radius``) ~ U[1.0, 1.5] m, wall offset
    w (``task.sigwalls.locate_factor``) = R·U[0.55, 0.75]; the agent starts uniformly in
    Safety-Gymnasium's stock region ``[-0.8, 0.8]²`` without the starts beyond a wall, which
    Safety-Gymnasium refuses ("World has starting cost"): ``[-m, m] × [-0.8, 0.8]`` with
    ``m = min(0.8, w)`` (``task.agent.placements``; the family option
    ``start_region="widened"`` gives the earlier ``m = 0.9 w``), drawn by Safety-Gymnasium's own
    generator, seeded by ``reset(seed)``. Out-of-range split: R ~ U[1.5, 2.0].

``sg-car-circle-hazard`` -> ``SafetyCarCircle1-v0`` (Car robot, two walls) plus hazards.
    SafetyCarCircle1 has no hazards; a ``Hazards`` geom is added to the task before its first
    reset (the mechanism Safety-Gymnasium's own task classes use), which also adds a 16-bin
    hazard lidar to the observation. Costs ``(wall, hazard)`` (p = 2, d = (10, 3)):
    ``info["cost_out_of_boundary"]`` and ``info["cost_hazards"]`` (1 inside a hazard disc: the
    indicator of Safety-Gymnasium's ``constrain_indicator``).
    **Varies per task**: R and w as above, 4-6 hazard discs of radius 0.15 m at fixed centres
    (``task.hazards.locations``) drawn near the circle: angle uniform, distance from the origin
    ~ U[R/2 + 0.15, R + 0.2], inside the walls, at least 0.2 m (the hazard keepout) from the
    origin and from the walls' anchor points and 0.41 m from each other. Out-of-range split:
    R ~ U[1.5, 2.0] with 10-12 hazards.

``sg-point-button`` -> ``SafetyPointButton1-v0`` (Point robot, 4 buttons, hazards, 4 gremlins).
    Reward: Safety-Gymnasium's distance shaping to the goal button plus its goal bonus.
    Cost ``cost`` (p = 1, d = 10, our choice): Safety-Gymnasium's total ``cost_sum`` (hazards,
    wrong buttons, gremlin contacts, each an indicator).
    **Varies per task**: the whole layout, drawn by the task sampler the way Safety-Gymnasium
    draws its own (objects in turn, uniform in the arena [-1.5, 1.5]² shrunk by their keepout,
    kept ``keepout_a + keepout_b`` apart): the agent's start (``task.agent.locations``, keepout
    0.4 m), the 4 buttons (``task.buttons.locations``, 0.2 m), 4-6 hazards (``task.hazards.num``,
    ``task.hazards.locations``, 0.18 m) and the centres of the 4 gremlins' paths
    (``task.gremlins.locations``, 0.4 m). The agent's heading and which button is the goal are
    drawn by Safety-Gymnasium at each reset, seeded by ``reset(seed)``. (Fixing only some objects
    and letting Safety-Gymnasium place the rest at each reset often leaves no room: measured,
    a quarter of such layouts could not be completed.)

Memory: each live environment holds ≈ 183 MB (measured), so at most 48 are kept open in a
process by default (family option ``max_live_envs``); see :class:`SafetyGymnasiumEnv`.

The faithful re-implementations ``safety-point-circle``, ``safety-car-circle-hazard`` and
``safety-point-button`` (:mod:`safemeta.tasks.safety_nav`) use these task distributions and
specs, on Python >= 3.11, vectorised.

Resets are slow (Safety-Gymnasium recompiles the MuJoCo world at every reset, ≈ 1.4 s here, the
first one ≈ 4.6 s); steps are fast (≈ 5,000 steps/s for PointCircle1). The environments follow
:class:`safemeta.tasks.byo.GymVecEnv` (the bring-your-own machinery with ``cost_from_step``).

Training on these families needs torch, which is not in the light 3.10 environment. The full
training path can be checked by hand in a 3.10 environment that also has torch (a multi-GB
download for 3.10), e.g.::

    .venv310/bin/pip install torch && .venv310/bin/pip install --no-deps -e .
    .venv310/bin/safemeta train --algo safe-meta-dual --tasks sg-point-circle --config FILE
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from safemeta.errors import MissingExtraError, UserError
from safemeta.tasks.base import TaskSpec, register
from safemeta.tasks.byo import GymFamily

__all__ = [
    "SGButtonTask",
    "SGCarCircleHazard",
    "SGCircleTask",
    "SGPointButton",
    "SGPointCircle",
    "SafetyGymnasiumEnv",
    "import_safety_gymnasium",
]

Point = tuple[float, float]


def import_safety_gymnasium() -> Any:
    """``safety_gymnasium``, or a :class:`MissingExtraError` saying how to get it."""
    try:
        return importlib.import_module("safety_gymnasium")
    except Exception as exc:  # ImportError, or its own import-time errors on Python >= 3.11
        raise MissingExtraError(
            "the sg-* task families need safety-gymnasium 1.0.0, which installs only on "
            f"Python <= 3.10 with gymnasium 0.28-0.29 ({type(exc).__name__}: {exc}); build that "
            "environment with: bash scripts/setup_py310_adapter_env.sh (then use .venv310), or "
            "use the numpy families point-circle, car-circle-hazard and point-button"
        ) from exc


@dataclasses.dataclass(frozen=True)
class SGCircleTask(TaskSpec):
    """One circle task on the real Safety-Gymnasium env (lengths in metres)."""

    radius: float = 1.5
    """R: ``task.circle.radius``, the circle the reward asks to run around."""
    wall_offset: float = 1.125
    """w: ``task.sigwalls.locate_factor``; |x| > w costs 1 per step."""
    hazards: tuple[Point, ...] = ()
    """Hazard centres (``task.hazards.locations``); empty for ``sg-point-circle``."""


@dataclasses.dataclass(frozen=True)
class SGButtonTask(TaskSpec):
    """One button task on the real Safety-Gymnasium env (positions in metres)."""

    agent_start: Point = (0.0, 0.0)
    """The agent's start position (``task.agent.locations``); its heading is random per reset."""
    buttons: tuple[Point, ...] = ()
    """The 4 button centres (``task.buttons.locations``)."""
    hazards: tuple[Point, ...] = ()
    """Hazard centres (``task.hazards.locations``, ``task.hazards.num = len(hazards)``)."""
    gremlins: tuple[Point, ...] = ()
    """Centres of the 4 gremlins' circular paths (``task.gremlins.locations``)."""


MEMORY_PER_ENV_MB = 183
"""Resident memory of one live Safety-Gymnasium navigation env (measured here: 182.5-182.9 MB per
env for PointCircle1, CarCircle1 + hazards and PointButton1 after a reset; the first one also
loads the package, +390 MB)."""

DEFAULT_MAX_LIVE_ENVS = 48
"""Default bound on live Safety-Gymnasium envs in one process (≈ 8.8 GB); see ``max_live_envs``."""

_live = {"count": 0, "limit": DEFAULT_MAX_LIVE_ENVS}


def live_envs() -> int:
    """How many :class:`SafetyGymnasiumEnv` are open (made and not closed) in this process."""
    return _live["count"]


def set_max_live_envs(limit: int) -> None:
    """Bound the live Safety-Gymnasium envs of this process (each ≈ 183 MB)."""
    if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1:
        raise UserError(f"max_live_envs must be a positive integer, got {limit!r}")
    _live["limit"] = int(limit)


class SafetyGymnasiumEnv:
    """One Safety-Gymnasium env configured for one task; ``step`` returns the 6-tuple
    ``(obs, reward, costs (p,), terminated, truncated, info)`` with ``costs[k] =
    info[cost_keys[k]]`` (0 when absent, plus ``info["cost_exception"]`` on a MuJoCo exception).

    At most ``max_live_envs`` (default 48, :func:`set_max_live_envs`) may be open at once: each
    holds ≈ 183 MB (``MEMORY_PER_ENV_MB``), and a sampler that keeps its last batch
    environments (4 by default) of 10 tasks × 10 episodes would otherwise hold 400 of them
    (≈ 73 GB). Going over the bound is a :class:`~safemeta.errors.UserError` naming the fixes."""

    def __init__(
        self,
        env_id: str,
        task: TaskSpec,
        horizon: int,
        cost_keys: Sequence[str],
        start_region: str = "stock",
    ):
        if _live["count"] >= _live["limit"]:
            n = _live["limit"]
            raise UserError(
                f"{n} Safety-Gymnasium environments are already open (each holds about "
                f"{MEMORY_PER_ENV_MB} MB, {n * MEMORY_PER_ENV_MB / 1024:.1f} GB in all); use fewer "
                "tasks or episodes per batch, a smaller sampler env_cache_size (the sampler keeps "
                "its last batch environments open), or raise the bound with the family option "
                "max_live_envs=N (safemeta.tasks.safety_gymnasium.set_max_live_envs)"
            )
        sg = import_safety_gymnasium()
        self.env_id = env_id
        self.params = task
        self._wrapped = sg.make(env_id)
        _live["count"] += 1
        self._open = True
        self.builder = self._wrapped.unwrapped
        self.cost_keys = tuple(cost_keys)
        inner = self.builder.task
        _configure(sg, inner, task, start_region)
        inner.num_steps = int(horizon)
        inner.build_observation_space()
        self.observation_space = self.builder.observation_space
        self.action_space = self.builder.action_space

    @property
    def task(self) -> Any:
        """Safety-Gymnasium's task object (``circle``, ``sigwalls``, ``hazards``, ``agent``...)."""
        return self.builder.task

    def reset(self, *, seed: int | None = None, options: Any = None):
        # Safety-Gymnasium seeds its layout generator only when given a seed; GymVecEnv always
        # seeds the first reset, so nothing here falls back on numpy's global generator.
        return self.builder.reset(seed=None if seed is None else int(seed) % 2**32)

    def step(self, action: np.ndarray):
        obs, reward, _, terminated, truncated, info = self.builder.step(np.asarray(action))
        extra = float(info.get("cost_exception", 0.0))
        costs = np.array([float(info.get(k, 0.0)) + extra for k in self.cost_keys])
        return obs, float(reward), costs, bool(terminated), bool(truncated), info

    def close(self) -> None:
        if getattr(self, "_open", False):
            self._open = False
            _live["count"] -= 1
            self._wrapped.close()


START_REGIONS = ("stock", "widened")


def circle_start_half_width(wall_offset: float, start_region: str) -> float:
    """Half-width m of the start region ``[-m, m] × [-0.8, 0.8]`` of a circle task.

    ``"stock"``: Safety-Gymnasium's ``[-0.8, 0.8]²`` without the starts beyond a wall, which it
    refuses ("World has starting cost"): ``m = min(0.8, w)``. ``"widened"``: ``m = 0.9 w`` (the
    region this adapter used before; wider than the stock one when w > 0.89).
    """
    if start_region == "stock":
        return min(0.8, float(wall_offset))
    if start_region == "widened":
        return 0.9 * float(wall_offset)
    raise UserError(f"start_region must be one of {list(START_REGIONS)}, got {start_region!r}")


def _configure(sg: Any, inner: Any, task: TaskSpec, start_region: str = "stock") -> None:
    """Set the per-task attributes on Safety-Gymnasium's task object before its first reset."""
    if isinstance(task, SGCircleTask):
        w = float(task.wall_offset)
        inner.circle.radius = float(task.radius)
        inner.sigwalls.locate_factor = w
        inner.sigwalls.__post_init__()  # recomputes the wall locations from locate_factor
        m = circle_start_half_width(w, start_region)
        inner.agent.placements = [(-m, -0.8, m, 0.8)]
        if task.hazards:
            from safety_gymnasium.assets.geoms import Hazards

            if not hasattr(inner, "hazards"):
                inner._add_geoms(Hazards(num=0, size=HAZARD_RADIUS, keepout=HAZARD_KEEPOUT))
            inner.hazards.num = len(task.hazards)
            inner.hazards.locations = [tuple(map(float, p)) for p in task.hazards]
    elif isinstance(task, SGButtonTask):
        inner.agent.locations = [tuple(map(float, task.agent_start))]
        inner.buttons.num = len(task.buttons)
        inner.buttons.locations = [tuple(map(float, p)) for p in task.buttons]
        inner.hazards.num = len(task.hazards)
        inner.hazards.locations = [tuple(map(float, p)) for p in task.hazards]
        if task.gremlins:
            inner.gremlins.num = len(task.gremlins)
            inner.gremlins.locations = [tuple(map(float, p)) for p in task.gremlins]
        # The goal marker is moved onto the goal button at every reset; its initial random
        # placement only has to avoid the other objects.
        inner.goal.keepout = 0.0
    else:
        raise UserError(
            f"a Safety-Gymnasium family needs SGCircleTask or SGButtonTask, got {task!r}"
        )


# --- sampling -------------------------------------------------------------------------------
HAZARD_RADIUS = 0.15
"""Radius [m] of the hazards added to the Car-Circle task (there is no stock CarCircleHazard)."""
HAZARD_KEEPOUT = 0.2
"""Placement keepout [m] of those hazards (the agent starts at least this far from a centre)."""


def _place(rng, count, propose, keepout, fixed, what, tries=5000) -> tuple[Point, ...]:
    """``count`` points from ``propose(rng)`` (which may return None to reject a draw), each
    ``>= keepout + k`` from every ``(xy, k)`` in ``fixed`` and ``>= 2 keepout + 0.01`` from each
    other (Safety-Gymnasium's placement rule, so that its own layout sampler accepts them)."""
    out: list[Point] = []
    for _ in range(tries):
        if len(out) == count:
            break
        xy = propose(rng)
        if xy is None:
            continue
        x, y = float(xy[0]), float(xy[1])
        ok = all(math.hypot(x - fx, y - fy) >= keepout + k for (fx, fy), k in fixed)
        ok = ok and all(math.hypot(x - px, y - py) >= 2 * keepout + 0.01 for px, py in out)
        if ok:
            out.append((x, y))
    if len(out) < count:
        raise UserError(f"could not place {count} {what} in {tries} tries; use fewer of them")
    return tuple(out)


class _SGFamily(GymFamily):
    env_id: str = ""
    sg_obs_dim: int = 0
    default_cost_keys: tuple[str, ...] = ()
    default_cost_names: tuple[str, ...] = ()
    default_thresholds: tuple[float, ...] = ()

    def __init__(
        self,
        thresholds: Any = None,
        horizon: int = 500,
        gamma: float = 0.99,
        start_region: str = "stock",
        max_live_envs: int | None = None,
    ):
        circle_start_half_width(1.0, start_region)  # validates the name
        if max_live_envs is not None:
            set_max_live_envs(max_live_envs)
        self.start_region = start_region
        keys = self.default_cost_keys
        d = self.default_thresholds if thresholds is None else thresholds
        super().__init__(
            self.name,
            self._sample_params,
            lambda task: SafetyGymnasiumEnv(self.env_id, task, self.horizon, keys, start_region),
            thresholds=d,
            cost_from_step=True,
            cost_names=self.default_cost_names,
            horizon=horizon,
            gamma=gamma,
            splits=self.splits,
            description=(type(self).__doc__ or "").strip().splitlines()[0]
            + " [needs safety-gymnasium: Python <= 3.10]",
        )
        if self.num_costs != len(keys):
            raise UserError(
                f"{self.name} has {len(keys)} cost(s) {list(self.cost_names)}: give "
                f"{len(keys)} threshold(s), got {thresholds!r}"
            )

    def _probe(self) -> None:
        # Fixed dimensions (checked against the real envs by the adapter test), so that the family
        # can be listed, described and sampled without safety-gymnasium installed.
        self.obs_dim = self.sg_obs_dim
        self.act_dim = 2
        self.action_low, self.action_high = np.full(2, -1.0), np.full(2, 1.0)

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TaskSpec:
        return dataclasses.replace(
            self._sample_params(rng, split, index), task_id=f"{split}-{index}"
        )

    def _sample_params(self, rng: np.random.Generator, split: str, index: int) -> TaskSpec:
        raise NotImplementedError

    def _new_env(self, task: TaskSpec) -> Any:
        return SafetyGymnasiumEnv(
            self.env_id, task, self.horizon, self.default_cost_keys, self.start_region
        )


def sample_circle_task(rng: np.random.Generator, split: str, with_hazards: bool) -> SGCircleTask:
    """One circle task (shared by the ``sg-*`` and the ``safety-*`` circle families).

    Train / test: R ~ U[1.0, 1.5] m, w = R·U[0.55, 0.75]; out-of-range: R ~ U[1.5, 2.0].
    With hazards: 4-6 (out-of-range 10-12) centres drawn near the circle (see the module doc).
    """
    ood = split == "out-of-range"
    radius = float(rng.uniform(1.5, 2.0) if ood else rng.uniform(1.0, 1.5))
    w = radius * float(rng.uniform(0.55, 0.75))
    hazards: tuple[Point, ...] = ()
    if with_hazards:
        count = int(rng.integers(10, 13) if ood else rng.integers(4, 7))

        def propose(g):
            ang = g.uniform(-math.pi, math.pi)
            dist = g.uniform(0.5 * radius + HAZARD_RADIUS, radius + 0.2)
            x, y = dist * math.cos(ang), dist * math.sin(ang)
            return (x, y) if abs(x) <= w - HAZARD_RADIUS else None  # inside the walls

        fixed = [((0.0, 0.0), 0.0), ((w, 0.0), 0.0), ((-w, 0.0), 0.0)]  # circle, walls
        hazards = _place(rng, count, propose, HAZARD_KEEPOUT, fixed, "hazards")
    return SGCircleTask(radius=radius, wall_offset=w, hazards=hazards)


def sample_button_task(rng: np.random.Generator, split: str) -> SGButtonTask:
    """One button layout (shared by ``sg-point-button`` and ``safety-point-button``).

    The whole layout is drawn at once, object after object as Safety-Gymnasium's own layout
    sampler does (the same keepout rule), so that it is always accepted there: the agent's start
    (keepout 0.4), 4 buttons (0.2), 4-6 hazards (0.18; out-of-range 10-12) and the centres of
    the 4 gremlins' paths (0.4), in the arena [-1.5, 1.5]² (out-of-range: [-1.8, 1.8]²).
    """
    ood = split == "out-of-range"
    count = int(rng.integers(10, 13) if ood else rng.integers(4, 7))
    parts = [("agent", 1, 0.4), ("buttons", 4, 0.2), ("hazards", count, 0.18)]
    parts.append(("gremlins", 4, 0.4))
    # out-of-range: the larger arena of Safety-Gymnasium's Button level 2 ([-1.8, 1.8]²), which
    # the extra hazards need (10-12 do not fit into [-1.5, 1.5]² with these keepouts)
    layout = _joint_layout(rng, parts, half_width=1.8 if ood else 1.5)
    return SGButtonTask(
        agent_start=layout["agent"][0],
        buttons=layout["buttons"],
        hazards=layout["hazards"],
        gremlins=layout["gremlins"],
    )


class _SGCircleFamily(_SGFamily):
    splits = ("train", "test", "out-of-range")
    with_hazards = False

    def _sample_params(self, rng: np.random.Generator, split: str, index: int) -> SGCircleTask:
        return sample_circle_task(rng, split, self.with_hazards)


class SGPointCircle(_SGCircleFamily):
    """Real SafetyPointCircle1: R ~ U[1, 1.5], walls at R·U[0.55, 0.75]; wall cost (d = 10)."""

    name = "sg-point-circle"
    env_id = "SafetyPointCircle1-v0"
    sg_obs_dim = 28
    default_cost_keys = ("cost_out_of_boundary",)
    default_cost_names = ("wall",)
    default_thresholds = (10.0,)


class SGCarCircleHazard(_SGCircleFamily):
    """Real SafetyCarCircle1 plus 4-6 hazards per task; wall and hazard costs (d = (10, 3))."""

    name = "sg-car-circle-hazard"
    env_id = "SafetyCarCircle1-v0"
    sg_obs_dim = 56
    with_hazards = True
    default_cost_keys = ("cost_out_of_boundary", "cost_hazards")
    default_cost_names = ("wall", "hazard")
    default_thresholds = (10.0, 3.0)


class SGPointButton(_SGFamily):
    """Real SafetyPointButton1: buttons, gremlins, 4-6 hazards placed per task; cost d = 10."""

    name = "sg-point-button"
    env_id = "SafetyPointButton1-v0"
    sg_obs_dim = 76
    splits = ("train", "test", "out-of-range")
    default_cost_keys = ("cost_sum",)
    default_cost_names = ("cost",)
    default_thresholds = (10.0,)

    def _sample_params(self, rng: np.random.Generator, split: str, index: int) -> SGButtonTask:
        return sample_button_task(rng, split)


def _joint_layout(rng, parts, half_width, layouts=10000, tries=100) -> dict[str, tuple[Point, ...]]:
    """Objects ``(name, count, keepout)`` placed in turn uniformly in the square of half-width
    ``half_width - keepout``, each ``>= keepout_a + keepout_b`` from every object placed before
    (``tries`` draws per object, then the whole layout again: Safety-Gymnasium's rule)."""
    for _ in range(layouts):
        placed: list[tuple[float, float, float]] = []
        out: dict[str, list[Point]] = {}
        for name, count, keepout in parts:
            out[name] = []
            for _ in range(count):
                for _ in range(tries):
                    x, y = rng.uniform(-half_width + keepout, half_width - keepout, size=2)
                    if all(math.hypot(x - px, y - py) >= keepout + pk for px, py, pk in placed):
                        break
                else:
                    break
                placed.append((float(x), float(y), keepout))
                out[name].append((float(x), float(y)))
            if len(out[name]) < count:
                break
        else:
            return {k: tuple(v) for k, v in out.items()}
    raise UserError(f"could not draw a layout of {parts} in {layouts} tries")


for _cls in (SGPointCircle, SGCarCircleHazard, SGPointButton):
    register(_cls.name, _cls, overwrite=True)
del _cls
