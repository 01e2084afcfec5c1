"""The meta-test evaluator, shared by every algorithm: explore → adapt → evaluate, K times.

For each held-out test task, π_0 = π_φ (the meta-policy). At every step k = 0..K the evaluator
runs π_k for ``eval_episodes`` episodes (the *stochastic* policy, as it explores) and measures its
mean discounted reward and costs on the task; for k < K it then runs π_k for a *separate* batch
of ``explore_episodes`` episodes (the few-shot batch) and adapts π_k to π_{k+1} from that batch
alone with the algorithm's rule. The evaluation episodes measure, they never adapt: the learner
sees only its few-shot batches, as in deployment (and nothing is fed back into it: its
calibrated margin, if any, stays the one fitted on meta-training data). All test tasks run at
once through the shared sampler.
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
    few_shot_costs: np.ndarray | None = None
    """Mean discounted cost per task of the few-shot batch that adapted π_{k−1} into π_k
    (what the learner saw), ``(K, p)``; None at k = 0."""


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
    eval_sampler=None,
    eval_episodes: int | None = None,
) -> Iterator[AdaptationStep]:
    """The one adaptation loop: explore → adapt, K times, yielding every π_k (k = 0..K).

    The learner sees only its few-shot batches: for k < K, ``sampler`` runs π_k on every task
    and the first ``explore_episodes`` episodes go through the shared estimator into
    ``learner.adapt(policies, datas, state)``, the rule ``state`` carried from step to step.
    Nothing else reaches the learner (no ``observe``).

    How π_k is measured (mean discounted reward and costs per task, in the yielded record):
    with ``eval_sampler`` (the meta-test), on a separate batch of π_k from it (its first
    ``eval_episodes`` episodes, all by default), drawn before the few-shot batch and never
    adapted from; without (deployment, where there is no other data), on the few-shot batch
    itself. π_0 is a clone of ``learner.policy`` (or ``policies``). The meta-test
    (:func:`meta_test`) and deployment (:meth:`safemeta.deploy.MetaPolicy.adapt`) both run this
    loop.
    """
    policies = [learner.policy.clone() for _ in tasks] if policies is None else list(policies)
    state = None
    kls = np.zeros(len(tasks))
    adapt_info: list = []
    few_shot_costs = None
    sampling_seconds = adapt_seconds = 0.0

    def run(smp, episodes):
        nonlocal sampling_seconds
        t = time.perf_counter()
        out = smp.sample(tasks, policies)
        sampling_seconds += time.perf_counter() - t
        return out if episodes is None else [_subset(b, episodes) for b in out]

    def measure(batches):
        gammas = [getattr(b, "gamma", None) for b in batches]
        rewards = np.array([float(b.episode_rewards(g).mean()) for b, g in zip(batches, gammas)])
        costs = np.stack(
            [b.episode_costs(g).mean(0).double().numpy() for b, g in zip(batches, gammas)]
        )
        return rewards, costs

    for k in range(steps + 1):
        if eval_sampler is not None:
            measured = run(eval_sampler, eval_episodes)  # measures π_k, never adapts
            few_shot = run(sampler, explore_episodes) if k < steps else None
        else:
            few_shot = measured = run(sampler, explore_episodes)
        rewards, costs = measure(measured)
        yield AdaptationStep(
            k,
            list(policies),
            measured,
            rewards,
            costs,
            list(adapt_info),
            kls.copy(),
            sampling_seconds,
            adapt_seconds,
            few_shot_costs,
        )
        if k == steps:
            break
        t = time.perf_counter()
        datas = [estimate(b, lam=gae_lambda, critic=critic) for b in few_shot]
        few_shot_costs = measure(few_shot)[1]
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
    few_shot_sampler=None,
) -> dict[str, Any]:
    """Run K adaptation steps on ``tasks`` and measure every π_k. Returns ``meta_test.json``'s dict.

    ``steps[k]`` has ``reward_mean`` / ``reward_std`` (over tasks), ``cost_mean`` / ``cost_max``
    (p, over tasks), ``violations`` (tasks whose measured cost exceeds a threshold), ``kl`` (mean
    over tasks of E KL(π_k ‖ π_{k−1}), 0 at k = 0), ``certification`` and ``status`` counts of
    the steps that made π_k, ``stalled`` (of those: rejected or recovery steps), plus per-task
    values and diagnostics. The evaluation episodes of π_k and its few-shot batch are separate
    draws; only the few-shot batch reaches the learner (see :func:`adaptation_steps`). Warnings
    (a margin above d/2, ≥ 80% of the steps stalled; :mod:`safemeta.meta.safety_warnings`) are
    printed on stderr and kept under ``warnings``.

    Where the episodes run: ``sampler`` (a :class:`~safemeta.rollouts.SamplerBackend` with
    ``eval_episodes`` episodes per task: the evaluation episodes; left open) and
    ``few_shot_sampler`` (``explore_episodes`` per task; left open), or else samplers of
    ``backend`` (``local``, ``process`` or ``ray``; ``workers``, ``address`` as in
    :func:`~safemeta.rollouts.backends.make_sampler`) with seeds ``seed`` (evaluation) and
    ``int_seed(seed, "few-shot")``, closed at the end (the few-shot sampler runs on the
    evaluation sampler's workers: ``sampler.share``). Every back-end gives the same batches for
    the same seed, hence the same result (timings aside).
    """
    from safemeta.meta.safety_warnings import emit, meta_test_warnings
    from safemeta.rollouts.backends import make_sampler
    from safemeta.seeding import int_seed

    owned = []
    for given, episodes, what in (
        (sampler, eval_episodes, "eval_episodes"),
        (few_shot_sampler, explore_episodes, "explore_episodes"),
    ):
        if given is not None and int(getattr(given, "episodes_per_task", episodes)) != episodes:
            raise UserError(
                f"the meta-test sampler runs {given.episodes_per_task} episodes per task; this "
                f"meta-test needs {what} = {episodes}"
            )
    try:
        if sampler is None:
            sampler = make_sampler(
                family, eval_episodes, seed=seed, backend=backend, workers=workers, address=address
            )
            owned.append(sampler)
        if few_shot_sampler is None:
            few_seed = int_seed(seed, "few-shot")
            if hasattr(sampler, "share"):  # on the same workers: no second pool to start
                few_shot_sampler = sampler.share(explore_episodes, seed=few_seed)
            else:
                few_shot_sampler = make_sampler(
                    family,
                    explore_episodes,
                    seed=few_seed,
                    backend=backend,
                    workers=workers,
                    address=address,
                )
            owned.insert(0, few_shot_sampler)  # closed before a sampler it may share
        result = _meta_test(
            learner,
            family,
            tasks,
            sampler,
            few_shot_sampler,
            steps=steps,
            explore_episodes=explore_episodes,
            eval_episodes=eval_episodes,
            gae_lambda=gae_lambda,
            critic=critic,
            progress=progress,
        )
    finally:
        for s in owned:
            s.close()
    result["sampler_backend"] = getattr(sampler, "backend", "local")
    meta = getattr(learner, "meta", None)
    result["warnings"] = meta_test_warnings(
        result, miss_rate=getattr(meta, "calibration_miss_rate", None)
    )
    emit(result["warnings"])
    return result


def _meta_test(
    learner,
    family,
    tasks,
    sampler,
    few_shot_sampler,
    *,
    steps,
    explore_episodes,
    eval_episodes,
    gae_lambda,
    critic,
    progress,
) -> dict[str, Any]:
    """The body of :func:`meta_test` on open samplers (a consumer of
    :func:`adaptation_steps`)."""
    d = np.asarray(family.thresholds, dtype=np.float64)
    out_steps = []
    record = None
    for record in adaptation_steps(
        learner,
        tasks,
        few_shot_sampler,
        steps=steps,
        explore_episodes=explore_episodes,
        gae_lambda=gae_lambda,
        critic=critic,
        eval_sampler=sampler,
        eval_episodes=eval_episodes,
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
            certs = [getattr(i, "certification", None) for i in adapt_info]
            statuses = [str(getattr(i, "status", "ok")) for i in adapt_info]
            entry["certification"] = {
                c: certs.count(c) for c in ("accepted", "backtracked", "rejected")
            }
            entry["status"] = {s: statuses.count(s) for s in sorted(set(statuses))}
            entry["stalled"] = sum(
                1 for c, s in zip(certs, statuses) if c == "rejected" or s == "recovery"
            )
            entry["few_shot_cost_mean"] = record.few_shot_costs.mean(axis=0).tolist()
            entry["predicted_costs"] = [
                np.asarray(getattr(i, "predicted_costs", [np.nan] * len(d))).tolist()
                for i in adapt_info
            ]
        out_steps.append(entry)
        if progress is not None:
            progress(k, entry)
    sampling_seconds = record.sampling_seconds if record is not None else 0.0
    adapt_seconds = record.adaptation_seconds if record is not None else 0.0
    out = {
        "algo": getattr(learner, "name", type(learner).__name__),
        "tasks": [getattr(t, "task_id", str(i)) for i, t in enumerate(tasks)],
        "thresholds": d.tolist(),
        "steps": out_steps,
        "explore_episodes": explore_episodes,
        "eval_episodes": eval_episodes,
        "evaluation": "separate",  # the evaluation episodes are never the few-shot batch
        "sampling_seconds": sampling_seconds,
        "adaptation_seconds": adapt_seconds,
    }
    margin = getattr(learner, "margin", None)
    if callable(margin):  # the learner's safety margin m (p,) during the meta-test
        out["margin"] = [float(x) if np.isfinite(x) else None for x in margin()]
    return out
