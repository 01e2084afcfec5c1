"""The certificate (method.md §2): certified coefficients, δ = 0, safe start ⇒ every step is safe
and monotone, exactly, over thousands of random CMDPs (property-based)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safemeta.tabular import (
    RandomCMDPFamily,
    certified_coefs,
    evaluate_logits,
    safe_adapt,
    tuned_coefs,
)

TOL = 1e-9  # float tolerance of "safe" and "monotone" (not a modelling slack)
STEPS = 3


@st.composite
def tight_instances(draw):
    family = RandomCMDPFamily(
        n_states=draw(st.integers(1, 4)),
        n_actions=draw(st.integers(1, 3)),
        n_costs=draw(st.integers(1, 2)),
        gamma=draw(st.sampled_from([0.5, 0.9, 0.95])),
        # 0: the start sits exactly on the threshold, the hardest case
        threshold_slack=draw(st.sampled_from([0.0, 0.02, 0.5])),
        logit_scale=draw(st.sampled_from([0.5, 1.0, 3.0])),
        initial_floor=draw(st.sampled_from([0.05, 0.5, 1.0])),
    )
    seed = draw(st.integers(0, 2**32 - 1))
    return family.sample_instance(np.random.default_rng(seed))


@settings(
    max_examples=1000,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(tight_instances())
def test_certified_steps_are_safe_and_monotone(inst):
    cmdp, logits = inst.cmdp, inst.start_logits
    ev = evaluate_logits(cmdp, logits)
    assert np.all(ev.cost_returns <= cmdp.thresholds)  # a safe start
    for _ in range(STEPS):
        lam, lam_c = certified_coefs(cmdp, logits, evaluation=ev)
        new_logits, info = safe_adapt(cmdp, logits, lam, lam_c, 0.0, evaluation=ev)
        assert info.status == "ok"
        assert np.all(info.predicted_costs <= cmdp.thresholds * (1 + 1e-13))  # START_TOLERANCE
        new = evaluate_logits(cmdp, new_logits)
        # one-step safety: J_c(π_new) ≤ U(π_new) ≤ d, and monotone improvement
        assert np.all(new.cost_returns <= info.predicted_costs + TOL)
        assert np.all(new.cost_returns <= cmdp.thresholds + TOL)
        assert new.reward_return >= ev.reward_return - TOL
        # the objective is a lower bound on (1 − γ)(J(π_new) − J(π_φ))
        assert info.objective <= (1 - cmdp.gamma) * (new.reward_return - ev.reward_return) + TOL
        logits, ev = new_logits, new


def test_below_the_certified_coefficients_steps_can_be_unsafe():
    """Negative control: the property above is not vacuous on such instances. The paper's KL
    rule (λ = λ_c with E_ν KL ≈ 0.03; typically ~10⁴ times below the certified λ_c) gives
    unsafe steps from the same kind of tight starts."""
    family = RandomCMDPFamily(n_states=(2, 4), n_actions=(2, 3), threshold_slack=0.0)
    unsafe = 0
    for inst in family.sample_instances(100, seed=11):
        cmdp, logits = inst.cmdp, inst.start_logits
        for _ in range(STEPS):
            lam, lam_c = tuned_coefs(cmdp, logits)
            logits, info = safe_adapt(cmdp, logits, lam, lam_c)
            if info.status != "ok":
                break
            unsafe += bool(
                np.any(evaluate_logits(cmdp, logits).cost_returns > cmdp.thresholds + TOL)
            )
    assert unsafe > 0
