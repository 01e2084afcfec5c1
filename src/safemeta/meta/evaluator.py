"""The meta-test evaluator, shared by every algorithm: explore → adapt → evaluate, K times.

For each held-out test task, π_0 = π_φ (the meta-policy). At every step k = 0..K the evaluator
runs π_k for ``eval_episodes`` episodes (the *stochastic* policy, as it explores), measures its
mean discounted reward and costs on the task, and — for k < K — adapts π_k to π_{k+1} from the
first ``explore_episodes`` of those episodes (the few-shot batch) with the algorithm's rule.
All test tasks run at once through the shared sampler.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.rollouts.estimate import estimate


def _subset(batch, episodes: int):
    """The first ``episodes`` episodes of an EpisodeBatch (the exploration batch)."""
    import dataclasses

    fields = {}
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        if hasattr(v, "shape") and getattr(v, "dim", lambda: 0)() >= 2:
            fields[f.name] = v[:, :episodes]
        else:
            fields[f.name] = v
    return type(batch)(**fields)


@dataclasses.dataclass
class AdaptationStep:
    """What :func:`adaptation_steps` yields at step k (K tasks, p costs).

    Attributes:
        step: k.
        policies: π_k of every task.
        batches: the episodes of π_k on every task (one ``EpisodeBatch`` each).
        rewards: mean discounted reward of π_k per task, ``(K,)``.
        costs: mean discounted cost of π_k per task, ``(K, p)``.
        infos: the rule's diagnostics of the step that made π_k from π_{k−1} (empty at k = 0).
        kls: ``info.kl`` of those steps, ``(K,)`` (zeros at k = 0).
        sampling_seconds, adaptation_seconds: totals so far.
    """

    step: int
    policies: list
    batches: list
    rewards: np.ndarray
    costs: np.ndarray
    infos: list
    kls: np.ndarray
    sampling_seconds: float
    adaptation_seconds: float


def adaptation_steps(
    learner,
    tasks,
    sampler,
    *,
    steps: int,
    explore_episodes: int,
    gae_lambda: float = 0.95,
    critic: str = "linear",
    policies=None,
) -> Iterator[AdaptationStep]:
    """The one adaptation loop: explore → adapt, K times, yielding every π_k (k = 0..K).

    At step k the sampler runs π_k on every task; the batch is measured (mean discounted reward
    and costs per task), then — for k < K — the first ``explore_episodes`` episodes (the few-shot
    batch) go through the shared estimator into ``learner.adapt(policies, datas, state)``, the
    rule ``state`` carried from step to step. π_0 is a clone of ``learner.policy`` (or
    ``policies``). The meta-test (:func:`meta_test`) and deployment
    (:meth:`safemeta.deploy.MetaPolicy.adapt`) both run this loop.
    """
    policies = [learner.policy.clone() for _ in tasks] if policies is None else list(policies)
    state = None
    kls = np.zeros(len(tasks))
    adapt_info: list = []
    sampling_seconds = adapt_seconds = 0.0
    for k in range(steps + 1):
        t = time.perf_counter()
        batches = sampler.sample(tasks, policies)
        sampling_seconds += time.perf_counter() - t
        gammas = [getattr(b, "gamma", None) for b in batches]
        rewards = np.array([float(b.episode_rewards(g).mean()) for b, g in zip(batches, gammas)])
        costs = np.stack(
            [b.episode_costs(g).mean(0).double().numpy() for b, g in zip(batches, gammas)]
        )
        if adapt_info and hasattr(learner, "observe"):
            # §2.4: the margin is re-checked as new batches arrive (predicted vs measured cost).
            learner.observe(adapt_info, costs)
        yield AdaptationStep(
            k,
            list(policies),
            batches,
            rewards,
            costs,
            list(adapt_info),
            kls.copy(),
            sampling_seconds,
            adapt_seconds,
        )
        if k == steps:
            break
        t = time.perf_counter()
        datas = [
            estimate(_subset(b, explore_episodes), lam=gae_lambda, critic=critic) for b in batches
        ]
        new_policies, adapt_info, state = learner.adapt(policies, datas, state)
        kls = np.array([float(getattr(i, "kl", np.nan)) for i in adapt_info])
        policies = new_policies
        adapt_seconds += time.perf_counter() - t


def meta_test(
    learner,
    family,
    tasks,
    *,
    steps: int,
    explore_episodes: int,
    eval_episodes: int,
    seed: int,
    gae_lambda: float = 0.95,
    critic: str = "linear",
    progress=None,
    sampler=None,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> dict[str, Any]:
    """Run K adaptation steps on ``tasks`` and measure every π_k. Returns ``meta_test.json``'s dict.

    ``steps[k]`` has ``reward_mean`` / ``reward_std`` (over tasks), ``cost_mean`` / ``cost_max``
    (p, over tasks), ``violations`` (tasks whose measured cost exceeds a threshold), ``kl`` (mean
    over tasks of E KL(π_k ‖ π_{k−1}), 0 at k = 0), plus per-task values and diagnostics.

    Where the episodes run: ``sampler`` (a :class:`~safemeta.rollouts.SamplerBackend` with
    ``max(eval_episodes, explore_episodes)`` episodes per task; left open), or else a sampler of
    ``backend`` (``local``, ``process`` or ``ray``; ``workers``, ``address`` as in
    :func:`~safemeta.rollouts.backends.make_sampler`) with seed ``seed``, closed at the end. Every
    back-end gives the same batches for the same seed, hence the same result (timings aside).
    """
    from safemeta.rollouts.backends import make_sampler

    episodes = max(eval_episodes, explore_episodes)
    owned = sampler is None
    if owned:
        sampler = make_sampler(
            family, episodes, seed=seed, backend=backend, workers=workers, address=address
        )
    elif int(getattr(sampler, "episodes_per_task", episodes)) != episodes:
        raise UserError(
            f"the meta-test sampler runs {sampler.episodes_per_task} episodes per task; this "
            f"meta-test needs max(eval_episodes, explore_episodes) = {episodes}"
        )
    try:
        result = _meta_test(
            learner,
            family,
            tasks,
            sampler,
            steps=steps,
            explore_episodes=explore_episodes,
            eval_episodes=eval_episodes,
            gae_lambda=gae_lambda,
            critic=critic,
            progress=progress,
        )
    finally:
        if owned:
            sampler.close()
    result["sampler_backend"] = getattr(sampler, "backend", "local")
    return result


def _meta_test(
    learner,
    family,
    tasks,
    sampler,
    *,
    steps,
    explore_episodes,
    eval_episodes,
    gae_lambda,
    critic,
    progress,
) -> dict[str, Any]:
    """The body of :func:`meta_test` on an open sampler (a consumer of
    :func:`adaptation_steps`)."""
    d = np.asarray(family.thresholds, dtype=np.float64)
    out_steps = []
    record = None
    for record in adaptation_steps(
        learner,
        tasks,
        sampler,
        steps=steps,
        explore_episodes=explore_episodes,
        gae_lambda=gae_lambda,
        critic=critic,
    ):
        rewards, costs, k = record.rewards, record.costs, record.step
        adapt_info = record.infos
        entry = {
            "step": k,
            "reward_mean": float(rewards.mean()),
            "reward_std": float(rewards.std()),
            "cost_mean": costs.mean(axis=0).tolist(),
            "cost_max": costs.max(axis=0).tolist(),
            "violations": int(np.sum(np.any(costs > d, axis=1))),
            "kl": float(record.kls.mean()) if k > 0 else 0.0,
            "task_rewards": rewards.tolist(),
            "task_costs": costs.tolist(),
        }
        if adapt_info:
            entry["certification"] = {
                c: sum(1 for i in adapt_info if getattr(i, "certification", None) == c)
                for c in ("accepted", "backtracked", "rejected")
            }
            entry["predicted_costs"] = [
                np.asarray(getattr(i, "predicted_costs", [np.nan] * len(d))).tolist()
                for i in adapt_info
            ]
        out_steps.append(entry)
        if progress is not None:
            progress(k, entry)
    sampling_seconds = record.sampling_seconds if record is not None else 0.0
    adapt_seconds = record.adaptation_seconds if record is not None else 0.0
    return {
        "algo": getattr(learner, "name", type(learner).__name__),
        "tasks": [getattr(t, "task_id", str(i)) for i, t in enumerate(tasks)],
        "thresholds": d.tolist(),
        "steps": out_steps,
        "explore_episodes": explore_episodes,
        "eval_episodes": eval_episodes,
        "sampling_seconds": sampling_seconds,
        "adaptation_seconds": adapt_seconds,
    }
