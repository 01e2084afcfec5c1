"""The warnings that name a cause and an option: margins above d/2, stalled adaptation."""

from __future__ import annotations

import io
import types

import numpy as np

from safemeta.meta.base import MetaConfig
from safemeta.meta.safety_warnings import (
    iteration_warnings,
    margin_warnings,
    meta_test_warnings,
    report_iteration,
    stall_warning,
)


def test_margin_above_half_the_threshold_is_named_with_its_option():
    assert margin_warnings([10.0], [5.0]) == []  # exactly d/2: not above
    (msg,) = margin_warnings([10.0], [5.01], miss_rate=0.05)
    assert "calibrated margin of cost 0 is 5.01 > d/2 = 5" in msg
    assert "meta.calibration_miss_rate (now 0.05)" in msg and "coef_mode: tuned" in msg
    # per constraint, with None / inf (still calibrating) ignored
    msgs = margin_warnings([1.0, 4.0], [0.6, 1.0])
    assert len(msgs) == 1 and "cost 0" in msgs[0]
    assert margin_warnings([1.0, 4.0], [None, np.inf]) == []
    assert margin_warnings([-2.0], [1.5])  # |d| is the scale
    (msg,) = margin_warnings([1.0], None, 0.6)
    assert "meta.meta_cost_margin is 0.6 > 0.5" in msg and "0.4·d" in msg
    assert margin_warnings([1.0], None, 0.5) == []


def test_stall_warning_at_eighty_percent():
    assert stall_warning("x", 7, 9) is None  # 77.8%
    assert stall_warning("x", 0, 0) is None
    msg = stall_warning("meta-iteration 3", 8, 10)
    assert msg.startswith("8 of 10 adaptation steps of meta-iteration 3 were rejected")
    assert "adaptation.target_kl" in msg and "cost_test: surrogate-approx" in msg
    assert stall_warning("x", 4, 5) and stall_warning("x", 5, 5)


def test_iteration_and_meta_test_warnings():
    m = {"iteration": 4, "stalled_steps": 9, "adaptation_steps": 10, "margin": [0.7]}
    msgs = iteration_warnings(m, [1.0], 0.0)
    assert len(msgs) == 2 and "meta-iteration 4" in msgs[1]
    assert iteration_warnings({"stalled_steps": 1, "adaptation_steps": 10}, [1.0]) == []
    result = {
        "thresholds": [1.0],
        "tasks": ["a", "b"],
        "margin": [0.2],
        "steps": [{"step": 0}, {"step": 1, "stalled": 2}, {"step": 2, "stalled": 2}],
    }
    (msg,) = meta_test_warnings(result)
    assert msg.startswith("4 of 4 adaptation steps of the meta-test")
    result["steps"][2]["stalled"] = 1  # 3 of 4 = 75%
    assert meta_test_warnings(result) == []
    result["margin"] = [0.9]
    assert len(meta_test_warnings(result)) == 1


def test_report_prints_each_cause_once_and_keeps_every_message():
    learner = types.SimpleNamespace(thresholds=np.array([1.0]), meta=MetaConfig())
    out = io.StringIO()
    first = {"iteration": 0, "stalled_steps": 10, "adaptation_steps": 10, "margin": [0.6]}
    assert len(report_iteration(learner, first, stream=out)) == 2
    assert len(first["warnings"]) == 2
    second = {"iteration": 1, "stalled_steps": 9, "adaptation_steps": 10, "margin": [0.8]}
    report_iteration(learner, second, stream=out)
    assert len(second["warnings"]) == 2  # recorded every time ...
    lines = out.getvalue().strip().splitlines()
    assert len(lines) == 2  # ... printed once per cause
    assert all(line.startswith("safemeta: warning: ") for line in lines)
    quiet = {"iteration": 2, "stalled_steps": 0, "adaptation_steps": 10, "margin": [0.1]}
    assert report_iteration(learner, quiet, stream=out) == [] and "warnings" not in quiet


def test_a_conformal_meta_margin_above_half_the_threshold_is_named():
    m = {"iteration": 1, "stalled_steps": 0, "adaptation_steps": 10, "meta_margin": [0.6, 0.1]}
    (msg,) = iteration_warnings(m, [1.0, 1.0])
    assert "conformal margin of cost 0 is 0.6 > d/2 = 0.5" in msg
    assert "meta.meta_cost_miss_rate" in msg
    assert iteration_warnings({**m, "meta_margin": [0.5, 0.5]}, [1.0, 1.0]) == []


def test_training_prints_the_warning_once_and_logs_it(tmp_path, capsys):
    """The training loop calls :func:`report_iteration` once per iteration: a meta-cost margin
    above 0.5 is printed once (one line, naming the option) and kept in every iteration's
    metrics."""
    import json

    from safemeta.cli import main

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "tasks: point-circle\ntask_overrides: {horizon: 30}\niterations: 2\n"
        "tasks_per_iteration: 2\nepisodes_per_task: 3\npolicy: {hidden_sizes: [8]}\n"
        "meta: {meta_cost_margin: 0.6}\n"
    )
    run = tmp_path / "run"
    assert main(["train", "--config", str(cfg), "--out", str(run), "--no-test"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len([e for e in err if "meta.meta_cost_margin is 0.6 > 0.5" in e]) == 1, err
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(metrics) == 2
    assert all(any("meta_cost_margin" in w for w in m["warnings"]) for m in metrics)
