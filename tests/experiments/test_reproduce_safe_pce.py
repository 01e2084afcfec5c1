"""``safemeta reproduce --algos ... safe-pce``: the grid runs a learner without an adaptation rule
of its own (``rule_name`` None; issue 21), with its own safety knob, the same budget as the
others, and a report that lists it."""

from __future__ import annotations

import json

import pytest

from safemeta.config import from_dict
from safemeta.errors import UserError
from safemeta.experiments.reproduce import plan
from safemeta.experiments.reproduce.plan import BUDGETS, KNOBS, parse_algorithms, plan_cells
from safemeta.experiments.runs.config import TrainConfig
from safemeta.meta.safe_pce import SafePCEConfig


def test_algos_parse_and_the_default_grid_is_the_papers():
    assert parse_algorithms(None) == plan.ALGORITHMS
    assert parse_algorithms("safe-pce, safe-meta-dual,safe-pce") == ("safe-pce", "safe-meta-dual")
    with pytest.raises(UserError, match="--algos: nope cannot run.*choose from .*safe-pce"):
        parse_algorithms("safe-pce,nope")
    default = {c.spec["algo"] for c in plan_cells(["point-circle"], BUDGETS["tiny"])
               if c.kind in ("grid", "frontier")}  # fmt: skip
    assert default == set(plan.ALGORITHMS)  # adding safe-pce to the plan changed no default cell


def test_safe_pce_cells_have_the_same_budget_and_their_own_knob():
    algos = ("safe-meta-dual", "safe-pce")
    cells = plan_cells(["point-circle"], BUDGETS["small"], seeds=2, algorithms=algos)
    train = [c for c in cells if c.kind in ("grid", "frontier")]
    assert {c.spec["algo"] for c in train} == set(algos)
    for key in ("iterations", "tasks_per_iteration", "episodes_per_task", "test", "policy"):
        assert len({json.dumps(c.spec["config"][key], sort_keys=True) for c in train}) == 1, key
    mine = [c for c in train if c.spec["algo"] == "safe-pce"]
    swept: dict[str, set] = {}
    for c in mine:
        if c.kind == "frontier":
            swept.setdefault(c.spec["knob"]["key"], set()).add(c.spec["knob"]["value"])
    # both of its knobs, one at a time: the test phase's δ and π_s's Slater margin ξ
    assert swept == {"adaptation.test_delta": {0.01, 0.2}, "adaptation.slater_margin": {0.0, 0.3}}
    for c in mine:  # the knob lands in the learner's own config, validated; the other at default
        cfg = from_dict(TrainConfig, c.spec["config"]).rule_config()
        assert isinstance(cfg, SafePCEConfig)
        name = c.spec["knob"]["key"].removeprefix("adaptation.")
        assert getattr(cfg, name) == c.spec["knob"]["value"]
        other = "slater_margin" if name == "test_delta" else "test_delta"
        assert getattr(cfg, other) == getattr(SafePCEConfig(), other)
    assert KNOBS["safe-pce"].default == SafePCEConfig().test_delta


def test_safe_pce_grid_cell_runs_and_is_reported(tmp_path, capsys):
    from safemeta.cli import main

    out = tmp_path / "r"
    argv = ["reproduce", "--scenarios", "point-circle", "--budget", "tiny", "--out", str(out)]
    argv += ["--only", "grid", "--algos", "safe-pce"]
    assert main(argv) == 0, capsys.readouterr().err
    rec = json.loads((out / "cells" / "train__point-circle__safe-pce__test_delta=0.05__s0.json")
                     .read_text())  # fmt: skip
    assert rec["status"] == "ok", rec.get("error")
    assert len(rec["result"]["steps"]) == BUDGETS["tiny"].steps + 1  # π_0..π_K measured
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert "safe-pce" in summary["scenarios"]["point-circle"]["algorithms"]
    assert main([*argv[:-1], "nope"]) == 2
    assert "--algos: nope cannot run" in capsys.readouterr().err
