"""What the importance test reads from a batch (adaptation/dual/importance_data.py): the per-step
cost bounds, the held-out episodes' costs on the (T, n) grid and the candidate's log-ratios on the
same grid — exact values on hand-built batches."""

from __future__ import annotations

import types
import warnings

import numpy as np
import pytest
import torch

from safemeta.adaptation.dual.importance_data import (
    NO_COST_BOUNDS,
    _episode_costs_on_grid,
    _log_ratio_grid,
    step_cost_bounds,
)
from safemeta.errors import UserError


def _source(costs, mask, cost_bounds=None, horizon=None):
    """A stand-in for EpisodeBatch: costs (T, n, p), mask (T, n)."""
    c = torch.as_tensor(np.asarray(costs, np.float64), dtype=torch.float32)
    m = torch.as_tensor(np.asarray(mask, np.float64), dtype=torch.float32)
    return types.SimpleNamespace(
        costs=c, mask=m, cost_bounds=cost_bounds, horizon=horizon or c.shape[0]
    )


def _data(source, p):
    return types.SimpleNamespace(num_costs=p, source=source)


def _hc(bounds=()):
    return types.SimpleNamespace(cost_bounds=list(bounds))


# --- step_cost_bounds ----------------------------------------------------------------------


def test_the_config_bounds_win_and_are_pairs_per_cost():
    src = _source(np.zeros((2, 1, 2)), np.ones((2, 1)), cost_bounds=[[0, 9], [0, 9]])
    out = step_cost_bounds(_hc([-1.0, 2.0, 0.5, 3.0]), _data(src, 2))
    np.testing.assert_array_equal(out, [[-1.0, 2.0], [0.5, 3.0]])
    assert out.shape == (2, 2)


def test_bad_config_bounds_name_the_key():
    with pytest.raises(UserError, match="adaptation.high_confidence.cost_bounds"):
        step_cost_bounds(_hc([0.0, 1.0, 2.0]), _data(None, 2))
    with pytest.raises(UserError, match="adaptation.high_confidence.cost_bounds"):
        step_cost_bounds(_hc([1.0, 0.0]), _data(None, 1))  # low > high


def test_no_source_and_no_config_is_a_clear_error():
    with pytest.raises(UserError, match="source episodes") as e:
        step_cost_bounds(_hc(), _data(None, 1))
    assert "surrogate-approx" in str(e.value)


def test_the_family_bounds_come_from_the_source_as_pairs():
    src = _source(np.zeros((3, 2, 2)), np.ones((3, 2)), cost_bounds=[0.0, 1.0, -2.0, 4.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # declared bounds: no warning
        out = step_cost_bounds(_hc(), _data(src, 2))
    np.testing.assert_array_equal(out, [[0.0, 1.0], [-2.0, 4.0]])
    assert out.dtype == np.float64


def test_undeclared_bounds_warn_and_use_the_alive_steps_range_per_cost():
    costs = np.zeros((3, 2, 2))
    costs[:, :, 0] = [[0.5, 2.0], [-1.0, 0.25], [99.0, -99.0]]  # last row: dead steps
    costs[:, :, 1] = [[3.0, 3.5], [4.0, 7.0], [-50.0, 50.0]]
    mask = np.array([[1, 1], [1, 1], [0, 0]])
    with pytest.warns(UserWarning) as rec:
        out = step_cost_bounds(_hc(), _data(_source(costs, mask), 2))
    assert any(str(w.message) == NO_COST_BOUNDS for w in rec)
    np.testing.assert_array_equal(out, [[-1.0, 2.0], [3.0, 7.0]])


def test_undeclared_bounds_read_only_alive_steps_of_each_episode():
    costs = np.array([[[1.0], [5.0]], [[8.0], [2.0]]])  # (T=2, n=2, p=1)
    mask = np.array([[1, 1], [0, 1]])  # episode 0 ended after t = 0: its 8.0 is not a cost
    with pytest.warns(UserWarning):
        out = step_cost_bounds(_hc(), _data(_source(costs, mask), 1))
    np.testing.assert_array_equal(out, [[1.0, 5.0]])


# --- _log_ratio_grid -------------------------------------------------------------------------


def _part(t, e, n_episodes):
    return types.SimpleNamespace(
        time_steps=torch.as_tensor(t),
        episode_index=torch.as_tensor(e),
        num_episodes=n_episodes,
        num_samples=len(t),
    )


def test_log_ratios_land_on_their_cells_and_zero_elsewhere():
    t = np.array([0, 1, 0, 1, 2])
    e = np.array([0, 0, 1, 1, 1])
    ratio = np.array([2.0, 0.5, 1.0, 4.0, 0.25])
    grid = _log_ratio_grid(ratio, _part(t, e, 3), horizon=4)
    expected = np.zeros((4, 3))
    expected[t, e] = np.log(ratio)
    np.testing.assert_array_equal(grid, expected)
    assert grid.shape == (4, 3)
    # the cells passed in give the same grid
    np.testing.assert_array_equal(
        _log_ratio_grid(ratio, _part(t * 0, e * 0, 3), 4, (t, e)), expected
    )


def test_zero_and_huge_ratios_are_clipped_without_warnings():
    t, e = np.array([0, 1, 2]), np.array([0, 0, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        grid = _log_ratio_grid(np.array([0.0, np.inf, 1e-300]), _part(t, e, 1), 3)
    np.testing.assert_array_equal(grid[:, 0], [-700.0, 700.0, np.log(1e-300)])
    assert np.all(np.isfinite(grid))


def test_a_full_length_batch_without_episode_index_is_read_by_time_then_episode():
    t = np.repeat(np.arange(2), 3)  # (time, episode) order, 3 episodes
    part = types.SimpleNamespace(
        time_steps=torch.as_tensor(t), episode_index=None, num_episodes=3, num_samples=6
    )
    ratio = np.arange(1.0, 7.0)
    grid = _log_ratio_grid(ratio, part, 2)
    np.testing.assert_array_equal(grid, np.log(ratio).reshape(2, 3))


# --- _episode_costs_on_grid --------------------------------------------------------------------


def test_the_held_out_episodes_are_the_columns_after_the_fitting_ones():
    T, n, p = 3, 5, 2
    costs = np.arange(T * n * p, dtype=np.float64).reshape(T, n, p)
    mask = (np.arange(T * n).reshape(T, n) % 3 != 0).astype(np.float64)
    src = _source(costs, mask)
    c, m = _episode_costs_on_grid(src, 2, 3)
    np.testing.assert_array_equal(c, costs[:, 2:5])
    np.testing.assert_array_equal(m, mask[:, 2:5])
    assert c.dtype == np.float64 and c.shape == (T, 3, p)
    c1, m1 = _episode_costs_on_grid(src, 1, 2)
    np.testing.assert_array_equal(c1, costs[:, 1:3])
    np.testing.assert_array_equal(m1, mask[:, 1:3])
