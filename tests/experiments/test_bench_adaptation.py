"""``safemeta bench --suite adaptation`` runs the rule as the learners do (batched) and the
per-task reference on the same batches; the benchmark is run by ``safemeta bench``, never timed
here: this only checks what it reports."""

from __future__ import annotations

import pytest


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_adaptation_suite_reports_both_paths_and_the_split():
    from safemeta.experiments.bench import bench_adaptation

    out = bench_adaptation("point-circle", quick=True)
    med = out["median"]
    for key in ("sampling_seconds", "rule_seconds", "rule_seconds_per_task_path"):
        assert med[key] > 0.0, key
    # the tasks' own clocks (batched: each task's share of the solves) stay within the call
    assert 0.0 < med["dual_seconds"] + med["certification_seconds"] <= 2.0 * med["rule_seconds"]
    assert out["fraction_outside_sampling"] == pytest.approx(
        (med["estimation_seconds"] + med["rule_seconds"]) / med["total_seconds"]
    )
    assert out["agent_steps"] == 10 * 10 * 500
    assert set(out["targets"]) == {
        "fraction_outside_sampling<=0.10",
        "fraction_outside_sampling<=0.30 (point-circle)",
    }
