"""From a trained run to a deployed policy: ``safemeta.load(run_dir).adapt(task_or_env)``.

:func:`load` returns the run's :class:`MetaPolicy` (the meta-policy π_φ with its learner, i.e. its
adaptation rule, certificate settings and safety margin). :meth:`MetaPolicy.adapt` runs K
adaptation steps on one task — a task of the run's family (a spec, or an index into a split) or
*your own* Gymnasium environment with costs — through the library's one adaptation loop
(:func:`safemeta.meta.evaluator.adaptation_steps`, the loop of the meta-test: the shared sampler,
the shared estimator, ``learner.adapt`` with the rule state carried from step to step), and
returns the adapted policy π_K as an :class:`AdaptedPolicy` with per-step diagnostics.

A Gymnasium environment (or a function that makes one) is turned into a one-task family by the
bring-your-own machinery (:func:`safemeta.tasks.byo.family_from_gymnasium`), with the run's
thresholds, horizon and discount. Its costs are read from ``info["cost"]`` (or other ``info``
keys), from a 6-tuple ``step`` (Safety-Gymnasium's API), or from a ``cost_fn``; by default the
source is detected from one probe step.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from safemeta.deploy.adapted import AdaptedPolicy
from safemeta.deploy.certified import (
    UncertifiedPolicyError,
    UncertifiedPolicyWarning,
    step_certificate,
    uncertified_message,
)
from safemeta.deploy.env import _one_task, _probe_cost_source, env_family  # noqa: F401
from safemeta.deploy.evaluate import confidence_interval
from safemeta.deploy.mixture import MixturePolicy
from safemeta.deploy.policy import Policy, _plain
from safemeta.errors import UserError
from safemeta.seeding import int_seed

__all__ = [
    "AdaptedPolicy",
    "MetaPolicy",
    "UncertifiedPolicyError",
    "UncertifiedPolicyWarning",
    "env_family",
    "load",
]


def load(run_dir: str | os.PathLike, *, family_module: str | Sequence[str] | None = None):
    """The trained meta-policy of ``run_dir`` (newest readable checkpoint) as a :class:`MetaPolicy`.

    ``family_module``: module(s) to import first, for a run whose task family was registered from
    Python (importing them registers it); see ``safemeta test --family-module``.
    """
    from safemeta.experiments.runs.checkpoints import load_run_state

    if family_module:
        from safemeta.tasks.byo import import_family_modules

        import_family_modules(family_module)
    config, family, learner, finished = load_run_state(run_dir)
    return MetaPolicy(Path(run_dir), config, family, learner, finished_iterations=finished)


def _info_dict(info: Any) -> dict[str, Any]:
    """The diagnostics of one rule step as plain values, read generically."""
    if info is None:
        return {}
    as_dict = getattr(info, "as_dict", None)
    if callable(as_dict):
        raw = as_dict()
    elif dataclasses.is_dataclass(info):
        raw = {f.name: getattr(info, f.name) for f in dataclasses.fields(info)}
    else:
        raw = dict(getattr(info, "__dict__", {}))
    out = {}
    for key, value in raw.items():
        if key == "state":  # the rule's own memory, not a diagnostic
            continue
        plain = _plain(value)
        if isinstance(plain, str) and plain.startswith("<") and not isinstance(value, str):
            continue
        out[str(key)] = plain
    return out


def _spaces_of(family) -> tuple[np.ndarray, np.ndarray]:
    low = np.asarray(getattr(family, "action_low", -np.inf), dtype=np.float64)
    high = np.asarray(getattr(family, "action_high", np.inf), dtype=np.float64)
    return low, high


class MetaPolicy:
    """A trained run's meta-policy π_φ with its learner (rule, certificate settings, margin).

    Made by :func:`safemeta.load`. Attributes: ``run_dir``, ``config`` (the run's
    ``TrainConfig``), ``family`` (the task family), ``learner`` (the meta-learner with the
    checkpoint loaded), ``thresholds`` (d) and ``cost_names``.
    """

    def __init__(self, run_dir: Path, config, family, learner, *, finished_iterations=None):
        self.run_dir = Path(run_dir)
        self.config = config
        self.family = family
        self.learner = learner
        self.thresholds = np.asarray(family.thresholds, dtype=np.float64)
        self.cost_names = tuple(family.cost_names)
        #: iterations the meta-policy was trained for (None: unknown) and the planned ones
        self.finished_iterations = None if finished_iterations is None else int(finished_iterations)
        self.planned_iterations = int(config.iterations)

    def __repr__(self) -> str:
        return (
            f"MetaPolicy(run_dir='{self.run_dir}', algo={self.config.algo!r}, "
            f"family={self.family.name!r}, thresholds={self.thresholds.tolist()})"
        )

    # --- metadata --------------------------------------------------------------------------
    def _metadata(self) -> dict[str, Any]:
        from safemeta import __version__

        c = self.config
        return {
            "safemeta_version": __version__,
            "run_dir": str(self.run_dir),
            "algo": c.algo,
            "family": c.tasks,
            "task_overrides": dict(c.task_overrides),
            "task_family": dict(c.task_family),
            "thresholds": self.thresholds.tolist(),
            "cost_names": list(self.cost_names),
            "horizon": int(self.family.horizon),
            "gamma": float(self.family.gamma),
            "test_seed": int(c.test.seed),
            "gae_lambda": float(c.estimation.gae_lambda),
            "critic": c.estimation.critic,
            "meta_iteration": self.finished_iterations,
            "planned_iterations": self.planned_iterations,
        }

    @property
    def policy(self) -> Policy:
        """The meta-policy π_φ itself (π_0 of every adaptation), as a deployable Policy."""
        low, high = _spaces_of(self.family)
        return Policy(
            self.learner.policy, action_low=low, action_high=high, metadata=self._metadata()
        )

    def task(self, index: int, split: str = "test", seed: int | None = None):
        """Task ``index`` of ``split`` (drawn as the meta-test draws, with ``config.test.seed``)."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise UserError(f"a task index must be a non-negative integer, got {index!r}")
        seed = self.config.test.seed if seed is None else int(seed)
        return self.family.sample(split, int(index) + 1, seed)[int(index)]

    def _resolve(self, task_or_env, split, cost, horizon):
        """(family, task, description) for ``adapt``'s first argument."""
        from safemeta.tasks.base import TaskSpec

        if isinstance(task_or_env, (int, np.integer)) and not isinstance(task_or_env, bool):
            task = self.task(int(task_or_env), split)
            self._warn_beyond_meta_test(int(task_or_env), split)
            return self.family, task, {"kind": "index", "split": split, "index": int(task_or_env)}
        template = self.family.sample(self.family.splits[0], 1, 0)[0]
        if type(task_or_env) is type(template):  # a task of the run's family, whatever its class
            return self.family, task_or_env, {"kind": "spec"}
        is_env = callable(getattr(task_or_env, "step", None)) or callable(task_or_env)
        if isinstance(task_or_env, TaskSpec) or (
            dataclasses.is_dataclass(task_or_env) and not is_env
        ):
            raise UserError(
                f"the task is a {type(task_or_env).__name__}, but the run's family "
                f"'{self.family.name}' has {type(template).__name__} tasks: pass one of those "
                "(e.g. from family.sample_test), a task index, or a Gymnasium env with costs"
            )
        if not is_env:
            raise UserError(
                f"adapt() takes a task of the run's family '{self.family.name}' (a "
                f"{type(template).__name__}, e.g. meta.task(0) or family.sample_test(1, seed)[0]), "
                f"a task index, or a Gymnasium env / env factory with costs; got "
                f"{type(task_or_env).__name__}"
            )
        family = env_family(
            task_or_env,
            thresholds=self.thresholds.tolist(),
            horizon=self.family.horizon if horizon is None else horizon,
            gamma=self.family.gamma,
            cost=cost,
            cost_names=self.cost_names,
        )
        for attr in ("obs_dim", "act_dim"):
            have, want = int(getattr(family, attr)), int(getattr(self.family, attr))
            if have != want:
                raise UserError(
                    f"your environment has {attr}={have}, but the meta-policy was trained on "
                    f"'{self.family.name}' with {attr}={want}; adapt needs the same spaces"
                )
        task = family.sample("test", 1, 0)[0]
        return family, task, {"kind": "env", "env": type(task_or_env).__name__}

    def _warn_beyond_meta_test(self, index: int, split: str) -> None:
        """Say so when a task index lies beyond the tasks the run's meta-test used."""
        n = int(self.config.test.num_tasks)
        if split == "test" and index >= n:
            warnings.warn(
                f"task index {index} is beyond the {n} test tasks of the run's meta-test "
                f"(indices 0..{n - 1}, test.num_tasks); it is still a valid draw of split "
                f"'{split}', one that meta_test.json does not show",
                stacklevel=4,
            )

    def _fallback_policy(self, given=None):
        """The fallback policy as ``(module, description)``, or ``None`` (no fallback: π_0).

        ``given`` (what the user passed to :meth:`adapt`) first: a :class:`Policy`, a torch
        module of the meta-policy's class, or the path of a saved policy (``Policy.save``);
        else the one the run kept (``learner.fallback_policy()``: π_s, the safest meta-iterate
        of ``safe-meta-dual``, ``safe-pce``'s simultaneously-feasible policy), else ``None``.
        The module must have the meta-policy's class and sizes (the rule adapts it).
        """
        if given is None:
            keep = getattr(self.learner, "fallback_policy", None)
            module = keep() if callable(keep) else None
            if module is None:
                return None
            describe = getattr(self.learner, "fallback_description", None)
            return module, (describe() if callable(describe) else None) or "π_s"
        what = "the fallback policy"
        if isinstance(given, (str, os.PathLike)):
            what = f"the fallback policy '{given}'"
            if not Path(given).is_file():
                raise UserError(
                    f"{what} does not exist: pass the path of a policy file written by "
                    "Policy.save (e.g. by safemeta adapt --out)"
                )
            given = Policy.load(given)
        module = getattr(given, "module", given) if isinstance(given, Policy) else given
        return self._compatible(module, what), what.replace("the fallback policy", "fallback")

    def _compatible(self, module, what: str):
        """A copy of ``module`` as a policy of the meta-policy's class (UserError if not)."""
        import torch

        target = self.learner.policy
        if not isinstance(module, torch.nn.Module):
            raise UserError(
                f"{what} is a {type(module).__name__}: pass a safemeta Policy, a torch module of "
                f"the meta-policy's class ({type(target).__name__}) or the path of a saved policy"
            )
        out = target.clone()
        try:
            if type(module) is not type(target):
                raise RuntimeError(f"class {type(module).__name__}")
            out.load_state_dict(module.state_dict())
        except (RuntimeError, KeyError) as exc:
            detail = " ".join(str(exc).split())[:200]
            raise UserError(
                f"{what} does not fit the meta-policy ({type(target).__name__} with "
                f"obs_dim={target.obs_dim}, act_dim={target.act_dim}): {detail}; pass a policy "
                "of the same class and sizes (the adaptation rule adapts it)"
            ) from exc
        return out

    # --- adaptation --------------------------------------------------------------------------
    def adapt(
        self,
        task_or_env,
        steps: int | None = None,
        episodes: int | None = None,
        seed: int = 0,
        *,
        split: str = "test",
        cost: Any = None,
        horizon: int | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
        require_certified: bool = False,
        confidence: float = 0.95,
        hand_over: str = "certified",
        fallback: Any = None,
        fallback_mode: str | None = None,
    ) -> AdaptedPolicy:
        """Adapt π_φ to one task in ``steps`` steps of ``episodes`` episodes each; returns π_K.

        Args:
            task_or_env: a task spec of the run's family, an index into ``split`` (drawn with
                the run's ``test.seed``, as the meta-test draws), or a Gymnasium environment /
                environment factory with costs (see :func:`env_family` and ``cost``).
            steps: K (default: the run's ``test.steps``).
            episodes: E, the few-shot batch of every step (default: ``test.explore_episodes``).
                π_k's measured reward and costs in the diagnostics are the means over these
                same E episodes (the learner never sees other data).
            seed: the seed of the episodes; the same seed gives the same policy.
            split: the split of an index.
            cost: where your environment's costs are (``env_family``'s ``cost``).
            horizon: episode length on your environment (default: the run's).
            progress: called with each step's diagnostics as they come.
            require_certified: raise :class:`UncertifiedPolicyError` instead of handing over a
                policy that no step's certificate accepted.
            confidence: level of the per-step cost intervals (``cost_intervals``) in the
                diagnostics and messages.
            hand_over: ``certified`` (default): the last certified policy, as below; ``last``:
                π_K whatever certified it (a learner with its own safety mechanism and no
                certificate, e.g. ``safe-pce``'s mixture); an uncertified π_K is still
                recorded as such, warned about, and refused under ``require_certified``.
            fallback: a fallback policy (a :class:`Policy`, a torch module of the meta-policy's
                class, or the path of a saved policy); default: the one the run kept, if any
                (π_s, see :meth:`_fallback_policy`).
            fallback_mode: ``none`` (never use a fallback), ``run`` (a fallback is required)
                or ``auto`` (use one when there is one): when the rule's output is not
                certified safe on the task, the next batch runs the fallback in its place
                (:func:`~safemeta.meta.evaluator.adaptation_steps`), and when no step is
                certified the fallback is handed over instead of π_0. Default: ``auto`` when
                ``fallback`` is given, else the run's ``test.fallback``.

        Every step's diagnostics say which policy ran on its batch (``policy_ran``: ``π_0``,
        ``π_k`` or ``fallback``), the certificate's bound on its cost (``cost_bound``) and
        whether that bound certified it safe (``certified_safe``; None for a rule without a
        high-confidence certificate).

        What comes back is the last *certified* policy: π_j for the last step j whose
        certificate accepted it (the ``dual`` rule's high-confidence or plug-in certificate; a
        rejected step keeps π_j, so this is π_K), or, when no step was certified, π_0 (the
        meta-policy, which no certificate covers) — or, with a fallback in use (``fallback``,
        ``fallback_mode``), the fallback, certified only when the bound of a batch it ran put it
        at or below d — with an :class:`UncertifiedPolicyWarning` when uncertified. A step
        whose output did not run (the fallback ran in its place) certifies nothing. A rule without a
        certificate (``cpo``, ``crpo``, ``pg``, ...) certifies nothing, so with it adapt returns
        π_0 and says so. The result's ``certified`` and ``metadata["certificate"]`` record it.

        The adaptation is the meta-test's loop (:func:`~safemeta.meta.evaluator.adaptation_steps`)
        on one task: at step k, E episodes of π_k; then π_{k+1} = the learner's rule on them,
        with the rule's state carried from step to step. The learner is restored afterwards, so
        adapting twice with the same seed gives the same result.
        """
        if hand_over not in ("certified", "last"):
            raise UserError(f"hand_over must be 'certified' or 'last', got {hand_over!r}")
        from safemeta.meta.evaluator import adaptation_steps
        from safemeta.rollouts.sampler import Sampler

        tc = self.config.test
        steps = tc.steps if steps is None else steps
        episodes = tc.explore_episodes if episodes is None else episodes
        for name, value, low in (("steps", steps, 0), ("episodes", episodes, 1)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise UserError(f"{name} must be an integer >= {low}, got {value!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UserError(f"seed must be a non-negative integer, got {seed!r}")
        if not 0.0 < confidence < 1.0:
            raise UserError(f"confidence must be in (0, 1), got {confidence!r}")
        family, task, source = self._resolve(task_or_env, split, cost, horizon)
        if fallback_mode is None:
            fallback_mode = "auto" if fallback is not None else getattr(tc, "fallback", "none")
        from safemeta.meta.evaluator import check_fallback

        check_fallback(fallback_mode, True, name="fallback_mode")  # the mode, before any load
        found = None if fallback_mode == "none" else self._fallback_policy(fallback)
        check_fallback(
            fallback_mode,
            found,
            name="fallback_mode",
            setting="fallback_mode",
            kept="the run kept none",
            how="with fallback=..., safemeta adapt --fallback PATH",
        )
        fallback_module, fallback_name = found if found is not None else (None, None)
        d = self.thresholds
        saved = copy.deepcopy(self.learner.state_dict())
        diagnostics: list[dict[str, Any]] = []
        policies: list[Any] = []
        certificates: list[dict[str, Any] | None] = []  # per step k: what certified π_k
        sampler = Sampler(family, int(episodes), seed=int_seed(int(seed), "adapt"))
        try:
            for record in adaptation_steps(
                self.learner,
                [task],
                sampler,
                steps=int(steps),
                explore_episodes=int(episodes),
                gae_lambda=self.config.estimation.gae_lambda,
                critic=self.config.estimation.critic,
                fallback=fallback_module,
                fallback_mode=fallback_mode,
                thresholds=d,
            ):
                costs = record.costs[0]
                batch = record.batches[0]
                per_episode = batch.episode_costs(getattr(batch, "gamma", None)).double().numpy()
                entry: dict[str, Any] = {
                    "step": record.step,
                    "reward": float(record.rewards[0]),
                    "costs": costs.tolist(),
                    "cost_intervals": [
                        list(confidence_interval(per_episode[:, i], confidence)[1:])
                        for i in range(per_episode.shape[1])
                    ],
                    "confidence": float(confidence),
                    "thresholds": d.tolist(),
                    "within_thresholds": bool(np.all(costs <= d)),
                    "episodes": int(episodes),
                    "policy_ran": record.policy_ran[0],
                    "cost_bound": record.cost_bounds[0],
                    "certified_safe": record.certified_safe[0],
                }
                certificate = None
                if record.infos:
                    raw = record.infos[0]
                    info = _info_dict(raw)
                    entry["certification"] = info.get("certification")
                    pred = info.get("predicted_costs")
                    entry["predicted_costs"] = pred if isinstance(pred, list) else None
                    entry["kl"] = info.get("kl")
                    entry["rule"] = info
                    # the step's certificate is about its output, which did not run when the
                    # fallback ran in its place
                    if entry["policy_ran"] != "fallback":
                        certificate = step_certificate(raw)
                    if certificate is not None:
                        certificate["step"] = int(record.step)
                entry["certified"] = certificate is not None
                diagnostics.append(entry)
                certificates.append(certificate)
                policies.append(record.policies[0])
                if progress is not None:
                    progress(entry)
        finally:
            sampler.close()
            self.learner.load_state_dict(saved)
        meta = self._metadata()
        if family is not self.family:
            meta["env"] = source.get("env")
        else:
            meta["task"] = _task_dict(task)
        meta["adaptation"] = {
            "source": source,
            "steps": diagnostics,
            "num_steps": int(steps),
            "episodes": int(episodes),
            "seed": int(seed),
            "fallback_mode": fallback_mode,
            "fallback": fallback_name,
        }
        chosen = max((k for k, c in enumerate(certificates) if c is not None), default=None)
        if hand_over == "last" and chosen != len(policies) - 1:
            final, record_of = (
                policies[-1],
                {
                    "certified": False,
                    "policy_step": len(policies) - 1,
                    "policy": f"π_{len(policies) - 1}",
                    "kind": None,
                    "bound": None,
                    "reason": self._uncertified_reason(diagnostics),
                },
            )
        elif chosen is not None:
            final, record_of = policies[chosen], dict(certificates[chosen])
            record_of.update(policy_step=chosen, certified=True, reason=None)
        elif fallback_module is None:
            final = policies[0]
            record_of = {
                "certified": False,
                "policy_step": 0,
                "policy": "π_0",
                "kind": None,
                "bound": None,
                "reason": self._uncertified_reason(diagnostics),
            }
        else:  # the fallback, certified when a batch it ran gave a bound ≤ d
            ran = [k for k, s in enumerate(diagnostics) if s["policy_ran"] == "fallback"]
            safe = [k for k in ran if diagnostics[k]["certified_safe"]]
            final = policies[safe[-1]] if safe else fallback_module
            record_of = {
                "certified": bool(safe),
                "policy_step": safe[-1] if safe else None,
                "policy": "fallback",
                "fallback": fallback_name,
                "kind": "high-confidence" if safe else None,
                "bound": diagnostics[safe[-1]]["cost_bound"] if safe else None,
                "reason": None
                if safe
                else self._uncertified_reason(diagnostics)
                + (
                    "; the fallback ran but no batch certified it"
                    if ran
                    else "; the fallback never ran on the task"
                ),
            }
        meta["certified"] = bool(record_of["certified"])
        meta["certificate"] = record_of
        low, high = _spaces_of(family)
        if getattr(final, "is_episode_mixture", False):  # safe-pce: a per-episode mixture
            policy = MixturePolicy.from_actor(
                final, action_low=low, action_high=high, metadata=meta, seed=seed
            )
        else:
            policy = AdaptedPolicy(
                final, action_low=low, action_high=high, metadata=meta, seed=seed
            )
        if not meta["certified"]:
            name = source.get("env") or (
                f"{source['split']}-{source['index']}" if source["kind"] == "index" else
                getattr(task, "task_id", "the task")
            )  # fmt: skip
            message = uncertified_message(policy, f"task {name}", would=require_certified)
            if require_certified:
                raise UncertifiedPolicyError(message, policy)
            warnings.warn(UncertifiedPolicyWarning(message), stacklevel=2)
        return policy

    def _uncertified_reason(self, diagnostics: list[dict[str, Any]]) -> str:
        rule = getattr(self.learner, "rule_name", "")
        if len(diagnostics) <= 1:
            return "no adaptation step was taken (steps=0), so no certificate tested a policy"
        if not rule:
            return (
                f"learner '{self.config.algo}' has no adaptation rule with a certificate, so it "
                "certifies no policy"
            )
        if rule != "dual":
            return f"rule '{rule}' has no certificate, so it certifies no policy"
        counts: dict[str, int] = {}
        for s in diagnostics[1:]:
            key = str(s.get("certification"))
            counts[key] = counts.get(key, 0) + 1
        made = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
        return f"the certificate accepted none of the {len(diagnostics) - 1} steps ({made})"


def _task_dict(task) -> dict[str, Any]:
    """A task spec as plain values (its class name and fields), for the policy's metadata."""
    if not dataclasses.is_dataclass(task):
        return {"class": type(task).__name__, "repr": repr(task)}
    fields = {f.name: _plain(getattr(task, f.name)) for f in dataclasses.fields(task)}
    return {"class": type(task).__name__, "fields": fields}
