"""The statistical claim of the high-confidence certificate, where the truth is known: on binding
instances of both exact problems its accepted steps are truly unsafe at most at the rate
1 − confidence, while the plug-in check's are not (the measurement has teeth)."""

from __future__ import annotations

import pytest

from safemeta.experiments.verify_sampled import run_verify_sampled


@pytest.mark.slow
def test_high_confidence_keeps_its_promise_on_binding_instances():
    r = run_verify_sampled(
        instances=120,
        steps=3,
        episodes=(20, 100),
        seed=5,
        rules=("dual/high-confidence", "dual/plug-in"),
        workers=2,
    )
    hc, plug = r["rules"]["dual/high-confidence"], r["rules"]["dual/plug-in"]
    for j in range(2):
        assert hc["anytime_unsafe_fraction"][j] <= 0.05
        assert (
            hc["accepted_unsafe_fraction"][j] is None or hc["accepted_unsafe_fraction"][j] <= 0.05
        )
        assert plug["accepted_unsafe_fraction"][j] > 0.1
        assert hc["accepted_steps"][j] >= 60  # and it does accept steps
    assert hc["mean_true_improvement"][1] >= 0.5 * plug["mean_true_improvement"][1]
