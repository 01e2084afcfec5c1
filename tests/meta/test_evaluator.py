"""The meta-test evaluator: what it measures, and that the evaluation episodes never adapt.

A scripted learner (known steps, known diagnostics) and two scripted bandit samplers (evaluation
and few-shot, ``conftest.BanditSampler``) make every number of ``meta_test``'s result checkable
by hand: per-step mean reward, max cost, violations, KL, certification / status / stalled
counts; which batches reached ``learner.adapt`` (only the few-shot ones, each of the current
π_k); and that nothing is fed back into the learner.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from safemeta.errors import UserError
from safemeta.meta.base import MetaConfig
from safemeta.meta.evaluator import adaptation_steps, meta_test
from safemeta.meta.safe_meta_dual import SafeMetaDual
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.rollouts.estimate import estimate


@dataclasses.dataclass
class _Info:
    certification: str
    status: str
    kl: float
    predicted_costs: np.ndarray


class ScriptedLearner:
    """Adapts by adding ``shift`` to the mean's bias; the diagnostics cycle through ``script``
    (certification, status); records every batch it is given. ``observe`` must never be
    called by the meta-test."""

    name = "scripted"

    def __init__(self, policy, script, shift=0.25):
        self.policy = policy
        self.script = script
        self.shift = shift
        self.seen = []  # (step, task index, AdaptationBatch)
        self.calls = 0

    def adapt(self, policies, datas, state=None):
        out, infos = [], []
        for i, (pol, data) in enumerate(zip(policies, datas)):
            self.seen.append((self.calls, i, data, pol))
            cert, status = self.script[(self.calls * len(policies) + i) % len(self.script)]
            new = pol.clone()
            if cert != "rejected":
                with torch.no_grad():
                    new.mean_head.bias.add_(self.shift)
            out.append(new)
            infos.append(_Info(cert, status, 0.01 * (i + 1), np.array([0.5])))
        self.calls += 1
        return out, infos, [None] * len(policies)

    def observe(self, infos, costs):  # pragma: no cover - must not run
        raise AssertionError("the meta-test fed measurements back into the learner")


def _policy():
    return GaussianMLPPolicy(2, 1, hidden_sizes=(), init_log_std=-0.5, seed=0)


def _reward(call, x, a, task):
    return a[:, 0] + task.base


def _cost(call, x, a, task):
    return (task.base + a[:, 0])[:, None]


SCRIPT = [("accepted", "ok"), ("backtracked", "ok"), ("rejected", "ok"), ("accepted", "recovery")]


def _run(bandit, learner, *, steps=3, explore=4, evals=30, d=(0.7,)):
    family = bandit.family(d)
    tasks = bandit.tasks(0.0, 0.5, 1.0)
    ev = bandit.Sampler(evals, _reward, _cost, seed=1)
    fs = bandit.Sampler(explore, _reward, _cost, seed=2)
    result = meta_test(
        learner,
        family,
        tasks,
        steps=steps,
        explore_episodes=explore,
        eval_episodes=evals,
        seed=0,
        sampler=ev,
        few_shot_sampler=fs,
    )
    return result, ev, fs, tasks


def test_the_result_is_what_the_evaluation_episodes_measure(bandit):
    learner = ScriptedLearner(_policy(), SCRIPT)
    result, ev, fs, tasks = _run(bandit, learner)
    d = 0.7
    assert [s["step"] for s in result["steps"]] == [0, 1, 2, 3]
    assert result["evaluation"] == "separate"
    for k, entry in enumerate(result["steps"]):
        batches = [b for c, _, _, b in ev.record if c == k]
        assert len(batches) == 3
        rewards = np.array([float(b.rewards[0].mean()) for b in batches])  # one-step episodes
        costs = np.array([float(b.costs[0, :, 0].mean()) for b in batches])
        assert entry["reward_mean"] == pytest.approx(rewards.mean())
        assert entry["reward_std"] == pytest.approx(rewards.std())
        assert entry["cost_max"] == [pytest.approx(costs.max())]
        assert entry["cost_mean"] == [pytest.approx(costs.mean())]
        assert entry["task_costs"] == [[pytest.approx(c)] for c in costs]
        assert entry["violations"] == int(np.sum(costs > d))
        if k == 0:
            assert entry["kl"] == 0.0 and "certification" not in entry
            continue
        # the diagnostics of the step k−1 → k, task by task from the script
        script = [SCRIPT[((k - 1) * 3 + i) % len(SCRIPT)] for i in range(3)]
        certs = [c for c, _ in script]
        assert entry["certification"] == {
            c: certs.count(c) for c in ("accepted", "backtracked", "rejected")
        }
        statuses = [s for _, s in script]
        assert entry["status"] == {s: statuses.count(s) for s in set(statuses)}
        assert entry["stalled"] == sum(c == "rejected" or s == "recovery" for c, s in script)
        assert entry["kl"] == pytest.approx(np.mean([0.01, 0.02, 0.03]))
        assert entry["predicted_costs"] == [[0.5]] * 3
        fs_costs = [float(b.costs[0, :, 0].mean()) for c, _, _, b in fs.record if c == k - 1]
        assert entry["few_shot_cost_mean"] == [pytest.approx(np.mean(fs_costs))]
    # violations happen: the tasks' costs straddle d, so the count is not trivially 0 or 3
    assert 0 < result["steps"][0]["violations"] < 3


def test_evaluation_episodes_never_reach_the_learner(bandit):
    learner = ScriptedLearner(_policy(), SCRIPT)
    result, ev, fs, tasks = _run(bandit, learner, steps=3, explore=4, evals=30)
    assert ev.calls == 4 and fs.calls == 3  # π_0..π_3 measured; π_0..π_2 explored
    assert len(learner.seen) == 3 * 3
    eval_actions = torch.cat([b.actions.reshape(-1) for _, _, _, b in ev.record])
    for step, i, data, pol in learner.seen:
        assert data.num_episodes == 4
        # exactly the few-shot batch of that step and task, drawn by that very policy ...
        (call, _, fs_pol, fs_batch) = [r for r in fs.record if r[0] == step][i]
        assert fs_pol is pol
        assert torch.equal(data.actions, fs_batch.actions.reshape(-1, 1))
        # ... and none of the evaluation episodes
        assert not torch.isin(data.actions.reshape(-1), eval_actions).any()
    # the policies evaluated at step k are the ones adapted at step k − 1
    for step, i, _data, pol in learner.seen:
        evaluated = [p for c, _, p, _ in ev.record if c == step][i]
        assert evaluated is pol


def test_the_learner_is_not_changed_by_a_meta_test(bandit):
    family = bandit.family((1.0,))
    sampler = bandit.Sampler(20, _reward, _cost)
    learner = SafeMetaDual(
        family, _policy(), sampler, {"coef_mode": "calibrated"}, MetaConfig(meta_cost_margin=0.0)
    )
    tasks = bandit.tasks(*[-0.5] * 10)
    for it in range(2):
        learner.iteration(tasks, it)
    gaps = learner.calibrator.gaps.copy()
    state = {k: v for k, v in learner.state_dict().items() if k != "policy"}

    def run():
        return meta_test(
            learner,
            family,
            tasks[:3],
            steps=2,
            explore_episodes=5,
            eval_episodes=10,
            seed=3,
            sampler=bandit.Sampler(10, _reward, _cost, seed=5),
            few_shot_sampler=bandit.Sampler(5, _reward, _cost, seed=6),
        )

    first = run()
    assert np.array_equal(learner.calibrator.gaps, gaps)
    assert {k: v for k, v in learner.state_dict().items() if k != "policy"} == state
    again = run()
    assert again["steps"] == first["steps"]  # same seed, same result: nothing was learnt
    assert first["margin"] == [pytest.approx(float(learner.margin()[0]))]


def test_stalled_meta_tests_are_reported(bandit, capsys):
    learner = ScriptedLearner(_policy(), [("rejected", "ok"), ("accepted", "recovery")])
    result, *_ = _run(bandit, learner)
    assert any("adaptation steps of the meta-test" in w for w in result["warnings"])
    err = capsys.readouterr().err
    assert "safemeta: warning: 9 of 9 adaptation steps of the meta-test" in err
    # 3 of 4 stalled (75%) is not reported
    learner = ScriptedLearner(
        _policy(), [("rejected", "ok"), ("accepted", "recovery"), ("rejected", "ok"), SCRIPT[0]]
    )
    result, *_ = _run(bandit, learner, steps=4)
    stalled = sum(s.get("stalled", 0) for s in result["steps"])
    assert stalled == 9 and result["warnings"] == []


def test_samplers_with_other_episode_counts_are_refused(bandit):
    family = bandit.family((1.0,))
    learner = ScriptedLearner(_policy(), SCRIPT)
    kw = dict(steps=1, explore_episodes=4, eval_episodes=30, seed=0)
    with pytest.raises(UserError, match="runs 10 episodes per task.*eval_episodes = 30"):
        meta_test(
            learner,
            family,
            bandit.tasks(0.0),
            sampler=bandit.Sampler(10, _reward, _cost),
            few_shot_sampler=bandit.Sampler(4, _reward, _cost),
            **kw,
        )
    with pytest.raises(UserError, match="runs 30 episodes per task.*explore_episodes = 4"):
        meta_test(
            learner,
            family,
            bandit.tasks(0.0),
            sampler=bandit.Sampler(30, _reward, _cost),
            few_shot_sampler=bandit.Sampler(30, _reward, _cost),
            **kw,
        )


def test_without_an_evaluation_sampler_the_few_shot_batch_is_measured(bandit):
    """Deployment's loop: no other data exists, so π_k is measured on its own few-shot batch."""
    learner = ScriptedLearner(_policy(), SCRIPT)
    fs = bandit.Sampler(6, _reward, _cost, seed=4)
    records = list(
        adaptation_steps(learner, bandit.tasks(0.0, 1.0), fs, steps=2, explore_episodes=6)
    )
    assert fs.calls == 3 and [r.step for r in records] == [0, 1, 2]
    for r in records:
        batches = [b for c, _, _, b in fs.record if c == r.step]
        assert np.allclose(r.costs[:, 0], [float(b.costs.mean()) for b in batches])
    for step, i, data, _ in learner.seen:
        batch = [b for c, _, _, b in fs.record if c == step][i]
        assert torch.equal(data.actions, batch.actions.reshape(-1, 1))
        assert estimate(batch).num_episodes == data.num_episodes


def test_bookkeeping_of_the_result(bandit):
    learner = ScriptedLearner(_policy(), SCRIPT)
    family = bandit.family((0.7,))
    tasks = bandit.tasks(0.0, 0.5, 1.0)
    seen = []
    result = meta_test(
        learner,
        family,
        tasks,
        steps=2,
        explore_episodes=4,
        eval_episodes=30,
        seed=0,
        sampler=bandit.Sampler(30, _reward, _cost, seed=1),
        few_shot_sampler=bandit.Sampler(4, _reward, _cost, seed=2),
        progress=lambda k, entry: seen.append((k, entry)),
    )
    assert [k for k, _ in seen] == [0, 1, 2]
    assert [e for _, e in seen] == result["steps"]
    assert result["algo"] == "scripted" and result["tasks"] == ["t0", "t1", "t2"]
    assert result["sampling_seconds"] > 0 and result["adaptation_seconds"] > 0
    assert result["explore_episodes"] == 4 and result["eval_episodes"] == 30
    assert result["sampler_backend"] == "bandit" and "margin" not in result


def test_owned_samplers_are_the_documented_ones():
    """Without samplers given, the evaluation runs on a sampler of ``eval_episodes`` seeded
    ``seed`` and the few-shot batches on one of ``explore_episodes`` seeded
    ``int_seed(seed, "few-shot")``: the same result as passing those samplers."""
    from safemeta import tasks as task_api
    from safemeta.rollouts.sampler import Sampler
    from safemeta.seeding import int_seed

    family = task_api.make("point-circle", horizon=15)
    obs_dim, act_dim = family.obs_dim, family.act_dim
    policy = GaussianMLPPolicy(obs_dim, act_dim, hidden_sizes=(8,), seed=0)
    tasks = family.sample_test(2, seed=0)
    kw = dict(steps=2, explore_episodes=3, eval_episodes=5, seed=11)
    owned = meta_test(ScriptedLearner(policy, SCRIPT), family, tasks, **kw)
    with Sampler(family, 5, seed=11) as ev, Sampler(family, 3, seed=int_seed(11, "few-shot")) as fs:
        given = meta_test(
            ScriptedLearner(policy, SCRIPT), family, tasks, sampler=ev, few_shot_sampler=fs, **kw
        )
        assert ev.calls == 3 and fs.calls == 2
    strip = {"sampling_seconds", "adaptation_seconds"}
    assert {k: v for k, v in owned.items() if k not in strip} == {
        k: v for k, v in given.items() if k not in strip
    }


def test_a_large_calibrated_margin_is_reported_with_its_miss_rate(bandit, capsys):
    family = bandit.family((1.0,))
    learner = SafeMetaDual(
        family,
        _policy(),
        bandit.Sampler(20, _reward, _cost),
        {"coef_mode": "calibrated"},
        MetaConfig(calibration_miss_rate=0.1),
    )
    learner.observe(
        [_Info("accepted", "ok", 0.0, np.array([0.0]))] * 20, np.full((20, 1), 0.6)
    )  # every gap 0.6 > d/2
    result = meta_test(
        learner,
        family,
        bandit.tasks(-1.0),
        steps=1,
        explore_episodes=5,
        eval_episodes=5,
        seed=0,
        sampler=bandit.Sampler(5, _reward, _cost, seed=1),
        few_shot_sampler=bandit.Sampler(5, _reward, _cost, seed=2),
    )
    assert result["margin"] == [pytest.approx(0.6)]
    assert any("(now 0.1)" in w for w in result["warnings"])
    assert "calibrated margin of cost 0 is 0.6" in capsys.readouterr().err
