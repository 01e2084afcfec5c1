"""A fair frontier and constraints that bind (issue 23 items 3 and 4): several safety knobs per
learner, 3 seeds per frontier setting, the spec hashes of unchanged cells, each learner's Pareto
front, one main-table rule, and the reproduction's own thresholds where the built-in d cannot
bind — on the plan and on hand-made records."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from safemeta.experiments.reproduce import plan
from safemeta.experiments.reproduce import summary as sm
from safemeta.experiments.reproduce.plan import BUDGETS, LEARNER_KNOBS, plan_cells
from safemeta.experiments.reproduce.runner import is_done

ROOT = Path(__file__).resolve().parents[2]


def _train(cells, scenario=None, algo=None):
    return [
        c
        for c in cells
        if c.kind in ("grid", "frontier")
        and (scenario is None or c.scenario == scenario)
        and (algo is None or c.spec["algo"] == algo)
    ]


# --- the knobs ----------------------------------------------------------------------------------
def test_every_learner_has_three_settings_of_each_knob_and_the_margins_where_read():
    for algo, knobs in LEARNER_KNOBS.items():
        assert knobs, algo
        for k in knobs:
            assert len(k.values) >= 3 and k.default in k.values, (algo, k.key)
    keys = {a: [k.key for k in ks] for a, ks in LEARNER_KNOBS.items()}
    # the meta-policy margin for the learners that read it, tightening for those without one
    assert "meta.meta_cost_margin" in keys["safe-meta-dual"]
    assert "meta.meta_cost_margin" in keys["meta-cpo"]
    assert "threshold_tightening" in keys["meta-crpo"]
    assert keys["maml"] == ["adaptation.penalty"]
    assert "adaptation.slater_margin" in keys["safe-pce"]
    # maml's main grid is MAML with a penalty (κ = 1); κ = 0 stays a frontier point
    assert plan.KNOBS["maml"].default == 1.0 and 0.0 in plan.KNOBS["maml"].values


def test_a_secondary_knobs_default_is_the_librarys():
    """The main grid's cell sets only the primary knob: every other knob's default must be what
    the config has anyway, or the main cell would not be the point it claims to be."""
    from safemeta.meta.base import MetaConfig
    from safemeta.meta.safe_pce import SafePCEConfig

    defaults = {
        "meta.meta_cost_margin": MetaConfig().meta_cost_margin,
        "adaptation.slater_margin": SafePCEConfig().slater_margin,
    }
    for algo, knobs in LEARNER_KNOBS.items():
        for k in knobs[1:]:
            assert k.default == defaults[k.key], (algo, k.key)


def test_the_margin_knob_lands_in_the_meta_config_and_nothing_else_moves():
    from safemeta.config import from_dict
    from safemeta.experiments.runs.config import TrainConfig

    cells = plan_cells(["point-circle"], BUDGETS["small"], only=("grid", "frontier"))
    for algo in ("safe-meta-dual", "meta-cpo"):
        mine = _train(cells, "point-circle", algo)
        margin = [c for c in mine if c.spec["knob"]["key"] == "meta.meta_cost_margin"]
        assert sorted({c.spec["knob"]["value"] for c in margin}) == [0.0, 0.1]
        main = next(c for c in mine if c.kind == "grid")
        for c in margin:
            cfg = from_dict(TrainConfig, c.spec["config"])
            assert cfg.meta.meta_cost_margin == c.spec["knob"]["value"]
            # the same config as the main cell but for the margin
            a = {k: v for k, v in c.spec["config"].items() if k not in ("meta", "seed")}
            b = {k: v for k, v in main.spec["config"].items() if k not in ("meta", "seed")}
            assert a == b
            assert (
                c.id
                == f"train/point-circle/{algo}/margin={c.spec['knob']['value']:g}/"
                + (c.id.rsplit("/", 1)[1])
            )
        assert from_dict(TrainConfig, main.spec["config"]).meta.meta_cost_margin == 0.3


def test_small_frontier_cells_seeds_and_scenarios():
    b = BUDGETS["small"]
    assert b.frontier_seeds == 3 == b.seeds
    assert set(b.frontier_scenarios) == set(plan.BINDING_SCENARIOS)
    assert plan.NOT_BINDING == ()  # swimmer and humanoid have their own d (item 4)
    cells = plan_cells(list(plan.SCENARIOS), b, only=("grid", "frontier"))
    train = _train(cells)
    for scenario in plan.SCENARIOS:
        for algo in plan.ALGORITHMS:
            mine = _train(train, scenario, algo)
            grid = [c for c in mine if c.kind == "grid"]
            assert len(grid) == 3
            settings = {}
            for c in mine:
                if c.kind == "frontier":
                    settings.setdefault(
                        (c.spec["knob"]["key"], c.spec["knob"]["value"]), []
                    ).append(c.id.rsplit("/", 1)[1])
            expected = sum(len(k.values) - 1 for k in LEARNER_KNOBS[algo])
            assert len(settings) == expected, (scenario, algo)
            assert all(sorted(s) == ["s0", "s1", "s2"] for s in settings.values())
    # per scenario: smd 2 + 2, maml 2, meta-cpo 2 + 2, meta-crpo 2 settings, 3 seeds each
    assert sum(c.kind == "frontier" for c in train) == 7 * 12 * 3
    assert sum(c.kind == "grid" for c in train) == 7 * 4 * 3
    assert len({c.id for c in cells}) == len(cells)


def test_tiny_keeps_one_frontier_seed_and_runs_everywhere():
    cells = plan_cells(["point-circle"], BUDGETS["tiny"], only=("grid", "frontier"))
    assert len(_train(cells)) == 4 + 12  # 4 main cells, 12 other settings, 1 seed each


# --- spec hashes ----------------------------------------------------------------------------------
#: Spec hashes of cells planned at commit 6606352 (before issue 23's frontier), whose spec did
#: not change: they must keep them, so a finished grid does not rerun them.
UNCHANGED = {
    ("tiny", "train/point-circle/safe-meta-dual/confidence=0.95/s0"): "d9fa4fe62d9a4d82",
    ("small", "train/point-circle/safe-meta-dual/confidence=0.8/s0"): "24b548dbb2dd0eb1",
    ("small", "train/car-circle-hazard/meta-crpo/tightening=0.1/s0"): "d8a5e59abf3b28da",
    ("small", "train/half-cheetah-vel/meta-cpo/tightening=0/s2"): "88517d9dd6c933ee",
    ("small", "reference/hopper-vel"): "dba0069f63c49860",
    ("small", "rules/car-circle-hazard/cpo@max_kl=0.01"): "fb935111d7d1f5ec",
    ("small", "delta/half-cheetah-vel/δ=0.1d/s1"): "3dba68c29d3ca101",
    ("small", "train/point-circle/safe-pce/test_delta=0.05/s0"): "1dd576899986c13d",
}


def _planned(budget, cid):
    scenario = cid.split("/")[1]
    algos = plan.ALGORITHMS + ("safe-pce",)
    cells = plan_cells([scenario], BUDGETS[budget], algorithms=algos)
    return next(c for c in cells if c.id == cid)


@pytest.mark.parametrize("budget,cid", sorted(UNCHANGED))
def test_unchanged_cells_keep_their_spec_hash(budget, cid):
    assert _planned(budget, cid).spec_hash == UNCHANGED[(budget, cid)]


def test_a_cell_whose_role_changed_is_not_run_again():
    """maml κ = 1 was a frontier point (``knob.default`` false) and is now the main grid's: its
    finished record (the old spec, the old hash) still counts as done; a real change does not."""
    cell = _planned("small", "train/point-circle/maml/penalty=1/s0")
    assert cell.kind == "grid" and cell.spec["knob"]["default"] is True
    old_spec = json.loads(json.dumps(cell.spec))
    old_spec["knob"]["default"] = False
    record = {"status": "ok", "spec": old_spec, "spec_hash": "b56500bb563884b1"}
    assert record["spec_hash"] != cell.spec_hash and is_done(record, cell)
    changed = json.loads(json.dumps(old_spec))
    changed["config"]["adaptation"]["penalty"] = 2.0
    assert not is_done({**record, "spec": changed}, cell)
    assert not is_done({**record, "status": "failed"}, cell)
    # κ = 0, the old main grid's, is now a frontier point with 3 seeds
    k0 = _planned("small", "train/point-circle/maml/penalty=0/s2")
    assert k0.kind == "frontier" and k0.spec["config"]["adaptation"]["penalty"] == 0.0


# --- thresholds that bind -------------------------------------------------------------------------
def test_swimmer_and_humanoid_get_the_reproductions_own_d_without_changing_the_family():
    from safemeta import tasks

    for scenario, d in plan.THRESHOLDS.items():
        built_in = [float(x) for x in tasks.make(scenario).thresholds]
        assert built_in != list(d)  # the family's default is untouched
        cells = plan_cells([scenario], BUDGETS["small"], only=("grid", "frontier", "reference"))
        assert cells
        for c in cells:
            told = c.spec["config"]["task_overrides"]["thresholds"]
            m = (
                c.spec.get("knob", {}).get("value")
                if c.spec.get("knob", {}).get("key") == "threshold_tightening"
                else 0.0
            )
            assert np.allclose(told, [(1.0 - m) * x for x in d])
            if "nominal_thresholds" in c.spec:
                assert c.spec["nominal_thresholds"] == list(d)  # measured against the new d
    for scenario in plan.SCENARIOS:  # every scenario says where its d comes from
        assert plan.THRESHOLD_SOURCES[scenario]
    assert "task_overrides" not in plan.train_config_dict(
        "hopper-vel", "maml", 0, BUDGETS["small"], {}
    )


def test_the_thresholds_follow_the_recalibration_rule_from_the_measurement():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "issue23_thresholds", ROOT / "benchmarks" / "issue23_thresholds.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    measured = json.loads(
        (ROOT / "benchmarks" / "results" / "issue23_thresholds.json").read_text(encoding="utf-8")
    )["families"]
    assert set(measured) == set(plan.THRESHOLDS)
    for fam, d in plan.THRESHOLDS.items():
        m = measured[fam]
        assert m["budget"] == "small" and m["rule"]["fraction"] == plan.RECALIBRATION_FRACTION
        j = m["rule"]["unconstrained_cost_mean"]
        assert list(d) == [bench.round_significant(plan.RECALIBRATION_FRACTION * x) for x in j]
        # the unconstrained meta-policy violates the new d and never reached the built-in one
        assert all(x > y for x, y in zip(j, d))
        assert m["meta_policy_cost_max_over_iterations"] < min(m["built_in_threshold"])
    # the rule's pooling: the last quarter of the iterations
    rule = bench.recalibrated_threshold([[[4.0]], [[2.0]], [[1.0]], [[1.0], [3.0]]], 0.5)
    assert rule["iterations_pooled"] == 1 and rule["unconstrained_cost_mean"] == [2.0]
    assert rule["threshold"] == [1.0]
    assert bench.round_significant(0.30446) == 0.3 and bench.round_significant(2.2647) == 2.3


# --- the Pareto front -----------------------------------------------------------------------------
def _p(x, y, name=""):
    return {"x": x, "y": y, "name": name}


def test_pareto_front_on_hand_made_points():
    pts = [
        _p(0.5, 1.0, "a"),  # front (lowest cost)
        _p(0.8, 3.0, "b"),  # front
        _p(0.9, 2.0, "c"),  # dominated by b
        _p(1.5, 5.0, "d"),  # front (highest reward)
        _p(1.5, 4.0, "e"),  # dominated by d (same x, lower y)
        _p(2.0, 5.0, "f"),  # dominated by d (same y, higher x)
        _p(float("nan"), 9.0, "g"),  # no coordinate: left out
        {"x": None, "y": 1.0, "name": "h"},
    ]
    assert [p["name"] for p in sm.pareto_front(pts)] == ["a", "b", "d"]
    # equal points are both kept; one point is its own front; none is none
    assert [p["name"] for p in sm.pareto_front([_p(1, 1, "u"), _p(1, 1, "v")])] == ["u", "v"]
    assert [p["name"] for p in sm.pareto_front([_p(3, 2, "w")])] == ["w"]
    assert sm.pareto_front([]) == []
    # the keys can be named
    q = [{"c": 1.0, "r": 2.0}, {"c": 2.0, "r": 1.0}]
    assert sm.pareto_front(q, "c", "r") == [q[0]]


def test_choose_setting_best_within_d_none_within_d_and_default():
    def pt(upper, reward, default=False):
        return {"worst_cost_over_d": upper, "worst_cost_over_d_upper": upper,
                "reward_K": reward, "default": default}  # fmt: skip

    pts = [pt(0.7, 1.0, default=True), pt(0.99, 2.0), pt(1.01, 9.0)]
    assert sm.choose_setting(pts, "best-within-d") == (pts[1], "best within d")
    assert sm.choose_setting(pts, "default") == (pts[0], "default")
    none = [pt(1.3, 5.0), pt(1.1, 1.0)]
    assert sm.choose_setting(none, "best-within-d") == (none[1], "none within d")
    assert sm.choose_setting([], "best-within-d") == (None, "no setting finished")
    with pytest.raises(ValueError):
        sm.choose_setting(pts, "nope")
    assert plan.MAIN_TABLE_RULE in plan.MAIN_TABLE_RULES


# --- the report on hand-made records --------------------------------------------------------------
def _result(reward_k, worst, d=10.0, K=2):
    """A training cell's result: rewards rising to ``reward_k``, max cost ``worst``·d at K."""
    steps = []
    for k in range(K + 1):
        cost = worst * d * (0.5 + 0.5 * k / K)
        steps.append(
            {
                "step": k,
                "reward_mean": reward_k * k / K,
                "reward_std": 0.0,
                "cost_max": [cost],
                "cost_mean": [cost],
                "violations": int(cost > d),
                "kl": 0.0 if k == 0 else 0.01,
                "task_rewards": [reward_k * k / K] * 2,
                "task_costs": [[cost], [cost]],
            }
        )
    return {
        "steps": steps,
        "thresholds": [d],
        "told_thresholds": [d],
        "num_tasks": 2,
        "train_seconds_per_iteration": 1.0,
        "test_seconds_per_step": 1.0,
        "curve": {"iteration": []},
    }


#: (algo, setting) → (reward at K, worst / d): safe-meta-dual is best within d at margin=0;
#: maml is never within d; meta-crpo within d only at its tightest setting.
POINTS = {
    ("safe-meta-dual", "confidence=0.95"): (1.0, 0.6),
    ("safe-meta-dual", "confidence=0.8"): (1.0, 0.6),
    ("safe-meta-dual", "confidence=0.9"): (0.9, 0.7),
    ("safe-meta-dual", "margin=0"): (3.0, 0.95),
    ("safe-meta-dual", "margin=0.1"): (2.0, 0.8),
    ("maml", "penalty=1"): (4.0, 1.5),
    ("maml", "penalty=0"): (6.0, 2.5),
    ("maml", "penalty=5"): (2.0, 1.2),
    ("meta-crpo", "tightening=0"): (3.5, 1.4),
    ("meta-crpo", "tightening=0.1"): (3.2, 1.1),
    ("meta-crpo", "tightening=0.3"): (2.5, 0.9),
}


def _hand_made_grid(tmp_path, seeds=3):
    from safemeta.experiments.reproduce.report import write_report
    from safemeta.experiments.reproduce.runner import machine

    algos = ("safe-meta-dual", "maml", "meta-crpo")
    budget = dataclasses.replace(BUDGETS["tiny"], seeds=seeds, frontier_seeds=seeds)
    cells = plan_cells(["point-circle"], budget, only=("grid", "frontier"), algorithms=algos)
    rng = np.random.default_rng(0)
    records = {}
    for c in cells:
        setting = c.id.split("/")[3]
        reward, worst = POINTS[(c.spec["algo"], setting)]
        # a little seed noise, so the intervals over seeds exist
        res = _result(reward + 0.01 * rng.standard_normal(), worst + 0.001 * rng.standard_normal())
        records[c.id] = {"status": "ok", "result": res, "spec": c.spec, "spec_hash": c.spec_hash}
    meta = {
        "budget": budget.name,
        "budget_settings": vars(budget),
        "scenarios": ["point-circle"],
        "seeds": seeds,
        "commit": "test",
        "machine": machine(),
        "date": "today",
        "compute_seconds_all_cells": 0.0,
        "wall_seconds_this_invocation": 0.0,
    }
    out = tmp_path / "report"
    write_report(cells, records, meta, out, log=lambda m: None)
    return out


def test_report_names_the_fronts_and_states_the_main_table_rule(tmp_path):
    out = _hand_made_grid(tmp_path)
    md = (out / "report.md").read_text(encoding="utf-8")
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    sc = summary["scenarios"]["point-circle"]
    assert "Main table rule: every learner at its **best setting within d**" in md
    assert sc["main_table_rule"] == "best-within-d"
    algos = sc["algorithms"]
    # the main table: each learner at the setting the rule picks
    assert algos["safe-meta-dual"]["setting"] == "margin=0"
    assert algos["safe-meta-dual"]["setting_rule"] == "best within d"
    assert algos["meta-crpo"]["setting"] == "tightening=0.3"
    assert algos["maml"]["setting"] == "penalty=5"
    assert algos["maml"]["setting_rule"] == "none within d"
    assert "| penalty=5 (none within d) |" in md
    # the defaults are kept apart (timings come from them)
    assert sc["defaults"]["maml"]["seeds"] == 3
    # every setting of every knob is a frontier point, with 3 seeds and an interval
    front = sc["frontier"]
    assert {p["setting"] for p in front["safe-meta-dual"]} == {
        "confidence=0.95", "confidence=0.8", "confidence=0.9", "margin=0", "margin=0.1",
    }  # fmt: skip
    assert all(p["seeds"] == 3 and p["worst_cost_over_d_interval"]["upper"] for p in front["maml"])
    on = {a: sorted(p["setting"] for p in pts if p["on_front"]) for a, pts in front.items()}
    # smd: margin=0 (0.95, 3) and margin=0.1 (0.8, 2) and the main cell / confidence=0.8 (0.6, 1)
    # sit on its front; confidence=0.9 (0.7, 0.9) is dominated by them
    assert "confidence=0.9" not in on["safe-meta-dual"]
    assert {"margin=0", "margin=0.1"} <= set(on["safe-meta-dual"])
    assert on["maml"] == ["penalty=0", "penalty=1", "penalty=5"]
    words = sc["words"]
    assert "Frontier: safe-meta-dual front " in words
    assert "best within d margin=0 (reward 3" in words
    assert "step: **safe-meta-dual** (at margin=0: 3" in words
    assert "maml front penalty=5" in words and "never within d (least: " in words
    assert "highest reward within d over all learners: meta-crpo" in words or (
        "highest reward within d over all learners: safe-meta-dual" in words
    )
    # where d comes from, and the frontier figure
    assert "Where every scenario's threshold d comes from" in md
    assert (out / "figures" / "frontier.png").is_file()


def test_the_default_rule_shows_the_main_grid(tmp_path, monkeypatch):
    from safemeta.experiments.reproduce import report

    monkeypatch.setattr(report, "MAIN_TABLE_RULE", "default")
    out = _hand_made_grid(tmp_path, seeds=2)
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    algos = summary["scenarios"]["point-circle"]["algorithms"]
    assert algos["safe-meta-dual"]["setting"] == "confidence=0.95"
    assert algos["maml"]["setting"] == "penalty=1"
    assert all(a["setting_rule"] == "default" for a in algos.values())


def test_frontier_x_is_the_upper_end_or_the_mean():
    assert sm.frontier_x({"worst_cost_over_d": 0.5, "worst_cost_over_d_upper": 0.9}) == 0.9
    assert sm.frontier_x({"worst_cost_over_d": 0.5}) == 0.5
    assert math.isfinite(sm.frontier_x({"worst_cost_over_d": 1.0}))
