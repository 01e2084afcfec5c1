"""safemeta.tabular.verify: the certified / tuned / calibrated comparison."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from safemeta.errors import UserError
from safemeta.tabular.verify import conformal_quantile, format_table, run_verification

KEYS = {"safe_fraction", "monotone_fraction", "mean_kl", "lp_gap"}


@pytest.fixture(scope="module")
def result():
    return run_verification(instances=30, steps=8, seed=1)


def test_result_shape_and_json(result):
    assert (result["instances"], result["steps"], result["seed"]) == (30, 8, 1)
    assert set(result["modes"]) == {"certified", "tuned", "calibrated"}
    for mode in result["modes"].values():
        assert KEYS <= set(mode)
        assert all(isinstance(v, (int, float, str)) for v in mode.values())
    assert json.loads(json.dumps(result)) == result


def test_certified_mode_is_safe_and_monotone_but_tiny(result):
    cert, tuned = result["modes"]["certified"], result["modes"]["tuned"]
    assert cert["safe_fraction"] == 1.0 and cert["monotone_fraction"] == 1.0
    assert cert["median_kl"] < 1e-5
    assert tuned["median_kl"] == pytest.approx(0.03, rel=0.03)
    # tuned steps move much further towards the constrained optimum
    assert tuned["lp_gap"] < 0.5 * cert["lp_gap"]
    assert cert["lp_gap"] > 0 and cert["start_gap"] >= cert["lp_gap"]


def test_calibrated_margin_is_reported(result):
    cal = result["modes"]["calibrated"]
    assert cal["margin_quantile"] > 0 and cal["alpha"] == 0.05
    assert cal["calibration_instances"] == 30
    assert 0.0 <= cal["test_coverage"] <= 1.0


def test_is_deterministic():
    a = run_verification(instances=5, steps=2, seed=3, alpha=0.2)
    b = run_verification(instances=5, steps=2, seed=3, alpha=0.2)
    for mode in ("certified", "tuned", "calibrated"):
        for key in KEYS:
            assert a["modes"][mode][key] == b["modes"][mode][key]


def test_format_table(result):
    text = format_table(result)
    lines = text.splitlines()
    assert "30 random CMDPs x 8 steps" in lines[0]
    for mode in ("certified", "tuned", "calibrated"):
        assert sum(line.startswith(mode) for line in lines) == 1
    assert "100.00%" in next(line for line in lines if line.startswith("certified"))
    assert "margin (calibrated)" in text


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"instances": 0}, "instances must be an integer >= 1"),
        ({"steps": 1.5}, "steps must be an integer >= 1"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"instances": 3, "alpha": 0.05}, "too few calibration instances"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(UserError, match=message):
        run_verification(**{"instances": 2, "steps": 1, **kwargs})


def test_conformal_quantile():
    scores = np.arange(1.0, 20.0)  # 19 scores
    assert conformal_quantile(scores, 0.1) == 18.0  # rank ⌈20 · 0.9⌉ = 18
    assert conformal_quantile(scores, 0.05) == 19.0
    assert math.isinf(conformal_quantile(scores, 0.01))
    assert conformal_quantile(scores[::-1], 0.1) == 18.0
    with pytest.raises(UserError, match="alpha must be in"):
        conformal_quantile(scores, 1.5)


@pytest.mark.slow
def test_full_table_200_instances_10_steps():
    """The numbers quoted in docs/tabular.md (about 10 s on one core)."""
    full = run_verification(instances=200, steps=10, seed=0)
    cert, tuned, cal = (full["modes"][m] for m in ("certified", "tuned", "calibrated"))
    assert cert["safe_fraction"] == 1.0 and cert["monotone_fraction"] == 1.0
    assert tuned["safe_fraction"] < 0.97  # the KL rule alone is unsafe on tight instances
    assert cal["safe_fraction"] > tuned["safe_fraction"]
    assert cal["lp_gap"] < 0.1 * cert["lp_gap"]
