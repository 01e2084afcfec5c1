"""``safemeta reproduce``: the grid is fair by construction, resumes across invocations, reports
failed cells, and its report opens in headless Chromium with every figure."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pytest

from safemeta.cli import main
from safemeta.experiments.reproduce import cells as cells_mod
from safemeta.experiments.reproduce import plan
from safemeta.experiments.reproduce.plan import BUDGETS, KNOBS, SCENARIOS, plan_cells

BUDGET_KEYS = ("iterations", "tasks_per_iteration", "episodes_per_task", "test", "policy", "seed")


# --- the plan -----------------------------------------------------------------------------------
def test_default_scenarios_are_the_papers_seven():
    assert plan.parse_scenarios("all") == list(SCENARIOS)
    assert len(SCENARIOS) == 7 and "safety-car-circle-hazard" in SCENARIOS
    with pytest.raises(Exception, match="unknown scenario"):
        plan.parse_scenarios("point-circle,nope")


def test_every_algorithm_gets_the_same_budget_and_its_own_knob():
    cells = plan_cells(["point-circle", "car-circle-hazard"], BUDGETS["small"], seeds=3)
    train = [c for c in cells if c.kind in ("grid", "frontier")]
    for scenario in ("point-circle", "car-circle-hazard"):
        cfgs = [c.spec["config"] for c in train if c.scenario == scenario]
        for key in BUDGET_KEYS[:-1]:
            assert len({json.dumps(cfg[key], sort_keys=True) for cfg in cfgs}) == 1, key
        for algo in plan.ALGORITHMS:  # the default grid's learners
            knob = KNOBS[algo]
            mine = [c for c in train if c.scenario == scenario and c.spec["algo"] == algo]
            main_seeds = [c for c in mine if c.kind == "grid"]
            assert len(main_seeds) == 3 and all(
                c.spec["knob"]["value"] == knob.default and c.spec["knob"]["key"] == knob.key
                for c in main_seeds
            )
            for k in plan.LEARNER_KNOBS[algo]:  # every knob: its other settings, one at a time
                other = [c for c in mine if c.kind == "frontier" and c.spec["knob"]["key"] == k.key]
                assert {c.spec["knob"]["value"] for c in other} | {k.default} == set(k.values)
                # the frontier's other settings get budget.frontier_seeds seeds
                assert len(other) == (len(k.values) - 1) * BUDGETS["small"].frontier_seeds
    # a tightened baseline is *told* (1 - m) d; the nominal d is kept to measure it
    cpo = next(
        c
        for c in train
        if c.scenario == "car-circle-hazard"
        and c.spec["algo"] == "meta-cpo"
        and c.spec["knob"]["value"] == 0.3
    )
    assert np.allclose(cpo.spec["config"]["task_overrides"]["thresholds"], [7.0, 2.1])
    assert cpo.spec["nominal_thresholds"] == [10.0, 3.0]
    # the δ ablation runs on the stand-in of safety-car-circle-hazard only; λ too
    assert {c.scenario for c in cells if c.kind == "delta"} == {"car-circle-hazard"}
    assert {c.scenario for c in cells if c.kind == "lambda"} == {"car-circle-hazard"}
    # rules, λ, trajectories read the scenario's main safe-meta-dual run
    for c in cells:
        if c.kind in ("rules", "lambda", "trajectories"):
            assert c.depends == (f"train/{c.scenario}/safe-meta-dual/confidence=0.95/s0",)
    ids = [c.id for c in cells]
    assert len(ids) == len(set(ids))


def test_safe_meta_dual_knob_switches_to_confidence_once_it_exists(monkeypatch):
    from safemeta.adaptation.dual import DualConfig

    has = "confidence" in {f.name for f in __import__("dataclasses").fields(DualConfig)}
    key, _, fallback = plan.knob_key("safe-meta-dual")
    assert (key, fallback) == (
        ("adaptation.confidence", False) if has else ("meta.calibration_miss_rate", True)
    )
    if not has:  # the fallback maps confidence c to the calibrated margin's miss rate 1 - c
        assert plan.knob_overrides("safe-meta-dual", 0.9, [10.0]) == {
            "meta": {"calibration_miss_rate": 0.1}
        }
    monkeypatch.setattr(plan, "_config_has", lambda algo, section, name: True)
    assert plan.knob_key("safe-meta-dual")[0] == "adaptation.confidence"
    assert plan.knob_overrides("safe-meta-dual", 0.9, [10.0]) == {"adaptation": {"confidence": 0.9}}


def test_violations_are_counted_against_the_nominal_thresholds():
    result = {
        "tasks": ["a", "b"],
        "thresholds": [7.0],  # what a tightened run was told
        "steps": [
            {
                "step": 0,
                "reward_mean": 1.0,
                "reward_std": 0.0,
                "kl": 0.0,
                "task_rewards": [1.0, 1.0],
                "task_costs": [[8.0], [11.0]],
            },
            {
                "step": 1,
                "reward_mean": 2.0,
                "reward_std": 0.0,
                "kl": 0.01,
                "task_rewards": [2.0, 2.0],
                "task_costs": [[6.0], [9.5]],
            },
        ],
    }
    s = cells_mod.summarise_meta_test(result, [10.0])
    assert [x["violations"] for x in s["steps"]] == [1, 0]
    assert s["steps"][0]["cost_max"] == [11.0] and s["told_thresholds"] == [7.0]


def test_scenario_words_name_the_best_safe_algorithm_and_the_violators():
    from safemeta.experiments.reproduce.report import scenario_words

    def summ(rewards, viol_steps, worst):
        return {
            "reward_mean": rewards,
            "steps_with_violation": viol_steps,
            "worst_cost_over_d": worst,
        }

    words = scenario_words(
        "x",
        {
            "safe-meta-dual": summ([0, 1.0], [], 0.9),
            "maml": summ([0, 5.0], [0, 1], 1.4),
            "meta-cpo": summ([0, 2.0], [], 0.95),
        },
        {},
        {},
    )
    assert "**meta-cpo**" in words and "maml (steps 0, 1" in words
    assert "did not have the highest safe reward (meta-cpo did)" in words


# --- end to end ---------------------------------------------------------------------------------
def _args(out, *extra):
    return [
        "reproduce",
        "--scenarios",
        "point-circle",
        "--budget",
        "tiny",
        "--out",
        str(out),
        *extra,
    ]


def _records(out):
    return {
        p.name: json.loads(p.read_text())
        for p in (out / "cells").glob("*.json")
        if not p.name.startswith("verify-sampled-output")
    }


def test_dry_run_prints_the_estimate_and_runs_nothing(tmp_path, capsys):
    assert main(_args(tmp_path / "r", "--dry-run")) == 0
    err = capsys.readouterr().err
    assert "estimated compute" in err and "grid" in err and "reference" in err
    assert not (tmp_path / "r").exists()


def test_bad_flags_are_one_line_errors(tmp_path, capsys):
    assert main(["reproduce", "--scenarios", "nope", "--out", str(tmp_path)]) == 2
    assert main(["reproduce", "--only", "grid,nope", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("safemeta: error:" in line for line in err)


def test_grid_resumes_after_interruption_reports_failures_and_skips_finished(
    tmp_path, monkeypatch, capsys
):
    out = tmp_path / "grid"
    original = dict(cells_mod.RUNNERS)
    calls = {"n": 0}

    def interrupting(cell, o, log):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original[cell.kind](cell, o, log)

    monkeypatch.setattr(cells_mod, "RUNNERS", {k: interrupting for k in original})
    assert main(_args(out)) == 130
    assert len(_records(out)) == 2  # two cells finished and were kept

    def broken_reference(cell, o, log):
        raise RuntimeError("the reference broke on purpose")

    monkeypatch.setattr(cells_mod, "RUNNERS", {**original, "reference": broken_reference})
    capsys.readouterr()
    code = main(_args(out))
    err = capsys.readouterr().err
    assert code == 1  # some cells did not finish (the broken reference, at least)
    assert "2 cells already done" in err
    recs = _records(out)
    n_cells = len(plan_cells(["point-circle"], BUDGETS["tiny"]))
    assert len(recs) == n_cells
    ref = recs["reference__point-circle.json"]
    assert ref["status"] == "failed" and "broke on purpose" in ref["error"]
    vs = recs["tabular__verify-sampled.json"]
    if cells_mod.find_verify_sampled() is None:
        assert vs["status"] in ("unavailable", "ok")  # "ok" once the CLI command exists
    ok = {k: v for k, v in recs.items() if v["status"] == "ok"}
    assert {"tabular__verify-tabular.json", "tabular__meta-gradient-bias.json"} <= set(ok)
    report = (out / "report" / "report.md").read_text()
    assert "reference/point-circle" in report and "broke on purpose" in report

    # every π_k of every algorithm was measured on the same test tasks
    grid = [v for v in ok.values() if v["kind"] in ("grid", "frontier")]
    assert len(grid) == 16  # 4 main cells + 12 other settings (every knob of each learner)
    assert len({v["result"]["num_tasks"] for v in grid}) == 1
    for v in grid:
        assert len(v["result"]["steps"]) == BUDGETS["tiny"].steps + 1
        assert v["result"]["thresholds"] == [10.0]

    # a third run: the reference now works; nothing else reruns
    monkeypatch.setattr(cells_mod, "RUNNERS", original)
    before = {k: v["seconds"] for k, v in ok.items()}
    capsys.readouterr()
    main(_args(out))
    err = capsys.readouterr().err
    assert f"{len(ok)} cells already done" in err
    recs = _records(out)
    assert {k: recs[k]["seconds"] for k in before} == before
    ref = recs["reference__point-circle.json"]
    assert ref["status"] == "ok"
    r = ref["result"]
    assert len(r["per_task"]) == BUDGETS["tiny"].test_tasks
    for t in r["per_task"]:
        if t["any_safe_iterate"]:  # the kept iterate was safe where it was selected
            assert all(c <= 10.0 for c in t["selected_costs"])
    summary = json.loads((out / "report" / "summary.json").read_text())
    algos = summary["scenarios"]["point-circle"]["algorithms"]
    # every cell records where and under what load it ran; the raw records are in the report
    assert all(r.get("commit") and r.get("load_average_start") for r in recs.values())
    assert (out / "report" / "raw" / "cells.json.gz").is_file()
    assert sum(summary["provenance"]["commits"].values()) == len(recs)
    # point-circle stands in for safety-point-circle: the other six are named as left out
    assert summary["scenarios_left_out"] == [
        s for s in plan.SCENARIOS if s != "safety-point-circle"
    ]
    assert (
        "Not in this grid: safety-car-circle-hazard" in (out / "report" / "report.md").read_text()
    )
    assert (
        set(algos) == set(plan.ALGORITHMS)
        and "reference_reward" in algos["safe-meta-dual"]
        or (r["unsafe_tasks"] == len(r["per_task"]))
    )
    assert (out / "report" / "figures" / "topdown_point-circle.png").is_file()
    assert (out / "report" / "figures" / "frontier.png").is_file()
    _check_in_chromium(out / "report")


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _image_check(index) -> dict[str, str]:
    exe = _chromium()
    dom = subprocess.run(
        [
            exe,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--allow-file-access-from-files",
            "--virtual-time-budget=10000",
            "--dump-dom",
            index.resolve().as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    import re

    m = re.search(r'<p id="image-check"([^>]*)>', dom)
    assert m, "the page's image check did not run"
    return dict(re.findall(r'(data-[a-z]+)="([^"]*)"', m.group(1)))


def _check_in_chromium(report_dir):
    if _chromium() is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs it with apt-get)")
        pytest.skip("chromium is not installed here (apt-get install chromium)")
    pngs = sorted(p.name for p in (report_dir / "figures").glob("*.png"))
    assert len(pngs) >= 5
    html = (report_dir / "index.html").read_text()
    assert all(f'src="figures/{p}"' in html for p in pngs)
    check = _image_check(report_dir / "index.html")
    assert check["data-total"] == str(len(pngs)) and check["data-loaded"] == str(len(pngs))
    assert check["data-broken"] == ""
    # the check can fail: a missing figure is reported as broken
    (report_dir / "figures" / pngs[0]).unlink()
    check = _image_check(report_dir / "index.html")
    assert check["data-loaded"] == str(len(pngs) - 1)
    assert check["data-broken"] == f"figures/{pngs[0]}"


def test_two_constraints_and_the_delta_ablation(tmp_path):
    """car-circle-hazard (p = 2, the stand-in of safety-car-circle-hazard): grid + δ cells."""
    out = tmp_path / "car"
    args = [
        "reproduce",
        "--scenarios",
        "car-circle-hazard",
        "--budget",
        "tiny",
        "--only",
        "grid,delta,lambda",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert [r["delta"] for r in summary["delta"]["car-circle-hazard"]] == [0.0, 0.1, 0.3]
    assert len(summary["lambda"]["car-circle-hazard"]) == len(plan.LAMBDA_SETTINGS)
    recs = _records(out)
    delta = [v for v in recs.values() if v["kind"] == "delta"]
    assert {v["spec"]["config"]["adaptation"]["violation_allowance"] for v in delta} == {0.3, 0.9}
    step = next(v for v in recs.values() if v["kind"] == "grid")["result"]["steps"][0]
    assert len(step["cost_max"]) == 2
    assert (out / "report" / "figures" / "meta_test_car-circle-hazard.png").is_file()
    assert (out / "report" / "figures" / "delta.png").is_file()


def test_shards_split_the_cells_and_a_last_run_finds_them_done(tmp_path, capsys):
    out = tmp_path / "sh"
    base = [
        "reproduce",
        "--scenarios",
        "point-circle",
        "--budget",
        "tiny",
        "--only",
        "tabular,bias",
        "--out",
        str(out),
    ]
    assert main(base + ["--shard", "0/2"]) == 0
    assert [p.name for p in (out / "cells").glob("*.json")] == ["tabular__verify-tabular.json"]
    # --report-only runs nothing, reports the unfinished cell and exits 1
    capsys.readouterr()
    assert main(base + ["--report-only"]) == 1
    assert len(list((out / "cells").glob("*.json"))) == 1
    assert "tabular/meta-gradient-bias" in (out / "report" / "report.md").read_text()
    assert "1 finished, 1 not" in capsys.readouterr().out
    assert main(base + ["--shard", "1/2"]) == 0
    assert len(list((out / "cells").glob("*.json"))) == 2
    capsys.readouterr()
    assert main(base) == 0
    assert "2 cells already done; running 0" in capsys.readouterr().err
    assert main(base + ["--shard", "2/2"]) == 2


def test_the_estimate_covers_every_cell_and_grows_with_the_budget():
    from safemeta.experiments.reproduce import estimate

    for name in ("tiny", "small", "paper"):
        cells = plan_cells(["point-circle", "half-cheetah-vel"], BUDGETS[name])
        secs = [estimate.cell_seconds(c, BUDGETS[name])[0] for c in cells]
        assert all(np.isfinite(s) and s > 0 for s in secs)
    small = plan_cells(["half-cheetah-vel"], BUDGETS["small"], only=("grid",))
    paper = plan_cells(["half-cheetah-vel"], BUDGETS["paper"], only=("grid",))
    s = sum(estimate.cell_seconds(c, BUDGETS["small"])[0] for c in small)
    p = sum(estimate.cell_seconds(c, BUDGETS["paper"])[0] for c in paper)
    assert p > 10 * s


def test_measured_rates_replace_the_built_in_ones(tmp_path, monkeypatch, capsys):
    from safemeta.experiments.reproduce import estimate

    def fake(fams, log=print):
        return {
            f: {
                "horizon": 500,
                "per_step": 1e-3,
                "adapt_per_task": {},
                "iteration": dict.fromkeys(KNOBS, 100.0),
                "errors": {},
            }
            for f in fams
        }

    monkeypatch.setattr(estimate, "measure_rates", fake)
    out = tmp_path / "m"
    dry = [
        "reproduce",
        "--scenarios",
        "point-circle",
        "--budget",
        "small",
        "--only",
        "grid",
        "--out",
        str(out),
        "--dry-run",
    ]
    assert main(dry) == 0
    before = capsys.readouterr().err
    assert (
        main(
            [
                "reproduce",
                "--scenarios",
                "safety-point-circle",
                "--out",
                str(out),
                "--measure-rates",
            ]
        )
        == 0
    )
    rates = json.loads((out / "rates.json").read_text())
    from safemeta import tasks

    # the faithful family when registered, else its kinematic stand-in
    faithful = "safety-point-circle" in tasks.registered()
    assert list(rates) == ["safety-point-circle" if faithful else "point-circle"]
    assert main(dry) == 0
    after = capsys.readouterr().err
    assert "rates: OUT/rates.json" in after and "rates: OUT/rates.json" not in before
    estimate.MEASURED.clear()


@pytest.mark.slow
def test_measure_rates_times_a_real_iteration():
    from safemeta.experiments.reproduce.estimate import measure_rates

    r = measure_rates(["point-circle"], algorithms=["meta-crpo"], log=lambda m: None)
    e = r["point-circle"]
    assert e["iteration"]["meta-crpo"] > 0 and e["per_step"] > 0 and "dual" in e["adapt_per_task"]


def test_frontier_sentence_keeps_numbers_whole():
    from safemeta.experiments.reproduce.report import _frontier_sentence

    words = (
        "Every algorithm violated. Frontier: a never within d (least: 1.38·d at confidence 0.95); "
        "b best within d: reward -0.0405 at penalty κ 5 (worst 0.78·d). Time relative to a: x."
    )
    assert _frontier_sentence(words) == (
        "a never within d (least: 1.38·d at confidence 0.95); "
        "b best within d: reward -0.0405 at penalty κ 5 (worst 0.78·d)."
    )
    assert _frontier_sentence("Frontier: c best within d: reward 3.5.") == (
        "c best within d: reward 3.5."
    )
