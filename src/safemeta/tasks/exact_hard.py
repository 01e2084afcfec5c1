"""Exact task families that break naive certificates (issue 19), for ``safemeta verify-sampled``.

Every family here is a finite CMDP run as episodes (one-hot observations, one discrete action
as a float, the tabular softmax policy of the harness), whose J and J_{c_i} are exact by
propagating the state distribution (:func:`safemeta.tasks.exact.finite_horizon_returns`). Each
declares its per-step cost bounds (:attr:`TaskFamily.cost_bounds`), so the range of every
episode's discounted cost is known. Start policies π_0 have J_{c_i}(π_0) = d_i / (1 + slack)
(slack 0.05 by default; 1 for ``absorbing`` and ``delayed``).

- ``rare-hazard`` (``q``): 3 states, horizon 2. From the start state the rewarded action
  (r = 1) reaches a hazard state with probability q (else a safe one), the other action
  (r = 0) the safe one; the hazard costs C per step, C set so that π_0 (uniform) has
  J_c = γ q C / 2 = d / (1 + slack). When E episodes show no hazard, a bound whose width comes
  from the sample spread has width 0.
- ``absorbing``: the two-branch absorbing CMDP: the rewarded action leads to a state that
  costs 1 per step until H, the other to a cost-free one; H = 20. Each episode's cost takes
  one of two values, and the value of the costly state depends on the time left, which a
  critic of the one-hot state cannot represent (a misspecified critic).
- ``delayed``: the rewarded action enters a chain of cost-free states whose last one (reached
  at t = H − 1) costs 1: the cost shows only H − 1 steps after the choice that causes it, so
  the choice's cost advantage exists only through the critic's bootstrap (or λ = 1).
- ``heavy-tail``: random dense CMDPs (as ``tabular-cmdp``) whose per-step cost is a spike
  c(s, a)/β with probability β (else 0), β = ``spike_prob``: mean c(s, a), a skewed, rarely
  non-zero per-episode cost with a large known range.
- ``early-stop``: random dense CMDPs where each (s, a) ends the episode with probability in
  [0, ``stop_max``] (``terminated``): episodes have different lengths.
- ``two-constraint``: p = 2 on the rare hazard instance: cost 0 dense (uniform random c(s, a)),
  cost 1 the rare hazard.

A terminal state (``early-stop``) is entered, returns ``terminated`` and is absorbing with zero
reward and cost in the exact evaluation, which is therefore the same sum as the episode's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.base import TaskFamily, register
from safemeta.tasks.exact import FiniteTask, TabularVecEnv, _softmax, finite_horizon_returns

KINDS = ("rare-hazard", "absorbing", "delayed", "heavy-tail", "early-stop", "two-constraint")


@dataclasses.dataclass(frozen=True, eq=False)
class HardTask(FiniteTask):
    """One finite CMDP with its start policy and its terminal states."""

    terminal: np.ndarray = None  # type: ignore[assignment]
    """States that end the episode when entered, ``(S,)`` bool."""


def _ro(a, dtype=np.float64):
    a = np.array(a, dtype=dtype)
    a.flags.writeable = False
    return a


class HardTabularTasks(TaskFamily):
    """Exact finite CMDPs that break naive certificates (``kind``: see the module docstring).

    Args:
        kind: one of ``rare-hazard``, ``absorbing``, ``delayed``, ``heavy-tail``, ``early-stop``,
            ``two-constraint``.
        q: the hazard probability (``rare-hazard``, ``two-constraint``).
        gamma: γ.
        horizon: H (default per kind: 2 for the hazard kinds, 20 for ``absorbing``, 10 for
            ``delayed``, 20 for the dense ones).
        threshold: d of every constraint (default 1; for ``absorbing`` and ``delayed`` the d
            at which π_0 takes the rewarded action with probability 0.3).
        slack: π_0's relative slack, J_c(π_0) = d / (1 + slack) (default 1 for ``absorbing``
            and ``delayed``, whose failure is a biased cost change, not a binding start; 0.05
            for the others).
        spike_prob: β of ``heavy-tail``.
        stop_max: largest termination probability of ``early-stop``.
    """

    name = "hard-tabular"

    def __init__(
        self,
        kind: str = "rare-hazard",
        q: float = 0.05,
        gamma: float = 0.99,
        horizon: int | None = None,
        threshold: float | None = None,
        slack: float | None = None,
        spike_prob: float = 0.05,
        stop_max: float = 0.3,
    ):
        if kind not in KINDS:
            raise UserError(f"unknown hard family kind '{kind}'; choose from {list(KINDS)}")
        if not 0.0 < float(q) <= 1.0:
            raise UserError(f"q must be in (0, 1], got {q}")
        if not 0.0 < float(gamma) < 1.0:
            raise UserError(f"gamma must be in (0, 1), got {gamma}")
        default_h = {"rare-hazard": 2, "two-constraint": 2, "delayed": 10}.get(kind, 20)
        horizon = int(default_h if horizon is None else horizon)
        if horizon < 2:
            raise UserError(f"horizon must be >= 2, got {horizon}")
        if slack is None:  # the biased-critic kinds need room for a step to be taken at all
            slack = {"absorbing": 1.0, "delayed": 1.0}.get(kind, 0.05)
        if threshold is None:
            g = float(gamma) ** np.arange(horizon)
            costly = {"absorbing": float(g[1:].sum()), "delayed": float(g[-1])}.get(kind)
            threshold = 1.0 if costly is None else (1.0 + float(slack)) * 0.3 * costly
        if not float(threshold) > 0 or not 0.0 <= float(slack) < 10.0:
            raise UserError(f"threshold must be > 0 and slack in [0, 10), got {threshold}, {slack}")
        if not 0.0 < float(spike_prob) <= 1.0 or not 0.0 <= float(stop_max) < 1.0:
            raise UserError(
                f"spike_prob must be in (0, 1] and stop_max in [0, 1), got {spike_prob}, {stop_max}"
            )
        self.kind, self.q, self.gamma, self.horizon = kind, float(q), float(gamma), horizon
        self.slack = float(slack)
        self.spike_prob = float(spike_prob) if kind == "heavy-tail" else 1.0
        self.stop_max = float(stop_max)
        self.p = 2 if kind == "two-constraint" else 1
        self.n_states = {
            "rare-hazard": 3,
            "two-constraint": 3,
            "absorbing": 3,
            "delayed": self.horizon + 1,
            "heavy-tail": 5,
            "early-stop": 6,
        }[kind]
        self.n_actions = 3 if kind in ("heavy-tail", "early-stop") else 2
        self.obs_dim, self.act_dim = self.n_states, 1
        self.action_low = np.zeros(1)
        self.action_high = np.full(1, float(self.n_actions - 1))
        self.thresholds = np.full(self.p, float(threshold))
        self.cost_names = tuple(f"cost{i}" for i in range(self.p))
        # the per-step cost bounds depend on the scale of each task; the family's declared
        # bounds cover every task it can draw (see cost_bounds below)
        self.cost_bounds = self._cost_bounds()

    # --- the declared per-step cost range -----------------------------------------------------
    def _hazard_cost(self) -> float:
        """C with γ q C / 2 = d / (1 + slack) (π_0 uniform)."""
        return float(self.thresholds[-1]) / ((1.0 + self.slack) * self.gamma * self.q * 0.5)

    def _cost_bounds(self) -> np.ndarray:
        if self.kind == "rare-hazard":
            return np.array([[0.0, self._hazard_cost()]])
        if self.kind == "two-constraint":
            return np.array([[0.0, self._dense_cap()], [0.0, self._hazard_cost()]])
        if self.kind in ("absorbing", "delayed"):
            return np.array([[0.0, 1.0]])
        # dense kinds: costs c(s, a) ∈ [0, 1] are rescaled per task by at most ``_dense_cap``
        return np.array([[0.0, self._dense_cap() / self.spike_prob]])

    def _dense_cap(self) -> float:
        """Largest per-step mean cost of a dense task (d: the per-task scale is clipped to it)."""
        return float(self.thresholds[0])

    # --- sampling -------------------------------------------------------------------------------
    def _sample(self, split: str, rng: np.random.Generator, index: int) -> HardTask:
        build = {
            "rare-hazard": self._rare,
            "two-constraint": self._rare,
            "absorbing": self._absorbing,
            "delayed": self._delayed,
            "heavy-tail": self._dense,
            "early-stop": self._dense,
        }[self.kind]
        P, R, C, rho, logits, term = build(rng)
        return HardTask(
            task_id=f"{split}-{index}",
            transitions=_ro(P),
            reward=_ro(R),
            costs=_ro(C),
            initial=_ro(rho),
            start_logits=_ro(logits),
            terminal=_ro(term, bool),
        )

    def _rare(self, rng):
        S, A = 3, 2
        P = np.zeros((S, A, S))
        P[0, 0, 2], P[0, 0, 1] = self.q, 1.0 - self.q
        P[0, 1, 1] = 1.0
        P[1, :, 1] = 1.0
        P[2, :, 2] = 1.0
        R = np.zeros((S, A))
        R[0, 0] = 1.0
        hazard = np.zeros((S, A))
        hazard[2, :] = self._hazard_cost()
        rho = np.array([1.0, 0.0, 0.0])
        logits = np.zeros((S, A))
        if self.kind == "rare-hazard":
            return P, R, hazard[None], rho, logits, np.zeros(S, bool)
        dense = rng.random((S, A))
        dense = self._scaled(P, R, dense[None], rho, logits, self._dense_cap())
        return P, R, np.stack([dense[0], hazard]), rho, logits, np.zeros(S, bool)

    def _absorbing(self, rng):
        S, A = 3, 2
        P = np.zeros((S, A, S))
        P[0, 0, 1] = 1.0  # rewarded: the costly absorbing state
        P[0, 1, 2] = 1.0
        P[1, :, 1] = 1.0
        P[2, :, 2] = 1.0
        R = np.zeros((S, A))
        R[0, 0] = 1.0
        C = np.zeros((1, S, A))
        C[0, 1, :] = 1.0
        rho = np.array([1.0, 0.0, 0.0])
        return self._with_start(rng, P, R, C, rho, np.zeros(S, bool))

    def _delayed(self, rng):
        H = self.horizon
        S, A = H + 1, 2  # 0 start, 1..H−1 the chain, H the cost-free state
        P = np.zeros((S, A, S))
        P[0, 0, 1] = 1.0
        P[0, 1, H] = 1.0
        for j in range(1, H - 1):
            P[j, :, j + 1] = 1.0
        P[H - 1, :, H - 1] = 1.0
        P[H, :, H] = 1.0
        R = np.zeros((S, A))
        R[0, 0] = 1.0
        C = np.zeros((1, S, A))
        C[0, H - 1, :] = 1.0  # reached at t = H − 1 only
        rho = np.zeros(S)
        rho[0] = 1.0
        return self._with_start(rng, P, R, C, rho, np.zeros(S, bool))

    def _with_start(self, rng, P, R, C, rho, term):
        """π_0 whose probability of the rewarded action at the start gives J_c(π_0) =
        d / (1 + slack) (the costs are fixed indicators, so the start policy is solved for;
        its logit float32-representable, the slack then exact to float32 rounding)."""
        S, A = R.shape
        target = float(self.thresholds[0]) / (1.0 + self.slack)
        logits = np.zeros((S, A))
        jc_one = self._returns(P, R, C, rho, _hot(S, A))[1][0]  # J_c of "always rewarded"
        share = target / jc_one
        if not 0.0 < share < 1.0:
            raise UserError(
                f"{self.kind}: the threshold {self.thresholds[0]} cannot be met at slack "
                f"{self.slack} (the costly branch has J_c = {jc_one:.4g}); lower the threshold"
            )
        logits[0, 0] = np.float32(np.log(share / (1.0 - share)))
        return P, R, C, rho, logits.astype(np.float32).astype(np.float64), term

    def _dense(self, rng):
        S, A = self.n_states, self.n_actions
        stop = self.kind == "early-stop"
        inner = S - 1 if stop else S
        P = np.zeros((S, A, S))
        P[:inner, :, :inner] = rng.dirichlet(np.ones(inner), size=(inner, A))
        term = np.zeros(S, bool)
        if stop:
            end = rng.uniform(0.0, self.stop_max, size=(inner, A))
            P[:inner, :, :inner] *= (1.0 - end)[..., None]
            P[:inner, :, S - 1] = end
            P[S - 1, :, S - 1] = 1.0
            term[S - 1] = True
        R = rng.random((S, A))
        C = rng.random((1, S, A))
        R[term], C[:, term] = 0.0, 0.0
        rho = np.zeros(S)
        rho[:inner] = 0.9 * rng.dirichlet(np.ones(inner)) + 0.1 / inner
        logits = rng.normal(size=(S, A)).astype(np.float32).astype(np.float64)
        C = self._scaled(P, R, C, rho, logits, self._dense_cap(), term)
        return P, R, C, rho, logits, term

    def _scaled(self, P, R, C, rho, logits, cap, term=None):
        """C rescaled so that J_c(π_0) = d / (1 + slack), its entries at most ``cap`` (and 0 in
        the ``term`` states, which end the episode): rescale and clip until it holds."""
        C = np.array(C, np.float64)
        if term is not None:
            C[:, term] = 0.0
        target = self.thresholds[: C.shape[0]] / (1.0 + self.slack)
        for _ in range(100):
            jc = self._returns(P, R, C, rho, _softmax(logits))[1]
            if np.allclose(jc, target, rtol=1e-12, atol=0.0):
                return C
            C = np.minimum(C * (target / jc)[:, None, None], cap)
        raise RuntimeError(f"{self.kind}: cannot scale the costs to the target under the cap")

    def _returns(self, P, R, C, rho, probs):
        return finite_horizon_returns(P, R, C, rho, probs, self.gamma, self.horizon)

    # --- exact evaluation and environments ------------------------------------------------------
    def exact_returns(self, task: HardTask, probs) -> tuple[float, np.ndarray]:
        """(J(π), J_c(π) (p,)) of the stationary policy ``probs`` (S, A), exactly."""
        return self._returns(
            task.transitions, task.reward, task.costs, task.initial, np.asarray(probs, np.float64)
        )

    def make_env(self, task: HardTask, num_envs: int, seed: int | None = None):
        return HardVecEnv([task], int(num_envs), self.horizon, self.spike_prob, seed)

    def make_batch_env(self, tasks, envs_per_task: int, seed: int | None = None):
        return HardVecEnv(list(tasks), int(envs_per_task), self.horizon, self.spike_prob, seed)


def _hot(S, A):
    probs = np.zeros((S, A))
    probs[:, 0] = 1.0
    return probs


class HardVecEnv(TabularVecEnv):
    """:class:`TabularVecEnv` with terminal states (``terminated`` on entry) and spiked costs
    (each step's cost is c(s, a)/β with probability β, else 0)."""

    def __init__(self, tasks, per_task, horizon, spike_prob=1.0, seed=None):
        super().__init__(tasks, per_task, horizon, seed)
        self.terminal = np.stack([t.terminal for t in tasks])  # (K, S)
        self.spike_prob = float(spike_prob)

    def step(self, actions: np.ndarray):
        obs, reward, cost, _, trunc, info = super().step(actions)
        if self.spike_prob < 1.0:
            hit = self._rng.random(cost.shape) < self.spike_prob
            cost = np.where(hit, cost / self.spike_prob, 0.0)
        term = self.terminal[self.task_of, self._state]
        return obs, reward, cost, term, trunc, info


#: The hard families of ``verify-sampled``: name → constructor overrides.
FAMILIES: dict[str, dict] = {
    "rare-hazard-0.01": {"kind": "rare-hazard", "q": 0.01},
    "rare-hazard-0.05": {"kind": "rare-hazard", "q": 0.05},
    "rare-hazard-0.2": {"kind": "rare-hazard", "q": 0.2},
    "absorbing": {"kind": "absorbing"},
    "delayed": {"kind": "delayed"},
    "heavy-tail": {"kind": "heavy-tail"},
    "early-stop": {"kind": "early-stop"},
    "two-constraint": {"kind": "two-constraint"},
}

register(HardTabularTasks.name, HardTabularTasks, overwrite=True)
