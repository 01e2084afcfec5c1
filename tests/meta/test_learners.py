"""The baseline meta-learners behind the registry: one iteration each, checkpoints, meta-test."""

from __future__ import annotations

import io
import types

import numpy as np
import pytest
import torch

from safemeta.errors import ConfigError, UserError
from safemeta.experiments.config import TrainConfig
from safemeta.experiments.run import build
from safemeta.meta.base import get_learner, learners
from safemeta.meta.evaluator import meta_test
from safemeta.meta.meta_crpo import MetaCRPO
from safemeta.policies.gaussian import GaussianMLPPolicy
from safemeta.policies.params import flat_params

BASELINES = {"maml": "pg", "meta-cpo": "cpo", "meta-crpo": "crpo"}


def _config(algo, **over):
    from safemeta.config import from_dict

    data = {
        "algo": algo,
        "tasks": "point-circle",
        "task_overrides": {"horizon": 30},
        "tasks_per_iteration": 2,
        "episodes_per_task": 3,
        "policy": {"hidden_sizes": [16]},
        **over,
    }
    return from_dict(TrainConfig, data)


def test_registry_and_rule_names():
    assert set(BASELINES) | {"safe-meta-dual"} <= set(learners())
    for algo, rule in BASELINES.items():
        assert get_learner(algo).rule_name == rule
    # the adaptation section is validated against the learner's rule config
    assert _config("maml", adaptation={"lr": 0.2, "penalty": 1.0}).rule_config().penalty == 1.0
    with pytest.raises(ConfigError, match="adaptation"):
        _config("maml", adaptation={"coef_mode": "tuned"}).rule_config()
    with pytest.raises(ConfigError, match="adaptation"):
        _config("meta-cpo", adaptation={"max_kl": -1.0}).rule_config()


@pytest.mark.parametrize("algo", sorted(BASELINES))
def test_iteration_checkpoint_and_meta_test(algo):
    config = _config(algo)
    family, learner, sampler = build(config)
    phi0 = flat_params(learner.policy)
    tasks = family.sample_train(2, seed=0)
    m = learner.iteration(tasks, 0)
    for key in ("branch", "meta_reward_mean", "adapted_reward_mean", "meta_cost_max"):
        assert key in m
    assert all(isinstance(m[k], float) for k in m if k.endswith("_seconds"))
    assert m["iteration_seconds"] > 0
    assert not torch.equal(phi0, flat_params(learner.policy)), "the meta-policy did not move"

    buf = io.BytesIO()
    torch.save(learner.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    _, fresh, _ = build(config)
    fresh.load_state_dict(state)
    assert torch.equal(flat_params(fresh.policy), flat_params(learner.policy))

    result = meta_test(
        learner,
        family,
        family.sample_test(2, seed=1),
        steps=2,
        explore_episodes=2,
        eval_episodes=3,
        seed=0,
    )
    assert [s["step"] for s in result["steps"]] == [0, 1, 2]
    assert result["steps"][1]["kl"] > 0
    assert len(result["steps"][1]["predicted_costs"]) == 2
    sampler.close()


def test_meta_crpo_moves_initialisation_toward_task_solutions():
    family = types.SimpleNamespace(thresholds=np.array([1.0]), num_costs=1)
    policy = GaussianMLPPolicy(3, 1, hidden_sizes=(8,), seed=0)
    obs = torch.randn(500, 3, generator=torch.Generator().manual_seed(0))
    datas = [types.SimpleNamespace(obs=obs), types.SimpleNamespace(obs=obs)]
    solutions = []
    for shift in (0.3, 0.5):
        s = policy.clone()
        with torch.no_grad():
            s.mean_head.bias.add_(shift)
        solutions.append(s)

    def mean_shift(p):
        with torch.no_grad():
            return float((p(obs)[0] - policy(obs)[0]).mean())

    for distance in ("kl", "parameters"):
        learner = MetaCRPO(family, policy.clone(), None, distance=distance)
        learner.meta.max_kl = 0.5
        before = mean_shift(learner.policy)
        step = learner._move_toward(solutions, datas)
        after = mean_shift(learner.policy)
        assert before == pytest.approx(0.0, abs=1e-7)
        assert 0.2 < after < 0.55, (distance, step)
    # the parameter distance with the full step lands exactly on the mean of the solutions
    learner = MetaCRPO(family, policy.clone(), None, distance="parameters")
    learner.meta.max_kl = 10.0
    learner._move_toward(solutions, datas)
    mean = (flat_params(solutions[0]) + flat_params(solutions[1])) / 2
    torch.testing.assert_close(flat_params(learner.policy), mean)
    # a tight trust region shortens the step
    learner = MetaCRPO(family, policy.clone(), None, distance="parameters")
    learner.meta.max_kl = 1e-3
    rec = learner._move_toward(solutions, datas)
    assert 0 < rec["step_fraction"] < 1 and rec["kl"] <= 1e-3
    with pytest.raises(UserError, match="distance"):
        MetaCRPO(family, policy.clone(), None, distance="cosine")


def test_meta_cpo_task_margin_is_the_task_conformal_quantile_of_safe_meta_dual():
    """meta-cpo's mean-cost limit is lowered by the task-conformal margin: max − mean of the
    point estimates (the `any` rule) until 39 scores are known, then the quantile (rank
    ⌈(n+1)·0.975⌉) of U_k − mean_{k'≠k} Ĵ_k, U_k each task's t-bound (by hand here); 0 for
    the other rules; the scores survive a checkpoint."""
    from scipy.stats import t as student_t

    from safemeta.meta.base import MetaConfig
    from safemeta.meta.meta_cpo import MetaCPO

    family, base, _ = build(_config("meta-cpo"))
    learner = MetaCPO(family, base.policy, None, None, MetaConfig(violation_rule="task-conformal"))
    rng = np.random.default_rng(0)
    scores = []
    for it in range(5):
        eps = [rng.normal(3.0 + k, 1.0, size=(6, 1)) for k in range(10)]
        datas = [
            types.SimpleNamespace(
                cost_returns=torch.as_tensor(e.mean(0)), episode_costs=torch.as_tensor(e)
            )
            for e in eps
        ]
        c = np.array([e.mean() for e in eps])
        u = np.array([e.mean() + student_t.ppf(0.975, 5) * e.std(ddof=1) / 6**0.5 for e in eps])
        scores.extend((u - (c.sum() - c) / 9).tolist())
        m = learner.task_margin(datas)
        if it < 3:
            assert m == pytest.approx([c.max() - c.mean()])
        else:
            s = np.sort(scores)
            assert m == pytest.approx([s[int(np.ceil((len(s) + 1) * 0.975)) - 1]])
    fresh = MetaCPO(family, base.policy, None, None, MetaConfig(violation_rule="task-conformal"))
    fresh.load_state_dict(learner.state_dict())
    assert np.array_equal(fresh.task_calibrator.gaps, learner.task_calibrator.gaps)
    other = MetaCPO(family, base.policy, None, None, MetaConfig(violation_rule="any"))
    assert np.array_equal(other.task_margin(datas), [0.0])
