"""``safemeta verify-sampled``: the JSON format named in issue 10, seeding, the CLI, bad input,
and the per-step bookkeeping checked against an independent recomputation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safemeta.cli import main
from safemeta.experiments.verify_sampled import (
    DEFAULT_RULES,
    run_rule,
    run_verify_sampled,
    summarise,
    tabular_problem,
)

SMALL = dict(instances=4, steps=2, episodes=(5, 8), seed=3)


@pytest.fixture(scope="module")
def small_result():
    return run_verify_sampled(**SMALL)


def test_json_has_the_issue_format(small_result):
    r = small_result
    assert set(r["rules"]) == set(DEFAULT_RULES)
    assert r["confidence"] == 0.95 and r["instances"] == 4
    for row in r["rules"].values():
        assert row["episodes"] == [5, 8]
        for key in (
            "accepted_unsafe_fraction",
            "anytime_unsafe_fraction",
            "mean_true_improvement",
            "mean_kl",
        ):
            assert len(row[key]) == 2
    assert set(r["problems"]) == {"tabular", "bandit"}
    json.dumps(r)  # plain JSON


def test_same_seed_same_json(small_result):
    again = run_verify_sampled(**SMALL)
    assert json.dumps(again, sort_keys=True) == json.dumps(small_result, sort_keys=True)


def test_summary_recomputed_from_the_per_step_arrays():
    prob = tabular_problem((0.0, 0.02))
    tasks = prob.family.sample_test(4, seed=1)
    run = run_rule(
        prob, tasks, "dual/plug-in", 20, 3, 0, confidence=0.95, gae_lambda=0.95, critic="linear"
    )
    # the exact returns of the stored policies are consistent with the arrays
    assert run["rewards"].shape == (4, 4) and run["costs"].shape == (4, 4, 1)
    d = prob.family.thresholds
    np.testing.assert_array_equal(run["unsafe"], np.any(run["costs"][:, 1:] > d, axis=2))
    np.testing.assert_allclose(run["improvement"], np.diff(run["rewards"], axis=1))
    assert np.all(run["kl"][~run["accepted"]] == 0) and np.all(run["kl"] >= 0)
    s = summarise([run], [d])
    acc = run["accepted"]
    if acc.any():
        expect = (run["unsafe"] & acc).sum() / acc.sum()
        assert s["accepted_unsafe_fraction"] == pytest.approx(expect)
    assert s["anytime_unsafe_fraction"] == pytest.approx(run["unsafe"].any(axis=1).mean())
    assert s["mean_true_improvement"] == pytest.approx(run["improvement"].mean())


def test_cli_writes_json_and_prints_a_table(tmp_path, capsys):
    out = tmp_path / "v.json"
    code = main(
        [
            "verify-sampled",
            "--instances",
            "2",
            "--steps",
            "1",
            "--episodes",
            "5",
            "--rules",
            "dual/plug-in,cpo",
            "--kinds",
            "binding,loose",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0
    data = json.loads(out.read_text())
    assert set(data["rules"]) == {"dual/plug-in", "cpo"}
    assert set(data["by_kind"]) == {"binding", "loose"} and data["instances"] == 4
    assert "acc-uns" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--rules", "nope"], "unknown rule"),
        (["--rules", "dual/strange"], "unknown setting"),
        (["--problems", "lqr"], "unknown problem"),
        (["--kinds", "tight"], "unknown instance kind"),
        (["--set", "dual/plug-in.no_such=1", "--rules", "dual/plug-in"], "no option"),
        (["--set", "cpo.max_kl=1", "--rules", "dual/plug-in"], "not one of the --rules"),
        (["--set", "broken"], "LABEL.KEY=VALUE"),
    ],
)
def test_bad_input_exits_2_with_a_message(argv, needle, capsys):
    code = main(["verify-sampled", "--instances", "1", "--steps", "1", *argv])
    assert code == 2
    assert needle in capsys.readouterr().err


def test_episodes_below_two_are_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["verify-sampled", "--episodes", "1"])
    assert exc.value.code == 2


def test_workers_do_not_change_the_result():
    kw = dict(instances=2, steps=1, episodes=(5,), seed=1, rules=("dual/plug-in", "cpo"))
    one = run_verify_sampled(**kw, workers=1)
    two = run_verify_sampled(**kw, workers=2)
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
