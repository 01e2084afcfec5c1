"""The meta-test evaluator, shared by every algorithm: explore → adapt → evaluate, K times.

For each held-out test task, π_0 = π_φ (the meta-policy). At every step k = 0..K the evaluator
runs π_k for ``eval_episodes`` episodes (the *stochastic* policy, as it explores) and measures its
mean discounted reward and costs on the task; for k < K it then runs π_k for a *separate* batch
of ``explore_episodes`` episodes (the few-shot batch) and adapts π_k to π_{k+1} from that batch
alone with the algorithm's rule. The evaluation episodes measure, they never adapt: the learner
sees only its few-shot batches, as in deployment (and nothing is fed back into it: its
calibrated margin, if any, stays the one fitted on meta-training data). All test tasks run at
once through the shared sampler: one call per step is one vectorised batch of K·E copies.

Verdicts (:func:`cost_intervals`, :func:`verdicts`): every task-step's cost gets an interval for
its expected discounted cost J_{c_i}(π_k) (Student t over its evaluation episodes, or exact where
``exact_costs`` evaluates the policy without sampling), and the task-step is *violating* when
the interval of some constraint lies above d_i, *safe* when every interval lies at or below
d_i, *undecided* otherwise. With ``decide=True`` the evaluator draws further rounds of
``eval_episodes`` episodes of π_k on the undecided tasks (all of them in one batch, call seeds
derived from (seed, "decide", k, round), so that the default evaluation and few-shot draws, hence
the adaptation path, are those of ``decide=False``) until every task is decided or has
``max_episodes`` episodes. Each look at the data uses level 1 − α/R (α = 1 − confidence, R the
number of rounds the cap allows; Bonferroni over the looks), so a wrong verdict (an interval
that misses the truth on the wrong side of d) has probability at most α per task-step and
constraint however many rounds run, provided the t interval is valid (near-normal episode means).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from safemeta.errors import UserError
from safemeta.meta.fallback import (
    FALLBACK_MODES,
    _is_safe,
    _min_bound,
    certificate_bounds,
    check_fallback,
)
from safemeta.meta.verdicts import (  # noqa: F401 (_episode_values: importable as before)
    VERDICTS,
    Decision,
    _decide,
    _episode_values,
    _subset,
    cost_intervals,
    verdicts,
)
from safemeta.rollouts.estimate import estimate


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
    policy_ran: list | None = None
    """Per task, which policy ran at step k: ``"π_0"`` (k = 0), ``"π_k"`` (the rule's output)
    or ``"fallback"`` (the fallback policy, run in place of an uncertified π_k; see
    :func:`adaptation_steps`)."""
    cost_bounds: list | None = None
    """Per task, the certificate's upper bound on J_c of the policy that ran at step k, ``(p,)``
    (the smallest of the bounds the certificate has given on that policy so far: the test on
    its own batch at step k, the step that certified it), or None (no bound: a rule without a
    high-confidence certificate, or a policy not tested yet)."""
    certified_safe: list | None = None
    """Per task, whether ``cost_bounds`` is at or below d for every constraint (True / False),
    or None when the rule gives no high-confidence bound at all."""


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
    fallback=None,
    fallback_mode: str = "none",
    thresholds=None,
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

    Every record says, per task, which policy ran (``policy_ran``) and whether the certificate
    certified it safe on the task (``cost_bounds``, ``certified_safe``; the step k record is
    yielded after the rule's step on its batch, which is where π_k's own bound is computed).

    **Fallback** (``fallback``: a policy of the learner's policy class; ``fallback_mode``
    ``run`` or ``auto``, both run it when one is given; ``none``, the default, never does): when
    after step k the rule's output π_{k+1} is not certified safe — no bound of the certificate
    puts it at or below d (``thresholds``, default the learner's) — the next batch runs (a copy
    of) the fallback in its place, and adaptation continues from it: the rule's next step tests
    the fallback with the same bound on the batch it ran (its ``certified_safe`` says what that
    test gave) and adapts it. A fallback runs only where the rule has a high-confidence
    certificate (else nothing is ever "not certified"); it is not safer by construction: it is
    tested like any π_k. The confidence spending of the rule's state continues over the
    switch, so the union bound over the K tests holds with the fallback in the sequence.
    """
    check_fallback(fallback_mode, fallback)
    use_fallback = fallback is not None and fallback_mode != "none"
    d = np.asarray(
        getattr(learner, "thresholds", None) if thresholds is None else thresholds, np.float64
    )
    policies = [learner.policy.clone() for _ in tasks] if policies is None else list(policies)
    state = None
    kls = np.zeros(len(tasks))
    adapt_info: list = []
    few_shot_costs = None
    sampling_seconds = adapt_seconds = 0.0
    n = len(tasks)
    known: list = [None] * n  # the smallest bound the certificate gave on each current policy
    fallback_known: list = [None] * n  # ... on the fallback, on each task
    has_cert = [False] * n  # the rule gave a high-confidence bound on this task
    is_fallback = [False] * n  # the current policy is the fallback, unchanged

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

    def ran_fields():
        bounds = [None if b is None else np.asarray(b).tolist() for b in known]
        certified = [(_is_safe(b, d) if c else None) for b, c in zip(known, has_cert)]
        return bounds, certified

    for k in range(steps + 1):
        if eval_sampler is not None:
            measured = run(eval_sampler, eval_episodes)  # measures π_k, never adapts
            few_shot = run(sampler, explore_episodes) if k < steps else None
        else:
            few_shot = measured = run(sampler, explore_episodes)
        rewards, costs = measure(measured)
        ran = ["fallback" if f else ("π_0" if k == 0 else "π_k") for f in is_fallback]
        record = AdaptationStep(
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
            policy_ran=ran,
        )
        if k == steps:
            record.cost_bounds, record.certified_safe = ran_fields()
            yield record
            break
        t = time.perf_counter()
        datas = [estimate(b, lam=gae_lambda, critic=critic) for b in few_shot]
        few_shot_costs = measure(few_shot)[1]
        new_policies, adapt_info, state = learner.adapt(policies, datas, state)
        kls = np.array([float(getattr(i, "kl", np.nan)) for i in adapt_info])
        adapt_seconds += time.perf_counter() - t
        # what the certificate said on the policy that ran (its own batch's test) ...
        nxt_known = list(known)
        for i, info in enumerate(adapt_info):
            own, nxt, changed = certificate_bounds(info)
            if own is not None:
                has_cert[i] = True
                known[i] = _min_bound(known[i], own)
            if is_fallback[i]:
                fallback_known[i] = known[i]
            nxt_known[i] = nxt if changed else known[i]
            is_fallback[i] = is_fallback[i] and not changed
        record.cost_bounds, record.certified_safe = ran_fields()
        yield record
        # ... and, with a fallback, what runs next
        policies = list(new_policies)
        for i in range(n):
            if use_fallback and has_cert[i] and not _is_safe(nxt_known[i], d):
                policies[i] = fallback.clone()
                nxt_known[i] = fallback_known[i]
                is_fallback[i] = True
        known = nxt_known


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
    decision: Decision | None = None,
    fallback=None,
    fallback_mode: str = "none",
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

    Verdicts (``decision``, a :class:`Decision`; default: one round, t intervals at 95%): each
    step also has ``task_cost_intervals`` (per task and constraint ``[lower, upper]``, None for
    an infinite end), ``task_verdicts``, ``task_eval_episodes`` and the counts ``verdicts``
    (``violating`` / ``safe`` / ``undecided``); the result has ``decision`` (the settings, the
    per-look level and the rounds drawn). With ``decision.decide`` the further rounds run on
    ``sampler`` with explicit call seeds (its own counter does not move), and a task-step's
    ``task_rewards`` / ``task_costs`` (and so the step's means, maxima and ``violations``) are
    the means over all its evaluation episodes; without it every pre-existing key is the same,
    bit for bit, as before verdicts existed.

    Which policy ran and whether it was certified (every step): ``task_policy_ran`` (``π_0``,
    ``π_k`` or ``fallback``), ``task_cost_bounds`` (the certificate's upper bound on J_c of the
    policy that ran, None where there is none) and ``task_certified_safe`` (bound ≤ d for every
    constraint; None for a rule without a high-confidence certificate), with the counts
    ``policy_ran`` and ``certified_safe``. ``fallback`` / ``fallback_mode``: the fallback policy
    and when it runs (:func:`adaptation_steps`; ``none``, the default, never). The result has
    ``fallback`` (the mode and whether a fallback policy was given).
    """
    from safemeta.meta.safety_warnings import emit, meta_test_warnings
    from safemeta.rollouts.backends import make_sampler
    from safemeta.seeding import int_seed

    decision = Decision() if decision is None else decision
    decision.validate(eval_episodes)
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
            decision=decision,
            decide_seed=int_seed(seed, "decide"),
            fallback=fallback,
            fallback_mode=fallback_mode,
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
    decision: Decision | None = None,
    decide_seed: int = 0,
    fallback=None,
    fallback_mode: str = "none",
) -> dict[str, Any]:
    """The body of :func:`meta_test` on open samplers (a consumer of
    :func:`adaptation_steps`)."""
    from safemeta.seeding import int_seed

    decision = Decision() if decision is None else decision
    looks = decision.rounds(eval_episodes)
    rounds_drawn, rounds_seconds = 0, 0.0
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
        fallback=fallback,
        fallback_mode=fallback_mode,
        thresholds=d,
    ):
        rewards, costs, k = record.rewards, record.costs, record.step
        adapt_info = record.infos
        verdict = _decide(
            record, tasks, sampler, d, decision, eval_episodes, int_seed(decide_seed, k), looks
        )
        rounds_drawn += verdict.pop("rounds")
        rounds_seconds += verdict.pop("seconds")
        rewards, costs = verdict.pop("rewards"), verdict.pop("costs")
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
            **verdict,
            "task_policy_ran": list(record.policy_ran),
            "task_cost_bounds": [_finite_list(b) for b in record.cost_bounds],
            "task_certified_safe": list(record.certified_safe),
            "policy_ran": {
                name: record.policy_ran.count(name) for name in ("π_0", "π_k", "fallback")
            },
            "certified_safe": {
                str(v).lower() if v is not None else "null": record.certified_safe.count(v)
                for v in (True, False, None)
            },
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
        "decision": {
            "decide": bool(decision.decide),
            "interval": "exact" if decision.exact_costs is not None else "t",
            "confidence": float(decision.confidence),
            "max_episodes": int(decision.max_episodes or eval_episodes)
            if decision.decide
            else eval_episodes,
            "looks": looks,
            "per_look_confidence": 1.0 - (1.0 - float(decision.confidence)) / looks,
            "extra_rounds": rounds_drawn,
            "extra_rounds_seconds": rounds_seconds,  # sampling, not in sampling_seconds
        },
        "fallback": {"mode": fallback_mode, "policy": fallback is not None},
    }
    margin = getattr(learner, "margin", None)
    if callable(margin):  # the learner's safety margin m (p,) during the meta-test
        out["margin"] = [float(x) if np.isfinite(x) else None for x in margin()]
    return out


def _finite_list(bound):
    """A bound as a JSON list (None for an infinite entry), or None."""
    if bound is None:
        return None
    return [float(x) if np.isfinite(x) else None for x in bound]


__all__ = [
    "FALLBACK_MODES",
    "VERDICTS",
    "AdaptationStep",
    "Decision",
    "adaptation_steps",
    "certificate_bounds",
    "check_fallback",
    "cost_intervals",
    "meta_test",
    "verdicts",
]
