"""The constrained optimum by the occupancy-measure LP."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from safemeta.errors import InfeasibleError
from safemeta.tabular import (
    RandomCMDPFamily,
    evaluate,
    evaluate_logits,
    min_cost,
    safe_adapt,
    solve_constrained_optimum,
    tuned_coefs,
)


def _deterministic_policies(s, a):
    for actions in itertools.product(range(a), repeat=s):
        probs = np.zeros((s, a))
        probs[np.arange(s), actions] = 1.0
        yield probs


def test_unconstrained_optimum_equals_brute_force_over_deterministic_policies():
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3), threshold_slack=1e6)
    for inst in family.sample_instances(10, seed=1):
        cmdp = inst.cmdp
        opt = solve_constrained_optimum(cmdp)
        assert opt.status == "optimal"
        best = max(
            evaluate(cmdp, p).reward_return
            for p in _deterministic_policies(cmdp.n_states, cmdp.n_actions)
        )
        assert opt.reward_return == pytest.approx(best, abs=1e-8)
        assert opt.lp_value == pytest.approx(best, abs=1e-7)
        assert opt.occupancy.sum() == pytest.approx(1 / (1 - cmdp.gamma), rel=1e-8)


@pytest.mark.parametrize("n_costs", [1, 2])
def test_constrained_optimum_respects_constraints_and_dominates_feasible_policies(n_costs):
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3), n_costs=n_costs)
    for inst in family.sample_instances(10, seed=2 + n_costs):
        cmdp = inst.cmdp
        opt = solve_constrained_optimum(cmdp)
        assert opt.status == "optimal"
        assert np.all(opt.cost_returns <= cmdp.thresholds + 1e-7)
        assert np.allclose(evaluate(cmdp, opt.probs).cost_returns, opt.cost_returns)
        # at least as good as every feasible deterministic policy, the start, and a tuned step
        for p in _deterministic_policies(cmdp.n_states, cmdp.n_actions):
            ev = evaluate(cmdp, p)
            if np.all(ev.cost_returns <= cmdp.thresholds):
                assert opt.reward_return >= ev.reward_return - 1e-7
        start = evaluate_logits(cmdp, inst.start_logits)
        assert opt.reward_return >= start.reward_return - 1e-7
        lam, lam_c = tuned_coefs(cmdp, inst.start_logits)
        new_logits, info = safe_adapt(cmdp, inst.start_logits, lam, lam_c)
        new = evaluate_logits(cmdp, new_logits)
        if np.all(new.cost_returns <= cmdp.thresholds):
            assert opt.reward_return >= new.reward_return - 1e-7
        # it is no better than the unconstrained optimum
        loose = solve_constrained_optimum(cmdp.with_thresholds(np.full(n_costs, 1e9)))
        assert opt.reward_return <= loose.reward_return + 1e-8


def test_infeasible_thresholds_give_a_status_or_an_error():
    inst = RandomCMDPFamily(n_states=3, n_actions=2).sample_instances(1, seed=4)[0]
    floor = min_cost(inst.cmdp)
    cmdp = inst.cmdp.with_thresholds(floor - 0.1)
    opt = solve_constrained_optimum(cmdp)
    assert opt.status == "infeasible" and opt.probs is None and np.isnan(opt.reward_return)
    assert "no stationary policy satisfies every threshold" in opt.message
    with pytest.raises(InfeasibleError, match="no stationary policy satisfies every threshold"):
        solve_constrained_optimum(cmdp, raise_if_infeasible=True)
    # right at the minimum cost it is feasible again
    assert solve_constrained_optimum(inst.cmdp.with_thresholds(floor + 1e-9)).status == "optimal"


def test_min_cost_equals_brute_force():
    inst = RandomCMDPFamily(n_states=3, n_actions=3).sample_instances(1, seed=5)[0]
    cmdp = inst.cmdp
    best = min(evaluate(cmdp, p).cost_returns[0] for p in _deterministic_policies(3, 3))
    assert min_cost(cmdp) == pytest.approx(best, abs=1e-8)
