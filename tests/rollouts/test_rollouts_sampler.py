"""The sampler: shapes, seeding, masks, per-task policies, signal checks, env cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from safemeta.errors import EnvironmentSignalError, UserError
from safemeta.policies import GaussianMLPPolicy
from safemeta.rollouts import Actor, EpisodeBatch, Sampler, SamplerBackend


def policy(seed=0, init_log_std=-0.5):
    return GaussianMLPPolicy(4, 2, hidden_sizes=(8,), init_log_std=init_log_std, seed=seed)


def const_policy(value: float) -> GaussianMLPPolicy:
    """A policy whose mean action is ``value`` in every state (tiny std)."""
    pol = GaussianMLPPolicy(4, 2, hidden_sizes=(8,), init_log_std=-5.0)
    with torch.no_grad():
        pol.mean_head.weight.zero_()
        pol.mean_head.bias.fill_(value)
    return pol


def assert_same(a: list[EpisodeBatch], b: list[EpisodeBatch]):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for f in ("obs", "actions", "log_probs", "rewards", "costs", "mask"):
            assert torch.equal(getattr(x, f), getattr(y, f)), f


def differs(a: list[EpisodeBatch], b: list[EpisodeBatch]) -> bool:
    return any(not torch.equal(x.actions, y.actions) for x, y in zip(a, b))


def test_shapes_dtypes_and_protocols(make_family, toy_tasks):
    fam = make_family(horizon=20)
    sampler = Sampler(fam, episodes_per_task=4, seed=1)
    assert isinstance(sampler, SamplerBackend)
    assert isinstance(policy(), Actor)
    batches = sampler.sample(toy_tasks, policy())
    assert len(batches) == 3
    for i, (b, task) in enumerate(zip(batches, toy_tasks)):
        assert b.obs.shape == (20, 4, 4) and b.obs.dtype == torch.float32
        assert b.actions.shape == (20, 4, 2) and b.actions.dtype == torch.float32
        assert b.log_probs.shape == (20, 4) and b.log_probs.dtype == torch.float32
        assert b.rewards.shape == (20, 4) and b.rewards.dtype == torch.float64
        assert b.costs.shape == (20, 4, 2) and b.costs.dtype == torch.float64
        assert b.mask.shape == (20, 4) and bool((b.mask == 1).all())
        assert (b.task_index, b.task_id, b.task) == (i, task.task_id, task)
        assert b.gamma == fam.gamma and b.horizon == 20 and b.num_episodes == 4
        assert b.num_steps == 80 and b.num_costs == 2
        # observations carry the task's goal: the right task ran in the right copies
        assert np.allclose(b.obs[:, :, 2].numpy(), task.goal_x)
        assert np.allclose(b.obs[:, :, 3].numpy(), task.goal_y)


def test_log_probs_match_policy_and_actions_are_unclipped(make_family, toy_tasks):
    fam = make_family(horizon=15)
    pol = policy(init_log_std=1.0)  # σ ≈ 2.7: many samples fall outside [-1, 1]
    b = Sampler(fam, 5, seed=3).sample(toy_tasks, pol)
    for batch in b:
        flat_obs, flat_act = batch.flat(batch.obs), batch.flat(batch.actions)
        with torch.no_grad():
            expected = pol.log_prob(flat_obs, flat_act)
        assert torch.allclose(batch.flat(batch.log_probs), expected, atol=1e-4)
    assert max(float(x.actions.abs().max()) for x in b) > 1.5
    env = fam.envs[-1]
    sent = np.stack(env.actions_seen)  # (T, N, act_dim) as the env received them
    stored = torch.cat([x.actions for x in b], dim=1).numpy()
    assert np.array_equal(sent.astype(np.float32), stored)


def test_same_seed_same_batches_and_different_seeds_differ(make_family, toy_tasks):
    fam = make_family(horizon=10)
    pol = policy()
    s1, s2, s3 = Sampler(fam, 3, seed=7), Sampler(fam, 3, seed=7), Sampler(fam, 3, seed=8)
    a1, a2, a3 = s1.sample(toy_tasks, pol), s2.sample(toy_tasks, pol), s3.sample(toy_tasks, pol)
    assert_same(a1, a2)
    assert differs(a1, a3)
    # the next call of the same sampler draws new randomness (initial states and actions)
    b1 = s1.sample(toy_tasks, pol)
    assert differs(a1, b1)
    assert not torch.equal(a1[0].obs[0], b1[0].obs[0])


def test_explicit_seed_and_state_dict(make_family, toy_tasks):
    fam = make_family(horizon=10)
    pol = policy()
    s = Sampler(fam, 2, seed=0)
    x = s.sample(toy_tasks, pol, seed=42)
    assert s.calls == 0  # an explicit seed does not advance the stream
    y = Sampler(fam, 2, seed=99).sample(toy_tasks, pol, seed=42)
    assert_same(x, y)
    s.sample(toy_tasks, pol)
    state = s.state_dict()
    assert state == {"seed": 0, "calls": 1}
    nxt = s.sample(toy_tasks, pol)
    other = Sampler(fam, 2, seed=5)
    other.load_state_dict(state)
    assert_same(nxt, other.sample(toy_tasks, pol))
    with pytest.raises(UserError):
        other.load_state_dict({"seed": 1})


def test_batches_do_not_depend_on_policy_grouping(make_family, toy_tasks):
    """Per-task noise streams: task i's batch is the same whether its policy is shared or not."""
    fam = make_family(horizon=10)
    pol = policy()
    shared = Sampler(fam, 3, seed=0).sample(toy_tasks, pol)
    separate = Sampler(fam, 3, seed=0).sample(toy_tasks, [pol.clone() for _ in toy_tasks])
    for x, y in zip(shared, separate):
        assert torch.allclose(x.actions, y.actions, atol=1e-6)


def test_deterministic_uses_mean_action(make_family, toy_tasks):
    fam = make_family(horizon=8)
    pol = policy(seed=4)
    for b in Sampler(fam, 3, seed=0).sample(toy_tasks, pol, deterministic=True):
        with torch.no_grad():
            mean, log_std = pol(b.flat(b.obs))
            expected_lp = pol.log_prob(b.flat(b.obs), mean)
        assert torch.allclose(b.flat(b.actions), mean, atol=1e-6)
        assert torch.allclose(b.flat(b.log_probs), expected_lp, atol=1e-5)


def test_per_task_policies_act_on_their_tasks(make_family, toy_tasks):
    fam = make_family(horizon=6)
    calls = {"A": 0, "B": 0}

    class Counting:
        def __init__(self, inner, name):
            self.inner, self.name = inner, name

        def act(self, obs, noise):
            calls[self.name] += 1
            return self.inner.act(obs, noise)

    a, b = Counting(const_policy(0.5), "A"), Counting(const_policy(-0.5), "B")
    batches = Sampler(fam, 3, seed=0).sample(toy_tasks, [a, b, a])
    assert torch.allclose(batches[0].actions, torch.tensor(0.5), atol=0.05)
    assert torch.allclose(batches[1].actions, torch.tensor(-0.5), atol=0.05)
    assert torch.allclose(batches[2].actions, torch.tensor(0.5), atol=0.05)
    assert calls == {"A": 6, "B": 6}  # one forward per distinct policy per step


def test_mask_and_zeros_after_termination(make_family, toy):
    fam = make_family(horizon=12)
    tasks = [toy.ToyTask(task_id="a", terminate_after=3), toy.ToyTask(task_id="b")]
    batches = Sampler(fam, 4, seed=0).sample(tasks, policy())
    b = batches[0]
    t = torch.arange(12)[:, None]
    expected = (t < 3 + torch.arange(4)[None, :]).float()  # copy e lives 3 + e steps
    assert torch.equal(b.mask, expected)
    dead = b.mask == 0
    assert torch.all(b.rewards[dead] == 0) and torch.all(b.costs[dead] == 0)
    assert torch.all(b.obs[dead] == 0) and not torch.any(b.rewards == toy.DEAD_VALUE)
    assert b.num_steps == 3 + 4 + 5 + 6
    assert torch.equal(b.episode_lengths, torch.tensor([3, 4, 5, 6]))
    assert bool((batches[1].mask == 1).all())  # the other task ran the whole horizon
    # episode returns sum the alive steps only
    g = fam.gamma
    w = g ** torch.arange(12, dtype=torch.float64)
    manual = [(w[:n] * b.rewards[:n, e]).sum() for e, n in enumerate([3, 4, 5, 6])]
    assert torch.allclose(b.episode_rewards(), torch.stack(manual))


def test_all_terminated_stops_early(make_family, toy):
    fam = make_family(horizon=50)
    b = Sampler(fam, 2, seed=0).sample([toy.ToyTask(terminate_after=2)], policy())[0]
    assert len(fam.envs[-1].actions_seen) == 3  # stepped until the last copy ended
    assert b.mask.shape == (50, 2) and b.num_steps == 2 + 3


@pytest.mark.parametrize(
    "signal, name",
    [("reward", "reward"), ("cost", "cost 'energy'"), ("observation", "observation")],
)
def test_non_finite_signal_raises_naming_task_step_signal(make_family, toy, signal, name):
    fam = make_family(horizon=10)
    tasks = [
        toy.ToyTask(task_id="fine"),
        toy.ToyTask(task_id="broken-7", nan_step=5, nan_signal=signal, nan_copy=1),
    ]
    with pytest.raises(EnvironmentSignalError) as info:
        Sampler(fam, 3, seed=0).sample(tasks, policy())
    msg = str(info.value)
    assert "broken-7" in msg and "step 5" in msg and name in msg
    err = info.value
    assert (err.task_id, err.task_index, err.step, err.signal, err.episode) == (
        "broken-7",
        1,
        5,
        signal,
        1,
    )


def test_non_finite_signal_of_finished_copy_is_ignored(make_family, toy):
    fam = make_family(horizon=10)
    task = toy.ToyTask(task_id="t", terminate_after=2, nan_step=6, nan_copy=0)
    b = Sampler(fam, 2, seed=0).sample([task], policy())[0]
    assert torch.isfinite(b.rewards).all()


def test_env_cache_reuses_and_evicts(make_family, toy_tasks):
    fam = make_family(horizon=5)
    pol = policy()
    s = Sampler(fam, 2, seed=0, env_cache_size=1)
    s.sample(toy_tasks, pol)
    s.sample(toy_tasks, pol)
    s.sample(list(toy_tasks), pol)  # equal tasks in a new list: same key
    assert fam.builds == 1
    first = fam.envs[-1]
    s.sample(toy_tasks[:2], pol)
    assert fam.builds == 2 and first.closed
    s.close()
    assert fam.envs[-1].closed
    fresh = make_family(horizon=5)
    s0 = Sampler(fresh, 2, seed=0, env_cache_size=0)
    s0.sample(toy_tasks, pol)
    s0.sample(toy_tasks, pol)
    assert fresh.builds == 2


def test_cached_env_gives_same_batches_as_fresh_env(make_family, toy_tasks):
    fam = make_family(horizon=8)
    pol = policy()
    s = Sampler(fam, 2, seed=0)
    s.sample(toy_tasks, pol)
    again = s.sample(toy_tasks, pol, seed=11)
    fresh = Sampler(make_family(horizon=8), 2, seed=0).sample(toy_tasks, pol, seed=11)
    assert_same(again, fresh)


def test_concat_env_path(make_family, toy_tasks):
    fam = make_family(horizon=7, native_batch=False)
    pol = policy()
    a = Sampler(fam, 3, seed=2).sample(toy_tasks, pol)
    b = Sampler(make_family(horizon=7, native_batch=False), 3, seed=2).sample(toy_tasks, pol)
    assert_same(a, b)
    assert a[1].obs.shape == (7, 3, 4)
    assert np.allclose(a[1].obs[:, :, 2].numpy(), toy_tasks[1].goal_x)


def test_user_errors(make_family, toy_tasks):
    fam = make_family()
    s = Sampler(fam, 2, seed=0)
    with pytest.raises(UserError, match="2 policies for 3 tasks"):
        s.sample(toy_tasks, [policy(), policy()])
    with pytest.raises(UserError, match="at least one task"):
        s.sample([], policy())
    with pytest.raises(UserError, match="obs_dim"):
        s.sample(toy_tasks, GaussianMLPPolicy(3, 2))
    with pytest.raises(UserError):
        Sampler(fam, 0)
    with pytest.raises(UserError):
        s.sample(toy_tasks, policy(), seed=-1)


def test_timings_recorded(make_family, toy_tasks):
    s = Sampler(make_family(horizon=10), 2, seed=0)
    s.sample(toy_tasks, policy())
    t = s.last_timings
    for key in ("sampling_seconds", "policy_seconds", "env_seconds"):
        assert t[key] > 0
    assert t["policy_seconds"] + t["env_seconds"] <= t["sampling_seconds"]
    assert t["agent_steps"] == 3 * 2 * 10


def test_no_global_rng_use(make_family, toy_tasks):
    state = torch.get_rng_state()
    np_state = np.random.get_state()[1].copy()  # noqa: NPY002 (checks it is untouched)
    Sampler(make_family(horizon=5), 2, seed=0).sample(toy_tasks, policy())
    assert torch.equal(state, torch.get_rng_state())
    assert np.array_equal(np_state, np.random.get_state()[1])  # noqa: NPY002


def test_point_circle_smoke():
    from safemeta import tasks

    if "point-circle" not in tasks.registered():
        pytest.skip("point-circle is not registered")
    fam = tasks.make("point-circle", horizon=20)
    pol = GaussianMLPPolicy(fam.obs_dim, fam.act_dim)
    batches = Sampler(fam, 2, seed=0).sample(fam.sample_train(2, seed=0), pol)
    assert [b.obs.shape for b in batches] == [(20, 2, fam.obs_dim)] * 2
    assert all(torch.isfinite(b.rewards).all() for b in batches)


def test_dataclass_is_frozen(make_family, toy_tasks):
    b = Sampler(make_family(horizon=3), 1, seed=0).sample(toy_tasks, policy())[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        b.task_id = "x"


def test_each_task_and_episode_gets_its_own_noise(make_family, toy_tasks):
    fam = make_family(horizon=5)
    task = toy_tasks[0]
    pol = const_policy(0.0)  # actions = σ·ε exactly, whatever the state
    a, b = Sampler(fam, 3, seed=0).sample([task, task], pol)
    assert not torch.equal(a.actions, b.actions)
    assert not torch.equal(a.actions[:, 0], a.actions[:, 1])


def test_stacked_fast_path_matches_per_policy_forwards(make_family, toy_tasks, monkeypatch):
    fam = make_family(horizon=9)
    pols = [policy(seed=k, init_log_std=-0.3 * k) for k in range(3)]
    pols[1] = pols[2]  # a repeated policy is fine for the stacked path too

    class Plain:  # the same policies without stack_actors: one forward per distinct policy
        def __init__(self, inner):
            self.inner = inner

        def act(self, obs, noise):
            return self.inner.act(obs, noise)

    wrapped = {id(p): Plain(p) for p in pols}
    stacked_calls = []
    original = GaussianMLPPolicy.stack_actors.__func__

    def spy(cls, ps):
        stacked_calls.append(len(ps))
        return original(cls, ps)

    monkeypatch.setattr(GaussianMLPPolicy, "stack_actors", classmethod(spy))
    fast = Sampler(fam, 4, seed=0).sample(toy_tasks, pols)
    slow = Sampler(fam, 4, seed=0).sample(toy_tasks, [wrapped[id(p)] for p in pols])
    assert stacked_calls == [3]
    for a, b in zip(fast, slow):
        assert torch.allclose(a.actions, b.actions, atol=1e-5)
        assert torch.allclose(a.log_probs, b.log_probs, atol=1e-5)
        assert torch.allclose(a.obs, b.obs, atol=1e-5)


def test_env_cannot_modify_stored_actions(make_family, toy_tasks, toy):
    fam = make_family(horizon=4)

    class InPlaceClip(toy.ToyVecEnv):
        def step(self, actions):
            np.clip(actions, -0.1, 0.1, out=actions)
            return super().step(actions)

    def build(tasks, envs_per_task, seed=None):
        return InPlaceClip([t for t in tasks for _ in range(envs_per_task)], envs_per_task, 4)

    fam.make_batch_env = build
    b = Sampler(fam, 3, seed=0).sample(toy_tasks, policy(init_log_std=1.0))
    assert max(float(x.actions.abs().max()) for x in b) > 0.5
