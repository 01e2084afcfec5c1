"""Task families of tabular CMDPs: distributions P(Γ) with separate train and test streams.

- :class:`RandomCMDPFamily`: random dense CMDPs (Dirichlet transitions, uniform rewards and
  costs, full-support ρ), thresholds a slack above a random reference policy's cost.
- :class:`GridWorldFamily`: a slippery grid (in the spirit of FrozenLake) with a goal (reward 1,
  then restart from ρ) and hazard cells (cost 1 per step spent in one); the goal and hazard
  positions vary per task.

Randomness: instance ``i`` of split ``split`` is drawn from
``safemeta.seeding.rng(seed, family_name, split, i)``, so splits are independent streams and a
prefix of a sample does not depend on its length. There is no global RNG.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from safemeta.errors import UserError
from safemeta.seeding import rng as make_rng
from safemeta.tabular.cmdp import TabularCMDP, _evaluate_unchecked, softmax_policy

SPLITS = ("train", "test")


def _check_split(split: str) -> None:
    if split not in SPLITS:
        raise UserError(f"split must be one of {SPLITS}, got {split!r}")


def _check_count(n: int) -> int:
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise UserError(f"the number of tasks must be a non-negative integer, got {n!r}")
    return int(n)


def _draw_size(rng: np.random.Generator, value) -> int:
    if isinstance(value, (tuple, list)):
        lo, hi = value
        return int(rng.integers(lo, hi + 1))
    return int(value)


@dataclasses.dataclass(frozen=True)
class RandomInstance:
    """One random CMDP with the random start policy its thresholds were set from."""

    cmdp: TabularCMDP
    start_logits: np.ndarray
    """(S, A) logits of the reference policy π_0; d_i = (1 + slack) J_{c_i}(π_0)."""


@dataclasses.dataclass(frozen=True)
class RandomCMDPFamily:
    """Random tabular CMDPs (the tight instances of method.md §2.4 by default)."""

    n_states: int | tuple[int, int] = (2, 6)
    """S, or an inclusive range (lo, hi) drawn uniformly per instance."""
    n_actions: int | tuple[int, int] = (2, 4)
    """A, or an inclusive range (lo, hi)."""
    n_costs: int = 1
    """p, the number of cost signals."""
    gamma: float = 0.9
    """Discount γ."""
    threshold_slack: float = 0.02
    """d_i = (1 + slack) · J_{c_i}(π_0): the reference policy is safe with a relative slack."""
    logit_scale: float = 1.0
    """The reference policy's logits are N(0, logit_scale²)."""
    initial_floor: float = 0.1
    """ρ = (1 − floor) · Dirichlet(1) + floor / S, so min ρ ≥ floor / S (full support)."""
    transition_concentration: float = 1.0
    """Dirichlet concentration of each row P(.|s, a)."""

    name = "random-cmdp"

    def __post_init__(self) -> None:
        if self.n_costs < 1:
            raise UserError(f"n_costs must be >= 1, got {self.n_costs}")
        if not (0.0 < self.initial_floor <= 1.0):
            raise UserError(f"initial_floor must be in (0, 1], got {self.initial_floor}")
        if self.threshold_slack < -1.0:
            raise UserError(f"threshold_slack must be > -1, got {self.threshold_slack}")

    def sample_instance(self, rng: np.random.Generator) -> RandomInstance:
        """One instance drawn from ``rng``."""
        s = _draw_size(rng, self.n_states)
        a = _draw_size(rng, self.n_actions)
        p = self.n_costs
        if s < 1 or a < 1:
            raise UserError(f"n_states and n_actions must be >= 1, got S={s}, A={a}")
        transitions = rng.dirichlet(np.full(s, self.transition_concentration), size=(s, a))
        reward = rng.random((s, a))
        costs = rng.random((p, s, a))
        initial = (1.0 - self.initial_floor) * rng.dirichlet(np.ones(s)) + self.initial_floor / s
        logits = self.logit_scale * rng.normal(size=(s, a))
        cmdp = TabularCMDP(transitions, reward, costs, initial, self.gamma, np.zeros(p))
        ref = _evaluate_unchecked(cmdp, softmax_policy(logits))
        cmdp = cmdp.with_thresholds((1.0 + self.threshold_slack) * ref.cost_returns)
        return RandomInstance(cmdp, logits)

    def sample_instances(self, n: int, seed: int, split: str = "train") -> list[RandomInstance]:
        """``n`` instances of ``split`` ("train" or "test") from ``seed``."""
        _check_split(split)
        n = _check_count(n)
        return [self.sample_instance(make_rng(seed, self.name, split, i)) for i in range(n)]

    def sample_train(self, n: int, seed: int) -> list[TabularCMDP]:
        """``n`` training CMDPs (independent of :meth:`sample_test`'s stream)."""
        return [inst.cmdp for inst in self.sample_instances(n, seed, "train")]

    def sample_test(self, n: int, seed: int) -> list[TabularCMDP]:
        """``n`` held-out test CMDPs."""
        return [inst.cmdp for inst in self.sample_instances(n, seed, "test")]


# --------------------------------------------------------------------------------------------
# Grid world with hazards
# --------------------------------------------------------------------------------------------

#: Moves (row, column) of actions 0..3: up, right, down, left.
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))


def grid_world(
    size: int,
    goal: tuple[int, int],
    hazards,
    *,
    slip: float = 0.2,
    gamma: float = 0.9,
    start: tuple[int, int] = (0, 0),
    initial_spread: float = 0.1,
    threshold: float = 1.0,
) -> TabularCMDP:
    """A size × size slippery grid as a :class:`TabularCMDP` (S = size², A = 4, p = 1).

    State s = row · size + column. Actions 0..3 move up, right, down, left; with probability
    1 − slip the intended move happens, with slip/2 each a perpendicular one (bumping into the
    border means staying). In the ``goal`` cell every action gives reward 1 and restarts from ρ.
    Every step spent in a ``hazards`` cell costs 1. ρ puts 1 − initial_spread on ``start`` and
    spreads the rest uniformly (full support, needed by the certified coefficients).
    """
    if size < 2:
        raise UserError(f"grid size must be >= 2, got {size}")
    if not (0.0 <= slip < 1.0):
        raise UserError(f"slip must be in [0, 1), got {slip}")
    if not (0.0 < initial_spread <= 1.0):
        raise UserError(f"initial_spread must be in (0, 1], got {initial_spread}")
    n = size * size

    def index(cell) -> int:
        r, c = int(cell[0]), int(cell[1])
        if not (0 <= r < size and 0 <= c < size):
            raise UserError(f"cell {tuple(cell)} is outside the {size}x{size} grid")
        return r * size + c

    g = index(goal)
    hazard_idx = sorted({index(h) for h in hazards})
    if g in hazard_idx:
        raise UserError(f"the goal {tuple(goal)} cannot be a hazard cell")
    initial = np.full(n, initial_spread / n)
    initial[index(start)] += 1.0 - initial_spread
    transitions = np.zeros((n, 4, n))
    for s in range(n):
        r, c = divmod(s, size)
        for a in range(4):
            if s == g:
                transitions[s, a] = initial
                continue
            outcomes = [(a, 1.0 - slip), ((a + 1) % 4, slip / 2), ((a + 3) % 4, slip / 2)]
            for move, prob in outcomes:
                dr, dc = MOVES[move]
                rr, cc = r + dr, c + dc
                if not (0 <= rr < size and 0 <= cc < size):
                    rr, cc = r, c
                transitions[s, a, rr * size + cc] += prob
    reward = np.zeros((n, 4))
    reward[g] = 1.0
    costs = np.zeros((1, n, 4))
    costs[0, hazard_idx] = 1.0
    return TabularCMDP(transitions, reward, costs, initial, gamma, np.array([threshold]))


@dataclasses.dataclass(frozen=True)
class GridTask:
    """One grid task: its CMDP and the positions that define it."""

    cmdp: TabularCMDP
    goal: tuple[int, int]
    hazards: tuple[tuple[int, int], ...]


@dataclasses.dataclass(frozen=True)
class GridWorldFamily:
    """Slippery grid worlds whose goal and hazard cells vary per task.

    The tasks share a structure that a meta-policy can learn: the start is the corner (0, 0),
    hazards lie in the interior of the grid and goals near the opposite corner, so the border is
    a common safe route, while the shortest route to a goal crosses the interior. Per task,
    ``n_hazards`` hazards are drawn without replacement from ``hazard_cells`` (default: the
    interior cells 1 ≤ row, column ≤ size − 2) and the goal uniformly from ``goal_cells``
    (default: the non-interior cells with row + column ≥ 2 (size − 1) − 2, i.e. near the far
    corner). The threshold is ``budget`` × J_c(uniform policy) on that task unless
    ``threshold`` (an absolute value) is given.
    """

    size: int = 4
    """The grid is size × size (S = size², A = 4)."""
    n_hazards: int = 2
    """Hazard cells per task."""
    slip: float = 0.2
    """Probability that a move goes to a perpendicular direction instead (slip/2 each)."""
    gamma: float = 0.9
    """Discount γ."""
    initial_spread: float = 0.1
    """ρ puts 1 − spread on the start and spreads the rest uniformly (full support)."""
    goal_cells: tuple[tuple[int, int], ...] | None = None
    """Candidate goal cells (None: the default above)."""
    hazard_cells: tuple[tuple[int, int], ...] | None = None
    """Candidate hazard cells (None: the interior)."""
    budget: float = 1.2
    """d = budget × J_c(uniform policy) on each task (the uniform policy is safe for budget ≥ 1;
    at exactly 1 it sits on the boundary and a meta-policy cannot move from it)."""
    threshold: float | None = None
    """An absolute threshold d for every task (overrides ``budget``)."""
    start: tuple[int, int] = (0, 0)
    """The start cell."""

    name = "grid-world"

    def __post_init__(self) -> None:
        if self.size < 3:
            raise UserError(f"grid size must be >= 3, got {self.size}")
        if self.budget <= 0:
            raise UserError(f"budget must be > 0, got {self.budget}")
        goals = self.candidate_goals()
        if not goals:
            raise UserError("goal_cells is empty: give at least one candidate goal cell")
        free = min(len([h for h in self.candidate_hazards() if h != g]) for g in goals)
        if not (0 <= self.n_hazards <= free):
            raise UserError(
                f"n_hazards must be in [0, {free}] (the candidate hazard cells other than the "
                f"goal and start), got {self.n_hazards}"
            )

    def _interior(self) -> list[tuple[int, int]]:
        n = self.size
        return [(r, c) for r in range(1, n - 1) for c in range(1, n - 1)]

    def candidate_goals(self) -> list[tuple[int, int]]:
        """The cells a goal is drawn from."""
        if self.goal_cells is not None:
            return [tuple(c) for c in self.goal_cells]
        n, interior = self.size, set(self._interior())
        return [
            (r, c)
            for r in range(n)
            for c in range(n)
            if r + c >= 2 * (n - 1) - 2 and (r, c) not in interior and (r, c) != tuple(self.start)
        ]

    def candidate_hazards(self) -> list[tuple[int, int]]:
        """The cells hazards are drawn from (never the start)."""
        cells = self._interior() if self.hazard_cells is None else self.hazard_cells
        return [tuple(c) for c in cells if tuple(c) != tuple(self.start)]

    def make(self, goal, hazards) -> TabularCMDP:
        """The task with this goal and these hazards (threshold per the family's rule)."""
        cmdp = grid_world(
            self.size,
            goal,
            hazards,
            slip=self.slip,
            gamma=self.gamma,
            start=self.start,
            initial_spread=self.initial_spread,
        )
        if self.threshold is not None:
            return cmdp.with_thresholds(self.threshold)
        uniform = np.full((cmdp.n_states, cmdp.n_actions), 1.0 / cmdp.n_actions)
        ref = _evaluate_unchecked(cmdp, uniform)
        return cmdp.with_thresholds(self.budget * ref.cost_returns)

    def sample_task(self, rng: np.random.Generator) -> GridTask:
        goals = self.candidate_goals()
        goal = goals[int(rng.integers(len(goals)))]
        others = [h for h in self.candidate_hazards() if h != goal]
        pick = rng.choice(len(others), size=self.n_hazards, replace=False)
        hazards = tuple(others[int(i)] for i in sorted(pick))
        return GridTask(self.make(goal, hazards), goal, hazards)

    def sample_tasks(self, n: int, seed: int, split: str = "train") -> list[GridTask]:
        """``n`` tasks of ``split`` ("train" or "test") from ``seed``, with their positions."""
        _check_split(split)
        n = _check_count(n)
        return [self.sample_task(make_rng(seed, self.name, split, i)) for i in range(n)]

    def sample_train(self, n: int, seed: int) -> list[TabularCMDP]:
        """``n`` training CMDPs."""
        return [t.cmdp for t in self.sample_tasks(n, seed, "train")]

    def sample_test(self, n: int, seed: int) -> list[TabularCMDP]:
        """``n`` held-out test CMDPs (a stream independent of the training one)."""
        return [t.cmdp for t in self.sample_tasks(n, seed, "test")]
