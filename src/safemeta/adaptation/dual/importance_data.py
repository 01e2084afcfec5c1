"""What the importance test of the high-confidence certificate reads from a batch: the per-step
cost bounds, the held-out episodes' costs on the (T, n) grid and the candidate's log-ratios on the
same grid (numpy; no policy)."""

from __future__ import annotations

import numpy as np

from safemeta.adaptation.base import AdaptationData
from safemeta.adaptation.certificate import flat_pairs
from safemeta.errors import UserError
from safemeta.rollouts.split import episode_ids

NO_COST_BOUNDS = (
    "the importance test of the high-confidence certificate needs per-step cost bounds: the "
    "task family declares none (set its cost_bounds, or indicator_costs = True for 0/1 "
    "costs) and adaptation.high_confidence.cost_bounds is empty; using the measured range of "
    "this batch's costs, which is NOT a bound: the certificate is then not valid"
)


def step_cost_bounds(hc, data: AdaptationData) -> np.ndarray:
    """The per-step cost bounds (p, 2) the importance test uses: ``cost_bounds`` of the config,
    else the family's (carried by the batch's source), else — with a warning that it is not a
    bound — the measured range of the batch's costs."""
    p = data.num_costs
    if len(hc.cost_bounds):
        return flat_pairs(hc.cost_bounds, p, "adaptation.high_confidence.cost_bounds")
    src = data.source
    if src is None:
        raise UserError(
            "the importance test of the high-confidence certificate needs the batch's source "
            "episodes (their per-step costs): pass the batch safemeta.rollouts.estimate "
            "returned, or set adaptation.high_confidence.cost_test: surrogate-approx"
        )
    if src.cost_bounds is not None:
        return np.asarray(src.cost_bounds, np.float64).reshape(p, 2)
    import warnings

    warnings.warn(NO_COST_BOUNDS, UserWarning, stacklevel=4)
    alive = src.mask.detach().cpu().numpy() > 0
    c = src.costs.detach().double().cpu().numpy()[alive]
    return np.stack([c.min(axis=0), c.max(axis=0)], axis=1)


def _log_ratio_grid(
    ratio: np.ndarray, part: AdaptationData, horizon: int, cells=None
) -> np.ndarray:
    """The per-sample ratios ρ_t of ``part``'s samples as log-ratios on a (T, n) grid (zeros
    where no sample: after the episode's end); ``cells``: the samples' (t, e), if known."""
    if cells is None:
        cells = part.time_steps.detach().cpu().numpy().astype(np.int64), episode_ids(part)
    t, e = cells
    grid = np.zeros((int(horizon), part.num_episodes))
    with np.errstate(divide="ignore"):
        grid[t, e] = np.clip(np.log(ratio), -700.0, 700.0)
    return grid


def _episode_costs_on_grid(source, first_episode: int, n: int):
    """The per-step costs (T, n, p) and alive mask (T, n) of source episodes
    ``first_episode`` .. ``first_episode + n − 1`` (the importance test's episodes)."""
    rows = slice(first_episode, first_episode + n)
    costs = source.costs[:, rows].detach().double().cpu().numpy()
    return costs, source.mask[:, rows].detach().cpu().numpy()
