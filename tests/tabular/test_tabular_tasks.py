"""Tabular task families: seeding, splits, the grid world's structure."""

from __future__ import annotations

import numpy as np
import pytest

from safemeta.errors import UserError
from safemeta.tabular import (
    GridWorldFamily,
    RandomCMDPFamily,
    evaluate,
    evaluate_logits,
    grid_world,
)


def _same(a, b):
    return all(
        np.array_equal(getattr(a, k), getattr(b, k))
        for k in ("transitions", "reward", "costs", "initial", "thresholds")
    )


@pytest.mark.parametrize("family", [RandomCMDPFamily(), GridWorldFamily()])
def test_samplers_are_seeded_with_separate_streams(family):
    train = family.sample_train(4, seed=3)
    assert all(_same(a, b) for a, b in zip(train, family.sample_train(4, seed=3)))
    assert all(_same(a, b) for a, b in zip(train[:2], family.sample_train(2, seed=3)))
    # (the grid has few distinct tasks, so single tasks may coincide, whole samples do not)
    test = family.sample_test(4, seed=3)
    assert not all(_same(a, b) for a, b in zip(train, test))
    other = family.sample_train(4, seed=4)
    assert not all(_same(a, b) for a, b in zip(train, other))


def test_samplers_reject_bad_counts_and_splits():
    with pytest.raises(UserError, match="non-negative integer"):
        RandomCMDPFamily().sample_train(-1, 0)
    with pytest.raises(UserError, match="split must be one of"):
        GridWorldFamily().sample_tasks(2, 0, split="validation")


def test_random_family_thresholds_are_a_slack_above_the_start():
    family = RandomCMDPFamily(n_costs=2, threshold_slack=0.02)
    for inst in family.sample_instances(5, seed=1):
        cost = evaluate_logits(inst.cmdp, inst.start_logits).cost_returns
        assert np.allclose(inst.cmdp.thresholds, 1.02 * cost)
        assert 2 <= inst.cmdp.n_states <= 6 and 2 <= inst.cmdp.n_actions <= 4
        assert inst.cmdp.initial.min() >= 0.1 / inst.cmdp.n_states - 1e-15


def test_grid_world_dynamics_and_signals():
    cmdp = grid_world(3, goal=(2, 2), hazards=[(1, 1)], slip=0.0, gamma=0.9, initial_spread=0.5)
    assert cmdp.transitions.shape == (9, 4, 9)
    # deterministic moves: right from (0, 0) is (0, 1); up from (0, 0) bumps into the border
    assert cmdp.transitions[0, 1, 1] == 1.0 and cmdp.transitions[0, 0, 0] == 1.0
    # the goal pays 1 and restarts from ρ
    assert np.all(cmdp.reward[8] == 1.0) and np.allclose(cmdp.transitions[8, 2], cmdp.initial)
    assert cmdp.reward.sum() == 4.0
    assert np.all(cmdp.costs[0, 4] == 1.0) and cmdp.costs.sum() == 4.0
    assert cmdp.initial[0] == pytest.approx(0.5 + 0.5 / 9)
    slippery = grid_world(3, goal=(2, 2), hazards=[], slip=0.2)
    assert slippery.transitions[4, 1, 5] == pytest.approx(0.8)  # right from the centre
    assert slippery.transitions[4, 1, 1] == pytest.approx(0.1)  # slips up
    assert slippery.transitions[4, 1, 7] == pytest.approx(0.1)  # slips down


def test_grid_world_validation():
    with pytest.raises(UserError, match="outside the 3x3 grid"):
        grid_world(3, goal=(3, 0), hazards=[])
    with pytest.raises(UserError, match="cannot be a hazard"):
        grid_world(3, goal=(1, 1), hazards=[(1, 1)])
    with pytest.raises(UserError, match="slip must be in"):
        grid_world(3, goal=(2, 2), hazards=[], slip=1.0)
    with pytest.raises(UserError, match="n_hazards must be in"):
        GridWorldFamily(size=4, n_hazards=9)


def test_grid_family_structure():
    family = GridWorldFamily()
    tasks = family.sample_tasks(20, seed=0)
    interior = {(r, c) for r in (1, 2) for c in (1, 2)}
    goals = {t.goal for t in tasks}
    assert len(goals) > 1  # goals vary per task
    assert len({t.hazards for t in tasks}) > 1  # hazards vary per task
    for t in tasks:
        assert set(t.hazards) <= interior and t.goal not in interior
        # the threshold is budget × the uniform policy's cost
        uniform = np.full((16, 4), 0.25)
        assert t.cmdp.thresholds[0] == pytest.approx(
            1.2 * evaluate(t.cmdp, uniform).cost_returns[0]
        )
