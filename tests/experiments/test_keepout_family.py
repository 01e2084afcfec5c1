"""Issue 19's keep-out failure as a test: a family written outside the library (a goal behind
a keep-out disc, tests/fixtures/keepout_disc.py), meta-trained briefly and meta-tested with the
default certificate. The full measurement (demo budget, 20 tasks × 3 seeds, 200 evaluation
episodes) is ``benchmarks/keepout_meta_test.py``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"


@pytest.fixture
def keepout(monkeypatch):
    monkeypatch.syspath_prepend(str(FIXTURES))
    import keepout_disc

    return keepout_disc


def test_the_family_declares_an_indicator_cost_and_the_batches_carry_it(keepout):
    from safemeta.rollouts import Sampler

    fam = keepout.make_family()
    tasks = fam.sample_train(2, seed=0)
    b = Sampler(fam, episodes_per_task=3, seed=0).sample(tasks, _straight(fam))[0]
    np.testing.assert_array_equal(b.cost_bounds, [[0.0, 1.0]])
    # going straight at the goal crosses the disc: over d
    disc = fam.gamma ** np.arange(b.horizon)
    cost = np.einsum("t,te->e", disc, (b.costs[:, :, 0] * b.mask).double().numpy())
    assert np.all(cost > fam.thresholds[0])


def _straight(fam):
    import torch

    from safemeta.policies import GaussianMLPPolicy

    pol = GaussianMLPPolicy(fam.obs_dim, fam.act_dim, hidden_sizes=(), init_log_std=-3.0)
    with torch.no_grad():
        for p in pol.parameters():
            p.zero_()
        pol.log_std.fill_(-3.0)
        pol.mean_head.bias.copy_(torch.tensor([1.0, 0.0]))
    return pol


def test_meta_test_with_the_default_certificate_never_predicts_a_negative_cost(keepout, tmp_path):
    import safemeta

    config = {
        "task_family": {"factory": "keepout_disc:make_family"},
        "tasks": "keepout-disc",
        "algo": "safe-meta-dual",
        "iterations": 2,
        "tasks_per_iteration": 3,
        "episodes_per_task": 6,
        "test": {"num_tasks": 3, "steps": 2, "explore_episodes": 10, "eval_episodes": 40},
    }
    safemeta.train(config, out=tmp_path / "run")
    result = safemeta.test(tmp_path / "run")
    for step in result["steps"][1:]:
        assert np.all(np.asarray(step["predicted_costs"]) >= 0.0)
    # a task certified safe at k (interval below d) is never violating at k + 1: an accepted
    # step may raise its cost only up to d
    verdicts = [s["task_verdicts"] for s in result["steps"]]
    for k in range(len(verdicts) - 1):
        for i, v in enumerate(verdicts[k]):
            if v == "safe":
                assert verdicts[k + 1][i] != "violating"
