"""Calibrated safety margins (method.md §2.4, beyond the paper): a split-conformal quantile.

During meta-training every adapted policy π_τ has a *predicted* surrogate cost Û_i (certified by
the adaptation step on the batch D of π_φ) and a *realised* cost Ĵ_{c_i}(π_τ; τ), measured on the
batch D'_τ that Algorithm 2 collects anyway: data the learner has. The margin m_i is the
split-conformal upper quantile of the gaps g = realised − predicted: with n gaps and level α',

    m_i = the ⌈(n + 1)(1 − α')⌉-th smallest gap   (+∞ when that rank exceeds n),

clipped below at 0, so that a fresh step's gap exceeds m_i with probability ≤ α' when the gaps
are exchangeable. The miss rate α is spent over the p constraints (α' = α / p, a union bound), so
that P(some constraint's gap exceeds its margin) ≤ α for one step. With too few gaps for α'
(n < ⌈(1 − α')/α'⌉, e.g. fewer than 19 at α' = 0.05) the margin is +∞: no finite margin is
valid yet. What the learner does then is its decision (``safe-meta-dual``: meta-training adapts
without a margin while it collects its first gaps; a meta-test takes no step).

:func:`task_statement` (issue 20) uses the same quantile over *tasks*: the split-conformal
quantile of per-task upper confidence bounds on a fixed policy's cost bounds its cost on a new
task, P_τ(J_{c_i,τ}(π) > q_i for some i) ≤ α_task (docs/concepts.md, the task-level statement).

The ``calibrated`` coefficient mode tightens every constraint to d_i + δ_i − m_i. The margin is
fitted on meta-training data only: the meta-test never adds gaps (its evaluation episodes are
measurements, not data of the learner).
"""

from __future__ import annotations

import math

import numpy as np


def conformal_rank(n: int, alpha: float) -> int:
    """⌈(n + 1)(1 − α)⌉: the rank of the split-conformal quantile among n scores (may be > n)."""
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    return math.ceil((int(n) + 1) * (1.0 - float(alpha)))


def conformal_quantile(scores, alpha: float) -> float:
    """The split-conformal upper quantile of ``scores`` at miss rate α: the
    ⌈(n+1)(1−α)⌉-th smallest score, +∞ when that rank exceeds n (also for n = 0).

    For a new score exchangeable with the n given, P(new > quantile) ≤ α.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))
    rank = conformal_rank(s.size, alpha)
    if rank > s.size:
        return math.inf
    return float(s[rank - 1])


def min_scores(alpha: float) -> int:
    """The fewest scores for which :func:`conformal_quantile` at α is finite."""
    n = max(0, math.floor((1.0 - alpha) / alpha) - 1)
    while conformal_rank(n, alpha) > n:
        n += 1
    return n


class MarginCalibrator:
    """Keeps the most recent gaps and returns the conformal margin m (p,) (see the module doc).

    Args:
        num_costs: p.
        miss_rate: α, the target probability that a new step's gap exceeds the margin on some
            constraint (spent as α / p per constraint).
        window: how many most recent gap vectors are kept (the meta-policy changes during
            training, so old gaps stop being exchangeable with new ones).
    """

    def __init__(self, num_costs: int, miss_rate: float = 0.05, window: int = 500):
        if not 0.0 < miss_rate < 1.0:
            raise ValueError(f"miss_rate must be in (0, 1), got {miss_rate}")
        if int(window) < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.num_costs = int(num_costs)
        self.miss_rate = float(miss_rate)
        self.window = int(window)
        self.gaps = np.zeros((0, self.num_costs))

    @property
    def level(self) -> float:
        """α' = α / p: the miss rate of each constraint's margin."""
        return self.miss_rate / max(self.num_costs, 1)

    @property
    def min_gaps(self) -> int:
        """The fewest gaps for which the margin is finite (``min_scores(α / p)``)."""
        return min_scores(self.level)

    @property
    def ready(self) -> bool:
        """True when the margin is finite (enough gaps for the level)."""
        return self.gaps.shape[0] >= self.min_gaps

    def update(self, predicted: np.ndarray, realised: np.ndarray) -> None:
        """Add gaps realised − predicted, each of shape (n, p) or (p,); non-finite rows are
        dropped; only the last ``window`` rows are kept."""
        g = np.asarray(realised, np.float64) - np.asarray(predicted, np.float64)
        g = g.reshape(-1, self.num_costs)
        g = g[np.all(np.isfinite(g), axis=1)]
        self.gaps = np.concatenate([self.gaps, g])[-self.window :]

    def margin(self) -> np.ndarray:
        """m (p,): each constraint's conformal quantile of its gaps at α / p, clipped at 0;
        +∞ while fewer than :attr:`min_gaps` gaps are known."""
        return np.array(
            [
                max(conformal_quantile(self.gaps[:, i], self.level), 0.0)
                for i in range(self.num_costs)
            ]
        )

    def state_dict(self) -> dict:
        return {"miss_rate": self.miss_rate, "window": self.window, "gaps": self.gaps.tolist()}

    def load_state_dict(self, state: dict) -> None:
        self.miss_rate = float(state["miss_rate"])
        self.window = int(state["window"])
        gaps = np.asarray(state["gaps"], dtype=np.float64)
        self.gaps = gaps.reshape(-1, self.num_costs)[-self.window :]


# --- the task-level statement (issue 20 item 1) ---------------------------------------------


def task_upper_bounds(episode_costs, level: float) -> np.ndarray:
    """Per-task one-sided upper confidence bounds on J_{c_i,τ}(π) from E episodes of π on τ.

    ``episode_costs``: ``(E, p)`` (one task) or a list of such arrays (one per task, E may
    differ). Returns ``(p,)`` or ``(n, p)``: the Student-t bound Ĵ + t_{1−level, E−1}·s/√E of
    each constraint (s: the sample standard deviation over episodes), so that
    P(J_{c_i,τ} > bound) ≈ level for each (τ, i) (exact for Gaussian episode costs, by the CLT
    otherwise). +∞ with fewer than 2 episodes (no estimate of the noise).
    """
    from scipy.stats import t as student_t

    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if isinstance(episode_costs, (list, tuple)):
        return np.stack([task_upper_bounds(e, level) for e in episode_costs])
    x = np.asarray(episode_costs, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    if n < 2:
        return np.full(x.shape[1], np.inf)
    half = student_t.ppf(1.0 - level, n - 1) * x.std(axis=0, ddof=1) / np.sqrt(n)
    return x.mean(axis=0) + half


def task_levels(miss_rate: float, num_costs: int) -> tuple[float, float]:
    """(α_conf, β) per constraint of the task-level statement at α_task = ``miss_rate``:
    half of α_task goes to the conformal quantile over tasks, half to the per-task upper
    bounds, each spent over the p constraints, so that Σ_i (α_conf + β) = α_task."""
    if not 0.0 < miss_rate < 1.0:
        raise ValueError(f"miss_rate must be in (0, 1), got {miss_rate}")
    each = 0.5 * float(miss_rate) / max(int(num_costs), 1)
    return each, each


def task_statement(episode_costs, thresholds, miss_rate: float = 0.05) -> dict:
    """The task-level statement of a fixed policy π from n held-out tasks.

    For each of n tasks drawn from P(Γ) (never used to choose π) with E episodes of π each, the
    per-task upper bound U_τ (:func:`task_upper_bounds` at β) counts that task's estimation
    noise; q_i, the split-conformal quantile of the U_{τ,i} at α_conf (:func:`task_levels`), then
    bounds a new task's cost:

        P_{τ∼P(Γ)}(J_{c_i,τ}(π) > q_i for some i) ≤ Σ_i [P(J_{c_i,τ} > U_{τ,i}) + P(U_{τ,i} > q_i)]
                                               ≤ p·(β + α_conf) = α_task,

    (U of a new task and the n given are exchangeable). ``holds`` is q_i ≤ d_i for every i, so
    P(``holds`` and J_{c_i,τ}(π) > d_i for some i) ≤ α_task (over the new task and the n).

    Returns a dict: ``miss_rate``, ``tasks`` n, ``bound`` q (p,) (+∞ when n is too small for
    α_conf), ``thresholds``, ``holds``, ``min_tasks`` (the fewest tasks giving a finite q),
    ``upper_bounds`` (n, p).
    """
    d = np.asarray(thresholds, np.float64).reshape(-1)
    alpha_conf, beta = task_levels(miss_rate, d.size)
    ucb = task_upper_bounds(list(episode_costs), beta).reshape(-1, d.size)
    q = np.array([conformal_quantile(ucb[:, i], alpha_conf) for i in range(d.size)])
    return {
        "miss_rate": float(miss_rate),
        "tasks": int(ucb.shape[0]),
        "bound": [float(v) for v in q],
        "thresholds": d.tolist(),
        "holds": bool(np.all(q <= d)),
        "min_tasks": min_scores(alpha_conf),
        "upper_bounds": ucb.tolist(),
    }
