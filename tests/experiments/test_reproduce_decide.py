"""The grid's verdicts: a budget with ``decide`` gives every cell's meta-test rounds and
intervals, a budget without keeps its cells' specs, and summaries judge against the nominal d."""

from __future__ import annotations

import dataclasses

from safemeta.cli import main
from safemeta.experiments.reproduce import cells as cells_mod
from safemeta.experiments.reproduce.plan import BUDGETS, plan_cells


def test_summaries_judge_the_intervals_against_the_nominal_thresholds():
    step = {
        "step": 0,
        "reward_mean": 0.0,
        "reward_std": 0.0,
        "task_rewards": [0.0, 0.0, 0.0],
        "task_costs": [[8.0], [9.5], [12.0]],
        # the run was told 7 (a tightened baseline): against 7 all three would violate
        "task_cost_intervals": [[[7.5, 8.5]], [[9.0, 10.5]], [[11.0, None]]],
        "task_verdicts": ["violating", "violating", "violating"],
        "task_eval_episodes": [20, 40, 40],
    }
    result = {"tasks": ["a", "b", "c"], "thresholds": [7.0], "steps": [step]}
    (s,) = cells_mod.summarise_meta_test(result, [10.0])["steps"]
    assert s["task_verdicts"] == ["safe", "undecided", "violating"]
    assert s["verdicts"] == {"violating": 1, "safe": 1, "undecided": 1}
    assert s["violations"] == 1 and s["task_eval_episodes"] == [20, 40, 40]
    # a meta-test from before verdicts existed: no verdict fields, the rest as before
    old = {**result, "steps": [{k: v for k, v in step.items() if not k.startswith("task_c")}]}
    old["steps"][0]["task_costs"] = step["task_costs"]
    (s_old,) = cells_mod.summarise_meta_test(old, [10.0])["steps"]
    assert "verdicts" not in s_old and s_old["violations"] == 1


def test_a_budget_that_decides_gives_its_cells_rounds(tmp_path):
    tiny = BUDGETS["tiny"]
    plain = plan_cells(["point-circle"], tiny, only=("grid",))
    assert all("decide" not in c.spec["config"]["test"] for c in plain)  # same spec hashes
    deciding = dataclasses.replace(tiny, decide=True, max_eval_episodes=9)
    cells = plan_cells(["point-circle"], deciding, only=("grid",))
    cell = next(c for c in cells if "safe-meta-dual" in c.id)
    assert cell.spec["config"]["test"]["decide"] is True
    assert cell.spec_hash != next(c for c in plain if c.id == cell.id).spec_hash
    result, _ = cells_mod.run_cell(cell, tmp_path, lambda m: None)
    import json

    meta = json.loads((tmp_path / result["run_dir"] / "meta_test.json").read_text())
    assert meta["decision"]["decide"] is True and meta["decision"]["max_episodes"] == 9
    episodes = [n for s in result["steps"] for n in s["task_eval_episodes"]]
    assert max(episodes) <= 9 and min(episodes) >= tiny.eval_episodes
    # rounds are drawn exactly when a task-step was undecided after the first one (which ones
    # are depends on the policies; the rounds themselves: tests/meta/test_evaluator_decide.py)
    if meta["decision"]["extra_rounds"] > 0:
        assert max(episodes) > tiny.eval_episodes
    else:
        assert set(episodes) == {tiny.eval_episodes}
        assert all(s["verdicts"]["undecided"] == 0 for s in result["steps"])
    for s in result["steps"]:
        assert sum(s["verdicts"].values()) == tiny.test_tasks


def test_grid_backend_flags_are_one_line_errors(tmp_path, capsys):
    out = str(tmp_path)
    args = ["reproduce", "--scenarios", "point-circle", "--budget", "tiny", "--out", out]
    assert main([*args, "--only", "tabular", "--address", "auto"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--address is only used with --backend ray" in err[0]
