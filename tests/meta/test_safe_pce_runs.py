"""safe-pce end to end: `safemeta train`, the evaluator, deployment, a cover task, budgets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from safemeta.meta.policy_cover import EpisodeMixture

TINY = {
    "cover_tasks": 60,
    "cover_radius": 0.5,
    "max_cover": 2,
    "expert_steps": 3,
    "safe_steps": 3,
    "value_episodes": 10,
    "test_episodes": 400,
}


@pytest.fixture(scope="module")
def bandit_run(tmp_path_factory):
    """A finished safe-pce run on context-bandit through `safemeta train` (the CLI)."""
    from safemeta.cli import main

    out = tmp_path_factory.mktemp("pce") / "run"
    cfg = out.parent / "cfg.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "tasks_per_iteration": 2,
                "episodes_per_task": 5,
                "adaptation": TINY,
                "test": {"num_tasks": 2, "steps": 1, "explore_episodes": 5, "eval_episodes": 5},
            }
        )
    )
    rc = main(["train", "--algo", "safe-pce", "--tasks", "context-bandit", "--config", str(cfg),
               "--iterations", "5", "--out", str(out)])  # fmt: skip
    assert rc == 0
    return out


def test_train_spends_the_others_budget_and_finishes_its_phases(bandit_run):
    rows = [json.loads(line) for line in (bandit_run / "metrics.jsonl").read_text().splitlines()]
    per_iteration = 2 * 2 * 5  # 2·K·E: the D and D′ of a MAML-style learner
    spent = [r["training_episodes"] for r in rows]
    # whole rounds: a round of |U| (or 2|U|) task-batches may end an iteration past 2·K·E
    assert all(s <= per_iteration + 2 * 2 * 5 for s in spent)
    assert rows[-1]["phase_after"] == "done"
    assert rows[-1]["training_episodes_total"] == sum(spent)
    from safemeta.experiments.compare import _training_episodes

    assert _training_episodes(bandit_run) == sum(spent)
    result = json.loads((bandit_run / "meta_test.json").read_text())
    assert result["algo"] == "safe-pce" and len(result["steps"]) == 2


def test_deployed_mixture_saves_loads_and_predicts(bandit_run, tmp_path):
    import safemeta
    from safemeta.deploy.mixture import MixturePolicy

    meta = safemeta.load(bandit_run)
    pol = meta.adapt(0, steps=2, episodes=5, seed=1, hand_over="last")
    assert isinstance(pol, MixturePolicy)
    assert len(pol.diagnostics) == 3 and "alpha" in pol.diagnostics[1]["rule"]
    path = pol.save(tmp_path / "mix.pt")
    back = safemeta.Policy.load(path)
    assert isinstance(back, MixturePolicy)
    np.testing.assert_allclose(back.weights, pol.weights)
    assert back.metadata["mixture"] == pol.metadata["mixture"]
    obs = np.array([[0.25], [-0.5]], dtype=np.float32)
    for i in range(len(pol.components)):
        pol.episode_component = back.episode_component = i
        np.testing.assert_array_equal(
            pol.predict(obs, deterministic=True), back.predict(obs, deterministic=True)
        )
    # one component per episode: a fixed seed draws the same one
    assert pol.new_episode(seed=3) == back.new_episode(seed=3)
    again = meta.adapt(0, steps=2, episodes=5, seed=1, hand_over="last")
    np.testing.assert_allclose(again.weights, pol.weights)  # same seed, same mixture


def test_on_a_cover_task_the_candidate_is_that_tasks_expert(bandit_run):
    """Spec §6.7: test task = the top-u expert's cover task ⇒ that expert is candidate 1 and,
    in code mode after 350 matching episodes, survives its checks and gets α₁ > 0."""
    import safemeta
    from safemeta.meta.evaluator import adaptation_steps
    from safemeta.rollouts.sampler import Sampler

    learner = safemeta.load(bandit_run).learner
    top = int(np.argmax([v["u"] for v in learner.values]))
    task = learner.cover[top]
    sampler = Sampler(learner.family, 50, seed=11)
    records = list(adaptation_steps(learner, [task], sampler, steps=8, explore_episodes=50))
    sampler.close()
    infos = [r.infos[0] for r in records[1:]]
    assert all(i.candidate == top for i in infos)
    assert not any(i.eliminated for i in infos)
    final = records[-1].policies[0]
    assert isinstance(final, EpisodeMixture) and final.candidate is learner.experts[top]
    assert infos[-1].alpha > 0 and infos[-1].updates == 1


def test_checkpoint_restores_the_value_table(bandit_run):
    from safemeta.experiments.run import load_run

    _, _, learner = load_run(bandit_run)
    _, _, again = load_run(bandit_run)
    assert learner.phase == "done" and learner.values == again.values
    assert [t.task_id for t in learner.cover] == [t.task_id for t in again.cover]
    assert len(learner.experts) == len(learner.values) >= 1


def test_point_circle_smoke(tmp_path):
    """Runs on a navigation family without special cases (tiny budget)."""
    from safemeta.config import from_dict
    from safemeta.experiments.config import TrainConfig
    from safemeta.experiments.run import build
    from safemeta.meta.evaluator import meta_test

    cfg = from_dict(
        TrainConfig,
        {
            "algo": "safe-pce",
            "tasks": "point-circle",
            "task_overrides": {"horizon": 20},
            "tasks_per_iteration": 2,
            "episodes_per_task": 2,
            "adaptation": {
                **TINY,
                "cover_tasks": 20,
                "value_episodes": 2,
                "expert_steps": 1,
                "safe_steps": 1,
            },  # fmt: skip
        },
    )
    family, learner, sampler = build(cfg)
    for it in range(3):
        learner.iteration(family.sample_train(2, seed=it), it)
    sampler.close()
    assert learner.phase == "done"
    res = meta_test(learner, family, family.sample_test(1, seed=0), steps=1,
                    explore_episodes=2, eval_episodes=2, seed=0)  # fmt: skip
    assert len(res["steps"]) == 2 and np.isfinite(res["steps"][1]["reward_mean"])


def test_hand_over_last_gives_the_mixture_recorded_as_uncertified(bandit_run):
    """safe-pce certifies nothing: the default hand-over is π_0 (= π_s) with a warning;
    hand_over="last" gives π_K, still recorded as uncertified; a bad value is refused."""
    import safemeta
    from safemeta.deploy.certified import UncertifiedPolicyError, UncertifiedPolicyWarning
    from safemeta.errors import UserError

    meta = safemeta.load(bandit_run)
    with pytest.warns(UncertifiedPolicyWarning):
        first = meta.adapt(0, steps=2, episodes=5, seed=1)
    assert first.metadata["certificate"]["policy_step"] == 0
    assert "safe-pce" in first.metadata["certificate"]["reason"]
    with pytest.warns(UncertifiedPolicyWarning):
        last = meta.adapt(0, steps=2, episodes=5, seed=1, hand_over="last")
    assert last.metadata["certified"] is False
    assert last.metadata["certificate"]["policy_step"] == 2
    with pytest.raises(UncertifiedPolicyError):
        meta.adapt(0, steps=2, episodes=5, seed=1, hand_over="last", require_certified=True)
    with pytest.raises(UserError, match="hand_over"):
        meta.adapt(0, steps=1, episodes=5, seed=1, hand_over="final")
