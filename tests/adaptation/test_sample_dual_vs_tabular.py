"""The sample dual of §2.3 equals the exact tabular dual of eqs. (4)–(5) when the batch
enumerates every (state, action) pair with weights ν(s)·π(a|s), grouped by state."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.adaptation.dual_math import DualProblem, solve_dual
from safemeta.tabular import RandomCMDPFamily, evaluate_logits, softmax_policy
from safemeta.tabular.adapt import adaptation_problem, dual_gradient, dual_value, safe_adapt


def enumerated_problem(cmdp, logits, lam, lam_c, delta=0.0):
    ev = evaluate_logits(cmdp, logits)
    probs = softmax_policy(logits)
    s_count, a_count = probs.shape
    states = np.repeat(np.arange(s_count), a_count)
    weights = (ev.visitation[:, None] * probs).reshape(-1)
    prob = DualProblem.build(
        ev.advantages.reshape(-1),
        ev.cost_advantages.reshape(cmdp.n_costs, -1).T,
        ev.cost_returns,
        cmdp.thresholds + delta,
        lam,
        lam_c,
        1.0 / (1.0 - cmdp.gamma),
        sample_weights=weights,
        group=states,
    )
    return prob, ev


@pytest.mark.parametrize("seed", range(8))
def test_sample_dual_value_and_gradient_equal_exact_dual(seed):
    inst = RandomCMDPFamily().sample_instances(1, seed=seed)[0]
    lam, lam_c = 0.5, 0.7
    prob, _ = enumerated_problem(inst.cmdp, inst.start_logits, lam, lam_c)
    exact = adaptation_problem(inst.cmdp, inst.start_logits, lam, lam_c)
    rng = np.random.default_rng(seed)
    for u in rng.uniform(0, 3, size=(5, inst.cmdp.n_costs)):
        assert prob.value(u) == pytest.approx(dual_value(exact, u), rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(prob.gradient(u), dual_gradient(exact, u), rtol=1e-7, atol=1e-10)


def test_sample_dual_solution_matches_exact_adaptation():
    active = 0
    for seed in range(40):
        inst = RandomCMDPFamily().sample_instances(1, seed=seed)[0]
        lam = lam_c = 0.2  # a sizeable step, so the constraint is often active
        prob, _ = enumerated_problem(inst.cmdp, inst.start_logits, lam, lam_c)
        sol = solve_dual(prob)
        _, info = safe_adapt(inst.cmdp, inst.start_logits, lam, lam_c)
        assert info.status == "ok" and sol.status in ("ok", "unconstrained")
        active += sol.status == "ok"
        np.testing.assert_allclose(sol.multipliers, info.multipliers, rtol=1e-5, atol=1e-8)
        np.testing.assert_allclose(sol.surrogate_costs, info.predicted_costs, rtol=1e-6, atol=1e-8)
        assert sol.kl == pytest.approx(info.kl, rel=1e-5, abs=1e-10)
    assert active >= 5  # the constraint binds on a fair share of the instances
