"""Calibrated safety margins (method.md §2.4, beyond the paper).

During meta-training every adapted policy π_{τ} has a *predicted* surrogate cost Û_i (certified
by the adaptation step) and a *realised* cost Ĵ_{c_i}(π_τ; τ), measured on the batch D'_τ that
Algorithm 2 collects anyway. The margin m_i is a split-conformal upper quantile of the gaps
g = realised − predicted: with n gaps, m_i = the ⌈(n + 1)(1 − α)⌉-th smallest gap (clipped at 0),
so that a fresh task's gap exceeds m_i with probability ≤ α when gaps are exchangeable. The
``calibrated`` coefficient mode then tightens every constraint to d_i + δ_i − m_i. At meta-test the
margin is re-checked as new batches arrive: every observed (predicted, realised) pair is appended.
"""

from __future__ import annotations

import math

import numpy as np


class MarginCalibrator:
    """Keeps the most recent gaps per constraint and returns the conformal margin m (p,).

    Args:
        num_costs: p.
        miss_rate: α, the target probability that a new gap exceeds the margin.
        window: how many most recent gaps are kept (the meta-policy changes during training).
    """

    def __init__(self, num_costs: int, miss_rate: float = 0.05, window: int = 500):
        if not 0.0 < miss_rate < 1.0:
            raise ValueError(f"miss_rate must be in (0, 1), got {miss_rate}")
        self.num_costs = int(num_costs)
        self.miss_rate = float(miss_rate)
        self.window = int(window)
        self.gaps = np.zeros((0, self.num_costs))

    def update(self, predicted: np.ndarray, realised: np.ndarray) -> None:
        """Add gaps realised − predicted, each of shape (n, p) or (p,)."""
        g = np.asarray(realised, np.float64) - np.asarray(predicted, np.float64)
        g = g.reshape(-1, self.num_costs)
        g = g[np.all(np.isfinite(g), axis=1)]
        self.gaps = np.concatenate([self.gaps, g])[-self.window :]

    def margin(self) -> np.ndarray:
        """m (p,): the conformal quantile of the gaps, ≥ 0 (0 while no gap is known)."""
        n = self.gaps.shape[0]
        if n == 0:
            return np.zeros(self.num_costs)
        k = math.ceil((n + 1) * (1.0 - self.miss_rate))
        if k > n:  # too few gaps for this α: the largest seen, a conservative choice
            k = n
        q = np.sort(self.gaps, axis=0)[k - 1]
        return np.maximum(q, 0.0)

    def state_dict(self) -> dict:
        return {"miss_rate": self.miss_rate, "window": self.window, "gaps": self.gaps.tolist()}

    def load_state_dict(self, state: dict) -> None:
        self.miss_rate = float(state["miss_rate"])
        self.window = int(state["window"])
        gaps = np.asarray(state["gaps"], dtype=np.float64)
        self.gaps = gaps.reshape(-1, self.num_costs)
