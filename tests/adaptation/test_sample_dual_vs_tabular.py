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


# --- through the real pipeline: sampler → estimator → rule ---------------------------------------


def _through_the_sampler(slack, episodes, horizon, gae_lambda, lam, n_tasks):
    """``dual`` (plug-in, fixed λ = λ_c, natural projection) on tabular-cmdp tasks through the
    shared sampler and estimator, and the exact tabular step ``safe_adapt`` on the same CMDPs."""
    from safemeta.adaptation.base import ConstraintSpec
    from safemeta.adaptation.dual import DualConfig, dual_step
    from safemeta.policies import TabularSoftmaxPolicy
    from safemeta.rollouts import Sampler, estimate
    from safemeta.tasks.exact import TabularCMDPTasks

    fam = TabularCMDPTasks(horizon=horizon, slack=(slack, slack))
    tasks = fam.sample_test(n_tasks, seed=0)
    pols = [TabularSoftmaxPolicy(5, 3, t.start_logits) for t in tasks]
    batches = Sampler(fam, episodes, seed=1).sample(tasks, pols)
    cfg = DualConfig(
        certification="plug-in",
        coef_mode="fixed",
        fixed={"kl_coef": lam, "cost_kl_coef": lam},
        projection_steps=40,
        fisher_damping=1e-6,
        fisher_samples=10**6,
        require_improvement=False,
    )
    out = []
    for task, pol, batch in zip(tasks, pols, batches):
        new, info = dual_step(
            pol, estimate(batch, lam=gae_lambda), ConstraintSpec.make(fam.thresholds), cfg
        )
        logits, exact = safe_adapt(fam.cmdp(task), task.start_logits, lam, lam)
        p0, p_exact = pol.probs(), softmax_policy(logits)
        out.append((info, exact, np.abs(p_exact - p0).max(), np.abs(new.probs() - p_exact).max()))
    return out


def test_dual_through_the_sampler_matches_the_exact_step_when_unconstrained():
    for info, exact, step, err in _through_the_sampler(0.3, 1000, 40, 1.0, 2.0, 1):
        assert info.status == "unconstrained" and float(exact.multipliers[0]) == 0.0
        assert step > 0.05
        assert err < 0.1 * step  # natural projection = the closed form f + A/λ (large E)


@pytest.mark.slow
def test_dual_through_the_sampler_matches_the_exact_step_in_the_large_batch_limit():
    """Unconstrained steps agree to ≈ 3% of the step; with the constraint active the sample
    dual's multiplier is biased by the per-sample advantage noise (the weights exp(B_n/η) are
    nonlinear in the noisy Â_n; measured: GAE λ = 1 made the constraint look active on tasks
    where it is not), so it is compared with low-noise TD advantages (GAE λ = 0) and a looser
    tolerance: the policies agree to ≈ 20% of the step and both see the constraint active."""
    for info, exact, step, err in _through_the_sampler(0.3, 4000, 80, 1.0, 2.0, 2):
        assert info.status == "unconstrained" and float(exact.multipliers[0]) == 0.0
        assert err < 0.05 * step
    info, exact, step, err = _through_the_sampler(0.02, 4000, 80, 0.0, 2.0, 3)[2]
    assert exact.status == "ok" and float(exact.multipliers[0]) > 0.5
    assert info.status == "ok" and float(info.multipliers[0]) > 0.5
    assert err < 0.3 * step
