"""The issue-21 benchmark scripts: their tables, intervals and timing ratios on tiny budgets."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import yaml
from scipy.stats import binom

ROOT = Path(__file__).resolve().parents[2]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


loco = _script("safe_pce_locomotion")
timing = _script("safe_pce_timing")


@pytest.mark.parametrize("k,n", [(0, 20), (3, 20), (20, 20), (7, 40)])
def test_clopper_pearson_ends_are_exact(k, n):
    lo, hi = loco.clopper_pearson(k, n)
    # the ends solve P(X ≥ k | lo) = 2.5% and P(X ≤ k | hi) = 2.5%
    if k > 0:
        assert binom.sf(k - 1, n, lo) == pytest.approx(0.025, abs=1e-9)
    else:
        assert lo == 0.0
    if k < n:
        assert binom.cdf(k, n, hi) == pytest.approx(0.025, abs=1e-9)
    else:
        assert hi == 1.0


def _result(verdicts_per_step, rewards):
    steps = []
    for k, (vs, r) in enumerate(zip(verdicts_per_step, rewards)):
        steps.append(
            {
                "step": k,
                "reward_mean": r,
                "cost_max": [1.0 + k],
                "violations": vs.count("violating"),
                "task_verdicts": vs,
                "verdicts": {v: vs.count(v) for v in ("violating", "safe", "undecided")},
            }
        )
    return {"steps": steps}


def test_step_table_counts_over_seeds_and_brackets_the_rate():
    a = _result([["safe", "violating", "undecided"], ["safe", "safe", "violating"]], [1.0, 2.0])
    b = _result([["safe", "safe", "safe"], ["undecided", "safe", "safe"]], [3.0, 6.0])
    rows = loco.step_table([a, b])
    assert [r["step"] for r in rows] == [0, 1]
    assert rows[0]["verdicts"] == {"violating": 1, "safe": 4, "undecided": 1}
    assert rows[0]["task_steps"] == 6
    assert rows[0]["reward_mean"] == 2.0 and rows[0]["reward_sd_over_seeds"] == 1.0
    assert rows[1]["reward_mean"] == 4.0 and rows[1]["cost_max"] == 2.0
    lo, hi = rows[0]["violating_fraction_ci95"]
    assert lo == loco.clopper_pearson(1, 6)[0]  # violating verdicts only
    assert hi == loco.clopper_pearson(2, 6)[1]  # violating + undecided
    tasks = loco.any_violating([a, b])
    # task 1 of a violates at k=0, task 2 of a at k=1; task 0 of b is undecided at k=1
    assert tasks["tasks"] == 6 and tasks["violating_at_some_step"] == 2
    assert tasks["undecided_at_some_step_never_violating"] == 1
    algos = {"x": {"steps": rows, "tasks_any_violating": tasks}}
    doc = {"results": {"fam": {"few_shot": {"algorithms": algos}}}}
    (row,) = [line for line in loco.format_markdown(doc).splitlines() if line.startswith("| `x`")]
    assert "2.0 → 4.0" in row and "1/1/4, " in row and "2/6 (+1 undec.)" in row


def test_timing_interleaves_both_learners_and_reports_consistent_ratios(tmp_path):
    cfg = {
        "tasks": "context-bandit",
        "iterations": 3,
        "tasks_per_iteration": 2,
        "episodes_per_task": 5,
        "per_algo": {
            "safe-pce": {
                "adaptation": {
                    "cover_tasks": 60,
                    "cover_radius": 0.5,
                    "max_cover": 2,
                    "expert_steps": 3,
                    "safe_steps": 3,
                    "value_episodes": 10,
                }
            }
        },
    }
    (tmp_path / "safe_pce_context-bandit.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "timing.json"
    rc = timing.main(
        [
            "--families",
            "context-bandit",
            "--config-dir",
            str(tmp_path),
            "--tasks",
            "2",
            "--explore",
            "5",
            "--steps",
            "1",
            "--json",
            str(out),
        ]  # fmt: skip
    )
    assert rc == 0
    res = json.loads(out.read_text())["results"]["context-bandit"]
    tr = res["training"]
    # 3 iterations of 2·K·E = 20 episodes are not enough for safe-pce's phases (3 + 3 rounds
    # of 2 task-batches, then 2 rounds of 4): both learners ran on until it finished
    assert tr["iterations"] > 3
    assert [r["iteration"] for r in tr["per_iteration"]["safe-pce"]] == list(
        range(tr["iterations"])
    )
    assert tr["safe-meta-dual"]["episodes_total"] == 20 * tr["iterations"]
    pce = tr["per_iteration"]["safe-pce"]
    assert tr["safe-pce"]["episodes_total"] == sum(r["episodes"] for r in pce)
    ratio = tr["ratio_safe_pce_over_safe_meta_dual"]["seconds_per_iteration"]
    assert ratio == pytest.approx(
        tr["safe-pce"]["mean_seconds_sampling_iterations"]
        / tr["safe-meta-dual"]["mean_seconds_sampling_iterations"]
    )
    (step,) = res["adaptation"]
    assert step["explore_episodes"] == 5 and step["steps"] == 1
    assert step["ratio_safe_pce_over_safe_meta_dual"]["rule_seconds_per_step"] == pytest.approx(
        step["safe-pce"]["rule_seconds_per_step"] / step["safe-meta-dual"]["rule_seconds_per_step"]
    )
