"""The maths of ``safe-pce`` (Ni & Kamgarpour, ICML 2026), as pure functions, and its mixture actor.

Spec: ``shared/spec/ni-kamgarpour.md``. Margins are v^j(π; M) = d_j − J_c^j(π; M) (≥ 0 is feasible);
L = 1/(1−γ) + 2γ/(1−γ)² is the value-Lipschitz constant of the paper.

- Training (Alg. 1): :func:`greedy_cover` over a 0/1 "ε-close" matrix, the acceptance test
  :func:`cover_accepted` of step 4, :func:`default_cover_tasks` (N = ⌈ln²δ / δ²⌉).
- Testing (Alg. 2): the mixture weight α (Eq. 6) — :func:`first_alpha`, :func:`next_alpha`,
  :func:`alpha_closed_form`, :func:`alpha_schedule`, :func:`max_updates` — the interval widths
  :func:`interval_widths`, the two-sided elimination test :func:`should_eliminate` and the update
  test :func:`updates_after`, in the two constant sets of the spec (``paper`` and ``code``).
- :class:`EpisodeMixture`: α·π_l + (1−α)·π_s as an actor for the shared sampler, with one
  Bernoulli(α) draw per episode (per row of a sampler call), kept for the whole episode.

Nothing here touches an environment; the imperative loop is :mod:`safemeta.meta.safe_pce`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from safemeta.errors import UserError
from safemeta.seeding import int_seed

MODES = ("paper", "code")

#: The code's constants (``main.py adapt``): eliminate after 300 episodes of a phase, update
#: after 350, at most 15 updates.
CODE_ELIMINATE_AFTER = 300
CODE_UPDATE_AFTER = 350
CODE_MAX_UPDATES = 15


def lipschitz_constant(gamma: float) -> float:
    """L = 1/(1−γ) + 2γ/(1−γ)² (spec §1)."""
    g = float(gamma)
    if not 0.0 <= g < 1.0:
        raise UserError(f"gamma must be in [0, 1) for the paper's constants, got {gamma}")
    return 1.0 / (1.0 - g) + 2.0 * g / (1.0 - g) ** 2


def _mode(mode: str) -> str:
    if mode not in MODES:
        raise UserError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    return mode


# --- training: the cover ------------------------------------------------------------------------


def default_cover_tasks(delta: float) -> int:
    """N = ⌈ln²δ / δ²⌉, the first number of sampled tasks of Alg. 1 (δ = .05: 3589)."""
    if not 0.0 < delta < 1.0:
        raise UserError(f"the cover's δ must be in (0, 1), got {delta}")
    return int(math.ceil(math.log(delta) ** 2 / delta**2))


def greedy_cover(close: np.ndarray, stop_uncovered: int, max_size: int | None = None) -> list[int]:
    """Alg. 1 step 3: the greedy cover of the tasks by ε-balls around chosen tasks.

    ``close[i, j]`` = 1 when task i lies within ε of task j (A_ij = O_c(M_i, M_j)). Starting from
    U = ∅ and T = all tasks, add j* = argmax_{j ∉ U} Σ_{i ∈ T} A_ij (ties: the smallest index)
    and remove from T every i with A_ij* = 1; stop when |T| ≤ ``stop_uncovered``, when no task
    covers anything new, or at ``max_size`` elements. Returns U in the order chosen.
    """
    a = np.asarray(close, dtype=bool)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise UserError(f"the closeness matrix must be square, got shape {a.shape}")
    n = a.shape[0]
    uncovered = np.ones(n, dtype=bool)
    chosen: list[int] = []
    while uncovered.sum() > stop_uncovered and (max_size is None or len(chosen) < max_size):
        gain = (a & uncovered[:, None]).sum(0)
        gain[chosen] = -1
        j = int(np.argmax(gain))
        if gain[j] <= 0:
            break
        chosen.append(j)
        uncovered &= ~a[:, j]
    return chosen


def cover_accepted(cover_size: int, n_tasks: int, delta: float) -> bool:
    """Alg. 1 step 4: accept when √(|U| ln(2N/δ) / (N − |U|)) ≤ δ."""
    if cover_size >= n_tasks:
        return False
    return math.sqrt(cover_size * math.log(2 * n_tasks / delta) / (n_tasks - cover_size)) <= delta


# --- testing: the mixture weight α (Eq. 6) -------------------------------------------------------


def _slacks(s) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(s, dtype=np.float64))
    if not np.all(np.isfinite(arr)):
        raise UserError(f"the slacks s = v_s must be finite, got {arr.tolist()}")
    return arr


def first_alpha(s, *, eps: float, gamma: float, mode: str, code_bound: float = 2.0) -> float:
    """α₁ of Eq. 6, the minimum over constraints (s_j = v_s^j, π_s's margin on the candidate's
    cover task).

    ``paper``: α₁ = (s − 2ε(L+2)) / (s − 2ε(L+2) + 2/(1−γ)), 0 when the numerator is ≤ 0.
    ``code``: s ← max(|s|, 10⁻⁶), α₁ = s / (s + B) with the code's B = 2 (Eq. 6 with ε = 0 and
    2/(1−γ) → 2: twice the largest violation π_l may have, in the cost's units; ``code_bound``).
    """
    s = _slacks(s)
    if _mode(mode) == "code":
        s = np.maximum(np.abs(s), 1e-6)
        return float(np.min(s / (s + float(code_bound))))
    L = lipschitz_constant(gamma)
    top = s - 2.0 * eps * (L + 2.0)
    vals = np.where(top > 0, top / (np.maximum(top, 0.0) + 2.0 / (1.0 - gamma)), 0.0)
    return float(np.min(vals))


def next_alpha(alpha: float, s, *, eps: float, gamma: float, mode: str) -> float:
    """α_{m+1} from α_m (m ≥ 1): α_m · min_j 3 s_j / ((2 + α_m) s_j + c ε), c = 4L + 9
    (``code``: ε = 0, i.e. 3α/(2+α)). Converges to 1 − cε/s (``code``: to 1)."""
    s = _slacks(s)
    if _mode(mode) == "code":
        return float(3.0 * alpha / (2.0 + alpha))
    c = 4.0 * lipschitz_constant(gamma) + 9.0
    if np.any(s <= 0):
        return 0.0
    return float(alpha * np.min(3.0 * s / ((2.0 + alpha) * s + c * eps)))


def alpha_closed_form(
    m: int, s: float, *, eps: float, gamma: float, mode: str, code_bound: float = 2.0
) -> float:
    """α_{m+1} in closed form for one constraint (App. E, exponent corrected):
    α_{m+1} = (s − cε) α₁ / (s α₁ + (s − cε − s α₁) C^m), C = 2/3 + cε/(3s)
    (``code``: ε = 0, C = 2/3). ``m = 0`` gives α₁."""
    a1 = first_alpha(s, eps=eps, gamma=gamma, mode=mode, code_bound=code_bound)
    if m == 0 or a1 == 0.0:
        return a1
    if _mode(mode) == "code":
        s, ce = max(abs(float(s)), 1e-6), 0.0
    else:
        s, ce = float(s), (4.0 * lipschitz_constant(gamma) + 9.0) * eps
    big_c = 2.0 / 3.0 + ce / (3.0 * s)
    return float((s - ce) * a1 / (s * a1 + (s - ce - s * a1) * big_c**m))


def alpha_limit(s: float, *, eps: float, gamma: float, mode: str) -> float:
    """lim_m α_m = 1 − cε/s (``code``: 1)."""
    if _mode(mode) == "code":
        return 1.0
    return 1.0 - (4.0 * lipschitz_constant(gamma) + 9.0) * eps / float(s)


def max_updates(s, *, eps: float, gamma: float, mode: str, cap: int) -> int:
    """m(l), the number of α updates allowed: ``code`` 15 (or ``cap`` if smaller); ``paper``
    log_C ε with C = max_j (2/3 + cε/(3 s_j)), at most ``cap`` (ε = 0 or C ≥ 1: ``cap``)."""
    if _mode(mode) == "code":
        return min(CODE_MAX_UPDATES, int(cap))
    s = _slacks(s)
    if eps <= 0 or np.any(s <= 0):
        return int(cap) if eps <= 0 else 0
    c = 4.0 * lipschitz_constant(gamma) + 9.0
    big_c = float(np.max(2.0 / 3.0 + c * eps / (3.0 * s)))
    if big_c >= 1.0:
        return 0
    return int(min(cap, math.floor(math.log(eps) / math.log(big_c))))


def alpha_schedule(
    s, *, eps: float, gamma: float, mode: str, updates: int, code_bound: float = 2.0
) -> list[float]:
    """[α₁, …, α_updates] by the recursion (``next_alpha``); Hopper's code, s = .3585:
    .152, .212, .287, … (spec §3)."""
    out: list[float] = []
    a = first_alpha(s, eps=eps, gamma=gamma, mode=mode, code_bound=code_bound)
    for _ in range(int(updates)):
        out.append(a)
        a = next_alpha(a, s, eps=eps, gamma=gamma, mode=mode)
    return out


# --- testing: intervals, elimination, update ---------------------------------------------------


def log_term(test_episodes: int, confidence_delta: float, num_costs: int) -> float:
    """ln(2(1+p)K/δ): the union bound over the 1 + p statistics and K episodes
    (p = 1: ln(4K/δ), the paper's)."""
    if test_episodes < 1 or not 0.0 < confidence_delta < 1.0:
        raise UserError(
            f"the test phase needs K >= 1 episodes and δ in (0, 1), got {test_episodes}, "
            f"{confidence_delta}"
        )
    return math.log(2.0 * (1 + num_costs) * test_episodes / confidence_delta)


def interval_widths(
    n: int,
    *,
    mode: str,
    scales: Sequence[float],
    eps: float,
    gamma: float,
    log_k: float,
) -> np.ndarray:
    """The half-widths of the 1 + p intervals (reward, then each cost) after n episodes.

    ``paper``: w = b √(2 ln(2(1+p)K/δ) / n) + ε(L+1), b the bound on an episode's return
    (1/(1−γ) for normalised tasks; ``scales``). ``code``: the code's widths rescaled to each
    statistic's scale b (reward: √(60000/n) + 280ε at b = 200, i.e. b(√(1.5/n) + 1.4ε); cost:
    √(600/n) + 10ε at b = d = 5, i.e. b(√(24/n) + 2ε)).
    """
    b = np.asarray(scales, dtype=np.float64)
    n = max(int(n), 1)
    if _mode(mode) == "code":
        rel = np.full(b.shape, math.sqrt(24.0 / n) + 2.0 * eps)
        rel[0] = math.sqrt(1.5 / n) + 1.4 * eps
        return b * rel
    return b * math.sqrt(2.0 * log_k / n) + eps * (lipschitz_constant(gamma) + 1.0)


def should_eliminate(means, predictions, widths) -> bool:
    """Ineq. 5 fails: some |mean − prediction| > width (two-sided), over reward and costs."""
    gap = np.abs(np.asarray(means, np.float64) - np.asarray(predictions, np.float64))
    return bool(np.any(gap > np.asarray(widths, np.float64)))


def updates_after(predicted_margins, *, mode: str, scales: Sequence[float], log_k: float) -> float:
    """Episodes of a phase before α may be updated: ``code`` 350; ``paper``
    max_j 32 ln(·) b_j² / ν_j² with ν_j = v_m^j (the mixture's predicted margin; ∞ if ≤ 0)."""
    if _mode(mode) == "code":
        return float(CODE_UPDATE_AFTER)
    nu = np.asarray(predicted_margins, np.float64)
    b = np.asarray(scales, np.float64)[1:]
    if np.any(nu <= 0):
        return math.inf
    return float(np.max(32.0 * log_k * b**2 / nu**2))


def eliminate_after(mode: str) -> int:
    """Episodes of a phase before the check runs: ``code`` more than 300; ``paper`` 1."""
    return CODE_ELIMINATE_AFTER + 1 if _mode(mode) == "code" else 1


def mixture_prediction(alpha: float, cand: Sequence[float], safe: Sequence[float]) -> np.ndarray:
    """Eq. 3: α·(u, v) + (1−α)·(u_s, v_s), elementwise."""
    return alpha * np.asarray(cand, np.float64) + (1.0 - alpha) * np.asarray(safe, np.float64)


# --- the mixture actor --------------------------------------------------------------------------


def episode_arms(alpha: float, n: int, seed: int) -> torch.Tensor:
    """One Bernoulli(α) draw per episode: ``(n,)`` bool, True = the candidate acts.

    Draw e is a function of (seed, e) only, so rows keep their arm at every step of a call."""
    gen = torch.Generator().manual_seed(int(seed))
    return torch.rand(int(n), generator=gen, dtype=torch.float64) < float(alpha)


class EpisodeMixture:
    """α·π_l + (1−α)·π_s with one arm per episode, as an actor for the shared sampler.

    ``act(obs, noise)`` on n rows (the episodes of a sampler call, the same rows at every step)
    uses the candidate π_l on the rows whose draw :func:`episode_arms` is True and π_s on the
    others; the log-probabilities are those of the arm that acted. The draws are fresh in every
    sampler call: the sampler calls :meth:`begin_call` with a seed derived from its call seed, and
    the arms are :func:`episode_arms` (α, n, seed of (``seed``, that call seed)); so two calls
    (the few-shot batch and the evaluation episodes, or two rounds of ``test.decide``) are
    independent draws of the mixture, and the same call seed gives the same arms. :meth:`arms`
    returns the arms of the current (last begun) call. With
    ``candidate=None`` (no candidate left) it is π_s. ``candidate_id``: which value-table entry
    the candidate is (for diagnostics and the deployed policy's metadata).
    """

    is_episode_mixture = True

    def __init__(self, candidate, safe, alpha: float, seed: int, candidate_id: int | None = None):
        if not 0.0 <= float(alpha) <= 1.0:
            raise UserError(f"a mixture weight must be in [0, 1], got {alpha}")
        self.candidate = candidate
        self.safe = safe
        self.alpha = float(alpha) if candidate is not None else 0.0
        self.seed = int(seed)
        self.candidate_id = candidate_id
        self.obs_dim = int(safe.obs_dim)
        self.act_dim = int(safe.act_dim)
        self._arms: dict[int, torch.Tensor] = {}
        self._call_seed: int | None = None

    def begin_call(self, call_seed: int) -> None:
        """A sampler call begins: its episodes draw their arms afresh from ``call_seed``."""
        self._call_seed = int(call_seed)
        self._arms = {}

    def _draw_seed(self) -> int:
        if self._call_seed is None:  # outside a sampler (direct use): the mixture's own seed
            return self.seed
        return int_seed(self.seed, "call", self._call_seed)

    def arms(self, n: int) -> torch.Tensor:
        """The arm of each of n rows of the current call (True = candidate), cached."""
        if n not in self._arms:
            self._arms[n] = (
                episode_arms(self.alpha, n, self._draw_seed())
                if self.candidate is not None
                else torch.zeros(n, dtype=torch.bool)
            )
        return self._arms[n]

    def act(self, obs: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        arms = self.arms(obs.shape[0])
        actions, logp = self.safe.act(obs, noise)
        if bool(arms.any()):
            a_c, lp_c = self.candidate.act(obs, noise)
            actions = torch.where(arms[:, None], a_c, actions)
            logp = torch.where(arms, lp_c, logp)
        return actions, logp

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_arms"] = {}
        return state

    def __repr__(self) -> str:
        return f"EpisodeMixture(alpha={self.alpha:.4g}, candidate={self.candidate_id})"


__all__ = [
    "MODES",
    "EpisodeMixture",
    "alpha_closed_form",
    "alpha_limit",
    "alpha_schedule",
    "cover_accepted",
    "default_cover_tasks",
    "episode_arms",
    "first_alpha",
    "greedy_cover",
    "interval_widths",
    "lipschitz_constant",
    "log_term",
    "max_updates",
    "mixture_prediction",
    "next_alpha",
    "should_eliminate",
    "updates_after",
]
