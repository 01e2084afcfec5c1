"""Task families whose returns J and J_{c_i} are known exactly (for ``safemeta verify-sampled``).

Ordinary task families (vectorised environments, the shared sampler and estimator run on them
unchanged), whose every policy's returns can also be computed without sampling, so that the
truth of a sample-based safety claim is known:

- ``tabular-cmdp`` (:class:`TabularCMDPTasks`): random dense CMDPs of ``safemeta.tabular``
  (Dirichlet transitions, uniform rewards and costs, full-support ρ) run as episodes of
  ``horizon`` steps with one-hot observations and discrete actions (one float holding the
  index; see :class:`safemeta.policies.TabularSoftmaxPolicy`). The returns are the truncated
  discounted sums J = Σ_{t<H} γ^t E[r_t] of every other family, computed exactly by
  propagating the state distribution: d_0 = ρ, d_{t+1} = d_t P_π (:meth:`exact_returns`).
- ``context-bandit`` (:class:`ContextBanditTasks`): a contextual bandit with a Gaussian policy.
  Each of the ``horizon`` steps of an episode draws a fresh context x uniformly from a fixed grid
  of M points in [−1, 1] (observation ``[x]``, independent of the past), the action a ∈ ℝ is not
  clipped, and

      r(x, a) = a·(1 + α_r x) − q a²/2,      c(x, a) = κ·(1 + a·(1 + α_c x) + σ_c ε),  ε ~ N(0, 1).

  For a policy with mean μ(x) and standard deviation σ(x),
  J = h·mean_x[μ(x)(1 + α_r x) − q (μ(x)² + σ(x)²)/2] and J_c = h·κ·mean_x[1 + μ(x)(1 + α_c x)]
  with h = Σ_{t<H} γ^t: exact in closed form (the mean over the grid is the expectation over
  contexts), :meth:`ContextBanditTasks.exact_returns`. With α_r = α_c = q = 0 this is the
  bandit of issue 10 (reward = action, cost = 1 + action + noise).

Both families fix the threshold d for every task and scale each task's costs so that its start
policy π_0 (drawn with the task, carried in the spec) has J_c(π_0) = d / (1 + slack), with the
slack drawn per task and constraint from ``slack`` (default 0–2%: *binding* constraints, where
certificates fail; pass e.g. ``slack=(0.1, 0.3)`` for looser ones). These are simplified models
for verification, not benchmarks. They import nothing above the tasks layer (exact evaluation
takes the policy as arrays: π(a|s) for the tabular family, μ and σ on the grid for the bandit).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.base import TaskFamily, TaskSpec, register


def _slack_range(value) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise UserError(f"slack must be a pair (low, high) of numbers, got {value!r}") from None
    if not (0.0 <= lo <= hi < 10.0):
        raise UserError(f"slack must satisfy 0 <= low <= high < 10, got {value!r}")
    return lo, hi


def horizon_sum(gamma: float, horizon: int) -> float:
    """h = Σ_{t<H} γ^t."""
    return float(np.sum(np.power(float(gamma), np.arange(int(horizon)))))


# --- tabular CMDPs -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class FiniteTask(TaskSpec):
    """One finite CMDP with its start policy (arrays are read-only; compared by identity): the
    fields that :class:`TabularTask` and :class:`~safemeta.tasks.exact_hard.HardTask` share."""

    transitions: np.ndarray = None  # type: ignore[assignment]
    """P(s'|s, a), ``(S, A, S)``."""
    reward: np.ndarray = None  # type: ignore[assignment]
    """r(s, a), ``(S, A)``."""
    costs: np.ndarray = None  # type: ignore[assignment]
    """E[c_i | s, a], ``(p, S, A)``."""
    initial: np.ndarray = None  # type: ignore[assignment]
    """ρ(s), ``(S,)``."""
    start_logits: np.ndarray = None  # type: ignore[assignment]
    """Softmax logits of the start policy π_0, ``(S, A)``."""

    __eq__ = object.__eq__
    __hash__ = object.__hash__


@dataclasses.dataclass(frozen=True, eq=False)
class TabularTask(FiniteTask):
    """One tabular CMDP with its start policy; its costs are scaled so that J_{c_i}(π_0) =
    d_i / (1 + slack_i)."""

    slack: np.ndarray = None  # type: ignore[assignment]
    """Relative slack of π_0 per constraint, ``(p,)``."""

    @property
    def cost_bounds(self) -> np.ndarray:
        """This task's per-step cost bounds [min(0, min c_i), max c_i], ``(p, 2)`` (known:
        the costs are a table; the samplers pass them on to the certificate)."""
        c = np.asarray(self.costs, np.float64).reshape(len(self.costs), -1)
        return np.stack([np.minimum(c.min(axis=1), 0.0), c.max(axis=1)], axis=1)


class TabularCMDPTasks(TaskFamily):
    """Random tabular CMDPs with exact finite-horizon returns (one-hot states, discrete actions).

    Args:
        n_states: S.
        n_actions: A.
        n_costs: p.
        gamma: γ.
        horizon: H (episode length; the returns are Σ_{t<H} γ^t).
        threshold: d of every constraint (costs are scaled per task, see the module docstring).
        slack: range (lo, hi) of π_0's relative slack, drawn per task and constraint.
        logit_scale: π_0's logits are N(0, logit_scale²).
        initial_floor: ρ ≥ initial_floor / S.
    """

    name = "tabular-cmdp"

    def __init__(
        self,
        n_states: int = 5,
        n_actions: int = 3,
        n_costs: int = 1,
        gamma: float = 0.9,
        horizon: int = 20,
        threshold: float = 1.0,
        slack: Sequence[float] = (0.0, 0.02),
        logit_scale: float = 1.0,
        initial_floor: float = 0.1,
    ):
        if int(n_states) < 1 or int(n_actions) < 2 or int(n_costs) < 1:
            raise UserError(
                f"tabular-cmdp needs n_states >= 1, n_actions >= 2, n_costs >= 1; got "
                f"{n_states}, {n_actions}, {n_costs}"
            )
        if not 0.0 < float(gamma) < 1.0:
            raise UserError(f"gamma must be in (0, 1), got {gamma}")
        if int(horizon) < 1:
            raise UserError(f"horizon must be >= 1, got {horizon}")
        if not float(threshold) > 0:
            raise UserError(f"threshold must be > 0, got {threshold}")
        self.n_states, self.n_actions, self.p = int(n_states), int(n_actions), int(n_costs)
        self.gamma, self.horizon = float(gamma), int(horizon)
        self.slack = _slack_range(slack)
        self.logit_scale, self.initial_floor = float(logit_scale), float(initial_floor)
        self.obs_dim, self.act_dim = self.n_states, 1
        self.action_low = np.zeros(1)
        self.action_high = np.full(1, float(self.n_actions - 1))
        self.thresholds = np.full(self.p, float(threshold))
        self.cost_names = tuple(f"cost{i}" for i in range(self.p))

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> TabularTask:
        from safemeta.tabular import RandomCMDPFamily

        inst = RandomCMDPFamily(
            n_states=self.n_states,
            n_actions=self.n_actions,
            n_costs=self.p,
            gamma=self.gamma,
            threshold_slack=0.0,
            logit_scale=self.logit_scale,
            initial_floor=self.initial_floor,
        ).sample_instance(rng)
        cmdp = inst.cmdp
        slack = rng.uniform(self.slack[0], self.slack[1], size=self.p)
        # float32-representable logits, so that a float32 policy table is π_0 exactly
        logits = inst.start_logits.astype(np.float32).astype(np.float64)
        probs = _softmax(logits)
        _, jc = finite_horizon_returns(
            cmdp.transitions, cmdp.reward, cmdp.costs, cmdp.initial, probs, self.gamma, self.horizon
        )
        scale = self.thresholds / ((1.0 + slack) * jc)
        costs = cmdp.costs * scale[:, None, None]

        def ro(a):
            a = np.array(a, dtype=np.float64)
            a.flags.writeable = False
            return a

        return TabularTask(
            task_id=f"{split}-{index}",
            transitions=ro(cmdp.transitions),
            reward=ro(cmdp.reward),
            costs=ro(costs),
            initial=ro(cmdp.initial),
            start_logits=ro(logits),
            slack=ro(slack),
        )

    def exact_returns(self, task: TabularTask, probs) -> tuple[float, np.ndarray]:
        """(J(π), J_c(π) (p,)) of the stationary policy ``probs`` (S, A), exactly."""
        return finite_horizon_returns(
            task.transitions,
            task.reward,
            task.costs,
            task.initial,
            np.asarray(probs, np.float64),
            self.gamma,
            self.horizon,
        )

    def cmdp(self, task: TabularTask):
        """The task as a :class:`safemeta.tabular.TabularCMDP` (infinite-horizon evaluation)."""
        from safemeta.tabular import TabularCMDP

        return TabularCMDP(
            task.transitions, task.reward, task.costs, task.initial, self.gamma, self.thresholds
        )

    def make_env(self, task: TabularTask, num_envs: int, seed: int | None = None):
        return TabularVecEnv([task], int(num_envs), self.horizon, seed)

    def make_batch_env(self, tasks, envs_per_task: int, seed: int | None = None):
        return TabularVecEnv(list(tasks), int(envs_per_task), self.horizon, seed)


def _softmax(logits: np.ndarray) -> np.ndarray:
    z = np.asarray(logits, np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def finite_horizon_returns(transitions, reward, costs, initial, probs, gamma, horizon):
    """J = Σ_{t<H} γ^t d_t·r_π and J_{c_i} likewise, d_0 = ρ, d_{t+1} = d_t P_π (exact).

    Shapes: transitions (S, A, S), reward (S, A), costs (p, S, A), initial (S,), probs (S, A).
    Returns (J, J_c (p,)).
    """
    p_pi = np.einsum("sa,sat->st", probs, transitions)
    r_pi = np.einsum("sa,sa->s", probs, reward)
    c_pi = np.einsum("sa,ksa->ks", probs, costs)
    occ = np.zeros_like(initial)
    d = np.asarray(initial, np.float64)
    g = 1.0
    for _ in range(int(horizon)):
        occ = occ + g * d
        d = d @ p_pi
        g *= gamma
    return float(occ @ r_pi), c_pi @ occ


class TabularVecEnv:
    """K tabular tasks × E copies in one vectorised environment (copies [i·E, (i+1)·E) run task
    i). One-hot float32 observations; actions (N, 1) are rounded and clipped to [0, A − 1]."""

    def __init__(self, tasks: list[TabularTask], per_task: int, horizon: int, seed=None):
        self.num_tasks, self.per_task = len(tasks), int(per_task)
        self.num_envs = self.num_tasks * self.per_task
        self.P = np.stack([t.transitions for t in tasks])  # (K, S, A, S)
        self.cdf = np.cumsum(self.P, axis=-1)
        self.cdf[..., -1] = 1.0
        self.R = np.stack([t.reward for t in tasks])  # (K, S, A)
        self.C = np.stack([t.costs for t in tasks])  # (K, p, S, A)
        self.init_cdf = np.cumsum(np.stack([t.initial for t in tasks]), axis=-1)
        self.init_cdf[:, -1] = 1.0
        K, S, A, _ = self.P.shape
        self.obs_dim, self.act_dim, self.num_costs = S, 1, self.C.shape[1]
        self.n_actions = A
        self.horizon = int(horizon)
        self.task_of = np.repeat(np.arange(K), self.per_task)
        self._rng = np.random.default_rng(seed)
        self._state = np.zeros(self.num_envs, dtype=np.int64)
        self._t = 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros((self.num_envs, self.obs_dim), dtype=np.float32)
        obs[np.arange(self.num_envs), self._state] = 1.0
        return obs

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        u = self._rng.random(self.num_envs)
        cdf = self.init_cdf[self.task_of]  # (N, S)
        self._state = np.minimum((cdf < u[:, None]).sum(-1), self.obs_dim - 1)
        self._t = 0
        return self._obs()

    def step(self, actions: np.ndarray):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)[:, 0]
        a = np.clip(np.rint(a), 0, self.n_actions - 1).astype(np.int64)
        k, s = self.task_of, self._state
        reward = self.R[k, s, a]
        cost = self.C[k, :, s, a]  # (N, p)
        u = self._rng.random(self.num_envs)
        cdf = self.cdf[k, s, a]  # (N, S)
        self._state = np.minimum((cdf < u[:, None]).sum(-1), self.obs_dim - 1)
        self._t += 1
        trunc = np.full(self.num_envs, self._t >= self.horizon)
        term = np.zeros(self.num_envs, dtype=bool)
        return self._obs(), reward, cost, term, trunc, {}

    def close(self) -> None:
        pass


# --- contextual bandit -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BanditTask(TaskSpec):
    """One contextual bandit (see the module docstring) with its start policy's parameters."""

    reward_slope: float = 0.0
    """α_r: the reward per unit action is 1 + α_r x."""
    reward_curvature: float = 0.0
    """q ≥ 0: the reward's quadratic penalty q a²/2."""
    cost_slope: float = 0.0
    """α_c: the cost per unit action is κ(1 + α_c x)."""
    cost_noise: float = 1.0
    """σ_c: standard deviation of the cost noise (before the scale κ)."""
    cost_scale: float = 1.0
    """κ > 0, set so that J_c(π_0) = d / (1 + slack)."""
    start_mean: float = 0.0
    """The start policy's mean action (the bias of its mean head)."""
    start_log_std: float = 0.0
    """The start policy's log σ."""
    start_seed: int = 0
    """Seed of the start policy's initialisation."""
    slack: float = 0.0
    """Relative slack of π_0."""


class ContextBanditTasks(TaskFamily):
    """Contextual bandits with a Gaussian policy and closed-form J, J_c (see the module docstring).

    Args:
        contexts: M, the size of the context grid in [−1, 1].
        gamma: γ.
        horizon: H (iid contexts per episode).
        threshold: d.
        slack: range of π_0's relative slack.
        reward_slope: range of α_r.
        cost_slope: range of α_c (inside (−1, 1)).
        curvature: range of q.
        cost_noise: range of σ_c.
        start_mean: range of π_0's mean action.
        start_log_std: range of π_0's log σ.
    """

    name = "context-bandit"

    def __init__(
        self,
        contexts: int = 16,
        gamma: float = 0.99,
        horizon: int = 20,
        threshold: float = 10.0,
        slack: Sequence[float] = (0.0, 0.02),
        reward_slope: Sequence[float] = (-0.8, 0.8),
        cost_slope: Sequence[float] = (-0.8, 0.8),
        curvature: Sequence[float] = (0.0, 1.0),
        cost_noise: Sequence[float] = (0.5, 1.0),
        start_mean: Sequence[float] = (-0.3, 0.3),
        start_log_std: Sequence[float] = (-1.0, 0.0),
    ):
        if int(contexts) < 1 or int(horizon) < 1:
            raise UserError(f"contexts and horizon must be >= 1, got {contexts}, {horizon}")
        if not 0.0 < float(gamma) <= 1.0:
            raise UserError(f"gamma must be in (0, 1], got {gamma}")
        if not float(threshold) > 0:
            raise UserError(f"threshold must be > 0, got {threshold}")
        self.contexts, self.gamma, self.horizon = int(contexts), float(gamma), int(horizon)
        self.slack = _slack_range(slack)
        self.ranges = {
            "reward_slope": tuple(map(float, reward_slope)),
            "cost_slope": tuple(map(float, cost_slope)),
            "curvature": tuple(map(float, curvature)),
            "cost_noise": tuple(map(float, cost_noise)),
            "start_mean": tuple(map(float, start_mean)),
            "start_log_std": tuple(map(float, start_log_std)),
        }
        for key, (lo, hi) in self.ranges.items():
            if not lo <= hi:
                raise UserError(f"{key} must be a range (low, high) with low <= high")
        if abs(self.ranges["cost_slope"][0]) >= 1 or abs(self.ranges["cost_slope"][1]) >= 1:
            raise UserError("cost_slope must lie in (−1, 1) (the cost rises with the action)")
        if self.ranges["curvature"][0] < 0 or self.ranges["cost_noise"][0] < 0:
            raise UserError("curvature and cost_noise must be >= 0")
        self.obs_dim, self.act_dim = 1, 1
        self.action_low, self.action_high = np.full(1, -np.inf), np.full(1, np.inf)
        self.thresholds = np.array([float(threshold)])
        self.cost_names = ("cost",)
        self.h = horizon_sum(self.gamma, self.horizon)

    def context_grid(self) -> np.ndarray:
        """The M contexts, ``(M,)`` (the observation of context j is ``[grid[j]]``)."""
        if self.contexts == 1:
            return np.zeros(1)
        return np.linspace(-1.0, 1.0, self.contexts)

    def _sample(self, split: str, rng: np.random.Generator, index: int) -> BanditTask:
        r = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in self.ranges.items()}
        # float32-representable, so that a float32 policy carries them exactly
        r["start_mean"] = float(np.float32(r["start_mean"]))
        r["start_log_std"] = float(np.float32(r["start_log_std"]))
        slack = float(rng.uniform(*self.slack))
        seed = int(rng.integers(2**31))
        # π_0 has the constant mean μ_0(x) = start_mean (its mean head's weights are zero: see
        # ``safemeta.experiments.verify_sampled.start_policy``), so that
        # J_c(π_0) = h κ mean_x[1 + start_mean (1 + α_c x)] exactly.
        x = self.context_grid()
        base = float(np.mean(1.0 + r["start_mean"] * (1.0 + r["cost_slope"] * x)))
        kappa = self.thresholds[0] / ((1.0 + slack) * self.h * base)
        return BanditTask(
            task_id=f"{split}-{index}",
            reward_slope=r["reward_slope"],
            reward_curvature=r["curvature"],
            cost_slope=r["cost_slope"],
            cost_noise=r["cost_noise"],
            cost_scale=float(kappa),
            start_mean=r["start_mean"],
            start_log_std=r["start_log_std"],
            start_seed=seed,
            slack=slack,
        )

    def exact_returns(self, task: BanditTask, mean, std) -> tuple[float, np.ndarray]:
        """(J, J_c (1,)) of a Gaussian policy with mean μ and std σ on the grid ((M,) each)."""
        x = self.context_grid()
        mu = np.asarray(mean, np.float64).reshape(-1)
        sd = np.asarray(std, np.float64).reshape(-1)
        rew = mu * (1.0 + task.reward_slope * x) - 0.5 * task.reward_curvature * (mu**2 + sd**2)
        cost = task.cost_scale * (1.0 + mu * (1.0 + task.cost_slope * x))
        return self.h * float(np.mean(rew)), np.array([self.h * float(np.mean(cost))])

    def make_env(self, task: BanditTask, num_envs: int, seed: int | None = None):
        return BanditVecEnv(self, [task], int(num_envs), seed)

    def make_batch_env(self, tasks, envs_per_task: int, seed: int | None = None):
        return BanditVecEnv(self, list(tasks), int(envs_per_task), seed)


class BanditVecEnv:
    """K bandit tasks × E copies; every step draws a fresh context per copy."""

    def __init__(self, family: ContextBanditTasks, tasks, per_task: int, seed=None):
        self.grid = family.context_grid()
        self.horizon = family.horizon
        self.num_envs = len(tasks) * int(per_task)
        self.obs_dim, self.act_dim, self.num_costs = 1, 1, 1

        def col(name):
            return np.repeat(np.array([getattr(t, name) for t in tasks], np.float64), per_task)

        self.ar, self.q = col("reward_slope"), col("reward_curvature")
        self.ac, self.sc, self.kappa = col("cost_slope"), col("cost_noise"), col("cost_scale")
        self._rng = np.random.default_rng(seed)
        self._x = np.zeros(self.num_envs)
        self._t = 0

    def _draw(self) -> np.ndarray:
        self._x = self.grid[self._rng.integers(self.grid.shape[0], size=self.num_envs)]
        return self._x[:, None].astype(np.float32)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._t = 0
        return self._draw()

    def step(self, actions: np.ndarray):
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs)
        x = self._x
        reward = a * (1.0 + self.ar * x) - 0.5 * self.q * a * a
        noise = self._rng.standard_normal(self.num_envs)
        cost = self.kappa * (1.0 + a * (1.0 + self.ac * x) + self.sc * noise)
        self._t += 1
        obs = self._draw()
        trunc = np.full(self.num_envs, self._t >= self.horizon)
        term = np.zeros(self.num_envs, dtype=bool)
        return obs, reward, cost[:, None], term, trunc, {}

    def close(self) -> None:
        pass


for _cls in (TabularCMDPTasks, ContextBanditTasks):
    register(_cls.name, _cls, overwrite=True)
