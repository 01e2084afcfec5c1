"""Tabular constrained MDPs and their exact evaluation (method.md §1).

A :class:`TabularCMDP` holds the transition kernel P, the reward r, p cost signals c_i, the initial
distribution ρ, the discount γ and the thresholds d. :func:`evaluate` computes every quantity the
adaptation step needs (J, J_{c_i}, Q, V, A, ν) by linear solves, exactly up to float rounding.

Policies are arrays ``probs`` of shape (S, A) (rows on the simplex) or softmax ``logits`` of the
same shape: π(a|s) = exp(f(s,a)) / Σ_a' exp(f(s,a')).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from safemeta.errors import UserError

#: Absolute tolerance on row sums of probability arrays (transitions, initial, policies).
SUM_TOLERANCE = 1e-8


def _readonly(array: np.ndarray) -> np.ndarray:
    array = np.array(array, dtype=np.float64, copy=True)
    array.flags.writeable = False
    return array


def _as_float_array(name: str, value) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{name} must be an array of numbers ({exc})") from exc
    if not np.all(np.isfinite(array)):
        raise UserError(f"{name} contains non-finite values (NaN or inf); give finite numbers")
    return array


def _check_distribution_rows(name: str, array: np.ndarray) -> None:
    """Raise unless ``array`` is non-negative with rows (last axis) summing to 1."""
    if np.any(array < 0):
        where = tuple(int(i) for i in np.argwhere(array < 0)[0])
        raise UserError(
            f"{name} must be non-negative (entry {where} is {array[where]:.3g}); "
            "probabilities cannot be negative"
        )
    sums = array.sum(axis=-1)
    bad = np.abs(sums - 1.0) > SUM_TOLERANCE
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0])
        total = float(np.atleast_1d(sums)[where])
        row = f"row {where} " if array.ndim > 1 else ""
        raise UserError(
            f"{name} must sum to 1 over its last axis ({row}sums to {total:.12g}); normalise it"
        )


@dataclasses.dataclass(frozen=True, eq=False)
class TabularCMDP:
    """A finite constrained MDP τ = (S, A, P, r, c_{1..p}, ρ, γ, d) (method.md §1).

    Parameters
    ----------
    transitions : (S, A, S) array
        P(s' | s, a); every row ``transitions[s, a]`` is a distribution over s'.
    reward : (S, A) array
        r(s, a).
    costs : (p, S, A) array
        c_i(s, a) for each of the p cost signals. A (S, A) array is taken as p = 1.
    initial : (S,) array
        ρ(s), the initial-state distribution.
    gamma : float
        Discount γ in (0, 1).
    thresholds : (p,) array
        d_i: the policy is safe iff J_{c_i}(π) ≤ d_i for every i. A scalar is taken as p = 1.

    All arrays are copied, stored as float64 and made read-only. Rows of ``transitions`` and
    ``initial`` must sum to 1 within ``SUM_TOLERANCE`` and are renormalised exactly.
    """

    transitions: np.ndarray
    reward: np.ndarray
    costs: np.ndarray
    initial: np.ndarray
    gamma: float
    thresholds: np.ndarray

    def __post_init__(self) -> None:
        transitions = _as_float_array("transitions", self.transitions)
        if transitions.ndim != 3 or transitions.shape[0] != transitions.shape[2]:
            raise UserError(
                f"transitions must have shape (S, A, S), got {transitions.shape}; "
                "transitions[s, a, s'] is P(s' | s, a)"
            )
        n_states, n_actions, _ = transitions.shape
        if n_states < 1 or n_actions < 1:
            raise UserError(
                f"transitions must have at least one state and action, got {transitions.shape}"
            )
        _check_distribution_rows("transitions", transitions)
        transitions = transitions / transitions.sum(axis=-1, keepdims=True)

        reward = _as_float_array("reward", self.reward)
        if reward.shape != (n_states, n_actions):
            raise UserError(
                f"reward must have shape (S, A) = {(n_states, n_actions)}, got {reward.shape}"
            )

        costs = _as_float_array("costs", self.costs)
        if costs.ndim == 2:
            costs = costs[None]
        if costs.ndim != 3 or costs.shape[1:] != (n_states, n_actions) or costs.shape[0] < 1:
            raise UserError(
                f"costs must have shape (p, S, A) = (p, {n_states}, {n_actions}) with p >= 1, "
                f"got {np.shape(self.costs)}"
            )
        n_costs = costs.shape[0]

        initial = _as_float_array("initial", self.initial)
        if initial.shape != (n_states,):
            raise UserError(f"initial must have shape (S,) = ({n_states},), got {initial.shape}")
        _check_distribution_rows("initial", initial)
        initial = initial / initial.sum()

        try:
            gamma = float(self.gamma)
        except (TypeError, ValueError) as exc:
            raise UserError(f"gamma must be a number in (0, 1), got {self.gamma!r}") from exc
        if not (0.0 < gamma < 1.0):
            raise UserError(f"gamma must be in the open interval (0, 1), got {gamma!r}")

        thresholds = _as_float_array("thresholds", self.thresholds)
        if thresholds.ndim == 0:
            thresholds = thresholds[None]
        if thresholds.shape != (n_costs,):
            raise UserError(
                f"thresholds must have shape (p,) = ({n_costs},), one per cost signal, "
                f"got {thresholds.shape}"
            )

        object.__setattr__(self, "transitions", _readonly(transitions))
        object.__setattr__(self, "reward", _readonly(reward))
        object.__setattr__(self, "costs", _readonly(costs))
        object.__setattr__(self, "initial", _readonly(initial))
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "thresholds", _readonly(thresholds))

    @property
    def n_states(self) -> int:
        """S, the number of states."""
        return self.transitions.shape[0]

    @property
    def n_actions(self) -> int:
        """A, the number of actions."""
        return self.transitions.shape[1]

    @property
    def n_costs(self) -> int:
        """p, the number of cost signals (constraints)."""
        return self.costs.shape[0]

    def with_thresholds(self, thresholds) -> TabularCMDP:
        """The same CMDP with thresholds d replaced by ``thresholds`` ((p,) or scalar).

        The other arrays are shared as they are (not re-validated or renormalised), so returns
        computed on ``self`` are bit-identical on the copy.
        """
        new = _as_float_array("thresholds", thresholds)
        try:
            new = np.broadcast_to(new, (self.n_costs,))
        except ValueError as exc:
            raise UserError(
                f"thresholds must have shape (p,) = ({self.n_costs},), got {new.shape}"
            ) from exc
        out = copy.copy(self)
        object.__setattr__(out, "thresholds", _readonly(new))
        return out

    def __repr__(self) -> str:
        return (
            f"TabularCMDP(S={self.n_states}, A={self.n_actions}, p={self.n_costs}, "
            f"gamma={self.gamma}, thresholds={np.array2string(self.thresholds, precision=4)})"
        )


# --------------------------------------------------------------------------------------------
# Softmax policies and KL
# --------------------------------------------------------------------------------------------


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """log π(a|s) for softmax logits f of shape (..., A), along the last axis (stable)."""
    logits = np.asarray(logits, dtype=np.float64)
    shifted = logits - logits.max(axis=-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))


def softmax_policy(logits: np.ndarray) -> np.ndarray:
    """π(a|s) = exp f(s,a) / Σ_a' exp f(s,a'); shape (S, A) → (S, A) (stable)."""
    return np.exp(log_softmax(logits))


def kl_per_state(new_logits: np.ndarray, old_logits: np.ndarray) -> np.ndarray:
    """KL(π_new(.|s) ‖ π_old(.|s)) for every state, from softmax logits; shapes (S, A) → (S,)."""
    new_logp = log_softmax(new_logits)
    old_logp = log_softmax(old_logits)
    return np.maximum(np.sum(np.exp(new_logp) * (new_logp - old_logp), axis=-1), 0.0)


def expected_kl(visitation: np.ndarray, new_logits: np.ndarray, old_logits: np.ndarray) -> float:
    """E_{s~ν}[KL(π_new(.|s) ‖ π_old(.|s))] with ν of shape (S,) (the data policy's visitation)."""
    return float(np.dot(visitation, kl_per_state(new_logits, old_logits)))


def validate_probs(cmdp: TabularCMDP, probs) -> np.ndarray:
    """Return ``probs`` as a (S, A) float array after checking shape, finiteness and rows."""
    probs = _as_float_array("probs", probs)
    if probs.shape != (cmdp.n_states, cmdp.n_actions):
        raise UserError(
            f"probs must have shape (S, A) = {(cmdp.n_states, cmdp.n_actions)}, got {probs.shape}"
        )
    _check_distribution_rows("probs", probs)
    return probs


def validate_logits(cmdp: TabularCMDP, logits) -> np.ndarray:
    """Return ``logits`` as a (S, A) float array after checking shape and finiteness."""
    logits = _as_float_array("logits", logits)
    if logits.shape != (cmdp.n_states, cmdp.n_actions):
        raise UserError(
            f"logits must have shape (S, A) = {(cmdp.n_states, cmdp.n_actions)}, got {logits.shape}"
        )
    return logits


# --------------------------------------------------------------------------------------------
# Exact evaluation
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Evaluation:
    """Exact returns, values, advantages and visitation of one policy π on one CMDP.

    Shapes: S states, A actions, p costs. Returns are discounted and not normalised (method.md §1).
    """

    reward_return: float
    """J(π) = E_π[Σ_t γ^t r(s_t, a_t)] = ρ·V."""
    cost_returns: np.ndarray
    """(p,) J_{c_i}(π)."""
    q: np.ndarray
    """(S, A) Q^π(s, a) = r(s, a) + γ Σ_s' P(s'|s, a) V^π(s')."""
    cost_q: np.ndarray
    """(p, S, A) Q^π_{c_i}."""
    values: np.ndarray
    """(S,) V^π(s) = Σ_a π(a|s) Q^π(s, a)."""
    cost_values: np.ndarray
    """(p, S) V^π_{c_i}."""
    advantages: np.ndarray
    """(S, A) A^π = Q^π − V^π."""
    cost_advantages: np.ndarray
    """(p, S, A) A^π_{c_i}."""
    visitation: np.ndarray
    """(S,) ν^π(s) = (1−γ) Σ_t γ^t Pr(s_t = s); sums to 1."""
    probs: np.ndarray
    """(S, A) the evaluated policy π."""


def _evaluate_unchecked(cmdp: TabularCMDP, probs: np.ndarray) -> Evaluation:
    gamma = cmdp.gamma
    n_states = cmdp.n_states
    p_pi = np.einsum("sa,sat->st", probs, cmdp.transitions)
    signals = np.concatenate([cmdp.reward[None], cmdp.costs], axis=0)  # (1+p, S, A)
    r_pi = np.einsum("sa,ksa->sk", probs, signals)  # (S, 1+p)
    system = np.eye(n_states) - gamma * p_pi
    v = np.linalg.solve(system, r_pi).T  # (1+p, S)
    occupancy = np.linalg.solve(system.T, cmdp.initial)
    visitation = (1.0 - gamma) * occupancy
    visitation = np.maximum(visitation, 0.0)
    visitation = visitation / visitation.sum()
    q = signals + gamma * np.einsum("sat,kt->ksa", cmdp.transitions, v)  # (1+p, S, A)
    adv = q - v[:, :, None]
    returns = v @ cmdp.initial
    return Evaluation(
        reward_return=float(returns[0]),
        cost_returns=_readonly(returns[1:]),
        q=_readonly(q[0]),
        cost_q=_readonly(q[1:]),
        values=_readonly(v[0]),
        cost_values=_readonly(v[1:]),
        advantages=_readonly(adv[0]),
        cost_advantages=_readonly(adv[1:]),
        visitation=_readonly(visitation),
        probs=_readonly(probs),
    )


def evaluate(cmdp: TabularCMDP, probs) -> Evaluation:
    """Exact evaluation of the stationary policy ``probs`` (S, A) on ``cmdp``.

    Solves (I − γ P_π) V = r_π for the reward and every cost at once (multiple right-hand sides),
    Q = r + γ P V, A = Q − V, J = ρ·V, and the visitation from (I − γ P_π)^T x = ρ, ν = (1−γ) x.
    Raises :class:`~safemeta.errors.UserError` for a wrongly shaped or non-stochastic ``probs``.
    """
    return _evaluate_unchecked(cmdp, validate_probs(cmdp, probs))


def evaluate_logits(cmdp: TabularCMDP, logits) -> Evaluation:
    """:func:`evaluate` of the softmax policy with ``logits`` (S, A)."""
    return _evaluate_unchecked(cmdp, softmax_policy(validate_logits(cmdp, logits)))


def is_safe(cmdp: TabularCMDP, evaluation: Evaluation, tolerance: float = 1e-9) -> bool:
    """True iff J_{c_i}(π) ≤ d_i + ``tolerance`` for every constraint i (method.md §1)."""
    return bool(np.all(evaluation.cost_returns <= cmdp.thresholds + tolerance))
