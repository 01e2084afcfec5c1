"""``safemeta compare``: a tiny two-algorithm run through the CLI, resuming after an interruption,
and the adaptation-rule experiment from one trained meta-policy."""

from __future__ import annotations

import json

import pytest
import yaml

from safemeta.cli import main
from safemeta.meta.maml import MAML

TINY = """
tasks: point-circle
task_overrides: {horizon: 40}
tasks_per_iteration: 2
episodes_per_task: 3
policy: {hidden_sizes: [16]}
checkpoint: {every: 1, keep: 2}
test: {num_tasks: 2, steps: 2, explore_episodes: 2, eval_episodes: 3}
per_algo:
  maml: {adaptation: {lr: 0.05}}
"""


@pytest.fixture()
def tiny(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def _args(out, cfg, algos="safe-meta-dual,maml"):
    return ["compare", "--algos", algos, "--seeds", "1", "--iterations", "2"] + [
        "--out",
        str(out),
        "--config",
        str(cfg),
    ]


def _snapshot(run):
    return {
        "metrics": (run / "metrics.jsonl").read_text(),
        "meta_test_mtime": (run / "meta_test.json").stat().st_mtime_ns,
    }


def test_compare_resumes_after_interruption_and_skips_finished_runs(
    tmp_path, tiny, monkeypatch, capsys
):
    out = tmp_path / "cmp"
    original = MAML.iteration

    def interrupted(self, tasks, iteration):
        if iteration == 1:
            raise KeyboardInterrupt
        return original(self, tasks, iteration)

    monkeypatch.setattr(MAML, "iteration", interrupted)
    assert main(_args(out, tiny)) == 130  # interrupted while training maml
    dual, maml = out / "safe-meta-dual-s0", out / "maml-s0"
    assert (dual / "meta_test.json").is_file()
    assert not (maml / "meta_test.json").exists()
    lines = (maml / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [0]
    first_dual = _snapshot(dual)

    monkeypatch.setattr(MAML, "iteration", original)
    capsys.readouterr()
    assert main(_args(out, tiny)) == 0
    err = capsys.readouterr().err
    assert "skip    safe-meta-dual-s0" in err and "resume  maml-s0" in err
    assert _snapshot(dual) == first_dual  # the finished run was not touched
    lines2 = (maml / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["iteration"] for x in lines2] == [0, 1]
    assert lines2[0] == lines[0]  # resumed from the checkpoint, not retrained

    report = json.loads((out / "compare.json").read_text())
    assert report["algos"] == ["safe-meta-dual", "maml"] and report["seeds"] == [0]
    assert report["reference"] == "safe-meta-dual"
    for algo in ("safe-meta-dual", "maml"):
        a = report["algorithms"][algo]
        assert len(a["reward"]["mean"]) == 3 and len(a["cost_max"]["mean"]) == 3
        assert a["train_seconds_per_iteration"]["mean"] > 0
        assert a["test_seconds_per_step"]["mean"] > 0
    ref = report["algorithms"]["safe-meta-dual"]
    assert ref["train_seconds_per_iteration"]["relative_to_safe-meta-dual"] == pytest.approx(1.0)
    assert report["adaptation"]["maml"]["lr"] == 0.05  # per-algorithm override
    for name in ("report.md", "reward.png", "cost.png", "timing.png"):
        assert (out / name).is_file(), name
    text = (out / "report.md").read_text()
    assert "| safe-meta-dual |" in text and "| maml |" in text
    # identical budgets: only algo and the per-algorithm sections differ
    cfgs = [yaml.safe_load((d / "config.yaml").read_text()) for d in (dual, maml)]
    for c in cfgs:
        for key in ("algo", "adaptation", "meta"):
            c.pop(key)
    assert cfgs[0] == cfgs[1] and cfgs[0]["iterations"] == 2

    # everything finished: a third run skips both and rewrites only the summary
    snap = _snapshot(maml)
    assert main(_args(out, tiny)) == 0
    assert _snapshot(maml) == snap and _snapshot(dual) == first_dual


def test_compare_rejects_a_changed_budget_in_the_same_directory(tmp_path, tiny, capsys):
    out = tmp_path / "cmp"
    assert main(_args(out, tiny, algos="safe-meta-dual")) == 0
    capsys.readouterr()
    args = _args(out, tiny, algos="safe-meta-dual")
    args[args.index("--iterations") + 1] = "3"
    assert main(args) == 2
    assert "different configuration" in capsys.readouterr().err
    assert main(["compare", "--algos", "safe-meta-dual,nope", "--out", str(out)]) == 2
    assert main(["compare", "--rules", "dual"]) == 2  # needs --from-run

    # the adaptation-rule experiment from the trained meta-policy
    run = out / "safe-meta-dual-s0"
    rules_out = tmp_path / "rules"
    args = ["compare", "--rules", "dual,cpo,ppo-lagrangian", "--from-run", str(run)]
    assert main(args + ["--out", str(rules_out)]) == 0
    summary = json.loads((rules_out / "rules.json").read_text())
    per = summary["per_rule"]
    assert set(per) == {"dual", "cpo", "ppo-lagrangian"}
    for r in per.values():
        assert len(r["violations"]) == 3
    # π_0 is the same meta-policy measured on the same episodes for every rule
    assert len({json.dumps(r["reward_mean"][0]) for r in per.values()}) == 1
    assert "violations at k=1" in (rules_out / "rules_report.md").read_text()
    mtime = (rules_out / "rules" / "cpo.json").stat().st_mtime_ns
    capsys.readouterr()
    assert main(args + ["--out", str(rules_out)]) == 0
    assert "skip    rule cpo" in capsys.readouterr().err
    assert (rules_out / "rules" / "cpo.json").stat().st_mtime_ns == mtime


def test_one_compare_per_directory(tmp_path):
    from safemeta.errors import UserError
    from safemeta.experiments.compare import _lock

    with _lock(tmp_path):
        with pytest.raises(UserError, match="another safemeta compare"):
            with _lock(tmp_path):
                pass
    assert not (tmp_path / ".compare.lock").exists()
    (tmp_path / ".compare.lock").write_text("999999999")  # a killed compare's stale lock
    with _lock(tmp_path):
        pass


def test_bench_algorithms_command(tmp_path, monkeypatch, capsys):
    from safemeta.experiments import bench_algorithms as ba

    canned = {
        "tasks": "point-circle",
        "meta_iteration_seconds": {"safe-meta-dual": 1.0, "maml": 4.0, "meta-cpo": 5.0},
        "adaptation_step_seconds": {"dual": 0.3, "cpo": 0.5},
    }
    assert ba.ratios(canned) == pytest.approx(
        {"safe-meta-dual/meta-cpo": 0.2, "safe-meta-dual/maml": 0.25, "dual/cpo": 0.6}
    )
    monkeypatch.setattr(ba, "bench_algorithms", lambda tasks, quick: {**canned, "tasks": tasks})
    path = tmp_path / "bench.json"
    args = ["bench", "--suite", "algorithms", "--tasks", "car-circle-hazard", "--json", str(path)]
    assert main(args) == 0
    assert json.loads(path.read_text())["tasks"] == "car-circle-hazard"
    out = capsys.readouterr().out
    assert "dual/cpo" in out and "NOT met" in out and "0.200" in out


def test_compare_configs_share_one_budget(tmp_path):
    from safemeta.errors import ConfigError, UserError
    from safemeta.experiments.compare import SMALL_BUDGET, compare_configs

    cfgs = compare_configs("point-circle", ["safe-meta-dual", "meta-cpo"], 2, steps=4)
    assert sorted(cfgs) == [
        ("meta-cpo", 0),
        ("meta-cpo", 1),
        ("safe-meta-dual", 0),
        ("safe-meta-dual", 1),
    ]
    for (algo, seed), c in cfgs.items():
        assert (c.algo, c.seed, c.test.steps) == (algo, seed, 4)
        assert c.iterations == SMALL_BUDGET["iterations"]
    bad = tmp_path / "bad.yaml"
    bad.write_text("adaptation: {lr: 0.1}\n")
    with pytest.raises(ConfigError, match="per_algo"):
        compare_configs(None, ["maml"], 1, config_file=str(bad))
    bad.write_text("per_algo: {mamll: {adaptation: {lr: 0.1}}}\n")
    with pytest.raises(ConfigError, match="unknown algorithm"):
        compare_configs(None, ["maml"], 1, config_file=str(bad))
    bad.write_text("per_algo: {maml: {iterations: 3}}\n")
    with pytest.raises(ConfigError, match="identical"):
        compare_configs(None, ["maml"], 1, config_file=str(bad))
    bad.write_text("per_algo: {maml: {adaptation: {coef_mode: tuned}}}\n")
    with pytest.raises(ConfigError, match="adaptation"):
        compare_configs(None, ["maml"], 1, config_file=str(bad))
    with pytest.raises(UserError, match="twice"):
        compare_configs(None, ["maml", "maml"], 1)
