"""The importance test's range narrowed by the candidate's per-step ratio bounds
(``high_confidence.ratio_range``): the narrowed range holds every value the variable can take,
is attained by the worst trajectory, and the certificate stays sound with it on the exact
harness while certifying more."""

import numpy as np
import pytest
import torch

from safemeta.adaptation import certificate as cert
from safemeta.policies import GaussianMLPPolicy, TabularSoftmaxPolicy
from safemeta.policies.params import log_ratio_bounds


def _tables(seed, scale=0.3, S=4, A=3):
    rng = np.random.default_rng(seed)
    old = rng.normal(size=(S, A))
    new = old + scale * rng.normal(size=(S, A))
    return TabularSoftmaxPolicy(S, A, old), TabularSoftmaxPolicy(S, A, new)


def test_table_ratio_bounds_are_the_min_and_max_log_ratio_over_every_state_and_action():
    old, new = _tables(0)
    lo, hi = new.log_ratio_bounds(old)
    exact = np.log(new.probs()) - np.log(old.probs())
    assert lo == pytest.approx(exact.min() - 1e-4, abs=1e-9)
    assert hi == pytest.approx(exact.max() + 1e-4, abs=1e-9)
    assert lo < 0.0 < hi
    # a policy against itself: only the rounding pad
    assert old.log_ratio_bounds(old) == pytest.approx((-1e-4, 1e-4))
    with pytest.raises(ValueError, match="same shape"):
        new.log_ratio_bounds(TabularSoftmaxPolicy(5, 3))
    # the generic entry point: tables have bounds, a Gaussian (unbounded ratio) has none
    assert log_ratio_bounds(new, old) == new.log_ratio_bounds(old)
    g = GaussianMLPPolicy(2, 1, (4,), seed=0)
    assert log_ratio_bounds(g, g.clone() if hasattr(g, "clone") else g) is None
    assert log_ratio_bounds(new, g) is None


def _trajectories(old, new, T, n, seed, cost_bounds):
    """n episodes of length ≤ T of ``old`` on random states, their per-step log-ratios of
    ``new``, costs in the bounds and an alive mask with early ends."""
    rng = np.random.default_rng(seed)
    S, A = old.n_states, old.n_actions
    po, pn = old.probs(), new.probs()
    s = rng.integers(S, size=(T, n))
    u = rng.random((T, n))
    a = (u[..., None] > np.cumsum(po[s], axis=-1)).sum(-1).clip(max=A - 1)
    lr = np.log(pn[s, a]) - np.log(po[s, a])
    lo, hi = cost_bounds
    costs = rng.uniform(lo, hi, size=(T, n, 1))
    mask = np.ones((T, n))
    ends = rng.integers(1, T + 1, size=n)
    mask[np.arange(T)[:, None] >= ends[None, :]] = 0.0
    return lr, costs, mask


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("rho_max", [1.5, 2.0, 10.0])
@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-1.0, 2.0)])
def test_narrowed_range_holds_every_value_and_lies_inside_the_fixed_one(seed, rho_max, bounds):
    old, new = _tables(seed, scale=0.2 + 0.1 * seed)
    T, g = 12, 0.9
    lr, costs, mask = _trajectories(old, new, T, 400, seed, bounds)
    rb = new.log_ratio_bounds(old)
    d, narrow = cert.importance_change_terms(lr, costs, mask, g, bounds, rho_max, rb)
    d0, fixed = cert.importance_change_terms(lr, costs, mask, g, bounds, rho_max)
    np.testing.assert_array_equal(d, d0)  # the variable itself is the same
    assert np.all(d >= narrow[:, 0]) and np.all(d <= narrow[:, 1])
    assert np.all(narrow[:, 0] >= fixed[:, 0] - 1e-12) and np.all(narrow[:, 1] <= fixed[:, 1])
    assert narrow[0, 1] < fixed[0, 1]  # strictly narrower for a step of this size


@pytest.mark.parametrize("bounds", [(0.0, 1.0), (-1.0, 2.0)])
def test_the_narrowed_range_is_attained_by_the_worst_trajectories(bounds):
    """Every step at the lowest ratio with the lowest cost reaches the top of the range; every
    step at the highest ratio with the lowest cost reaches its bottom (so it is not looser than
    it must be, given only the per-step bounds)."""
    T, g, rho_max = 8, 0.95, 3.0
    l_lo, l_hi = -0.2, 0.15
    lowest = np.full((T, 1, 1), min(bounds[0], 0.0))
    lr_lo = np.full((T, 1), l_lo)
    d_top, rng = cert.importance_change_terms(
        lr_lo, lowest, np.ones((T, 1)), g, bounds, rho_max, (l_lo, l_hi)
    )
    assert d_top[0, 0] == pytest.approx(rng[0, 1], rel=1e-12)
    lr_hi = np.full((T, 1), l_hi)
    d_bot, _ = cert.importance_change_terms(
        lr_hi, lowest, np.ones((T, 1)), g, bounds, rho_max, (l_lo, l_hi)
    )
    assert d_bot[0, 0] == pytest.approx(rng[0, 0], rel=1e-12)
    # the closed forms of the docstring
    t = np.arange(1, T + 1)
    disc = g ** np.arange(T)
    span = max(bounds[1], 0.0) - min(bounds[0], 0.0)
    assert rng[0, 1] == pytest.approx(span * disc @ (1 - np.exp(t * l_lo)))
    assert rng[0, 0] == pytest.approx(-span * disc @ (np.minimum(np.exp(t * l_hi), rho_max) - 1))


def test_bad_ratio_bounds_are_refused():
    lr, costs, mask = np.zeros((3, 2)), np.zeros((3, 2, 1)), np.ones((3, 2))
    for bad in [(0.1, 0.2), (-0.2, -0.1), (-np.inf, 0.1)]:
        with pytest.raises(ValueError, match="log_ratio_bounds"):
            cert.importance_change_terms(lr, costs, mask, 0.9, (0, 1), 2.0, bad)


def test_values_outside_claimed_ratio_bounds_are_caught_by_the_range_check():
    """A policy class that claimed too narrow bounds would put the variable outside its range:
    the bound refuses it (no silent acceptance)."""
    T = 5
    lr = np.full((T, 4), -0.5)
    d, rng = cert.importance_change_terms(
        lr, np.zeros((T, 4, 1)), np.ones((T, 4)), 0.9, (0, 1), 2.0, (-0.01, 0.01)
    )
    with pytest.raises(ValueError, match="outside their declared range"):
        cert.mean_upper(d, 0.05, "betting", rng)


def test_the_default_certificate_certifies_more_with_the_ratio_range_and_stays_safe():
    """verify-sampled's tabular family, loose constraints, E = 100: with the ratio range the
    default certificate accepts steps (exact gain > 0) and none is truly unsafe; without it,
    fewer steps are accepted on the same data."""
    from safemeta.experiments import verify_sampled as vs

    prob = vs.make_problem("tabular", "loose")
    tasks = prob.family.sample("test", 8, seed=5)
    runs = {}
    for on in (True, False):
        with torch.random.fork_rng():
            runs[on] = vs.run_rule(
                prob,
                tasks,
                "dual/high-confidence",
                100,
                2,
                0,
                confidence=0.95,
                gae_lambda=0.95,
                critic="linear",
                # the change form: the one whose decision the ratio range narrows
                options={"high_confidence": {"ratio_range": on, "importance_form": "change"}},
            )
    on, off = runs[True], runs[False]
    assert not on["unsafe"].any() and not off["unsafe"].any()
    assert on["accepted"].sum() > off["accepted"].sum()
    assert on["improvement"][on["accepted"]].min() > 0.0
    assert on["improvement"].sum() > off["improvement"].sum()
