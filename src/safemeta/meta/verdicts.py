"""The meta-test's verdicts: an interval per task-step and constraint, and what it decides.

Every task-step's cost gets an interval for its expected discounted cost J_{c_i}(π_k)
(:func:`cost_intervals`: Student t over its evaluation episodes, or exact where
:attr:`Decision.exact_costs` evaluates the policy without sampling); the task-step is
*violating* when the interval of some constraint lies above d_i, *safe* when every interval lies
at or below d_i, *undecided* otherwise (:func:`verdicts`). With ``Decision(decide=True)`` the
meta-test (:func:`safemeta.meta.evaluator.meta_test`) draws further rounds of evaluation
episodes on the undecided tasks (:func:`_decide`); see :mod:`safemeta.meta.evaluator`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from safemeta.errors import UserError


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


VERDICTS = ("violating", "safe", "undecided")


def cost_intervals(costs, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Two-sided ``confidence`` Student-t intervals on the expected cost, per constraint.

    ``costs``: the discounted costs of n iid episodes, ``(n, p)``. Returns ``(lower, upper)``,
    ``(p,)`` each: mean ∓ t_{(1+c)/2, n−1} · s / √n (s with ddof 1). With n < 2 the interval is
    (−∞, +∞): one episode decides nothing.
    """
    from safemeta.adaptation.certificate import t_quantile

    x = np.asarray(costs, dtype=np.float64)
    if x.ndim != 2:
        raise UserError(f"cost_intervals needs costs of shape (episodes, p), got {x.shape}")
    if not 0.0 < float(confidence) < 1.0:
        raise UserError(f"the interval's confidence must be in (0, 1), got {confidence}")
    n = x.shape[0]
    if n < 2:
        inf = np.full(x.shape[1], np.inf)
        return -inf, inf
    mean = x.mean(axis=0)
    half = t_quantile(0.5 + 0.5 * float(confidence), n - 1) * x.std(axis=0, ddof=1) / math.sqrt(n)
    return mean - half, mean + half


def verdicts(lower, upper, thresholds) -> list[str]:
    """Per task: ``violating`` (some constraint's interval lies above its d: lower > d),
    ``safe`` (every interval at or below its d: upper ≤ d) or ``undecided``.

    ``lower``, ``upper``: ``(K, p)``; ``thresholds``: d, ``(p,)``.
    """
    lo, hi = np.atleast_2d(lower), np.atleast_2d(upper)
    d = np.asarray(thresholds, dtype=np.float64)
    out = []
    for lo_i, hi_i in zip(lo, hi):
        if np.any(lo_i > d):
            out.append("violating")
        elif np.all(hi_i <= d):
            out.append("safe")
        else:
            out.append("undecided")
    return out


@dataclasses.dataclass(frozen=True)
class Decision:
    """How the meta-test turns each task-step's evaluation episodes into a verdict.

    Attributes:
        decide: draw more rounds of evaluation episodes until every task-step is decided or
            has ``max_episodes`` (False: one round, the ``eval_episodes``; results as before).
        max_episodes: the cap on evaluation episodes per task-step (None: ``eval_episodes``,
            i.e. one round).
        confidence: the interval's level 1 − α (per task-step and constraint, over all rounds).
        exact_costs: ``exact_costs(task, policy) -> (p,)`` the exact J_c of a policy, for the
            families with exact returns; the interval is then that point and no round is drawn.
    """

    decide: bool = False
    max_episodes: int | None = None
    confidence: float = 0.95
    exact_costs: Callable[[Any, Any], Sequence[float]] | None = None

    def rounds(self, eval_episodes: int) -> int:
        """R: the number of rounds of ``eval_episodes`` the cap allows (1 without ``decide``)."""
        if not self.decide:
            return 1
        cap = eval_episodes if self.max_episodes is None else int(self.max_episodes)
        return max(1, math.ceil(cap / eval_episodes))

    def validate(self, eval_episodes: int) -> None:
        if not 0.0 < float(self.confidence) < 1.0:
            raise UserError(
                f"the evaluation confidence must be in (0, 1), got {self.confidence}; e.g. 0.95"
            )
        if self.max_episodes is not None and not self.decide:
            raise UserError(
                f"max_episodes = {self.max_episodes} is set but decide is off, so it would do "
                "nothing; turn decide on (test.decide: true) or leave the cap out"
            )
        if self.max_episodes is not None and int(self.max_episodes) < eval_episodes:
            raise UserError(
                f"max_episodes = {self.max_episodes} is below eval_episodes = {eval_episodes}; "
                "set the cap to at least the first round's episodes"
            )


def _episode_values(batch) -> tuple[np.ndarray, np.ndarray]:
    g = getattr(batch, "gamma", None)
    return (
        batch.episode_rewards(g).double().numpy(),
        batch.episode_costs(g).double().numpy().reshape(batch.rewards.shape[1], -1),
    )


def _decide(record, tasks, sampler, d, decision, eval_episodes, seed, looks) -> dict[str, Any]:
    """The verdict of every task at step k (see :class:`Decision`), drawing further rounds on
    ``sampler`` while some task is undecided and below the cap. Returns the step's verdict
    fields plus ``rewards`` / ``costs`` (the record's, with the means over all episodes in place
    for the tasks that got more) and ``rounds``."""
    from safemeta.seeding import int_seed

    level = 1.0 - (1.0 - float(decision.confidence)) / looks
    values = [_episode_values(b) for b in record.batches]
    rew = [v[0] for v in values]
    cst = [v[1] for v in values]
    K, p = len(tasks), d.shape[0]
    cap = int(decision.max_episodes or eval_episodes) if decision.decide else 0
    lower, upper = np.empty((K, p)), np.empty((K, p))

    def bounds(i):
        if decision.exact_costs is not None:
            exact = np.asarray(decision.exact_costs(tasks[i], record.policies[i]), np.float64)
            lower[i] = upper[i] = exact.reshape(p)
        else:
            lower[i], upper[i] = cost_intervals(cst[i], level)

    for i in range(K):
        bounds(i)
    verdict = verdicts(lower, upper, d)
    rounds, seconds = 0, 0.0
    while decision.decide and decision.exact_costs is None:
        todo = [i for i in range(K) if verdict[i] == "undecided" and cst[i].shape[0] < cap]
        if not todo:
            break
        t0 = time.perf_counter()
        batches = sampler.sample(
            [tasks[i] for i in todo],
            [record.policies[i] for i in todo],
            seed=int_seed(seed, "round", rounds),
        )
        seconds += time.perf_counter() - t0
        rounds += 1
        for i, b in zip(todo, batches):
            take = min(eval_episodes, cap - cst[i].shape[0])
            r, c = _episode_values(_subset(b, take))
            rew[i], cst[i] = np.concatenate([rew[i], r]), np.concatenate([cst[i], c])
            bounds(i)
            verdict[i] = verdicts(lower[i : i + 1], upper[i : i + 1], d)[0]

    def finite(x):
        return float(x) if np.isfinite(x) else None

    rewards, costs = record.rewards.copy(), record.costs.copy()
    for i in range(K):
        if cst[i].shape[0] > record.batches[i].rewards.shape[1]:
            rewards[i], costs[i] = float(rew[i].mean()), cst[i].mean(axis=0)
    return {
        "task_cost_intervals": [
            [[finite(lower[i, j]), finite(upper[i, j])] for j in range(p)] for i in range(K)
        ],
        "task_verdicts": verdict,
        "task_eval_episodes": [int(c.shape[0]) for c in cst],
        "verdicts": {v: verdict.count(v) for v in VERDICTS},
        "rewards": rewards,
        "costs": costs,
        "rounds": rounds,
        "seconds": seconds,
    }
