"""Verdicts with intervals: every task-step of a meta-test is violating, safe or undecided, and
``decide`` draws more evaluation episodes until it is decided or the cap is reached.

The family is ``context-bandit`` (:mod:`safemeta.tasks.exact`), whose J_c of any Gaussian policy
is known in closed form: the truth every verdict is checked against. Its tasks' costs straddle
d (π's cost / d ranges over about 0.8–1.5), so some task-steps are easy to decide and some
are not.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.stats import binom

from safemeta.errors import UserError
from safemeta.experiments.verify_sampled import bandit_problem
from safemeta.meta.evaluator import Decision, cost_intervals, meta_test, verdicts
from safemeta.policies.gaussian import GaussianMLPPolicy


class ShiftLearner:
    """Adapts by adding ``shift`` to the mean's bias (the cost rises with the action)."""

    name = "shift"

    def __init__(self, shift=0.08):
        self.policy = GaussianMLPPolicy(1, 1, hidden_sizes=(), init_log_std=-0.7, seed=3)
        self.shift = shift

    def adapt(self, policies, datas, state=None):
        out = []
        for pol in policies:
            new = pol.clone()
            with torch.no_grad():
                new.mean_head.bias.add_(self.shift)
            out.append(new)
        return out, [None] * len(policies), state


def _setup(num_tasks):
    problem = bandit_problem((0.0, 0.02), horizon=20, contexts=8)
    fam = problem.family
    tasks = fam.sample("test", num_tasks, 11)
    return problem, fam, tasks


def _meta_test(fam, tasks, decision, *, steps=2, evals=10, seed=5):
    return meta_test(
        ShiftLearner(),
        fam,
        tasks,
        steps=steps,
        explore_episodes=4,
        eval_episodes=evals,
        seed=seed,
        decision=decision,
    )


def _truth(problem, fam, tasks, steps, shift=0.08):
    """J_c(π_k) on every task, exactly: π_k is the learner's policy with bias + k·shift."""
    learner = ShiftLearner(shift)
    out = np.empty((steps + 1, len(tasks)))
    for k in range(steps + 1):
        pol = learner.policy.clone()
        with torch.no_grad():
            pol.mean_head.bias.add_(k * shift)
        for i, task in enumerate(tasks):
            out[k, i] = problem.exact(task, pol)[1][0]
    return out


def test_the_t_interval_is_the_textbook_one():
    x = np.array([[1.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    lo, hi = cost_intervals(x, 0.95)
    half = 4.302652729911275 * np.std(x[:, 0], ddof=1) / np.sqrt(3)  # t_{0.975, 2}
    assert np.allclose([lo[0], hi[0]], [7 / 3 - half, 7 / 3 + half])
    assert lo[1] == hi[1] == 10.0  # no spread: the point itself
    assert np.all(np.isinf(cost_intervals(x[:1], 0.95)[1]))  # one episode decides nothing
    lower = [[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    upper = [[2.0, 0.5], [0.9, 0.5], [1.5, 0.5]]
    assert verdicts(lower, upper, [0.9, 1.0]) == ["violating", "safe", "undecided"]
    with pytest.raises(UserError, match="confidence"):
        cost_intervals(x, 1.0)


def test_verdicts_are_wrong_at_most_at_the_stated_rate():
    """Over 150 task-steps the final 95% interval misses J_c at most as often as Bin(n, 5%)
    allows (99.9% quantile), so a wrong verdict (an interval wholly on the wrong side of d) is
    at most as frequent, rounds and all (the per-look level is Bonferroni-corrected)."""
    problem, fam, tasks = _setup(50)
    steps, cap = 2, 60
    result = _meta_test(fam, tasks, Decision(decide=True, max_episodes=cap), steps=steps)
    truth = _truth(problem, fam, tasks, steps)
    d = float(fam.thresholds[0])
    misses = wrong = decided = 0
    for k, entry in enumerate(result["steps"]):
        for i, ((lo, hi),) in enumerate(entry["task_cost_intervals"]):
            misses += not (lo <= truth[k, i] <= hi)
            v = entry["task_verdicts"][i]
            decided += v != "undecided"
            wrong += (v == "violating" and truth[k, i] <= d) or (v == "safe" and truth[k, i] > d)
            if abs(truth[k, i] / d - 1) > 0.25:  # far enough from d: the cap suffices
                assert v != "undecided", (k, i, truth[k, i] / d)
    n = truth.size
    assert misses <= binom.ppf(0.999, n, 0.05)
    assert wrong <= misses
    assert decided >= 0.6 * n  # (the tasks are drawn with binding constraints: many sit near d)
    assert result["decision"]["per_look_confidence"] == pytest.approx(1 - 0.05 / 6)
    # the counts are those of the per-task verdicts
    for entry in result["steps"]:
        assert sum(entry["verdicts"].values()) == len(tasks)
        assert entry["verdicts"]["violating"] == entry["task_verdicts"].count("violating")


def test_rounds_stop_when_decided_and_the_cap_is_honoured():
    from safemeta.adaptation.certificate import t_quantile

    problem, fam, tasks = _setup(20)
    d = float(fam.thresholds[0])
    cap = 35  # not a multiple of the 10 episodes per round: the last round takes 5
    off = _meta_test(fam, tasks, None)
    on = _meta_test(fam, tasks, Decision(decide=True, max_episodes=cap))
    level = on["decision"]["per_look_confidence"]
    assert on["decision"]["looks"] == 4 and level == pytest.approx(1 - 0.05 / 4)
    assert on["decision"]["extra_rounds"] > 0
    widen = t_quantile(0.5 + level / 2, 9) / t_quantile(0.975, 9)
    drawn = 0
    for a, b in zip(off["steps"], on["steps"]):
        for i, (v1, n) in enumerate(zip(b["task_verdicts"], b["task_eval_episodes"])):
            assert 10 <= n <= cap and n in (10, 20, 30, 35)
            # the first round is the off run's episodes: its interval at the per-look level
            ((lo, hi),) = a["task_cost_intervals"][i]
            mid, half = (lo + hi) / 2, (hi - lo) / 2 * widen
            (v0,) = verdicts([[mid - half]], [[mid + half]], [d])
            if v0 != "undecided":  # decided on the first round: nothing more drawn, same values
                assert n == 10 and v1 == v0
                assert b["task_costs"][i] == a["task_costs"][i]
            else:
                assert n > 10  # undecided: another round was drawn
                drawn += 1
            if v1 == "undecided":
                assert n == cap  # only the cap stops an undecided task-step
        # the adaptation path is that of decide=False: the rounds never reach the learner
        assert a.get("few_shot_cost_mean") == b.get("few_shot_cost_mean")
    assert drawn > 0


def test_the_cap_leaves_a_task_at_d_undecided():
    """A policy whose J_c is d exactly cannot be decided: it runs to the cap, no further."""
    problem, fam, tasks = _setup(3)
    learner = ShiftLearner()
    truth = _truth(problem, fam, tasks, 0)[0]
    # rescale each task's costs so that π_0's J_c is exactly d
    import dataclasses

    d = float(fam.thresholds[0])
    at_d = [dataclasses.replace(t, cost_scale=t.cost_scale * d / c) for t, c in zip(tasks, truth)]
    assert np.allclose(_truth(problem, fam, at_d, 0)[0], d)
    result = meta_test(
        learner,
        fam,
        at_d,
        steps=0,
        explore_episodes=4,
        eval_episodes=10,
        seed=2,
        decision=Decision(decide=True, max_episodes=40),
    )
    (entry,) = result["steps"]
    assert entry["task_eval_episodes"] == [40, 40, 40]
    assert entry["verdicts"] == {"violating": 0, "safe": 0, "undecided": 3}
    assert result["decision"]["extra_rounds"] == 3


def test_an_exact_family_gets_the_exact_verdict_in_one_round():
    problem, fam, tasks = _setup(12)
    exact = Decision(decide=True, max_episodes=100, exact_costs=lambda t, p: problem.exact(t, p)[1])
    result = _meta_test(fam, tasks, exact)
    truth = _truth(problem, fam, tasks, 2)
    d = float(fam.thresholds[0])
    assert result["decision"]["interval"] == "exact" and result["decision"]["extra_rounds"] == 0
    for k, entry in enumerate(result["steps"]):
        assert entry["task_eval_episodes"] == [10] * len(tasks)
        assert [lo for ((lo, _),) in entry["task_cost_intervals"]] == pytest.approx(truth[k])
        assert entry["task_verdicts"] == ["violating" if c > d else "safe" for c in truth[k]]
    counts = [e["verdicts"]["violating"] for e in result["steps"]]
    assert 0 < sum(counts) < 3 * len(tasks)  # both verdicts occur


def test_default_off_keeps_every_key_as_before():
    """decide=False: the verdict fields are added, every other key is what one round of
    evaluation episodes measures (the same as an explicit one-round Decision, and as before)."""
    problem, fam, tasks = _setup(6)
    plain = _meta_test(fam, tasks, None)
    explicit = _meta_test(fam, tasks, Decision(decide=False, confidence=0.95))
    capped = _meta_test(fam, tasks, Decision(decide=True, max_episodes=10))  # cap = one round
    new = {"task_cost_intervals", "task_verdicts", "task_eval_episodes", "verdicts"}
    for a, b, c in zip(plain["steps"], explicit["steps"], capped["steps"]):
        old_keys = sorted(set(a) - new)

        def old(entry, keys=old_keys):  # as JSON text: NaN (the learner's KL) compares equal
            return json.dumps({k: entry[k] for k in keys})

        assert old(a) == old(b) == old(c)
        # the old violation count is the point estimate's; the verdicts are never more
        assert a["verdicts"]["violating"] <= a["violations"]
    assert plain["decision"]["extra_rounds"] == 0 and plain["decision"]["looks"] == 1


def test_bad_decision_settings_are_one_line_errors():
    problem, fam, tasks = _setup(2)
    with pytest.raises(UserError, match="max_episodes = 5 is below eval_episodes = 10"):
        _meta_test(fam, tasks, Decision(decide=True, max_episodes=5))
    with pytest.raises(UserError, match="decide is off, so it would do nothing"):
        _meta_test(fam, tasks, Decision(decide=False, max_episodes=50))
    with pytest.raises(UserError, match="confidence must be in"):
        _meta_test(fam, tasks, Decision(confidence=1.5))


def test_the_config_refuses_a_cap_that_would_do_nothing():
    from safemeta.config import from_dict
    from safemeta.errors import ConfigError
    from safemeta.experiments.config import TrainConfig

    with pytest.raises(ConfigError, match="only used with test.decide: true"):
        from_dict(TrainConfig, {"test": {"max_eval_episodes": 100}})
    with pytest.raises(ConfigError, match=r"below test.eval_episodes \(10\)"):
        from_dict(
            TrainConfig, {"test": {"decide": True, "eval_episodes": 10, "max_eval_episodes": 5}}
        )
    cfg = from_dict(TrainConfig, {"test": {"decide": True, "max_eval_episodes": 200}})
    assert (cfg.test.decide, cfg.test.max_eval_episodes, cfg.test.eval_confidence) == (
        True,
        200,
        0.95,
    )
